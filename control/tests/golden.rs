//! Golden values from an independent reference (python-control / scipy):
//! `tools/reference/generate.py` wrote `tests/fixtures/reference.json`.
//! Coefficients agree to 1e-9 relative, responses to 0.01 dB / 0.01°.

use control::analysis::{self, DiscreteLoop};
use control::blocks::{PeakZeros, PidGains, notch, peak_filter};
use control::config::{ModeSign, Settings};
use control::discretise::{Method, discretise};
use control::{Block, Complex64, ControllerDesign, Section};
use serde_json::Value;
use testkit::compare::floats;

fn fixture() -> Value {
    serde_json::from_str(include_str!("fixtures/reference.json")).unwrap()
}

/// The blocks and loops `tools/reference/generate.py` writes: a fixture
/// with one missing (or renamed) would otherwise be checked for less.
const BLOCKS: [&str; 10] = [
    "notch1",
    "notch2",
    "peak1",
    "peak1_rhp",
    "peak2",
    "peak2_rhp",
    "pid_30",
    "pid_60",
    "pid_m",
    "pid_m_unstable",
];
const LOOPS: [&str; 6] = ["C_30", "C_60", "C_m", "C_m_unstable", "C_mp", "C_mp_rhp"];
/// Frequencies of every response in the fixture.
const FREQUENCIES: usize = 24;

fn names(v: &Value) -> Vec<&str> {
    let mut n: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    n.sort_unstable();
    n
}

fn frequencies(r: &Value) -> Vec<f64> {
    let f = floats(&r["freqs_hz"]);
    assert_eq!(f.len(), FREQUENCIES, "fixture frequencies");
    f
}

fn assert_coefficients(what: &str, got: &[f64], want: &[f64]) {
    assert_eq!(got.len(), want.len(), "{what}");
    let scale = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    for (g, w) in got.iter().zip(want) {
        let err = (g - w).abs() / w.abs().max(scale * 1e-6);
        assert!(
            err < 1e-9,
            "{what}: got {got:?}, want {want:?} (rel err {err:e})"
        );
    }
}

fn assert_response(what: &str, freqs: &[f64], got: impl Fn(f64) -> Complex64, want: &Value) {
    let re = floats(&want["re"]);
    let im = floats(&want["im"]);
    assert_eq!(
        (re.len(), im.len()),
        (freqs.len(), freqs.len()),
        "{what}: points"
    );
    for (i, &f) in freqs.iter().enumerate() {
        let w = Complex64::new(re[i], im[i]);
        let g = got(f);
        let db = 20.0 * (g.norm() / w.norm()).log10();
        let deg = analysis::wrap_deg((g / w).arg().to_degrees());
        assert!(
            db.abs() < 0.01 && deg.abs() < 0.01,
            "{what} at {f} Hz: got {g}, want {w} ({db:.4} dB, {deg:.4}°)"
        );
    }
}

fn block(name: &str) -> Section {
    let s = Settings::paper();
    let m_tilde = s.m_tilde();
    let printed = s.tracking_gains();
    match name {
        "pid_60" => PidGains::from_crossover(m_tilde, 60.0, 3.0).section(),
        "pid_30" => PidGains::from_crossover(m_tilde, 30.0, 3.0).section(),
        "pid_m" => printed.section(),
        "pid_m_unstable" => PidGains {
            ki: 1.38e4,
            ..printed
        }
        .section(),
        "notch1" => notch(2550.0, 0.2, 0.05),
        "notch2" => notch(5000.0, 0.5, 0.1),
        "peak1" => peak_filter(100.0, 0.005, 10.0, PeakZeros::Lhp),
        "peak2" => peak_filter(150.0, 0.005, 10.0, PeakZeros::Lhp),
        "peak1_rhp" => peak_filter(100.0, 0.005, 10.0, PeakZeros::Rhp),
        "peak2_rhp" => peak_filter(150.0, 0.005, 10.0, PeakZeros::Rhp),
        other => panic!("unknown block {other}"),
    }
}

const T: f64 = 1.0 / 20_000.0;

