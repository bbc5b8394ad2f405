//! Determinism across the processes: plant-sim in lockstep with rt-loop in
//! track-peaks for 10 s of simulated time gives a tracking error that is
//! bit-identical from run to run and to the in-process simulation of the
//! same seed (record A == record B == in-process).

use control::Settings;
use control::loop_controller::Mode;
use control::simulation;
use nanotrack_tests::{Proc, read_log, read_npy_f64, temp_dir, unique_instance};
use std::time::Duration;

const SAMPLES: u64 = 200_000; // 10 s at 20 kHz

/// One lockstep run; returns the measured column of plant-sim's record.
fn run(tag: &str) -> Vec<f64> {
    let dir = temp_dir(tag);
    let instance = unique_instance(tag);
    let record = dir.join("record.npy");
    let mut rt = Proc::spawn(
        "rt-loop",
        &[
            "--instance",
            &instance,
            "--mode",
            "track-peaks",
            "--sched",
            "other",
            "--no-mlock",
        ],
        &dir,
    );
    let samples = SAMPLES.to_string();
    let mut io = Proc::spawn(
        "plant-sim",
        &[
            "--instance",
            &instance,
            "--pace",
            "lockstep",
            "--samples",
            &samples,
            "--servo",
            "on",
            "--sched",
            "other",
            "--record",
            record.to_str().unwrap(),
            "--quiet",
        ],
        &dir,
    );
    let status = io.wait_timeout(Duration::from_secs(120));
    let rt_status = rt.terminate(Duration::from_secs(10));
    assert!(
        status.is_some_and(|s| s.success()),
        "plant-sim: {status:?}\n{}\nrt-loop:\n{}",
        read_log(&dir, "plant-sim"),
        read_log(&dir, "rt-loop")
    );
    assert!(
        rt_status.is_some_and(|s| s.success()),
        "rt-loop: {rt_status:?}\n{}",
        read_log(&dir, "rt-loop")
    );
    let (rows, cols, data) = read_npy_f64(&record);
    assert_eq!(rows as u64, SAMPLES);
    assert!(cols >= 2);
    let _ = std::fs::remove_dir_all(&dir);
    // Columns: seq, measured_um, ...
    (0..rows)
        .map(|r| {
            assert_eq!(data[r * cols], (r + 1) as f64, "seq of row {r}");
            data[r * cols + 1]
        })
        .collect()
}

#[test]
fn lockstep_is_bit_identical_across_runs_and_to_the_in_process_simulation() {
    let a = run("lsa");
    let b = run("lsb");
    let reference =
        simulation::lockstep(&Settings::paper(), Mode::TrackPeaks, true, SAMPLES).unwrap();
    let first_difference = |x: &[f64], y: &[f64]| {
        x.iter()
            .zip(y)
            .position(|(p, q)| p.to_bits() != q.to_bits())
    };
    assert_eq!(first_difference(&a, &b), None, "run A and run B differ");
    let in_process: Vec<f64> = reference.iter().map(|r| r.measured_um).collect();
    assert_eq!(
        first_difference(&a, &in_process),
        None,
        "the processes differ from the in-process simulation"
    );
    // And the figure itself: C_mp with the robot servo on, 15 nm rms ± 10 %.
    let rms = simulation::rms_nm(&reference, 20_000);
    assert!((rms - 15.0).abs() <= 1.5, "{rms} nm rms");
}
