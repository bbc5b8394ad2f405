//! One controller step (C_mp: PID, two notches, two peak filters = five
//! dependent biquads) and one plant-simulator step, in ns per sample.
//!
//! `c_mp_step` feeds each output back into the next input, so consecutive
//! steps cannot overlap: this is the latency of one step, what the loop
//! pays per sample. `c_mp_step_throughput` gives independent inputs.

use control::Settings;
use control::plant_sim::PlantSimulator;
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

fn controller_step(c: &mut Criterion) {
    let settings = Settings::paper();
    let controllers = settings.discrete_controllers().expect("paper design");
    let c_mp = controllers.c_mp.cascade;
    let mut state = c_mp.new_state();
    let mut x = 1e-3;
    c.bench_function("c_mp_step", |b| {
        b.iter(|| {
            let y = c_mp.step(&mut state, black_box(x));
            x = 1e-3 - y * 1e-9;
            y
        })
    });
    let mut state = c_mp.new_state();
    let mut k = 0u32;
    c.bench_function("c_mp_step_throughput", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            c_mp.step(&mut state, black_box(f64::from(k & 7) * 1e-4))
        })
    });
    let c_m = controllers.c_m.cascade;
    let mut state = c_m.new_state();
    c.bench_function("c_m_step", |b| {
        b.iter(|| c_m.step(&mut state, black_box(1e-3)))
    });
    let mut plant = PlantSimulator::new(&settings).expect("paper plant");
    plant.set_servo(true);
    c.bench_function("plant_step", |b| b.iter(|| plant.step(black_box(1e-3))));
    // One simulated second of the whole loop in one process (plant,
    // disturbance, sensor, C_mp): 20 000 samples.
    let mut group = c.benchmark_group("lockstep");
    group.sample_size(10);
    group.bench_function("lockstep_one_second", |b| {
        b.iter(|| {
            control::simulation::lockstep(
                &settings,
                control::loop_controller::Mode::TrackPeaks,
                true,
                20_000,
            )
            .expect("paper loop")
        })
    });
    group.finish();
}

criterion_group!(benches, controller_step);
criterion_main!(benches);
