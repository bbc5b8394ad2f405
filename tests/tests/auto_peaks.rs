//! `./run.sh --lockstep --experiment auto-peaks` through the real processes (issue 22) on
//! the scenario whose robot lines moved to 120/180 Hz: the configured C_mp (Table III, at
//! 100/150 Hz) is no better than C_m, the lines are found in 0.5 s of C_m's error, and the
//! design switched into the running loop brings the error back to the paper's level, as
//! predicted.

use testkit::machine::read_json;
use testkit::serial;

#[path = "common/lockstep_experiment.rs"]
mod lockstep_experiment;
use lockstep_experiment::run_experiment;

#[test]
fn run_sh_auto_peaks_finds_moved_lines_and_switches_in_a_design_that_rejects_them() {
    let _serial = serial();
    let (scratch, _) = run_experiment(
        "autopeaks",
        "auto-peaks",
        &["--config", "config/scenarios/lines-120-180.toml"],
    );
    let out = scratch.path("out");
    let json = read_json(&out.join("auto-peaks.json"));
    let figure = |key: &str| {
        json[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {json:#}"))
    };
    let (baseline, fixed, auto, predicted) = (
        figure("baseline_nm"),
        figure("fixed_nm"),
        figure("auto_nm"),
        figure("predicted_nm"),
    );
    // The fixed design misses the moved lines; the automatic one catches them.
    assert!(fixed > 0.9 * baseline, "fixed {fixed} vs C_m {baseline}");
    assert!(auto <= 16.5, "auto {auto} nm");
    assert!(
        (predicted / auto - 1.0).abs() <= 0.1,
        "predicted {predicted} vs {auto}"
    );
    assert!(figure("lock_s") <= 0.5);
    let found: Vec<f64> = json["found_hz"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    for truth in [120.0, 180.0] {
        assert!(
            found.iter().any(|f| (f - truth).abs() <= 0.2),
            "{truth} Hz in {found:?}"
        );
    }
    let filters = json["filters"].as_array().unwrap();
    assert_eq!(filters.len(), 2, "{filters:?}");
    for f in filters {
        for key in ["freq_hz", "zeros", "d_p", "zeta_p"] {
            assert!(f.get(key).is_some(), "{key} in {f}");
        }
    }
    assert_eq!(json["gate"]["stable"], true);
    assert!(json["gate"]["modulus_margin"].as_f64().unwrap() >= 0.4);
    assert!(json["gate"]["worst_pole"].as_f64().unwrap() < 1.0);
    assert_eq!(json["trips"].as_array().map(Vec::len), Some(0));
    assert!(json["refused"].is_array());
    assert!(out.join("auto-peaks.md").is_file());
}

/// `--track` on a line that dwells at 100 Hz, then sweeps to 120 Hz in 10 s: the filters
/// are found and proven over their ranges during the dwell, follow the sweep without a
/// trip, and the error over the whole follow window stays at the paper's level.
#[test]
fn run_sh_auto_peaks_track_follows_a_line_that_sweeps_100_to_120_hz() {
    let _serial = serial();
    let (scratch, _) = run_experiment(
        "autotrack",
        "auto-peaks",
        &[
            "--track",
            "--config",
            "config/scenarios/track-sweep-100-120.toml",
        ],
    );
    let json = read_json(&scratch.path("out").join("auto-peaks.json"));
    let tracking = &json["tracking"];
    let number = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("{json:#}"));
    let numbers = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap_or_else(|| panic!("{json:#}"))
            .iter()
            .map(number)
            .collect()
    };
    assert_eq!(json["trips"].as_array().map(Vec::len), Some(0), "{json:#}");
    assert_eq!(tracking["sweep_began_before"], false, "{tracking:#}");
    let run_nm = number(&tracking["run_nm"]);
    assert_eq!(number(&json["auto_nm"]), run_nm);
    // The window covers the dwell's end, the whole sweep and 1 s after it.
    assert!(number(&tracking["run_s"]) >= 11.0, "{tracking:#}");
    assert!(run_nm <= 18.0, "tracked {run_nm} nm over the window");
    let sweep_nm = number(&tracking["sweep_nm"]);
    assert!(
        sweep_nm <= 18.0,
        "tracked {sweep_nm} nm over the sweep and 1 s after"
    );
    // C_m with the line at rest at 120 Hz is far worse.
    assert!(number(&json["baseline_nm"]) > run_nm + 5.0, "{json:#}");
    let finals = numbers(&tracking["final_filter_hz"]);
    for truth in [120.0, 150.0] {
        assert!(
            finals.iter().any(|f| (f - truth).abs() <= 0.5),
            "a filter on {truth} Hz at the end: {finals:?}"
        );
    }
    // Each heartbeat is judged on the 0.5 s of the command centred on it (0.16 Hz here;
    // a window ending at the heartbeat lagged the 2 Hz/s sweep by 0.5 Hz, and by more
    // where the supervisor read behind the loop, which failed CI at 1.08 Hz).
    assert!(
        number(&tracking["max_spectrum_disagreement_hz"]) <= 0.5,
        "{tracking:#}"
    );
    let trajectory = tracking["trajectory"].as_array().unwrap();
    assert!(trajectory.len() >= 10, "{trajectory:?}");
    for range in tracking["design"]["ranges_hz"].as_array().unwrap() {
        let r = numbers(range);
        assert!(r[0] < r[1], "{r:?}");
    }
}
