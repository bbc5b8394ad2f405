//! Determinism across the processes: plant-sim in lockstep with rt-loop in
//! track-peaks for 10 s of simulated time gives a tracking error that is
//! bit-identical from run to run and to the in-process simulation of the
//! same seed (record A == record B == in-process).

use control::Settings;
use control::loop_controller::Mode;
use control::simulation;
use testkit::set::record_lockstep;
use testkit::{temp_dir, unique_instance};

const SAMPLES: u64 = 200_000; // 10 s at 20 kHz

/// One lockstep run; returns the measured column of plant-sim's record.
fn run(tag: &str) -> Vec<f64> {
    let dir = temp_dir(tag);
    let instance = unique_instance(tag);
    let record = dir.join("record.npy");
    record_lockstep(tag, &instance, &dir, "track-peaks", "on", SAMPLES, &record);
    let mut t = recfile::read(&record).unwrap();
    assert_eq!(t.rows() as u64, SAMPLES);
    let _ = std::fs::remove_dir_all(&dir);
    for (r, seq) in t.require("seq").unwrap().iter().enumerate() {
        assert_eq!(*seq, (r + 1) as f64, "seq of row {r}");
    }
    t.take("measured_um").expect("measured_um")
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
