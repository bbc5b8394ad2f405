//! Line detection (issue 22, item 2) on synthetic signals through the
//! crate's own Welch: sums of sines off the bins with known amplitudes, in
//! white and coloured noise, and the notes' disturbance model of the paper.
//!
//! The data length is the target, `lock_s` ≤ 0.5 s: 10 000 samples
//! at 20 kHz, one Hann segment of 10 000 (2 Hz bins). One segment rather
//! than Welch averages of shorter ones: the frequency error of a line far
//! above the floor falls as T^{-3/2} with the segment length T, and the
//! median floor with a 15 dB prominence keeps one segment's noisy floor
//! from giving false lines (each test below checks that).

use control::Settings;
use control::blocks::{high_pass, second_order_high_pass, second_order_low_pass};
use control::disturbance::{DisturbanceModel, ShapedNoise, component_rng, discretise_shape};
use control::{Cascade, Method};
use spectra::lines::{
    DetectedLine, LineDetectConfig, LineDetectError, detect_disturbance_lines, detect_lines,
    disturbance_psd, window_kernel, window_mean_square, without_lines,
};
use spectra::{Psd, WelchConfig, Window, welch};
use std::f64::consts::{FRAC_1_SQRT_2, TAU};
use testkit::noise::Gaussian;

const FS: f64 = 20_000.0;
const N: usize = 10_000;

/// (frequency Hz, rms, phase rad).
fn sines(lines: &[(f64, f64, f64)], n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| {
            let t = k as f64 / FS;
            lines
                .iter()
                .map(|&(f, rms, phi)| rms * 2f64.sqrt() * (TAU * f * t + phi).sin())
                .sum()
        })
        .collect()
}

fn psd_of(x: &[f64]) -> Psd {
    welch(x, &WelchConfig::new(FS, N, Window::Hann)).unwrap()
}

fn nearest(lines: &[DetectedLine], f: f64) -> &DetectedLine {
    lines
        .iter()
        .min_by(|a, b| (a.f_hz - f).abs().total_cmp(&(b.f_hz - f).abs()))
        .expect("a line")
}

#[test]
fn the_kernel_holds_the_power_of_a_line() {
    // Parseval: Σ_m W(m − x)² = mean(w²) for any offset x, every window.
    for w in Window::ALL {
        for x in [0.0, 0.17, 0.5] {
            let sum: f64 = (-400..=400)
                .map(|m| window_kernel(w, f64::from(m) - x).powi(2))
                .sum();
            assert!(
                (sum / window_mean_square(w) - 1.0).abs() < 2e-3,
                "{w} at {x}: {sum}"
            );
        }
    }
    // Hann: W(ν) = ½ sinc ν / (1 − ν²).
    let nu: f64 = 0.3;
    let expected =
        0.5 * (std::f64::consts::PI * nu).sin() / (std::f64::consts::PI * nu) / (1.0 - nu * nu);
    assert!((window_kernel(Window::Hann, nu) - expected).abs() < 1e-15);
}

#[test]
fn a_noiseless_line_anywhere_between_two_bins_is_found_exactly() {
    let mut worst_hz = 0.0f64;
    let mut worst_rms = 0.0f64;
    for i in 0..=20 {
        let f = 120.0 + 2.0 * f64::from(i) / 20.0; // 120 .. 122 Hz, bins of 2 Hz
        let x = sines(&[(f, 0.05, 0.3)], N);
        let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
        assert_eq!(lines.len(), 1, "{f} Hz: {lines:?}");
        worst_hz = worst_hz.max((lines[0].f_hz - f).abs());
        worst_rms = worst_rms.max((lines[0].rms / 0.05 - 1.0).abs());
        assert!(lines[0].width_hz < 0.05, "{f} Hz: {:?}", lines[0]);
    }
    println!("noiseless: worst frequency error {worst_hz:.2e} Hz, rms {worst_rms:.2e}");
    assert!(worst_hz < 1e-3, "{worst_hz} Hz");
    assert!(worst_rms < 2e-3, "{worst_rms}");
}

#[test]
fn sines_in_white_noise_within_a_fifth_of_a_hertz_and_a_few_percent() {
    let truth = [
        (61.37, 0.020, 0.1),
        (113.81, 0.045, 1.3),
        (187.23, 0.010, 2.9),
        (251.9, 0.030, 0.7),
    ];
    let mut g = Gaussian(7);
    let clean = sines(&truth, N);
    // 5 nm rms white over 10 kHz: 2.5e-9 µm²/Hz, the lines 30-45 dB above.
    let x: Vec<f64> = clean.iter().map(|v| v + 0.005 * g.next()).collect();
    let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
    assert_eq!(lines.len(), truth.len(), "{lines:#?}");
    let mut worst_hz = 0.0f64;
    let mut worst_rms = 0.0f64;
    for &(f, rms, _) in &truth {
        let l = nearest(&lines, f);
        worst_hz = worst_hz.max((l.f_hz - f).abs());
        worst_rms = worst_rms.max((l.rms / rms - 1.0).abs());
        assert!(l.f_sigma_hz < 0.05, "{l:?}");
        assert!(l.harmonic.is_none(), "{l:?}");
    }
    println!("white noise: worst frequency error {worst_hz:.4} Hz, rms {worst_rms:.4}");
    assert!(worst_hz < 0.2, "{worst_hz} Hz");
    assert!(worst_rms < 0.03, "{worst_rms}");
}

