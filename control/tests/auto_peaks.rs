//! Peak filters from lines (issue 22, item 3): the paper's rule, the gate
//! and the prediction, on the notes' disturbance model.

use control::Settings;
use control::analysis::analysis_grid;
use control::auto_peaks::{
    AutoPeakDesign, AutoPeakError, AutoPeakRules, DisturbanceSpectrum, LineSpec, design_auto_peaks,
};
use control::blocks::PeakZeros;
use control::config::PeakSettings;

/// The notes' model as d̂: the broadband part on a log grid, and every
/// robot line below 60 Hz as a line that gets no filter (the 50 Hz line the
/// detector does not claim in 0.5 s, spectra/tests/lines.rs).
fn model_spectrum(settings: &Settings) -> DisturbanceSpectrum {
    let grid = analysis_grid(0.1, 0.5 * settings.sampling.fs_hz * 0.9999, &[]);
    let mut spectrum = DisturbanceSpectrum::from_model(settings, grid).unwrap();
    for l in settings
        .disturbance
        .robot_lines
        .iter()
        .filter(|l| l.freq_hz < 60.0)
    {
        spectrum = spectrum.with_other_line(l.freq_hz, l.rms_um).unwrap();
    }
    spectrum
}

/// The model's lines above 60 Hz, offered for filters.
fn filter_lines(settings: &Settings) -> Vec<LineSpec> {
    settings
        .disturbance
        .robot_lines
        .iter()
        .filter(|l| l.freq_hz >= 60.0)
        .map(|l| LineSpec::steady(l.freq_hz, l.rms_um))
        .collect()
}

fn design(settings: &Settings, lines: &[LineSpec]) -> AutoPeakDesign {
    design_auto_peaks(
        settings,
        lines,
        &model_spectrum(settings),
        &AutoPeakRules::from_settings(settings),
    )
    .unwrap()
}

/// The lockstep run of the paper experiment (the repo's fingerprinted
/// set): C_m 27.9 nm, C_mp 15.1 nm.
const LOCKSTEP_C_M_NM: f64 = 27.9;
const LOCKSTEP_C_MP_NM: f64 = 15.1;

#[test]
fn the_papers_lines_give_table_iii_and_the_lockstep_rms() {
    let s = Settings::paper();
    let d = design(&s, &filter_lines(&s));
    println!(
        "paper: baseline {:.2} nm, configured {:.2} nm, predicted {:.2} nm, f_c {:.1} Hz, \
         gate {:?}",
        d.baseline_nm, d.configured_nm, d.predicted_nm, d.crossover_hz, d.gate
    );
    // Table III, in the order of the larger residual under C_m.
    let table_iii: Vec<PeakSettings> = s.tracking.peak_filters.clone();
    assert_eq!(d.filters, table_iii, "{d:#?}");
    assert!(d.refused.is_empty(), "{:?}", d.refused);
    assert!(d.gate.passed() && d.gate.stable && d.gate.worst_pole < 1.0);
    assert!(d.gate.modulus_margin >= s.peak_design.min_modulus_margin);
    // "about 20 dB" at each line (Sec. V-B).
    for detail in &d.details {
        assert!(detail.delta_s_at_line_db < -20.0, "{detail:?}");
    }
    assert!(
        (d.baseline_nm / LOCKSTEP_C_M_NM - 1.0).abs() < 0.10,
        "{}",
        d.baseline_nm
    );
    assert!(
        (d.predicted_nm / LOCKSTEP_C_MP_NM - 1.0).abs() < 0.10,
        "{}",
        d.predicted_nm
    );
    // The same filters as configured: the same prediction.
    assert!((d.configured_nm - d.predicted_nm).abs() < 1e-9);
    // The settings the lead sends build and prove the same C_mp.
    let applied = d.apply_to(&s);
    assert_eq!(applied.tracking.peak_filters, d.peak_settings());
    let built = applied.build().expect("the design builds");
    assert_eq!(built.loops().c_mp.design.sections(), d.design.sections());
}

#[test]
fn lines_at_120_and_180_hz_get_their_own_filters() {
    let mut s = Settings::paper();
    for l in &mut s.disturbance.robot_lines {
        if l.freq_hz > 60.0 {
            l.freq_hz *= 1.2; // 100 → 120, 150 → 180 Hz; 50 Hz stays
        }
    }
    let d = design(&s, &filter_lines(&s));
    println!(
        "120/180 Hz: baseline {:.2} nm, configured (100/150 Hz) {:.2} nm, predicted {:.2} nm",
        d.baseline_nm, d.configured_nm, d.predicted_nm
    );
    let freqs: Vec<f64> = d.filters.iter().map(|f| f.freq_hz).collect();
    assert_eq!(freqs, vec![120.0, 180.0], "{d:#?}");
    assert!(d.filters.iter().all(|f| f.zeros == PeakZeros::Lhp));
    assert!(d.predicted_nm <= 16.5, "{}", d.predicted_nm);
    assert!(
        (d.configured_nm / d.baseline_nm - 1.0).abs() < 0.05,
        "the fixed design does nothing here: {} vs {}",
        d.configured_nm,
        d.baseline_nm
    );
    d.apply_to(&s).build().expect("the design builds");
}