#[test]
fn block_coefficients_and_responses() {
    let r = fixture();
    let freqs = frequencies(&r);
    assert_eq!(names(&r["blocks"]), BLOCKS, "fixture blocks");
    for (name, want) in r["blocks"].as_object().unwrap() {
        let section = block(name);
        let mut num = section.num.to_vec();
        let mut den = section.den.to_vec();
        assert_coefficients(
            &format!("{name} num"),
            &num,
            &floats(&want["continuous"]["num"]),
        );
        assert_coefficients(
            &format!("{name} den"),
            &den,
            &floats(&want["continuous"]["den"]),
        );
        for (method, key) in [
            (Method::PoleZeroMatching, "matched"),
            (Method::TustinPrewarp, "tustin"),
        ] {
            let q = discretise(&section, T, method).unwrap();
            num = q.b.to_vec();
            den = vec![1.0, q.a[0], q.a[1]];
            assert_coefficients(&format!("{name} {key} b"), &num, &floats(&want[key]["b"]));
            assert_coefficients(&format!("{name} {key} a"), &den, &floats(&want[key]["a"]));
            assert_response(
                &format!("{name} {key}"),
                &freqs,
                |f| q.response(f, T),
                &want["response"][key],
            );
        }
        assert_response(
            &format!("{name} continuous"),
            &freqs,
            |f| section.response(f),
            &want["response"]["continuous"],
        );
    }
}

#[test]
fn plant_continuous_and_zoh() {
    let r = fixture();
    let freqs = frequencies(&r);
    let mut settings = Settings::paper();
    let plant = settings.plant();
    assert_response(
        "plant literal",
        &freqs,
        |f| plant.response(f),
        &r["plant"]["literal"]["continuous"],
    );
    let sampled = plant.zoh(T);
    assert_response(
        "plant zoh",
        &freqs,
        |f| sampled.eval(Complex64::from_polar(1.0, std::f64::consts::TAU * f * T)),
        &r["plant"]["literal"]["zoh"],
    );
    // ZOH poles are e^{pT} of the continuous poles.
    let mut got = sampled.poles();
    got.sort_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)));
    let (re, im) = (
        floats(&r["plant"]["literal"]["zoh_poles_re"]),
        floats(&r["plant"]["literal"]["zoh_poles_im"]),
    );
    assert_eq!((re.len(), im.len()), (got.len(), got.len()), "ZOH poles");
    for (g, (wr, wi)) in got.iter().zip(re.iter().zip(&im)) {
        // The double pole at z = 1 is resolved by eig only to ~sqrt(eps).
        assert!(
            (g - Complex64::new(*wr, *wi)).norm() < 1e-6,
            "{g} vs {wr}+{wi}j"
        );
    }
    settings.plant.mode_sign = ModeSign::Abs;
    let plant_abs = settings.plant();
    assert_response(
        "plant abs",
        &freqs,
        |f| plant_abs.response(f),
        &r["plant"]["abs"]["continuous"],
    );
}

fn design(name: &str, blocks: &[Value]) -> ControllerDesign {
    ControllerDesign {
        name: name.to_owned(),
        blocks: blocks
            .iter()
            .map(|b| {
                let n = b.as_str().unwrap();
                Block {
                    name: n.to_owned(),
                    section: block(n),
                }
            })
            .collect(),
    }
}

fn close(what: &str, got: Option<f64>, want: &Value, tolerance: f64, relative: bool) {
    match (got, want.as_f64()) {
        (None, None) => {}
        (Some(g), Some(w)) => {
            let err = if relative {
                (g - w).abs() / w.abs()
            } else {
                (g - w).abs()
            };
            assert!(err <= tolerance, "{what}: got {g}, want {w} (err {err:e})");
        }
        (g, _) => panic!("{what}: got {g:?}, want {want}"),
    }
}

