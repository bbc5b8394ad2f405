//! Welch PSD against scipy.signal.welch (the fixture of
//! tools/reference/generate.py), the rms from the integrated PSD against the
//! time domain, and the streaming accumulator against the batch estimate.

use serde_json::Value;
use spectra::{Psd, WelchAccumulator, WelchConfig, Window, rms_detrended, welch};
use testkit::compare::{fixture, fixture_json, floats, max_rel_error};

fn reference() -> Value {
    fixture_json("welch_reference.json")
}

/// The input signal, from the committed NPY (bit-exact: serde_json's
/// default float parser is not always correctly rounded, so the JSON copy
/// `x` can be one ulp off).
fn signal() -> Vec<f64> {
    let mut t = recfile::read(&fixture("welch_input.npy")).unwrap();
    assert_eq!(
        t.schema(),
        Some(&recfile::SIGNAL),
        "welch_input.npy is one column"
    );
    t.take("value").unwrap()
}

/// The Welch configuration of one fixture case (its window, segment length
/// and overlap) at the fixture's sample rate `fs_hz`.
fn config_of(case: &Value, fs_hz: f64) -> WelchConfig {
    WelchConfig {
        fs_hz,
        nperseg: case["nperseg"].as_u64().unwrap() as usize,
        noverlap: case["noverlap"].as_u64().unwrap() as usize,
        window: Window::parse(case["window"].as_str().unwrap()).unwrap(),
    }
}

#[test]
fn welch_matches_scipy_for_every_fixture_case() {
    let r = reference();
    let x = signal();
    let fs = r["fs_hz"].as_f64().unwrap();
    let cases = r["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for case in cases {
        let cfg = config_of(case, fs);
        let window = cfg.window;
        let psd = welch(&x, &cfg).unwrap();
        let f = floats(&case["f"]);
        let want = floats(&case["psd"]);
        assert_eq!(psd.f_hz, f, "{window}");
        assert_eq!(psd.df_hz(), case["df_hz"].as_f64().unwrap());
        let err = max_rel_error(&psd.psd, &want);
        println!("{window}/{}: max relative error {err:.2e}", cfg.nperseg);
        assert!(err < 1e-9, "{window}/{}: {err:e}", cfg.nperseg);
        let rms_ref = case["rms_from_psd"].as_f64().unwrap();
        assert!(
            (psd.rms() / rms_ref - 1.0).abs() < 1e-12,
            "{} {rms_ref}",
            psd.rms()
        );
        let cum = psd.cumulative();
        assert_eq!(cum.len(), psd.psd.len());
        assert!(cum.windows(2).all(|w| w[1] >= w[0]));
        assert!((cum.last().unwrap().sqrt() / rms_ref - 1.0).abs() < 1e-12);
    }
}

#[test]
fn committed_npy_input_is_the_fixture_signal() {
    let npy = signal();
    let json = floats(&reference()["x"]);
    assert_eq!(npy.len(), 20_000);
    assert_eq!(json.len(), npy.len());
    for (a, b) in npy.iter().zip(&json) {
        assert!((a - b).abs() <= 2.0 * f64::EPSILON * a.abs(), "{a} {b}");
    }
}