#[test]
fn the_gate_refuses_a_filter_that_breaks_the_loop_and_keeps_the_others() {
    let s = Settings::paper();
    let mut lines = filter_lines(&s);
    // LHP zeros forced for a line above the crossover (f_c ≈ 286 Hz): the
    // circle of Fig. 7(a) swallows −1.
    lines.push(LineSpec {
        zeros: Some(PeakZeros::Lhp),
        ..LineSpec::steady(330.0, 0.030)
    });
    // RHP zeros forced for a line well below it: the notes' finding that
    // RHP zeros at 100-150 Hz make the loop unstable (Fig. 7(b)).
    lines.push(LineSpec {
        zeros: Some(PeakZeros::Rhp),
        ..LineSpec::steady(125.0, 0.030)
    });
    let d = design(&s, &lines);
    for r in &d.refused {
        println!("refused {:.1} Hz: {}", r.freq_hz, r.reason);
    }
    let refused: Vec<f64> = d.refused.iter().map(|r| r.freq_hz).collect();
    assert!(
        refused.contains(&330.0) && refused.contains(&125.0),
        "{d:#?}"
    );
    for r in &d.refused {
        assert!(
            r.reason.contains("forced")
                && (r.reason.contains("unstable") || r.reason.contains("modulus margin")),
            "{r:?}"
        );
    }
    // The paper's two are kept, and the result passed the gate as a whole.
    let kept: Vec<f64> = d.filters.iter().map(|f| f.freq_hz).collect();
    assert_eq!(kept, vec![100.0, 150.0], "{d:#?}");
    assert!(d.gate.passed(), "{:?}", d.gate);
    // The refused lines stay in the disturbance: the kept design is the
    // configured C_mp, and so is its prediction.
    assert!((d.predicted_nm - d.configured_nm).abs() < 1e-9);
    assert!(d.predicted_nm < d.baseline_nm);
}

#[test]
fn the_width_rule_and_its_limit() {
    let s = Settings::paper();
    let rules = AutoPeakRules::from_settings(&s);
    assert_eq!((rules.attenuation, rules.min_zeta_p), (10.0, 0.005));
    // A steady line, or one within the paper's filter's ±0.05 Hz: ζ_min.
    assert_eq!(rules.zeta_p(100.0, 10.0, 0.0, 0.0), 0.005);
    assert_eq!(rules.zeta_p(100.0, 10.0, 0.0, 0.05), 0.005);
    // ±0.2 Hz at 100 Hz: the −3 dB band ζ f/√(d² − 2) must reach 0.2 Hz.
    let z = rules.zeta_p(100.0, 10.0, 0.0, 0.2);
    assert!((z * 100.0 / 98f64.sqrt() - 0.2).abs() < 1e-12, "{z}");
    // Too wide for a peak filter: refused with the numbers.
    let wide = LineSpec {
        width_hz: 10.0,
        drift_hz: 5.0,
        ..LineSpec::steady(100.0, 0.0465)
    };
    let d = design(&s, &[wide]);
    assert!(d.filters.is_empty());
    assert_eq!(d.refused.len(), 1);
    assert!(
        d.refused[0].reason.contains("max_zeta_p"),
        "{:?}",
        d.refused
    );
    assert!((d.predicted_nm - d.baseline_nm).abs() < 1e-12);
}

#[test]
fn bad_inputs_are_refused_naming_what_is_wrong() {
    let s = Settings::paper();
    let spectrum = model_spectrum(&s);
    let rules = AutoPeakRules::from_settings(&s);
    let bad_line = LineSpec::steady(-5.0, 0.01);
    assert!(matches!(
        design_auto_peaks(&s, &[bad_line], &spectrum, &rules),
        Err(AutoPeakError::Line {
            index: 0,
            field: "freq_hz",
            ..
        })
    ));
    let bad_rules = AutoPeakRules {
        attenuation: 1.2,
        ..rules
    };
    assert!(matches!(
        design_auto_peaks(&s, &[], &spectrum, &bad_rules),
        Err(AutoPeakError::Rule {
            field: "attenuation",
            ..
        })
    ));
    assert!(matches!(
        DisturbanceSpectrum::new(vec![1.0, 1.0], vec![0.0, 0.0]),
        Err(AutoPeakError::Spectrum(_))
    ));
    assert!(matches!(
        DisturbanceSpectrum::new(vec![1.0, 2.0], vec![0.0, f64::NAN]),
        Err(AutoPeakError::Spectrum(_))
    ));
}
