//! One controller step (C_mp: PID, two notches, two peak filters = five
//! dependent biquads) and one plant step, in ns per sample.

use control::Settings;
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
            // A changing input so the loop cannot be folded; the output
            // feeds the next input (a dependent chain, as in the loop).
            let y = c_mp.step(&mut state, black_box(x));
            x = -y * 1e-6 + 1e-3;
            y
        })
    });
    let c_m = controllers.c_m.cascade;
    let mut state = c_m.new_state();
    c.bench_function("c_m_step", |b| {
        b.iter(|| c_m.step(&mut state, black_box(1e-3)))
    });
}

criterion_group!(benches, controller_step);
criterion_main!(benches);