#[test]
fn pure_noise_white_or_coloured_gives_no_line() {
    let t = 1.0 / FS;
    for seed in 0..20u64 {
        let mut g = Gaussian(1000 + seed);
        let white: Vec<f64> = (0..N).map(|_| 0.01 * g.next()).collect();
        let lines = detect_lines(&psd_of(&white), &LineDetectConfig::new(1000.0)).unwrap();
        assert!(lines.is_empty(), "white, seed {seed}: {lines:?}");
        // The notes' floor and broadband shapes: decades of slope across
        // the band.
        let floor = discretise_shape(&[high_pass(1.0), second_order_low_pass(30.0, 0.4)], t);
        let mut floor = ShapedNoise::new(floor.unwrap(), 0.059, component_rng(seed, 1)).unwrap();
        let broadband = discretise_shape(
            &[
                second_order_high_pass(100.0, FRAC_1_SQRT_2),
                second_order_low_pass(1000.0, FRAC_1_SQRT_2),
            ],
            t,
        );
        let mut broadband =
            ShapedNoise::new(broadband.unwrap(), 0.00923, component_rng(seed, 2)).unwrap();
        let coloured: Vec<f64> = (0..N).map(|_| floor.next() + broadband.next()).collect();
        let lines = detect_lines(&psd_of(&coloured), &LineDetectConfig::new(1000.0)).unwrap();
        assert!(lines.is_empty(), "coloured, seed {seed}: {lines:?}");
    }
}

#[test]
fn a_harmonic_family_is_tagged_with_its_fundamental() {
    // 50 Hz weaker than its harmonics (as the robot's lines), 77 Hz apart.
    let truth = [
        (50.03, 0.010, 0.0),
        (77.4, 0.015, 0.5),
        (100.06, 0.0465, 1.0),
        (150.09, 0.0201, 2.0),
    ];
    let mut g = Gaussian(3);
    let x: Vec<f64> = sines(&truth, N)
        .iter()
        .map(|v| v + 0.003 * g.next())
        .collect();
    let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
    assert_eq!(lines.len(), 4, "{lines:#?}");
    let tags: Vec<Option<(f64, u32)>> = lines
        .iter()
        .map(|l| l.harmonic.map(|h| (h.fundamental_hz, h.order)))
        .collect();
    assert!(tags[0].is_none() && tags[1].is_none(), "{tags:?}");
    let (f0, k) = tags[2].unwrap();
    assert!((f0 - 50.03).abs() < 0.05 && k == 2, "{tags:?}");
    let (f0, k) = tags[3].unwrap();
    assert!((f0 - 50.03).abs() < 0.05 && k == 3, "{tags:?}");
    assert_eq!(lines[3].harmonic.unwrap().fundamental_index, 0);
}

#[test]
fn lines_outside_the_band_are_ignored_and_their_leakage_is_no_line() {
    // A huge line at 30 Hz (60 dB above the floor) and one at 500 Hz; band
    // 40 .. 300 Hz with one line at 120.7 Hz inside.
    let truth = [(30.3, 1.0, 0.0), (120.7, 0.02, 0.4), (500.9, 0.05, 1.1)];
    let mut g = Gaussian(11);
    let x: Vec<f64> = sines(&truth, N)
        .iter()
        .map(|v| v + 0.002 * g.next())
        .collect();
    let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
    assert_eq!(lines.len(), 1, "{lines:#?}");
    assert!((lines[0].f_hz - 120.7).abs() < 0.05, "{lines:?}");
    // The whole spectrum: three lines, none from the 30 Hz side lobes.
    let mut wide = LineDetectConfig::new(1000.0);
    wide.band_lo_hz = 1.0;
    let all = detect_lines(&psd_of(&x), &wide).unwrap();
    assert_eq!(all.len(), 3, "{all:#?}");
}

