//! `analyzer identify` as a user runs it on the supervisor's pass files:
//! the identification of issue 15 run in process (`ident::simulate`'s
//! `ClosedLoop`, every pass the `Identification` plans), each pass written
//! as a recording with rows of other modes before and after it (the mode
//! filter must drop them), the built binary run on the files. The fitted
//! modes must be within the targets, the same as the in-process
//! identification fitted from the same records, the JSON must carry the
//! issue's keys, the `[plant]` fragment must load back into the settings,
//! Fig. 4 must have its points and bands; bad input exits 2 naming the
//! problem, a saturated pass 1.

use control::Settings;
use control::loop_controller::Mode;
use ident::model::ModelParams;
use ident::simulate::ClosedLoop;
use ident::{IdentConfig, IdentSummary, Identification};
use recfile::recording::FLAG_SATURATED;
use recfile::{Recording, Sample};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The targets.
const FREQ_TOL: f64 = 0.01;
const ZETA_TOL: f64 = 0.25;
const DELAY_TOL: f64 = 0.10;

/// Rows in mode analyze before each pass and in mode off after it.
const ROWS_BEFORE: usize = 3000;
const ROWS_AFTER: usize = 700;

fn analyzer(args: &[&str]) -> Output {
    Command::new(testkit::bin("analyzer"))
        .current_dir(testkit::workspace())
        .args(args)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn sample(seq: u64, fs: f64, y: f64, r: f64, mode: Mode, flags: u32) -> Sample {
    Sample {
        seq,
        time_s: seq as f64 / fs,
        measurement_um: y,
        // Not recorded by the in-process loop, and not read by `identify`.
        command_a: f64::NAN,
        excitation_um: r,
        mode: mode.as_u32(),
        flags,
    }
}

/// A small deterministic wobble for the rows outside the pass (anything
/// but the pass's periodic excitation).
fn wobble(k: usize) -> f64 {
    1e-3 * ((k as f64) * 0.37).sin()
}

/// The pass as the supervisor's file, with rows of other modes around it:
/// analyze before (the loop before the switch), off after.
fn write_pass(path: &Path, first_seq: u64, fs: f64, r: &[f64], y: &[f64]) {
    let mut rec = Recording::with_capacity(ROWS_BEFORE + r.len() + ROWS_AFTER);
    let mut seq = first_seq;
    for k in 0..ROWS_BEFORE {
        rec.push(&sample(seq, fs, wobble(k), 0.0, Mode::Analyze, 0));
        seq += 1;
    }
    for (&r, &y) in r.iter().zip(y) {
        rec.push(&sample(seq, fs, y, r, Mode::Identify, 0));
        seq += 1;
    }
    for k in 0..ROWS_AFTER {
        rec.push(&sample(seq, fs, wobble(k), wobble(k + 1), Mode::Off, 0));
        seq += 1;
    }
    rec.write(path).unwrap();
}

struct Fixture {
    dir: PathBuf,
    passes: Vec<PathBuf>,
    /// The in-process identification of the same records.
    summary: IdentSummary,
    truth: ModelParams,
    lines: usize,
}

fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = testkit::temp_dir("identify");
        let settings = Settings::paper();
        let plant = settings.simulated_plant();
        let config = IdentConfig::default();
        let fs = settings.sampling.fs_hz;
        let mut closed_loop = ClosedLoop::new(&settings, &plant).unwrap();
        let mut id = Identification::new(&settings, config.clone()).unwrap();
        let mut passes = Vec::new();
        while let Some(plan) = id.next_plan().unwrap() {
            let record = closed_loop.run(&plan).unwrap();
            assert_eq!((record.trips, record.saturations), (0, 0));
            let path = dir.join(format!("identify-pass-{}.npy", plan.pass));
            write_pass(&path, 1000 * plan.pass as u64, fs, &record.r, &record.y);
            id.add_record(&plan, &record.r, &record.y).unwrap();
            passes.push(path);
        }
        let report = id.finish().unwrap();
        let summary = IdentSummary::new(&settings, &report, &config.notch_rule).unwrap();
        Fixture {
            dir,
            passes,
            summary,
            truth: ModelParams::from_plant(&plant),
            lines: report.points.len(),
        }
    })
}

fn count(text: &str, needle: &str) -> usize {
    text.matches(needle).count()
}

