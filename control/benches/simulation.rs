//! The in-process simulation's speed (issue 19: "≥ 500× real time with the disturbance
//! model"): `control::simulation::ClosedLoop`, the paper's plant and C_mp in
//! track-peaks with the robot servo on, one second of sample time (20 000 samples) per
//! iteration, with the disturbance model (floor, broadband, robot lines, sensor noise:
//! `DisturbanceModel::next` per sample) and without it (the plant stepped with a zero
//! disturbance: the plant and the controller alone). Criterion's throughput is samples per
//! second; × real time is that over the sample rate (BENCHMARKS.md).

use control::Settings;
use control::disturbance::DisturbanceSample;
use control::loop_controller::Mode;
use control::simulation::ClosedLoop;
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

fn simulation(c: &mut Criterion) {
    let settings = Settings::paper();
    let samples = settings.sampling.fs_hz.round() as u64;
    let mut group = c.benchmark_group("simulation_one_second");
    group.throughput(Throughput::Elements(samples));
    group.sample_size(20);
    let mut with_model =
        ClosedLoop::new(&settings, Mode::TrackPeaks, true).expect("the paper's set");
    group.bench_function("with_disturbance_model", |b| {
        b.iter(|| {
            let mut sum = 0.0;
            for _ in 0..samples {
                sum += with_model.step().record.measured_um;
            }
            black_box(sum)
        })
    });
    let mut without = ClosedLoop::new(&settings, Mode::TrackPeaks, true).expect("the paper's set");
    group.bench_function("without_disturbance_model", |b| {
        b.iter(|| {
            let mut sum = 0.0;
            for _ in 0..samples {
                let reading = without
                    .plant
                    .step_with(without.command_a, black_box(DisturbanceSample::default()));
                let out = without.controller.step(reading.reading());
                without.command_a = out.command_a;
                sum += reading.measured_um;
            }
            black_box(sum)
        })
    });
    group.finish();
}

criterion_group!(benches, simulation);
criterion_main!(benches);
