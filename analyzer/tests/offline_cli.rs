//! `analyzer psd` and `analyzer frf` as a user runs them: the PSD of the
//! committed `welch_input.npy` against scipy's fixture, an identification
//! recording made in process and analysed by the binary, and bad input
//! rejected with exit status 2 and a message naming the problem.

use control::analysis::DiscreteLoop;
use control::excitation::{Excitation, Multisine, MultisineSpec, Phases};
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use control::{Complex64, Settings};
use recfile::recording::{FLAG_OUT_OF_RANGE, FLAG_SATURATED};
use recfile::{RECORDING, SIGNAL, Sample, StreamWriter};
use serde_json::Value;
use std::f64::consts::FRAC_1_SQRT_2;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use testkit::compare::{fixture, fixture_json, floats, max_rel_error};
use testkit::workspace;

const FS: f64 = 20_000.0;

fn input_npy() -> PathBuf {
    fixture("welch_input.npy")
}

/// `analyzer psd` of the committed input at 20 kHz, with `args` added.
fn psd_of_input_npy(args: &[&str]) -> Output {
    let input = input_npy();
    let mut full = vec!["psd", "--input", input.to_str().unwrap(), "--fs", "20000"];
    full.extend(args);
    analyzer(&full)
}

fn temp_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("nanotrack-offline-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn analyzer(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_analyzer"))
        .current_dir(workspace())
        .args(args)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Runs `analyzer <subcommand> <args>` and checks that it is rejected as bad input: exit
/// status 2 and `needle` in the message.
fn assert_rejected(subcommand: &str, args: &[&str], needle: &str) -> Output {
    let mut full = vec![subcommand];
    full.extend(args);
    let out = analyzer(&full);
    let message = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{full:?}: {message}");
    assert!(
        message.contains(needle),
        "{full:?}: `{needle}` not in {message}"
    );
    out
}

/// `--plot <dir>/<stem>.png` writes the PNG and the SVG beside it, each more than 1000 bytes.
fn assert_plot_written(dir: &Path, stem: &str) {
    for ext in ["png", "svg"] {
        let len = std::fs::metadata(dir.join(format!("{stem}.{ext}")))
            .unwrap()
            .len();
        assert!(len > 1000, "{stem}.{ext}: {len} bytes");
    }
}

fn json_of(out: &Output) -> Value {
    assert!(out.status.success(), "{}", stderr(out));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn psd_json_matches_scipy_for_every_fixture_case() {
    let reference = fixture_json("welch_reference.json");
    for case in reference["cases"].as_array().unwrap() {
        let window = case["window"].as_str().unwrap();
        let nperseg = case["nperseg"].as_u64().unwrap();
        let noverlap = case["noverlap"].as_u64().unwrap();
        let overlap = (noverlap as f64 / nperseg as f64).to_string();
        let out = psd_of_input_npy(&[
            "--nperseg",
            &nperseg.to_string(),
            "--window",
            window,
            "--overlap",
            &overlap,
            "--json",
        ]);
        let got = json_of(&out);
        let mut keys: Vec<&str> = got
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            ["cpsd", "f", "fs_hz", "nperseg", "psd", "rms", "window"]
        );
        assert_eq!(got["fs_hz"], 20000.0);
        assert_eq!(got["nperseg"], nperseg);
        assert_eq!(got["window"], window);
        assert_eq!(floats(&got["f"]), floats(&case["f"]));
        let want = floats(&case["psd"]);
        let psd = floats(&got["psd"]);
        let err = max_rel_error(&psd, &want);
        println!("{window}/{nperseg}: max relative error {err:.2e}");
        assert!(err < 1e-9, "{window}/{nperseg}: {err:e}");
        // cpsd: scipy's psd, cumulatively summed, times Δf.
        let df = case["df_hz"].as_f64().unwrap();
        let mut acc = 0.0;
        let want_cpsd: Vec<f64> = want
            .iter()
            .map(|p| {
                acc += p;
                acc * df
            })
            .collect();
        assert!(max_rel_error(&floats(&got["cpsd"]), &want_cpsd) < 1e-9);
        let rms = got["rms"].as_f64().unwrap();
        let rms_ref = case["rms_from_psd"].as_f64().unwrap();
        assert!((rms / rms_ref - 1.0).abs() < 1e-9, "{rms} {rms_ref}");
    }
}

