//! Autotuning on the model (issue 20): on the paper's plant and disturbance, the search
//! over the crossover and γ of eq. (4)-(7), with the notches kept and peak filters on the
//! lines, finds a controller that predicts less error than the paper's C_mp with a larger
//! modulus margin, and its sampled loop passes the full gate and `Settings::build`.

use control::Settings;
use control::auto_peaks::{DisturbanceSpectrum, model_lines};
use control::autotune::{AutotuneRules, autotune};

fn spectrum(settings: &Settings) -> DisturbanceSpectrum {
    let grid: Vec<f64> = (1..10_000).map(f64::from).collect();
    DisturbanceSpectrum::from_model(settings, grid).unwrap()
}

#[test]
fn the_search_beats_the_paper_with_a_better_margin() {
    let settings = Settings::paper();
    let lines = model_lines(&settings);
    let started = std::time::Instant::now();
    let tuned = autotune(
        &settings,
        &lines,
        &spectrum(&settings),
        &AutotuneRules::default(),
    )
    .unwrap();
    let c = &tuned.chosen;
    println!(
        "chosen f_c {:.1} Hz, γ {:.2}: predicted {:.2} nm, modulus margin {:.3} (gate {:.3}), GM {:?} dB, PM {:?}°, current {:.3} A rms; configured C_mp predicted {:.2} nm at {:.3}; {} candidates in {:.1} s",
        c.crossover_hz,
        c.gamma,
        c.predicted_nm,
        c.modulus_margin,
        tuned.gate.modulus_margin,
        c.gain_margin_db,
        c.phase_margin_deg,
        c.current_rms_a,
        tuned.configured.predicted_nm,
        tuned.configured.modulus_margin,
        tuned.evaluated,
        started.elapsed().as_secs_f64()
    );
    // The paper's C_mp under the same prediction: about 15 nm at 0.47.
    assert!((tuned.configured.predicted_nm - 15.0).abs() < 1.0);
    assert!(c.predicted_nm <= 13.8, "{} nm", c.predicted_nm);
    assert!(tuned.gate.passed(), "{:?}", tuned.gate.failed);
    assert!(tuned.gate.modulus_margin >= 0.5);
    assert!(tuned.settings.build().is_ok());
}

#[test]
fn bad_rules_are_refused() {
    let settings = Settings::paper();
    let rules = AutotuneRules {
        crossover_hz: [400.0, 200.0],
        ..AutotuneRules::default()
    };
    let err = autotune(&settings, &[], &spectrum(&settings), &rules).unwrap_err();
    assert!(err.to_string().contains("crossover_hz"), "{err}");
}

/// When no candidate meets the floors, the refusal says which floor held them back and
/// how close the best came (a gain margin floor no candidate reaches here).
#[test]
fn floors_no_candidate_meets_are_named_with_the_best_figure() {
    let settings = Settings::paper();
    let lines = model_lines(&settings);
    let rules = AutotuneRules {
        min_gain_margin_db: 40.0,
        ..AutotuneRules::default()
    };
    let err = autotune(&settings, &lines, &spectrum(&settings), &rules).unwrap_err();
    let message = err.to_string();
    assert!(message.contains("no candidate met the floors"), "{message}");
    assert!(
        message.contains("425 below the gain margin floor 40 dB"),
        "{message}"
    );
    assert!(message.contains("of 425 candidates"), "{message}");
}
