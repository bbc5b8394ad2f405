//! The streaming Welch accumulator allocates nothing per push or per PSD
//! read: a counting global allocator watches this (single-test) binary.

use spectra::{WelchAccumulator, WelchConfig, Window};
use testkit::alloc::{CountingAllocator, count_allocations, start_counting, stop_counting};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator::new();

#[test]
fn pushing_and_reading_never_allocate() {
    let cfg = WelchConfig {
        fs_hz: 20_000.0,
        nperseg: 2000, // not a power of two: a mixed-radix plan
        noverlap: 1500,
        window: Window::Hann,
    };
    let mut acc = WelchAccumulator::new(cfg, 8).unwrap();
    start_counting();
    let mut segments = 0;
    let mut checksum = 0.0;
    for k in 0..60_000u32 {
        let x = (f64::from(k) * 0.013).sin() + 1e-3 * f64::from(k % 7);
        if acc.push(x) {
            segments += 1;
            checksum += acc.psd().unwrap()[10];
            checksum += acc.rms().unwrap();
        }
    }
    let streaming = stop_counting();
    assert_eq!(segments, (60_000 - 1500) / 500);
    assert!(checksum.is_finite());
    assert_eq!(streaming.allocations, 0, "allocations while streaming");
    // The counter does count: a snapshot copies the PSD.
    let (snapshot, counted) = count_allocations(|| acc.snapshot().unwrap());
    assert!(counted.allocations > 0);
    assert_eq!(snapshot.segments, 8);
}