#[test]
fn psd_text_names_the_100_hz_line_and_the_plot_is_written() {
    let dir = temp_dir();
    let png = dir.join("welch.png");
    let out = psd_of_input_npy(&["--nperseg", "2048", "--plot", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("rms 0.05201"), "{text}");
    assert!(text.contains("18 segments"), "{text}");
    let line = text
        .lines()
        .skip_while(|l| !l.starts_with("largest lines"))
        .nth(2)
        .unwrap_or_default();
    // The 0.02 µm sine at 100 Hz (rms 0.0141), on the 97.66 Hz bin.
    assert!(line.trim_start().starts_with("97.66"), "{text}");
    assert_plot_written(&dir, "welch");
}

#[test]
fn psd_of_recording_columns_and_of_a_one_column_csv() {
    let dir = temp_dir();
    let path = dir.join("small.csv");
    let mut w = StreamWriter::create(&path, &RECORDING).unwrap();
    for k in 0..4096u64 {
        let t = k as f64 / 1000.0;
        w.write_row(
            &Sample {
                seq: k + 1,
                time_s: t,
                measurement_um: 0.1 * (std::f64::consts::TAU * 125.0 * t).sin(),
                command_a: 2.0 * (std::f64::consts::TAU * 250.0 * t).sin(),
                excitation_um: 0.0,
                mode: Mode::Track.as_u32(),
                flags: 0,
            }
            .row(),
        )
        .unwrap();
    }
    w.finish().unwrap();
    let p = path.to_str().unwrap();
    let rms = |column: &str| -> f64 {
        let out = analyzer(&[
            "psd", "--input", p, "--fs", "1000", "--column", column, "--json",
        ]);
        json_of(&out)["rms"].as_f64().unwrap()
    };
    assert!((rms("measurement_um") / (0.1 * FRAC_1_SQRT_2) - 1.0).abs() < 1e-3);
    assert!((rms("command_a") / (2.0 * FRAC_1_SQRT_2) - 1.0).abs() < 1e-3);
    // e = r − y = −y.
    assert!((rms("error_um") / (0.1 * FRAC_1_SQRT_2) - 1.0).abs() < 1e-3);
    let out = analyzer(&["psd", "--input", p, "--fs", "1000"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("column measurement_um") && text.contains("µm"),
        "{text}"
    );
    assert!(text.contains("125.00"), "{text}");

    let one = dir.join("one.csv");
    let body: String = std::iter::once("y_um\n".to_owned())
        .chain((0..512).map(|k| format!("{}\n", if k % 2 == 0 { 1.0 } else { -1.0 })))
        .collect();
    std::fs::write(&one, body).unwrap();
    let out = analyzer(&[
        "psd",
        "--input",
        one.to_str().unwrap(),
        "--fs",
        "2",
        "--nperseg",
        "64",
        "--window",
        "boxcar",
        "--json",
    ]);
    let got = json_of(&out);
    // A Nyquist-rate square wave: all its power in the last bin.
    assert!((got["rms"].as_f64().unwrap() - 1.0).abs() < 1e-12);
    let psd = floats(&got["psd"]);
    assert!(psd[..psd.len() - 1].iter().all(|&v| v < 1e-20));
}

/// Bad input: exit status 2, and the message names what is wrong.
#[test]
fn bad_inputs_exit_2_naming_the_problem() {
    let dir = temp_dir();
    let good = input_npy();
    let good = good.to_str().unwrap();
    let wide = dir.join("wide.npy");
    {
        // A (N, 3) array: neither a signal nor a recording.
        let dict = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        let len = (10 + dict.len() + 1).div_ceil(64) * 64 - 10;
        bytes.extend_from_slice(&(len as u16).to_le_bytes());
        bytes.extend_from_slice(dict.as_bytes());
        bytes.resize(10 + len - 1, b' ');
        bytes.push(b'\n');
        bytes.extend_from_slice(&[0u8; 48]);
        std::fs::write(&wide, bytes).unwrap();
    }
    let text_csv = dir.join("text.csv");
    std::fs::write(&text_csv, "1.0\n2.0\nabc\n").unwrap();
    let nan_csv = dir.join("nan.csv");
    std::fs::write(&nan_csv, "1.0\nNaN\n2.0\n3.0\n").unwrap();
    let missing = dir.join("missing.npy");
    let _ = std::fs::remove_file(&missing);
    let (missing, wide) = (missing.to_str().unwrap(), wide.to_str().unwrap());
    let (text_csv, nan_csv) = (text_csv.to_str().unwrap(), nan_csv.to_str().unwrap());
    let cases: &[(&[&str], &str)] = &[
        (&["--input", good, "--fs", "0"], "--fs: the sample rate"),
        (&["--input", good, "--fs", "-20000"], "(got -20000)"),
        (&["--input", good, "--fs", "NaN"], "--fs: the sample rate"),
        (
            &["--input", good, "--fs", "20000", "--overlap", "1"],
            "[0, 1) (got 1)",
        ),
        (
            &["--input", good, "--fs", "20000", "--overlap", "-0.1"],
            "[0, 1) (got -0.1)",
        ),
        (
            &["--input", good, "--fs", "20000", "--nperseg", "30000"],
            "longer than the signal (20000 samples",
        ),
        (
            &["--input", good, "--fs", "20000", "--nperseg", "1"],
            "at least 2 samples",
        ),
        (
            &[
                "--input",
                good,
                "--fs",
                "20000",
                "--column",
                "measurement_um",
            ],
            "no column `measurement_um`",
        ),
        (
            &["--input", good, "--fs", "20000", "--window", "kaiser"],
            "kaiser",
        ),
        (
            &["--input", good, "--fs", "20000", "--plot", "/tmp/x.jpg"],
            ".png",
        ),
        (
            &["--input", missing, "--fs", "1"],
            "missing.npy: cannot read",
        ),
        (&["--input", wide, "--fs", "1"], "shape (2, 3)"),
        (&["--input", text_csv, "--fs", "1"], "line 3"),
        (&["--input", nan_csv, "--fs", "1"], "row 2"),
        (&["--fs", "1"], "required arguments were not provided"),
        (&["--input", good], "required arguments were not provided"),
    ];
    for &(args, needle) in cases {
        let out = assert_rejected("psd", args, needle);
        assert!(out.stdout.is_empty(), "psd {args:?}");
    }
}

// ---------------------------------------------------------------------------
// analyzer frf
// ---------------------------------------------------------------------------

// The output noise density of the notes' model is
// `control::disturbance::output_noise_density` (rt-loop sizes its
// identification multisine with it too).
use control::disturbance::output_noise_density;

/// Records 200 samples in mode off, then identify mode (C_60) with a
/// 16-line multisine (200 Hz – 5 kHz, period 4000 samples) sized for a
/// relative error of 1/50 per line over 20 s (see `spectra_frf.rs` for the
/// sizing), for 102 periods.
fn record_identification(path: &Path) -> u64 {
    let settings = Settings::paper();
    let set = settings.discrete_controllers().unwrap();
    let sampled = DiscreteLoop::new(&set.c_60, &settings.plant());
    let spec = MultisineSpec {
        sample_rate_hz: FS,
        record_len: 4000,
        f_lo_hz: 200.0,
        f_hi_hz: 5000.0,
        lines: 16,
        phases: Phases::Random { seed: 11 },
    };
    let multisine = Multisine::new(&spec, |f| {
        let l = sampled.response(f);
        let t = l / (1.0 + l);
        let noise = output_noise_density(&settings, (1.0 - t).norm(), f);
        50.0 * (noise / 20.0).sqrt() / t.norm()
    })
    .unwrap();
    let mut plant = PlantSimulator::new(&settings).unwrap();
    let mut controller = LoopController::new(&settings).unwrap();
    let mut writer = StreamWriter::create(path, &RECORDING).unwrap();
    let mut command = 0.0;
    let mut excitation = Some(Excitation::from(multisine));
    let total = 200 + 102 * 4000;
    for k in 0..total {
        if k == 200 {
            controller.change_mode(ModeChange {
                mode: Mode::Identify,
                excitation: excitation.take().unwrap(),
            });
        }
        let reading = plant.step(command);
        let out = controller.step(reading.reading());
        command = out.command_a;
        let mut flags = 0;
        if out.saturated {
            flags |= FLAG_SATURATED;
        }
        if reading.out_of_range {
            flags |= FLAG_OUT_OF_RANGE;
        }
        writer
            .write_row(
                &Sample {
                    seq: k + 1,
                    time_s: k as f64 / FS,
                    measurement_um: reading.measured_um,
                    command_a: out.command_a,
                    excitation_um: out.excitation_um,
                    mode: out.mode.as_u32(),
                    flags,
                }
                .row(),
            )
            .unwrap();
    }
    writer.finish().unwrap()
}

#[test]
fn frf_of_an_identification_recording_recovers_the_plant() {
    let dir = temp_dir();
    let rec = dir.join("identify.npy");
    assert_eq!(record_identification(&rec), 200 + 102 * 4000);
    let png = dir.join("frf.png");
    let out = analyzer(&[
        "frf",
        "--input",
        rec.to_str().unwrap(),
        "--json",
        "--plot",
        png.to_str().unwrap(),
    ]);
    let got = json_of(&out);
    assert_eq!(got["fs_hz"], 20000.0);
    assert_eq!(got["fs_source"], "time_s");
    assert_eq!(got["mode"], "identify");
    assert_eq!(got["controller"], "C_60");
    assert_eq!(got["period"], 4000);
    assert_eq!(got["nperseg"], 4000);
    assert_eq!(got["window"], "boxcar");
    assert_eq!(got["skip"], 4000);
    assert_eq!(got["segments"], 101);
    assert_eq!(got["rows"], serde_json::json!([4200, 200 + 102 * 4000]));
    assert_eq!(got["flagged_rows"], 0);
    assert!(got["refusal"].is_null());
    let lines = got["lines"].as_array().unwrap();
    assert_eq!(lines.len(), 16);
    assert_eq!(lines[0]["f_hz"], 200.0);
    assert_eq!(lines[15]["f_hz"], 5000.0);
    for l in lines {
        assert!(l["coherence"].as_f64().unwrap() > 0.75, "{l}");
        let t_dev = l["t_db"].as_f64().unwrap() - l["t_model_db"].as_f64().unwrap();
        assert!(t_dev.abs() < 1.0, "{l}");
        // S = 1 − T: consistent with T.
        let t = Complex64::from_polar(
            10f64.powf(l["t_db"].as_f64().unwrap() / 20.0),
            l["t_deg"].as_f64().unwrap().to_radians(),
        );
        let s = Complex64::new(1.0, 0.0) - t;
        assert!((20.0 * s.norm().log10() - l["s_db"].as_f64().unwrap()).abs() < 1e-9);
    }
    let dev = &got["plant_deviation"];
    assert_eq!(dev["lines"], 16);
    let (db, deg) = (
        dev["max_abs_db"].as_f64().unwrap(),
        dev["max_abs_deg"].as_f64().unwrap(),
    );
    println!("frf CLI: P̂ within {db:.3} dB, {deg:.2}°");
    assert!(db < 1.0 && deg < 5.0, "{dev}");
    assert_plot_written(&dir, "frf");

    // The text report.
    let out = analyzer(&["frf", "--input", rec.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("periodic excitation, period 4000 samples"),
        "{text}"
    );
    assert!(text.contains("controller C_60"), "{text}");
    assert!(
        text.contains("against the model P_zoh, 200–5000 Hz (16 lines)"),
        "{text}"
    );
    // The recording is 23 MB: do not leave it behind.
    let _ = std::fs::remove_file(&rec);
}

/// A small synthetic recording: a 3-line periodic excitation, y = r/2.
fn synthetic(path: &Path, mode: Mode, excitation_on: bool, saturated_row: Option<u64>) {
    let mut w = StreamWriter::create(path, &RECORDING).unwrap();
    let n = 1000u64;
    for k in 0..6 * n {
        let phase = std::f64::consts::TAU * (k % n) as f64 / n as f64;
        let r = if excitation_on {
            0.01 * ((20.0 * phase).cos() + (45.0 * phase + 1.0).cos() + (90.0 * phase).cos())
        } else {
            0.0
        };
        w.write_row(
            &Sample {
                seq: k,
                time_s: k as f64 / FS,
                measurement_um: 0.5 * r,
                command_a: 0.0,
                excitation_um: r,
                mode: mode.as_u32(),
                flags: if saturated_row == Some(k) {
                    FLAG_SATURATED
                } else {
                    0
                },
            }
            .row(),
        )
        .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn frf_refuses_a_saturated_run_and_rejects_bad_input() {
    let dir = temp_dir();
    // Exact data: T = 0.5 at every line, coherence 1.
    let clean = dir.join("clean.csv");
    synthetic(&clean, Mode::Identify, true, None);
    let got = json_of(&analyzer(&[
        "frf",
        "--input",
        clean.to_str().unwrap(),
        "--json",
    ]));
    let lines = got["lines"].as_array().unwrap();
    assert_eq!(
        lines
            .iter()
            .map(|l| l["f_hz"].as_f64().unwrap())
            .collect::<Vec<_>>(),
        [400.0, 900.0, 1800.0]
    );
    for l in lines {
        assert!((l["t_db"].as_f64().unwrap() - 20.0 * 0.5f64.log10()).abs() < 1e-9);
        assert!(l["t_deg"].as_f64().unwrap().abs() < 1e-9);
        assert!((l["coherence"].as_f64().unwrap() - 1.0).abs() < 1e-9);
    }

    // A saturated sample inside the analysed rows: the report, exit 1.
    let sat = dir.join("saturated.npy");
    synthetic(&sat, Mode::Identify, true, Some(2500));
    let out = analyzer(&["frf", "--input", sat.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(stderr(&out).contains("refused: 1 analysed rows are saturated"));
    assert!(!out.stdout.is_empty());

    let off = dir.join("off.npy");
    synthetic(&off, Mode::Off, true, None);
    let constant = dir.join("constant.npy");
    synthetic(&constant, Mode::Identify, false, None);
    let one = dir.join("one.npy");
    recfile::write_rows(&one, &SIGNAL, [[0.0], [1.0], [2.0]]).unwrap();
    let (one, off, constant) = (
        one.to_str().unwrap(),
        off.to_str().unwrap(),
        constant.to_str().unwrap(),
    );
    let clean = clean.to_str().unwrap();
    // (input, the other arguments, what the message names)
    let cases: &[(&str, &[&str], &str)] = &[
        (one, &[], "a single column"),
        (off, &[], "mode off"),
        (constant, &[], "excitation_um column is constant"),
        (clean, &["--controller", "C_x"], "unknown controller"),
        (clean, &["--fs", "0"], "--fs: the sample rate"),
        (clean, &["--fs", "-1"], "(got -1)"),
        (clean, &["--skip", "6000"], "--skip"),
        (
            clean,
            &["--config", "nowhere.toml"],
            "cannot read config nowhere.toml",
        ),
    ];
    for &(input, rest, needle) in cases {
        let mut args = vec!["--input", input];
        args.extend(rest);
        assert_rejected("frf", &args, needle);
    }
    // Mode off with --controller: analysed, with a note.
    let out = analyzer(&["frf", "--input", off, "--controller", "C_60"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        String::from_utf8(out.stdout)
            .unwrap()
            .contains("every row is in mode off")
    );
}
