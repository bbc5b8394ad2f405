//! What a stall of the controller costs the tracking error, and how the
//! controller should resume after one.
//!
//! The loop of the paper in one process (exact-ZOH plant, disturbance with the
//! robot servo on), with the I/O side's duties of the bus contract: without a
//! command for the previous sample the last current is held, after
//! `timeout` periods 0 A. Every `every` samples the controller does not run
//! for `len` samples (as rt-loop when its vCPU is descheduled); then it
//! resumes either
//! * **skip**: with the newest sample only, its filters not stepped over the
//!   samples it missed, or
//! * **catch-up**: running its difference equations over every missed sample
//!   in order first (what rt-loop does; the sensor queue keeps them).
//!
//! ```text
//! cargo run --release -p control --example stall_cost
//! ```
//!
//! The peak filters (eq. 11) are resonators locked to the 100/150 Hz lines:
//! skipping `len` samples leaves them `len` samples behind the disturbance's
//! phase, and C_mp's lightly damped loop rings for hundreds of ms after each
//! stall; caught up, only the held current of the stall itself costs.

use control::Settings;
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange, Reading};
use control::plant_sim::PlantSimulator;

/// How the controller resumes after a stall.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Resume {
    Skip,
    CatchUp,
}

/// A periodic stall of the controller.
#[derive(Clone, Copy, Debug)]
struct Stall {
    /// Samples the controller does not run for (0: never stalls).
    len: u64,
    /// Samples from one stall to the next.
    every: u64,
}

/// Seconds simulated; the first one (the loop settling) is not counted.
const SECONDS: u64 = 20;
const FS: u64 = 20_000;
/// Command timeout of the I/O side (`io.command_timeout_periods`).
const TIMEOUT_PERIODS: u64 = 4;

/// Tracking error (nm rms, after the first second) of `mode` with `stall`.
fn tracking_error_nm(settings: &Settings, mode: Mode, stall: Stall, resume: Resume) -> f64 {
    let mut plant = PlantSimulator::new(settings).expect("paper plant");
    plant.set_servo(true);
    let mut controller = LoopController::new(settings).expect("paper controller");
    controller.change_mode(ModeChange {
        mode,
        excitation: Excitation::Off,
    });
    let mut applied_a = 0.0;
    let mut answer_a: Option<f64> = None;
    let mut periods_without_answer = 0;
    let mut queued: Vec<(f64, bool)> = Vec::with_capacity(stall.len as usize + 1);
    let (mut sum_sq, mut counted) = (0.0, 0u64);
    for seq in 1..=SECONDS * FS {
        match answer_a.take() {
            Some(a) => {
                applied_a = a;
                periods_without_answer = 0;
            }
            None => {
                periods_without_answer += 1;
                if periods_without_answer >= TIMEOUT_PERIODS {
                    applied_a = 0.0;
                }
            }
        }
        let reading = plant.step(applied_a);
        if seq > FS {
            sum_sq += reading.measured_um * reading.measured_um;
            counted += 1;
        }
        queued.push((reading.measured_um, reading.out_of_range));
        // The controller runs again at the last sample of a stall.
        let stalled = stall.len > 0 && seq > FS && seq % stall.every < stall.len - 1;
        if stalled {
            continue;
        }
        let (newest_um, newest_out_of_range) = queued.pop().expect("this sample");
        if resume == Resume::CatchUp {
            for (y, out_of_range) in queued.drain(..) {
                controller.step(Reading::of(y, out_of_range));
            }
        }
        queued.clear();
        answer_a = Some(
            controller
                .step(Reading::of(newest_um, newest_out_of_range))
                .command_a,
        );
    }
    (sum_sq / counted as f64).sqrt() * 1e3
}

fn main() {
    let settings = Settings::paper();
    println!("one stall every 100 ms (2000 samples), robot servo on, {SECONDS} s simulated");
    println!(
        "{:<12} {:>14} {:>10} {:>14}",
        "mode", "stall", "skip", "catch-up"
    );
    for mode in [Mode::Track, Mode::TrackPeaks] {
        for len in [0u64, 2, 4, 8, 20, 40, 100] {
            let stall = Stall { len, every: 2000 };
            let skip = tracking_error_nm(&settings, mode, stall, Resume::Skip);
            let catch_up = tracking_error_nm(&settings, mode, stall, Resume::CatchUp);
            println!(
                "{:<12} {:>7} samples {:>7.2} nm {:>11.2} nm",
                mode.as_str(),
                len,
                skip,
                catch_up
            );
        }
    }
}
