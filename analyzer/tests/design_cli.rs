//! `analyzer design` as a user runs it: JSON keys and values against the
//! independent reference, the unstable design refused, bad input rejected.

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output};
use testkit::compare::fixture_json;
use testkit::workspace;

/// Runs `analyzer design <args>` from the workspace.
fn design(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_analyzer"))
        .current_dir(workspace())
        .arg("design")
        .args(args)
        .output()
        .unwrap()
}

/// The run exited 0 (else the failure shows its stderr).
fn assert_success(out: &Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn reference() -> Value {
    fixture_json("reference.json")
}

fn temp_config(name: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(workspace().join("config/paper.toml")).unwrap();
    assert!(text.contains(from), "{from}");
    let dir = std::env::temp_dir().join(format!("nanotrack-design-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    path
}

#[test]
fn json_report_agrees_with_python_control() {
    let out = design(&["--json"]);
    assert_success(&out);
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let want = reference();
    assert_eq!(got["fs_hz"], 20000.0);
    for name in ["C_30", "C_60", "C_m", "C_mp"] {
        let g = &got["controllers"][name];
        let w = &want["loops"][name];
        let names: Vec<&str> = g["blocks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b["name"].as_str().unwrap())
            .collect();
        let expected: &[&str] = match name {
            "C_m" => &["pid", "notch1", "notch2"],
            "C_mp" => &["pid", "notch1", "notch2", "peak1", "peak2"],
            _ => &["pid"],
        };
        assert_eq!(names, expected);
        // Coefficients of each block against the reference's matched ones.
        for (block, ref_name) in g["blocks"]
            .as_array()
            .unwrap()
            .iter()
            .zip(w["blocks"].as_array().unwrap())
        {
            let r = &want["blocks"][ref_name.as_str().unwrap()]["matched"];
            for key in ["b", "a"] {
                for (x, y) in block[key]
                    .as_array()
                    .unwrap()
                    .iter()
                    .zip(r[key].as_array().unwrap())
                {
                    let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
                    assert!(
                        (x - y).abs() <= 1e-9 * y.abs().max(1e-6),
                        "{name} {key}: {x} vs {y}"
                    );
                }
            }
        }
        for kind in ["continuous", "discrete"] {
            for key in [
                "crossover_hz",
                "phase_margin_deg",
                "gain_margin_db",
                "gain_margin_hz",
                "modulus_margin",
                "s_unity_hz",
                "s_peak_db",
                "stable",
                "worst_pole",
            ] {
                assert!(!g[kind][key].is_null(), "{name}.{kind}.{key} missing");
            }
            let ref_key = |k: &str| {
                if k == "phase_margin_deg" {
                    "phase_margin_signed_deg".to_owned()
                } else {
                    k.to_owned()
                }
            };
            for (key, tolerance) in [
                ("crossover_hz", 1e-6),
                ("phase_margin_deg", 0.01),
                ("s_peak_db", 0.01),
                ("modulus_margin", 1e-6),
            ] {
                let x = g[kind][key].as_f64().unwrap();
                let y = w[kind][ref_key(key)].as_f64().unwrap();
                let err = if key.ends_with("_hz") || key == "modulus_margin" {
                    (x - y).abs() / y
                } else {
                    (x - y).abs()
                };
                assert!(err <= tolerance, "{name}.{kind}.{key}: {x} vs {y}");
            }
            assert_eq!(g[kind]["stable"], w[kind]["stable"]);
        }
        for f in ["50", "100", "150"] {
            let x = g["sensitivity_db"][f].as_f64().unwrap();
            let y = w["discrete"]["sensitivity_db"][f].as_f64().unwrap();
            assert!((x - y).abs() < 0.01, "{name} |S| at {f}: {x} vs {y}");
        }
    }
    // The peak filters lower |S| by more than 18 dB at both lines.
    for f in ["100", "150"] {
        let drop = got["controllers"]["C_m"]["sensitivity_db"][f]
            .as_f64()
            .unwrap()
            - got["controllers"]["C_mp"]["sensitivity_db"][f]
                .as_f64()
                .unwrap();
        assert!(drop > 18.0, "{f} Hz: {drop} dB");
    }
}

#[test]
fn the_printed_integral_gain_is_refused_as_unstable() {
    let config = temp_config("unstable.toml", "ki = 1.38e3", "ki = 1.38e4");
    let out = design(&["--json", "--config", config.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let c_m = &got["controllers"]["C_m"];
    assert_eq!(c_m["discrete"]["stable"], false);
    assert!(c_m["discrete"]["worst_pole"].as_f64().unwrap() > 1.0);
    assert!(c_m["continuous"]["worst_pole"].as_f64().unwrap() > 0.0);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("unstable") && stderr.contains("C_m"),
        "{stderr}"
    );
}

#[test]
fn bad_config_is_rejected_with_the_field_named() {
    for (from, to, field) in [
        ("zeta = 0.2", "zeta = -0.2", "tracking.notches[0].zeta"),
        ("d_p = 10.0", "d_p = 0.5", "tracking.peak_filters[0].d_p"),
        ("fs_hz = 20000.0", "fs_hz = inf", "sampling.fs_hz"),
        ("[sampling]", "[sampling]\nbogus = 1", "bogus"),
    ] {
        let config = temp_config("bad.toml", from, to);
        let out = design(&["--config", config.to_str().unwrap()]);
        assert_eq!(out.status.code(), Some(2), "{from} -> {to}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(field), "{stderr}");
        assert!(out.stdout.is_empty());
    }
    let out = design(&["--config", "/nonexistent.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.toml"));
}

#[test]
fn peak_design_picks_lhp_zeros_below_the_crossover_and_refuses_what_fails() {
    let out = design(&["--json", "--peak", "100,150"]);
    assert_success(&out);
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let choices = got["peak_design"]["choices"].as_array().unwrap();
    assert_eq!(choices.len(), 2);
    for c in choices {
        assert_eq!(c["chosen"], "lhp");
        let band = &c["candidates"][0]["amplification"];
        // LHP zeros amplify above the peak (Sec. IV-C).
        assert!(band["lo_hz"].as_f64().unwrap() > c["request"]["freq_hz"].as_f64().unwrap());
    }
    // 400 Hz, above the crossover: neither location is acceptable here.
    let out = design(&["--peak", "400"]);
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("RHP zeros") && text.contains("refused"),
        "{text}"
    );
}

#[test]
fn plots_are_written_as_svg_and_png() {
    let dir = std::env::temp_dir().join(format!("nanotrack-plots-{}", std::process::id()));
    let out = design(&["--plots", dir.to_str().unwrap()]);
    assert_success(&out);
    for stem in [
        "fig4_plant",
        "fig6a_peak_filter_lhp",
        "fig6b_peak_filter_rhp",
        "fig7_nyquist",
        "fig8_delta_s",
        "fig9_controllers",
        "fig10a_sensitivity",
    ] {
        for ext in ["svg", "png"] {
            let path = dir.join(format!("{stem}.{ext}"));
            let len = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            assert!(
                len > 10_000,
                "{} is missing or too small ({len} bytes)",
                path.display()
            );
        }
        let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
        assert!(
            svg.contains("Frequency (Hz)") || svg.contains("Real axis"),
            "{stem}: no axis label"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