#[test]
fn loop_figures_of_every_controller() {
    let r = fixture();
    let freqs = frequencies(&r);
    let plant = Settings::paper().plant();
    assert_eq!(names(&r["loops"]), LOOPS, "fixture loops");
    for (name, want) in r["loops"].as_object().unwrap() {
        let design = design(name, want["blocks"].as_array().unwrap());
        let discrete = design.discretise(T, Method::PoleZeroMatching).unwrap();
        let figures = analysis::analyse(&design, &discrete, &plant);
        let sampled = DiscreteLoop::new(&discrete, &plant);
        assert_response(
            &format!("{name} L continuous"),
            &freqs,
            |f| design.response(f) * plant.response(f),
            &want["continuous"]["response"],
        );
        assert_response(
            &format!("{name} L discrete"),
            &freqs,
            |f| sampled.response(f),
            &want["discrete"]["response"],
        );
        for (kind, got) in [
            ("continuous", &figures.continuous),
            ("discrete", &figures.discrete),
        ] {
            let w = &want[kind];
            let what = |k: &str| format!("{name} {kind} {k}");
            close(
                &what("crossover_hz"),
                got.crossover_hz,
                &w["crossover_hz"],
                1e-6,
                true,
            );
            close(
                &what("phase_margin"),
                got.phase_margin_deg,
                &w["phase_margin_signed_deg"],
                0.01,
                false,
            );
            close(
                &what("gain_margin_db"),
                got.gain_margin_db,
                &w["gain_margin_db"],
                0.01,
                false,
            );
            close(
                &what("gain_margin_hz"),
                got.gain_margin_hz,
                &w["gain_margin_hz"],
                1e-6,
                true,
            );
            close(
                &what("modulus_margin"),
                Some(got.modulus_margin),
                &w["modulus_margin"],
                1e-6,
                true,
            );
            close(
                &what("s_unity_hz"),
                got.s_unity_hz,
                &w["s_unity_hz"],
                1e-6,
                true,
            );
            close(
                &what("s_peak_db"),
                Some(got.s_peak_db),
                &w["s_peak_db"],
                0.01,
                false,
            );
            assert_eq!(
                got.stable,
                w["stable"].as_bool().unwrap(),
                "{}",
                what("stable")
            );
            let worst_tolerance = if kind == "discrete" { 1e-7 } else { 1e-4 };
            close(
                &what("worst_pole"),
                Some(got.worst_pole),
                &w["worst_pole"],
                worst_tolerance,
                kind != "discrete",
            );
            assert_eq!(
                got.phase_crossovers.len(),
                w["phase_crossovers"].as_array().unwrap().len(),
                "{}",
                what("phase crossovers")
            );
        }
        for f in ["50", "100", "150"] {
            let hz: f64 = f.parse().unwrap();
            close(
                &format!("{name} |S| at {f} Hz"),
                Some(analysis::sensitivity_db(sampled.response(hz))),
                &want["discrete"]["sensitivity_db"][f],
                0.01,
                false,
            );
        }
    }
}

#[test]
fn delta_s_of_the_peak_filters() {
    let r = fixture();
    let freqs = frequencies(&r);
    let plant = Settings::paper().plant();
    let names = |v: &[&str]| v.iter().map(|s| Value::from(*s)).collect::<Vec<_>>();
    let c_m = design("C_m", &names(&["pid_m", "notch1", "notch2"]));
    let c_mp = design(
        "C_mp",
        &names(&["pid_m", "notch1", "notch2", "peak1", "peak2"]),
    );
    let want_c = floats(&r["delta_s"]["C_mp_over_C_m"]["continuous"]);
    let want_d = floats(&r["delta_s"]["C_mp_over_C_m"]["discrete"]);
    assert_eq!(
        (want_c.len(), want_d.len()),
        (freqs.len(), freqs.len()),
        "δS points"
    );
    let dm = DiscreteLoop::new(
        &c_m.discretise(T, Method::PoleZeroMatching).unwrap(),
        &plant,
    );
    let dmp = DiscreteLoop::new(
        &c_mp.discretise(T, Method::PoleZeroMatching).unwrap(),
        &plant,
    );
    for (i, &f) in freqs.iter().enumerate() {
        let p = plant.response(f);
        let got_c = analysis::delta_s(c_m.response(f) * p, c_mp.response(f) * p);
        let got_d = analysis::delta_s(dm.response(f), dmp.response(f));
        assert!(
            (20.0 * (got_c / want_c[i]).log10()).abs() < 0.01,
            "continuous δS at {f}"
        );
        assert!(
            (20.0 * (got_d / want_d[i]).log10()).abs() < 0.01,
            "discrete δS at {f}"
        );
    }
}
