//! `./run.sh --lockstep --experiment autotune` through the real processes (issue 20): on
//! the paper's plant and disturbance the search finds a controller that beats the paper's
//! C_mp with a larger modulus margin, rt-loop proves and switches it in, and the measured
//! error is what was predicted.

use std::time::Duration;
use testkit::machine::run_sh;
use testkit::{CleanOnDrop, read_log, serial, temp_dir, unique_instance};

#[test]
fn run_sh_autotune_beats_the_paper_with_a_better_margin() {
    let _serial = serial();
    let instance = unique_instance("autotune");
    let _clean = CleanOnDrop(instance.clone());
    let dir = temp_dir("autotune");
    let out = dir.join("out");
    let mut run = run_sh(
        "run.sh",
        &[
            "--lockstep",
            "--no-tune",
            "--experiment",
            "autotune",
            "--instance",
            &instance,
            "--out",
            out.to_str().unwrap(),
        ],
        &dir,
    );
    let status = run.wait_timeout(Duration::from_secs(300));
    let table = std::fs::read_to_string(dir.join("run.sh.stdout")).unwrap_or_default();
    let log = read_log(&dir, "run.sh");
    assert!(
        status.is_some_and(|s| s.success()),
        "run.sh --experiment autotune: {status:?}\n{table}\n{log}"
    );
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("autotune.json")).expect("out/autotune.json"),
    )
    .expect("autotune.json is JSON");
    let figure = |v: &serde_json::Value, key: &str| {
        v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {json:#}"))
    };
    let (baseline, tuned, predicted) = (
        figure(&json, "baseline_nm"),
        figure(&json, "tuned_nm"),
        figure(&json, "predicted_nm"),
    );
    assert_eq!(json["reverted"], false, "{json:#}");
    assert!(tuned <= 13.8, "tuned {tuned} nm (baseline {baseline})");
    assert!(tuned < baseline);
    assert!(
        (predicted / tuned - 1.0).abs() <= 0.1,
        "predicted {predicted} vs {tuned}"
    );
    let gate = &json["gate"];
    assert_eq!(gate["stable"], true);
    assert!(figure(gate, "modulus_margin") >= 0.55, "{gate}");
    for key in ["gain_margin_db", "phase_margin_deg"] {
        assert!(gate.get(key).is_some(), "{key} in {gate}");
    }
    let design = &json["design"];
    for key in [
        "crossover_hz",
        "gamma",
        "kp",
        "ki",
        "kd",
        "kt",
        "notches",
        "peak_filters",
    ] {
        assert!(design.get(key).is_some(), "{key} in {design}");
    }
    assert_eq!(design["notches"].as_array().map(Vec::len), Some(2));
    assert!(out.join("autotune.md").is_file());
    let _ = std::fs::remove_dir_all(&dir);
}
