//! `./run.sh --lockstep --experiment auto-peaks` through the real processes (issue 22) on
//! the scenario whose robot lines moved to 120/180 Hz: the configured C_mp (Table III, at
//! 100/150 Hz) is no better than C_m, the lines are found in 0.5 s of C_m's error, and the
//! design switched into the running loop brings the error back to the paper's level, as
//! predicted.

use std::time::Duration;
use testkit::machine::{lockstep_run, read_json};
use testkit::serial;

#[test]
fn run_sh_auto_peaks_finds_moved_lines_and_switches_in_a_design_that_rejects_them() {
    let _serial = serial();
    let (scratch, _) = lockstep_run(
        "autopeaks",
        &[
            "--experiment",
            "auto-peaks",
            "--config",
            "config/scenarios/lines-120-180.toml",
        ],
        Duration::from_secs(300),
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