#[test]
fn max_lines_keeps_the_strongest_and_min_separation_merges() {
    let truth = [
        (60.5, 0.01, 0.0),
        (90.5, 0.04, 0.0),
        (140.5, 0.02, 0.0),
        (200.5, 0.03, 0.0),
    ];
    let mut g = Gaussian(5);
    let x: Vec<f64> = sines(&truth, N)
        .iter()
        .map(|v| v + 0.002 * g.next())
        .collect();
    let mut config = LineDetectConfig::new(300.0);
    config.max_lines = 2;
    let lines = detect_lines(&psd_of(&x), &config).unwrap();
    let found = |lines: &[DetectedLine]| -> Vec<i64> {
        lines
            .iter()
            .map(|l| (l.f_hz * 10.0).round() as i64)
            .collect()
    };
    assert_eq!(found(&lines), vec![905, 2005], "{lines:#?}");
    config.max_lines = 8;
    assert_eq!(found(&detect_lines(&psd_of(&x), &config).unwrap()).len(), 4);
    // 70 Hz apart at least: 60.5 goes (90.5 is stronger), 140.5 goes
    // (200.5 is stronger).
    config.min_separation_hz = Some(70.0);
    let lines = detect_lines(&psd_of(&x), &config).unwrap();
    assert_eq!(found(&lines), vec![905, 2005], "{lines:#?}");
}

#[test]
fn a_drifting_line_is_wider_than_a_steady_one() {
    // A line drifting 130 → 150 Hz over the 0.5 s (a sweep, 40 Hz/s)
    // spreads over several bins (the Hann window weights the middle of the
    // sweep); a steady line beside it has no width of its own.
    let mut g = Gaussian(9);
    let x: Vec<f64> = (0..N)
        .map(|k| {
            let t = k as f64 / FS;
            let drifting = 0.028 * (TAU * (130.0 * t + 20.0 * t * t)).sin();
            let steady = 0.028 * (TAU * 71.3 * t).sin();
            drifting + steady + 0.0005 * g.next()
        })
        .collect();
    let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
    let steady = nearest(&lines, 71.3);
    let drifting = nearest(&lines, 140.0);
    println!(
        "width: steady {:.3} Hz (lobe {:.3}), drifting {:.3} Hz (lobe {:.3}) at {:.2} Hz",
        steady.width_hz,
        steady.lobe_width_hz,
        drifting.width_hz,
        drifting.lobe_width_hz,
        drifting.f_hz
    );
    assert!(steady.width_hz < 0.3, "{steady:?}");
    assert!(drifting.width_hz > 2.0, "{drifting:?}");
}

/// The notes' disturbance model with the robot servo on (config/paper.toml:
/// lines 50/100/150 Hz at 10/46.5/20.1 nm, floor, broadband, sensor noise):
/// d + n, 0.5 s, for several seeds. The harmonic tagging of the family is
/// checked in `a_harmonic_family_is_tagged_with_its_fundamental` (here 50 Hz,
/// the fundamental, is not found, and 150 Hz is no multiple of 100 Hz).
#[test]
fn the_papers_disturbance_gives_its_three_lines() {
    let mut settings = Settings::paper();
    let truth: Vec<(f64, f64)> = settings
        .disturbance
        .robot_lines
        .iter()
        .map(|l| (l.freq_hz, l.rms_um))
        .collect();
    let (mut worst_hz, mut worst_rms, mut worst_sigma) = (0.0f64, 0.0f64, 0.0f64);
    for seed in 1..=8 {
        settings.disturbance.seed = seed;
        let mut model = DisturbanceModel::new(&settings).unwrap();
        model.set_servo(true);
        let x: Vec<f64> = (0..N)
            .map(|_| {
                let s = model.next();
                s.d_um + s.noise_um
            })
            .collect();
        let lines = detect_lines(&psd_of(&x), &LineDetectConfig::new(300.0)).unwrap();
        // 100 and 150 Hz stand 30-40 dB out of the floor; 50 Hz (10 nm)
        // sits on the floor vibration's flank (about 10 nm²/Hz there), a
        // few dB above it in 0.5 s: not a line this detector claims.
        assert!(
            lines.len() == 2 || (lines.len() == 3 && (lines[0].f_hz - 50.0).abs() < 0.5),
            "seed {seed}: {lines:#?}"
        );
        for &(f, rms) in &truth[1..] {
            let l = nearest(&lines, f);
            worst_hz = worst_hz.max((l.f_hz - f).abs());
            worst_sigma = worst_sigma.max(l.f_sigma_hz);
            worst_rms = worst_rms.max((l.rms / rms - 1.0).abs());
        }
    }
    println!(
        "paper disturbance: worst frequency error {worst_hz:.4} Hz (largest 1σ reported \
         {worst_sigma:.4} Hz), rms {worst_rms:.4}"
    );
    assert!(worst_hz < 0.2, "{worst_hz} Hz");
    assert!(worst_rms < 0.05, "{worst_rms}");
}