#[test]
fn the_recorded_passes_are_identified_within_the_targets() {
    let fx = fixture();
    assert!(fx.passes.len() >= 2, "{:?}", fx.passes);
    let json = fx.dir.join("identify.json");
    let toml = fx.dir.join("plant.toml");
    let plots = fx.dir.join("plots");
    let mut args: Vec<String> = vec!["identify".into()];
    for p in &fx.passes {
        args.extend(["--input".into(), p.display().to_string()]);
    }
    args.extend([
        "--json".into(),
        json.display().to_string(),
        "--plant-toml".into(),
        toml.display().to_string(),
        "--plots".into(),
        plots.display().to_string(),
    ]);
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = analyzer(&argv);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    println!("{text}");
    assert!(out.status.success(), "{}", stderr(&out));

    // The mode filter: only the identify-mode rows, whole periods.
    for (k, p) in fx.passes.iter().enumerate() {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("pass {k}: {}", p.display())))
            .unwrap_or_else(|| panic!("no line for pass {k}: {text}"));
        let rows = Recording::from_table(recfile::read(p).unwrap())
            .unwrap()
            .len();
        assert!(
            line.contains(&format!(
                "{} of {rows} rows in identify mode",
                rows - ROWS_BEFORE - ROWS_AFTER
            )),
            "{line}"
        );
    }
    // The fitted table beside Table I.
    assert!(
        text.contains("zero pair (RHP)") && text.contains("[95 %]"),
        "{text}"
    );

    // The JSON: the keys; every mode of Table I within the targets.
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let modes = v["fitted_modes"].as_array().unwrap();
    assert_eq!(modes.len(), fx.truth.modes.len(), "{modes:?}");
    for (m, t) in modes.iter().zip(&fx.truth.modes) {
        let (f, zeta, p) = (
            m["freq_hz"].as_f64().unwrap(),
            m["zeta"].as_f64().unwrap(),
            m["p"].as_i64().unwrap(),
        );
        assert_eq!(p, i64::from(t.kind.p()), "{m} vs {t:?}");
        let df = f.abs() / t.freq_hz - 1.0;
        let dz = zeta / t.zeta - 1.0;
        println!(
            "{:>16} {:7.1} Hz ζ {:.4}: fitted {:9.3} Hz ζ {:.5} (Δf {:+.4} %, Δζ {:+.2} %)",
            t.kind.as_str(),
            t.freq_hz,
            t.zeta,
            f.abs(),
            zeta,
            100.0 * df,
            100.0 * dz
        );
        assert!(df.abs() < FREQ_TOL, "{m} vs {t:?}");
        assert!(dz.abs() < ZETA_TOL, "{m} vs {t:?}");
    }
    let delay = v["fitted_delay_s"].as_f64().unwrap();
    let dd = delay / fx.truth.delay_s - 1.0;
    println!("delay {:.3} µs (Δ {:+.2} %)", delay * 1e6, 100.0 * dd);
    assert!(dd.abs() < DELAY_TOL, "{delay}");
    for key in ["fit_max_db", "fit_max_deg"] {
        assert!(v[key].is_f64(), "{key}: {}", v[key]);
    }
    println!(
        "fit vs the last pass: {:.3} dB, {:.3}°",
        v["fit_max_db"], v["fit_max_deg"]
    );
    assert_eq!(v["lines"].as_u64().unwrap() as usize, fx.lines);
    let notches = v["proposed_notches"].as_array().unwrap();
    assert!(!notches.is_empty());
    for n in notches {
        assert!(
            n["freq_hz"].is_f64() && n["zeta"].is_f64() && n["eta"].is_f64(),
            "{n}"
        );
    }
    // The same records give the in-process identification's fit, exactly:
    // the plans read back excite the same bins. (Both through the same
    // text and parser: serde_json's default float parser may miss the
    // last bit, the same way for the same text.)
    let in_process: Value =
        serde_json::from_str(&serde_json::to_string(&fx.summary).unwrap()).unwrap();
    for key in [
        "fitted_modes",
        "fitted_delay_s",
        "fit_max_db",
        "fit_max_deg",
        "lines",
        "proposed_notches",
    ] {
        assert_eq!(v[key], in_process[key], "{key}");
    }

    // The [plant] fragment loads back into the settings: the fitted model.
    let fragment = std::fs::read_to_string(&toml).unwrap();
    let loaded = Settings::paper().with_plant_toml(&fragment).unwrap();
    assert_eq!(loaded.plant.modes.len(), fx.truth.modes.len());
    for (m, f) in loaded.plant.modes.iter().zip(&fx.summary.fitted_modes) {
        assert_eq!((m.freq_hz, m.zeta, m.p), (f.freq_hz, f.zeta, f.p));
    }
    assert_eq!(loaded.plant.delay_s, fx.summary.fitted_delay_s);
    assert_eq!(loaded.tracking, Settings::paper().tracking);

    // Fig. 4: every line a circle in both panels (plus one per pass and one
    // for the poor lines in the legend), each pass's band a polygon in both.
    let svg = std::fs::read_to_string(plots.join("fig4_identification.svg")).unwrap();
    assert!(plots.join("fig4_identification.png").exists());
    let circles = count(&svg, "<circle");
    assert!(
        (2 * fx.lines..=2 * fx.lines + fx.passes.len() + 1).contains(&circles),
        "{circles} circles for {} lines",
        fx.lines
    );
    assert!(
        count(&svg, "<polygon") >= 2 * fx.passes.len(),
        "{} polygons",
        count(&svg, "<polygon")
    );
}

