//! `./run.sh --lockstep --experiment identify` through the real processes (issue 15) on a
//! plant whose modes are moved 10-12 % from Table I: the line plans travel to rt-loop as
//! line tables, the passes are recorded from the telemetry, and the fit finds the plant the
//! simulator runs, not the paper's. Checks the targets against the config the set ran with,
//! the JSON keys, that the fitted `[plant]` loads back into the settings, and that each
//! pass's record was written.

use control::Settings;
use testkit::machine::read_json;
use testkit::serial;

#[path = "common/lockstep_experiment.rs"]
mod lockstep_experiment;
use lockstep_experiment::run_experiment;

/// Mode `i` of Table I at `FACTORS[i]` times its frequency (pole 2250, RHP zero 2350, pole
/// 2750, pole 4500 Hz → 1980, 2115, 3080, 4050 Hz): every mode moved, all inside the band.
const FACTORS: [f64; 4] = [0.88, 0.9, 1.12, 0.9];

fn moved_config() -> (Settings, String) {
    let text = std::fs::read_to_string(testkit::workspace().join("config/paper.toml"))
        .expect("config/paper.toml");
    let mut moved = String::new();
    let mut mode = 0;
    for line in text.lines() {
        match line.trim_start().strip_prefix("freq_hz = ") {
            // Only the plant's modes: they are the first four `freq_hz` keys of the file.
            Some(value) if mode < FACTORS.len() => {
                let f: f64 = value
                    .split_whitespace()
                    .next()
                    .and_then(|v| v.parse().ok())
                    .expect("a number");
                moved.push_str(&format!("freq_hz = {}\n", f * FACTORS[mode]));
                mode += 1;
            }
            _ => {
                moved.push_str(line);
                moved.push('\n');
            }
        }
    }
    assert_eq!(mode, 4, "four plant modes in config/paper.toml");
    let settings = Settings::from_toml_str(&moved).expect("the moved config loads");
    (settings, moved)
}

#[test]
fn run_sh_identify_fits_a_plant_with_moved_modes_within_the_targets() {
    let _serial = serial();
    let (settings, text) = moved_config();
    let config_dir = testkit::temp_dir("identify-config");
    let config = config_dir.join("moved.toml");
    std::fs::write(&config, text).unwrap();
    let (scratch, table) = run_experiment(
        "identify",
        "identify",
        &["--config", config.to_str().unwrap()],
    );
    let dir = &scratch.dir;
    let out = scratch.path("out");
    assert!(
        !table.lines().any(|l| l.trim_end().ends_with(" NO")),
        "a row out of its target:\n{table}"
    );
    let json = read_json(&out.join("identify.json"));
    for key in [
        "fitted_modes",
        "fitted_delay_s",
        "fit_max_db",
        "fit_max_deg",
        "lines",
        "proposed_notches",
    ] {
        assert!(json.get(key).is_some(), "{key} in {json:#}");
    }
    assert_eq!(json["all_ok"], true);
    assert_eq!(json["lockstep"], true);
    assert_eq!(json["lost_samples"], 0);
    assert!(json["fit_max_db"].as_f64().unwrap() <= 1.0, "{json:#}");
    assert!(json["fit_max_deg"].as_f64().unwrap() <= 5.0, "{json:#}");
    let sample_time = json["sample_time_s"].as_f64().unwrap();
    assert!(sample_time <= 60.0, "{sample_time} s of sample time");

    // Every configured (moved) mode found with its sign, frequency within 1 %, damping
    // within 25 %; the delay within 10 %.
    let fitted = json["fitted_modes"].as_array().unwrap();
    assert_eq!(fitted.len(), settings.plant.modes.len(), "{fitted:?}");
    for (truth, fit) in settings.plant.modes.iter().zip(fitted) {
        let (f, zeta, p) = (
            fit["freq_hz"].as_f64().unwrap(),
            fit["zeta"].as_f64().unwrap(),
            fit["p"].as_i64().unwrap(),
        );
        assert_eq!(p, i64::from(truth.p), "{fit}");
        assert!(
            (f / truth.freq_hz - 1.0).abs() <= 0.01,
            "{fit} vs {truth:?}"
        );
        assert!(
            (zeta / truth.zeta - 1.0).abs() <= 0.25,
            "{fit} vs {truth:?}"
        );
    }
    let delay = json["fitted_delay_s"].as_f64().unwrap();
    assert!(
        (delay / settings.plant.delay_s - 1.0).abs() <= 0.1,
        "{delay}"
    );
    // The proposal follows the moved resonances (Table II's rule: a group and a lone
    // sharp one).
    assert_eq!(json["proposed_notches"].as_array().map(Vec::len), Some(2));

    // The fitted plant loads back into the settings the set ran with.
    let fragment = std::fs::read_to_string(out.join("plant.toml")).expect("out/plant.toml");
    let refitted = settings
        .with_plant_toml(&fragment)
        .expect("plant.toml loads");
    assert_eq!(refitted.plant.modes.len(), 4);
    for k in 0..json["passes"].as_array().unwrap().len() {
        let pass = out.join(format!("identify-pass-{k}.npy"));
        let table = recfile::read(&pass).expect("a pass's record reads back");
        assert!(table.rows() > 0, "{}", pass.display());
    }
    assert!(out.join("fig4_identification.svg").is_file());

    // `analyzer identify` on the passes the experiment recorded finds the same model.
    let passes = json["passes"].as_array().unwrap().len();
    let mut args = vec!["identify".to_owned()];
    for k in 0..passes {
        args.push("--input".into());
        args.push(
            out.join(format!("identify-pass-{k}.npy"))
                .display()
                .to_string(),
        );
    }
    let offline = dir.join("offline.json");
    args.extend([
        "--config".into(),
        config.display().to_string(),
        "--json".into(),
        offline.display().to_string(),
    ]);
    let output = std::process::Command::new(testkit::bin("analyzer"))
        .args(&args)
        .output()
        .expect("analyzer runs");
    assert!(
        output.status.success(),
        "analyzer identify: {}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&offline).unwrap()).unwrap();
    assert_eq!(again["lines"], json["lines"]);
    for (a, b) in again["fitted_modes"].as_array().unwrap().iter().zip(fitted) {
        let (fa, fb) = (
            a["freq_hz"].as_f64().unwrap(),
            b["freq_hz"].as_f64().unwrap(),
        );
        assert!((fa / fb - 1.0).abs() < 1e-9, "{a} vs {b}");
    }
    let _ = std::fs::remove_dir_all(&config_dir);
}