/// The integrated PSD against the time-domain rms of the mean-removed
/// signal.
///
/// With a boxcar window and non-overlapping segments that tile the record,
/// Parseval makes Σ psd·Δf exactly the mean over segments of each segment's
/// variance about its own mean: equal to the time-domain value up to
/// rounding (1e-12), apart from the segments' means (removed per segment,
/// not once), which the test accounts for exactly.
///
/// With Hann (or the fixture's 50 % overlap) the estimate weights the
/// samples unevenly: overlapping Hann² windows sum to `1 − sin²(2θ)/2`
/// (±24 % about its mean), and the samples after the last whole segment get
/// no weight. For a stationary signal the expectation is still the variance;
/// the difference is statistical, with a relative standard deviation of the
/// power of `√(2 · mean(ε²) / N)` ≈ 0.3 % here (ε the relative weight
/// deviation, N = 20 000), i.e. ≈ 0.15 % on the rms; the fixture's cases
/// give −0.21 %, −0.06 % and +0.07 %. 1 % (≈ 7 σ) is allowed.
#[test]
fn rms_from_the_integrated_psd_equals_the_time_domain_rms() {
    let r = reference();
    let x = signal();
    let fs = r["fs_hz"].as_f64().unwrap();
    let time_rms = r["rms_time_domain_detrended"].as_f64().unwrap();
    assert!((rms_detrended(&x) / time_rms - 1.0).abs() < 1e-12);

    // Boxcar, segments tiling the record (20000 = 16 · 1250).
    let cfg = WelchConfig {
        fs_hz: fs,
        nperseg: 1250,
        noverlap: 0,
        window: Window::Boxcar,
    };
    let psd = welch(&x, &cfg).unwrap();
    assert_eq!(psd.segments, 16);
    let per_segment: f64 = x
        .chunks_exact(1250)
        .map(|s| rms_detrended(s).powi(2))
        .sum::<f64>()
        / 16.0;
    assert!((psd.rms() / per_segment.sqrt() - 1.0).abs() < 1e-12);
    // The segment means are the only difference to the whole-record rms.
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    let between: f64 = x
        .chunks_exact(1250)
        .map(|s| (s.iter().sum::<f64>() / 1250.0 - mean).powi(2))
        .sum::<f64>()
        / 16.0;
    assert!(((psd.rms().powi(2) + between) / time_rms.powi(2) - 1.0).abs() < 1e-12);

    // Each fixture case's configuration through our Welch, against our
    // time-domain rms (the fixture's values are not used here: comparing
    // them with each other would check scipy, not this code).
    let own_time_rms = rms_detrended(&x);
    let cases = r["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for case in cases {
        let cfg = config_of(case, fs);
        let window = cfg.window;
        let rel = welch(&x, &cfg).unwrap().rms() / own_time_rms - 1.0;
        println!("{window}/{}: {rel:+.2e}", cfg.nperseg);
        assert!(rel.abs() < 0.01, "{window}/{}: {rel}", cfg.nperseg);
    }
}

fn assert_close(got: &[f64], want: &Psd, tol: f64) {
    let err = max_rel_error(got, &want.psd);
    assert!(err < tol, "{err:e}");
}

#[test]
fn accumulator_equals_batch_welch_and_slides() {
    let x = signal();
    let r = reference();
    let case = &r["cases"][0];
    let cfg = WelchConfig {
        fs_hz: 20_000.0,
        nperseg: 2048,
        noverlap: 1024,
        window: Window::Hann,
    };
    // Window larger than the record: the whole-record estimate, which is
    // scipy's.
    let mut acc = WelchAccumulator::new(cfg, 32).unwrap();
    assert!(acc.psd().is_none());
    let mut completed = 0;
    for chunk in x.chunks(777) {
        completed += acc.push_slice(chunk);
    }
    assert_eq!(completed, 18);
    assert_eq!(acc.segments(), 18);
    assert_eq!(acc.frequencies(), floats(&case["f"]).as_slice());
    let err = max_rel_error(acc.psd().unwrap(), &floats(&case["psd"]));
    assert!(err < 1e-9, "{err:e}");

    // A sliding window of 5 segments: the batch estimate over the samples
    // those 5 segments cover, at every segment boundary after the window has
    // filled (so the running sum is checked across several wraps).
    let mut acc = WelchAccumulator::new(cfg, 5).unwrap();
    let mut checked = 0;
    for (i, &v) in x.iter().enumerate() {
        if acc.push(v) && acc.total_segments() >= 5 {
            let end = i + 1;
            let start = end - (2048 + 4 * 1024);
            let batch = welch(&x[start..end], &cfg).unwrap();
            assert_eq!(batch.segments, 5);
            assert_close(acc.psd().unwrap(), &batch, 1e-11);
            checked += 1;
        }
    }
    assert_eq!(checked, 14);
    let snapshot = acc.snapshot().unwrap();
    assert_eq!(snapshot.segments, 5);
    assert!((snapshot.rms() - acc.rms().unwrap()).abs() < 1e-15);

    acc.reset();
    assert!(acc.psd().is_none());
    acc.push_slice(&x[..2048]);
    assert_close(acc.psd().unwrap(), &welch(&x[..2048], &cfg).unwrap(), 1e-12);
}