/// A small recording of `rows` rows from `row`.
fn write_csv(path: &Path, rows: impl Iterator<Item = Sample>) {
    let mut rec = Recording::new();
    for s in rows {
        rec.push(&s);
    }
    rec.write(path).unwrap();
}

fn assert_refused(args: &[&str], status: i32, words: &[&str]) {
    let out = analyzer(args);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(status), "{args:?}: {err}");
    for w in words {
        assert!(err.contains(w), "{args:?}: `{w}` not in: {err}");
    }
}

#[test]
fn bad_input_exits_2_naming_the_problem() {
    let dir = testkit::temp_dir("identify-bad");
    let fs = 20_000.0;
    let path = |name: &str| dir.join(name).display().to_string();

    // Not a recording: other columns.
    std::fs::write(dir.join("columns.csv"), "a,b\n1,2\n3,4\n").unwrap();
    assert_refused(
        &["identify", "--input", &path("columns.csv")],
        2,
        &["columns.csv", "analyzer record"],
    );

    // No identify-mode rows.
    write_csv(
        &dir.join("analyze.csv"),
        (0..500).map(|k| sample(k, fs, wobble(k as usize), 0.0, Mode::Analyze, 0)),
    );
    assert_refused(
        &["identify", "--input", &path("analyze.csv")],
        2,
        &["analyze.csv", "no row in mode identify", "analyze"],
    );

    // Identify mode, but an excitation that does not repeat exactly.
    write_csv(
        &dir.join("aperiodic.csv"),
        (0..4000).map(|k| {
            let r = 1e-3 * (k as f64 * 0.011).sin() * (k as f64 * 0.0007).cos();
            sample(k, fs, wobble(k as usize), r, Mode::Identify, 0)
        }),
    );
    assert_refused(
        &["identify", "--input", &path("aperiodic.csv")],
        2,
        &["aperiodic.csv", "excitation_um", "does not repeat exactly"],
    );

    // No excitation at all.
    write_csv(
        &dir.join("constant.csv"),
        (0..1000).map(|k| sample(k, fs, wobble(k as usize), 0.0, Mode::Identify, 0)),
    );
    assert_refused(
        &["identify", "--input", &path("constant.csv")],
        2,
        &["constant.csv", "is constant"],
    );

    // A good file first, a bad one second: the second is named.
    // Seven samples of zero mean: three lines, none at DC or Nyquist.
    let table = |k: u64| 1e-3 * [0.3, -0.1, 0.5, 0.2, -0.6, 0.1, -0.4][(k % 7) as usize];
    write_csv(
        &dir.join("periodic.csv"),
        (0..800).map(|k| sample(k, fs, wobble(k as usize), table(k), Mode::Identify, 0)),
    );
    assert_refused(
        &[
            "identify",
            "--input",
            &path("periodic.csv"),
            "--input",
            &path("columns.csv"),
        ],
        2,
        &["columns.csv"],
    );

    // A pass whose loop saturated is refused (1), not fitted.
    write_csv(
        &dir.join("saturated.csv"),
        (0..800).map(|k| {
            let flags = if k == 500 { FLAG_SATURATED } else { 0 };
            sample(k, fs, wobble(k as usize), table(k), Mode::Identify, flags)
        }),
    );
    assert_refused(
        &["identify", "--input", &path("saturated.csv")],
        1,
        &["saturated.csv", "current limit", "refused"],
    );
}
