//! The autotuning search (issue 20: "the search must finish in seconds on this machine"):
//! `control::autotune::autotune` on the paper's plant and lines over d̂ on the grid the
//! supervisor measures it on (2 Hz bins to Nyquist, the lock's 10 000-sample segment),
//! and the same search's inner step alone: one candidate's cascade evaluated on that grid,
//! with z⁻¹ computed per point (as before) and precomputed once (as the search does now).

use control::Settings;
use control::auto_peaks::{DisturbanceSpectrum, model_lines};
use control::autotune::{AutotuneRules, autotune};
use control::biquad::z_inverse;
use criterion::{Criterion, criterion_group, criterion_main};
use num_complex::Complex64;
use std::hint::black_box;

fn search(c: &mut Criterion) {
    let settings = Settings::paper();
    let lines = model_lines(&settings);
    let grid: Vec<f64> = (1..5_000).map(|k| 2.0 * f64::from(k)).collect();
    let spectrum = DisturbanceSpectrum::from_model(&settings, grid.clone()).expect("model d̂");
    let rules = AutotuneRules::default();
    let mut group = c.benchmark_group("autotune");
    group.sample_size(10);
    group.bench_function("search", |b| {
        b.iter(|| autotune(&settings, &lines, black_box(&spectrum), &rules).expect("a design"))
    });
    group.finish();

    let controllers = settings.discrete_controllers().expect("paper design");
    let cascade = &controllers.c_mp.cascade;
    let t = settings.sample_period_s();
    let zinv: Vec<Complex64> = grid.iter().map(|&f| z_inverse(f, t)).collect();
    let mut group = c.benchmark_group("autotune_candidate_on_5000_points");
    group.bench_function("z_per_point", |b| {
        b.iter(|| {
            grid.iter()
                .map(|&f| cascade.response(black_box(f), t).norm_sqr())
                .sum::<f64>()
        })
    });
    group.bench_function("z_precomputed", |b| {
        b.iter(|| {
            zinv.iter()
                .map(|&z| cascade.response_at(black_box(z)).norm_sqr())
                .sum::<f64>()
        })
    });
    group.finish();
}

criterion_group!(benches, search);
criterion_main!(benches);
