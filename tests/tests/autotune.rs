//! `./run.sh --lockstep --experiment autotune` through the real processes (issue 20): on
//! the paper's plant and disturbance the search finds a controller that beats the paper's
//! C_mp with a larger modulus margin, rt-loop proves and switches it in, and the measured
//! error is what was predicted.

use testkit::machine::read_json;
use testkit::serial;

#[path = "common/lockstep_experiment.rs"]
mod lockstep_experiment;
use lockstep_experiment::run_experiment;

#[test]
fn run_sh_autotune_beats_the_paper_with_a_better_margin() {
    let _serial = serial();
    // The fitted plant first (issue 20: d̂ = e/S "with the fitted plant"): the
    // identification's plant.toml, then autotune on it.
    let (identified, _) = run_experiment("autotune-identify", "identify", &[]);
    let plant = identified.path("out").join("plant.toml");
    assert!(plant.is_file(), "identify wrote no plant.toml");
    let (scratch, _) = run_experiment(
        "autotune",
        "autotune",
        &["--plant", plant.to_str().unwrap()],
    );
    let out = scratch.path("out");
    let json = read_json(&out.join("autotune.json"));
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
    assert_eq!(json["plant"], plant.to_str().unwrap(), "{json:#}");
    // The fitted modes call for the notches the paper runs (within a few Hz).
    let notches = &json["notches_from_model"];
    assert_eq!(
        notches["proposed"].as_array().map(Vec::len),
        Some(2),
        "{notches}"
    );
    assert!(
        notches["max_shift_hz"].as_f64().unwrap() < 10.0,
        "{notches}"
    );
    // On the fitted plant they are part of the tuned controller (contract v7).
    assert_eq!(notches["switched_in"], true, "{notches}");
    assert_eq!(json["design"]["notches"], notches["proposed"], "{json:#}");
    assert!(tuned <= 13.8, "tuned {tuned} nm (baseline {baseline})");
    assert!(tuned < baseline);
    assert!(
        (predicted / tuned - 1.0).abs() <= 0.1,
        "predicted {predicted} vs {tuned}"
    );
    let gate = &json["gate"];
    assert_eq!(gate["stable"], true);
    assert!(figure(gate, "modulus_margin") >= 0.55, "{gate}");
    // The floors of config/paper.toml's [autotune].
    assert!(figure(gate, "gain_margin_db") >= 6.0, "{gate}");
    assert!(figure(gate, "phase_margin_deg") >= 30.0, "{gate}");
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
    // The report draws the error PSD before and after (measured, and the prediction) and
    // |S| of both.
    assert!(out.join("autotune.png").is_file());
    let md = std::fs::read_to_string(out.join("autotune.md")).unwrap();
    assert!(md.contains("autotune.png"), "{md}");
}

/// The search honours the settings' `[autotune]` section: with the crossover and γ held to
/// a range away from the paper's optimum (f_c ≈ 395 Hz, γ 10), the chosen design lies in
/// that range (one the floors leave room in: at 250-260 Hz and γ 3-3.2 every candidate
/// falls below the 6 dB gain margin floor), predicted as measured.
#[test]
fn run_sh_autotune_searches_the_configured_range() {
    let _serial = serial();
    let paper =
        std::fs::read_to_string(testkit::bins::workspace().join("config/paper.toml")).unwrap();
    let narrowed = paper
        .replacen(
            "crossover_hz = [150.0, 500.0]",
            "crossover_hz = [300.0, 320.0]",
            1,
        )
        .replacen("gamma = [1.5, 10.0]", "gamma = [6.0, 7.0]", 1);
    assert_ne!(narrowed, paper, "config/paper.toml's [autotune] changed");
    let config = std::env::temp_dir().join(format!("autotune-range-{}.toml", std::process::id()));
    std::fs::write(&config, narrowed).unwrap();
    let (scratch, _) = run_experiment(
        "autotune-range",
        "autotune",
        &["--config", config.to_str().unwrap()],
    );
    let _ = std::fs::remove_file(&config);
    let json = read_json(&scratch.path("out").join("autotune.json"));
    let design = &json["design"];
    let (fc, gamma) = (
        design["crossover_hz"].as_f64().unwrap(),
        design["gamma"].as_f64().unwrap(),
    );
    assert!(
        (300.0..=320.0).contains(&fc),
        "crossover {fc} Hz in {json:#}"
    );
    assert!((6.0..=7.0).contains(&gamma), "γ {gamma} in {json:#}");
    assert_eq!(json["plant"], "configured", "{json:#}");
    let (tuned, predicted) = (
        json["tuned_nm"].as_f64().unwrap(),
        json["predicted_nm"].as_f64().unwrap(),
    );
    assert!(
        (predicted / tuned - 1.0).abs() <= 0.1,
        "predicted {predicted} vs {tuned}"
    );
}