/// d̂ = e / S: a signal with lines through a known high-pass "S" (the shape
/// of a loop's sensitivity below crossover) is detected on e / |S|² with the
/// lines' undistorted rms, and with the lines removed the floor is left.
#[test]
fn the_disturbance_estimate_undoes_the_sensitivity() {
    let t = 1.0 / FS;
    let s_shape = Cascade::new(vec![
        control::discretise::discretise(
            &second_order_high_pass(250.0, 0.5),
            t,
            Method::PoleZeroMatching,
        )
        .unwrap(),
    ])
    .unwrap();
    let truth = [(100.3, 0.0465), (150.45, 0.0201)];
    let mut g = Gaussian(21);
    let d: Vec<f64> = sines(&[(100.3, 0.0465, 0.2), (150.45, 0.0201, 1.7)], 3 * N)
        .iter()
        .map(|v| v + 0.003 * g.next())
        .collect();
    let mut state = s_shape.new_state();
    let e: Vec<f64> = d.iter().map(|&v| s_shape.step(&mut state, v)).collect();
    // Past the filter's start-up transient.
    let error = psd_of(&e[2 * N..]);
    let s2: Vec<f64> = error
        .f_hz
        .iter()
        .map(|&f| s_shape.response(f.max(0.1), t).norm_sqr())
        .collect();
    let d_hat = disturbance_psd(&error, &s2).unwrap();
    let lines = detect_disturbance_lines(&error, &s2, &LineDetectConfig::new(300.0)).unwrap();
    assert_eq!(lines.len(), 2, "{lines:#?}");
    for (l, &(f, rms)) in lines.iter().zip(&truth) {
        assert!((l.f_hz - f).abs() < 0.01, "{l:?}");
        assert!((l.rms / rms - 1.0).abs() < 0.03, "{l:?} vs {rms}");
    }
    // On the divided PSD the rms is right, but the slope of |S|² across the
    // lobe pulls the refined frequency down.
    let divided = detect_lines(&d_hat, &LineDetectConfig::new(300.0)).unwrap();
    let skew = (divided[0].f_hz - truth[0].0).abs();
    println!(
        "frequency on e/|S|² bin by bin: off by {skew:.3} Hz; measured through S: {:.4} Hz",
        (lines[0].f_hz - truth[0].0).abs()
    );
    assert!((divided[0].rms / truth[0].1 - 1.0).abs() < 0.03);
    // On e the lines are 10-25 dB weaker: judged there they rank otherwise.
    let on_e = detect_lines(&error, &LineDetectConfig::new(300.0)).unwrap();
    assert!(on_e.iter().all(|l| l.rms < 0.5 * truth[0].1), "{on_e:?}");
    let floor = without_lines(&d_hat, &lines);
    let band = floor.band_rms(60.0, 200.0);
    let white_band = 0.003 * (140.0 / (FS / 2.0)).sqrt();
    assert!(
        (band / white_band - 1.0).abs() < 0.25,
        "{band} vs {white_band}"
    );
    // Mismatched or non-positive |S|² is refused.
    assert!(matches!(
        disturbance_psd(&error, &s2[1..]),
        Err(LineDetectError::Length { .. })
    ));
    let mut zero = s2.clone();
    zero[7] = 0.0;
    assert!(matches!(
        disturbance_psd(&error, &zero),
        Err(LineDetectError::Sensitivity { bin: 7, .. })
    ));
}

#[test]
fn a_bad_config_is_refused_naming_the_field() {
    let x = sines(&[(100.0, 0.01, 0.0)], N);
    let psd = psd_of(&x);
    let field = |c: LineDetectConfig| match detect_lines(&psd, &c) {
        Err(LineDetectError::Config { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    let ok = LineDetectConfig::new(300.0);
    assert_eq!(field(LineDetectConfig::new(20_000.0)), "band_hi_hz");
    assert_eq!(field(LineDetectConfig::new(30.0)), "band_hi_hz");
    assert_eq!(
        field(LineDetectConfig {
            min_prominence_db: -3.0,
            ..ok
        }),
        "min_prominence_db"
    );
    assert_eq!(
        field(LineDetectConfig {
            floor_reach_bins: 2,
            ..ok
        }),
        "floor_reach_bins"
    );
    assert_eq!(
        field(LineDetectConfig {
            floor_quantile: 1.0,
            ..ok
        }),
        "floor_quantile"
    );
    assert_eq!(field(LineDetectConfig { max_lines: 0, ..ok }), "max_lines");
    assert_eq!(
        field(LineDetectConfig {
            min_separation_hz: Some(f64::NAN),
            ..ok
        }),
        "min_separation_hz"
    );
    assert_eq!(
        field(LineDetectConfig {
            harmonic_tolerance: 0.3,
            ..ok
        }),
        "harmonic_tolerance"
    );
}
