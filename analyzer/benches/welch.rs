//! One update of the analyzer's streaming Welch estimator (the live PSD of
//! `analyzer live`): the `step` new samples that complete a segment, one Hann
//! windowed real FFT of `nperseg` points, the periodogram into the ring and
//! the running sum, then reading the mean PSD. Settings are the live view's
//! defaults (20 kHz, 4096 points, 50 % overlap, 16 segments averaged), so
//! the figure is what the analyzer pays every 2048 samples (102 ms of data).

use analyzer::live::{DEFAULT_NPERSEG, DEFAULT_SEGMENTS};
use criterion::{Criterion, criterion_group, criterion_main};
use spectra::{WelchAccumulator, WelchConfig, Window};
use std::hint::black_box;

fn welch_update(c: &mut Criterion) {
    let config = WelchConfig::new(20_000.0, DEFAULT_NPERSEG, Window::Hann);
    let step = config.step();
    let mut welch = WelchAccumulator::new(config, DEFAULT_SEGMENTS).expect("live defaults");
    // A tracking-error-like signal: two lines plus a deterministic broadband part.
    let signal: Vec<f64> = (0..(DEFAULT_NPERSEG * 4))
        .map(|k| {
            let t = k as f64 / 20_000.0;
            0.02 * (std::f64::consts::TAU * 100.0 * t).sin()
                + 0.01 * (std::f64::consts::TAU * 150.0 * t).sin()
                + 1e-3 * ((k as f64 * 0.618_033_988_7).fract() - 0.5)
        })
        .collect();
    // Fill the ring so every measured update also subtracts a retired segment.
    for _ in 0..DEFAULT_SEGMENTS + 1 {
        welch.push_slice(&signal[..step]);
    }
    welch.push_slice(&signal[..DEFAULT_NPERSEG]);
    let mut offset = 0;
    c.bench_function("welch_update", |b| {
        b.iter(|| {
            let chunk = &signal[offset..offset + step];
            offset = (offset + step) % (signal.len() - step);
            let completed = welch.push_slice(black_box(chunk));
            debug_assert_eq!(completed, 1);
            black_box(welch.psd().map(|p| p[1]))
        })
    });
}

criterion_group!(benches, welch_update);
criterion_main!(benches);
