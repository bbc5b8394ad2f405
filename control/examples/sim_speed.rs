//! The in-process simulation's speed by the minimum of many one-second runs (issue 19;
//! BENCHMARKS.md): `ClosedLoop` with the paper's plant, C_mp in track-peaks and the robot
//! servo on, 20 000 samples a run. Criterion's `control/benches/simulation.rs` is the
//! benchmark of record; this harness gives the min, p25 and median of `runs` runs, which
//! on a shared machine moves less than a mean, and is meant to be pinned:
//!
//! ```text
//! cargo build --release -p control --example sim_speed
//! chrt -f 90 taskset -c 1 target/release/examples/sim_speed [runs]
//! ```

use control::Settings;
use control::loop_controller::Mode;
use control::simulation::ClosedLoop;
use std::hint::black_box;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs: usize = match std::env::args().nth(1) {
        Some(text) => text
            .parse()
            .map_err(|e| format!("runs {text:?}: {e} (a whole number ≥ 4)"))?,
        None => 40,
    };
    if runs < 4 {
        return Err(format!("runs {runs}: at least 4 for a p25").into());
    }
    let settings = Settings::paper();
    let samples = settings.sampling.fs_hz.round() as u64;
    let mut closed = ClosedLoop::new(&settings, Mode::TrackPeaks, true)?;
    // Warm-up: caches, the branch predictor, the CPU's clock.
    for _ in 0..5 * samples {
        black_box(closed.step().record.measured_um);
    }
    let mut run_ms: Vec<f64> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            let mut sum = 0.0;
            for _ in 0..samples {
                sum += closed.step().record.measured_um;
            }
            black_box(sum);
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    run_ms.sort_by(f64::total_cmp);
    let min = run_ms[0];
    println!(
        "ms per simulated second: min {min:.3} p25 {:.3} median {:.3} ({runs} runs); \
         at the min {:.1} M samples/s, {:.0}× real time",
        run_ms[runs / 4],
        run_ms[runs / 2],
        samples as f64 / min / 1e3,
        1e3 / min
    );
    Ok(())
}
