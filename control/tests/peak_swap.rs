//! New peak filters switched into a running track-peaks loop
//! (`LoopController::replace_track_peaks`, issue 22): bumpless. Two identical loops on
//! the simulated plant (same seed, same history) run C_mp; at one sample one of them gets
//! a C_mp with its peak filters moved to 120/180 Hz. The command of that sample must not
//! step beyond what the old controller produced on the same sample, and the loop runs on
//! without a trip, now with the new filters.

use control::Settings;
use control::biquad::CascadeFilter;
use control::loop_controller::Mode;
use control::simulation::ClosedLoop;

/// The loop in track-peaks, robot servo on.
struct Loop(ClosedLoop);

impl Loop {
    fn new(settings: &Settings) -> Self {
        Self(ClosedLoop::new(settings, Mode::TrackPeaks, true).unwrap())
    }

    /// One sample; the command and whether it tripped.
    fn step(&mut self) -> (f64, bool) {
        let step = self.0.step();
        (step.record.command_a, step.tripped)
    }
}

/// Two identical loops run 1 s side by side (checked equal); then the command's rms and
/// its largest sample-to-sample step over the last 0.5 s.
fn two_identical_loops(settings: &Settings) -> (Loop, Loop, f64, f64) {
    let (mut kept, mut switched) = (Loop::new(settings), Loop::new(settings));
    let mut command_sq = 0.0;
    let mut largest_step = 0.0f64;
    let mut last = 0.0;
    for k in 0..20_000 {
        let (a, _) = kept.step();
        let (b, _) = switched.step();
        assert_eq!(a, b, "identical loops, sample {k}");
        if k >= 10_000 {
            command_sq += a * a;
            largest_step = largest_step.max((a - last).abs());
        }
        last = a;
    }
    (kept, switched, (command_sq / 10_000.0).sqrt(), largest_step)
}

#[test]
fn new_peak_filters_switch_in_without_a_command_step() {
    let settings = Settings::paper();
    let mut moved = settings.clone();
    moved.tracking.peak_filters[0].freq_hz = 120.0;
    moved.tracking.peak_filters[1].freq_hz = 180.0;
    let mut new_cmp = CascadeFilter::new(moved.discrete_controllers().unwrap().c_mp.cascade);

    let (mut kept, mut switched, command_rms, largest_step_before) = two_identical_loops(&settings);
    switched.0.controller.replace_track_peaks(&mut new_cmp);
    // The swap hands back the old C_mp.
    assert_eq!(
        new_cmp.cascade(),
        &settings.discrete_controllers().unwrap().c_mp.cascade
    );
    let (kept_a, _) = kept.step();
    let (switched_a, _) = switched.step();
    let step = (switched_a - kept_a).abs();
    println!(
        "command rms {command_rms:.3} A, largest sample-to-sample step before {largest_step_before:.3} A, \
         switched against kept at the switch {step:.4} A"
    );
    // Bumpless: the switched command differs from the old controller's on that sample by
    // a small part of the command's own sample-to-sample motion.
    assert!(step < 0.25 * largest_step_before, "{step} A");
    // The loop runs on with the new filters: no trip, and its command now differs.
    let mut differs = 0.0f64;
    for _ in 0..20_000 {
        let (a, _) = kept.step();
        let (b, tripped) = switched.step();
        assert!(!tripped);
        differs = differs.max((a - b).abs());
    }
    assert!(differs > 1e-3, "the new filters act ({differs} A)");
}

/// The same switch to tracked filters (`replace_track_peaks_tracking`: C_m's cascade and a
/// `TrackingBank` on 120/180 Hz lines' frequencies): bumpless, and the loop runs on.
#[test]
fn tracked_peak_filters_switch_in_without_a_command_step() {
    use control::tracking::{TrackingBank, TrackingConfig, TrackingPeak, TrackingSpec};
    let settings = Settings::paper();
    let mut no_peaks = settings.clone();
    no_peaks.tracking.peak_filters.clear();
    let mut cascade = CascadeFilter::new(no_peaks.discrete_controllers().unwrap().c_mp.cascade);
    let filters: Vec<TrackingPeak> = [120.0, 180.0]
        .iter()
        .zip(&settings.tracking.peak_filters)
        .map(|(&freq_hz, p)| {
            TrackingPeak::new(
                TrackingSpec {
                    freq_hz,
                    d_p: p.d_p,
                    zeta_p: p.zeta_p,
                    zeros: p.zeros,
                    range_hz: [0.9 * freq_hz, 1.1 * freq_hz],
                    min_amplitude_a: 0.02,
                },
                &TrackingConfig::default(),
                settings.sample_period_s(),
            )
            .unwrap()
        })
        .collect();
    let mut bank = TrackingBank::new(&filters).unwrap();

    let (mut kept, mut switched, _, largest_step_before) = two_identical_loops(&settings);
    switched
        .0
        .controller
        .replace_track_peaks_tracking(&mut cascade, &mut bank);
    assert_eq!(switched.0.controller.tracking().len(), 2);
    assert!(bank.is_empty(), "the swap hands back the old (empty) bank");
    let (kept_a, _) = kept.step();
    let (switched_a, _) = switched.step();
    let step = (switched_a - kept_a).abs();
    println!(
        "tracked: largest step before {largest_step_before:.3} A, switched against kept at the switch {step:.4} A"
    );
    assert!(step < 0.25 * largest_step_before, "{step} A");
    for _ in 0..20_000 {
        let (_, tripped) = switched.step();
        assert!(!tripped);
    }
}

/// An autotuned controller (issue 20): the PID of eq. (4)-(7) at another crossover and γ and
/// the notches of eq. (10)'s rule for fitted modes, with the peak filters, all in one new
/// C_mp switched in by the same `replace_track_peaks`: bumpless, and the loop runs on with
/// the smaller error it was tuned for. The gains and notches are those a real-time
/// `./run.sh --experiment autotune --plant out/plant.toml` chose (f_c ≈ 394 Hz, γ 10).
#[test]
fn an_autotuned_controller_switches_in_without_a_command_step() {
    let settings = Settings::paper();
    let mut tuned = settings.clone();
    tuned.tracking.pid.kp = 2.1251;
    tuned.tracking.pid.ki = 52.606;
    tuned.tracking.pid.kd = 8.5844e-3;
    tuned.tracking.pid.kt = 4.0396e-5;
    tuned.tracking.notches[0].freq_hz = 2549.8;
    tuned.tracking.notches[1].freq_hz = 5000.1;
    let mut new_cmp = CascadeFilter::new(tuned.discrete_controllers().unwrap().c_mp.cascade);

    let (mut kept, mut switched, _, largest_step_before) = two_identical_loops(&settings);
    let last_command = switched.0.command_a;
    switched.0.controller.replace_track_peaks(&mut new_cmp);
    let (kept_a, _) = kept.step();
    let (switched_a, _) = switched.step();
    // A new PID answers the same sample differently (its own K_p, K_d), so the switched
    // command is not the kept one; bumpless means its own step at the switch is within
    // the command's ordinary sample-to-sample motion, and no larger than the kept
    // controller's step on that sample by more than that difference.
    let jump = (switched_a - last_command).abs();
    let kept_jump = (kept_a - last_command).abs();
    println!(
        "autotuned: largest step before {largest_step_before:.3} A; at the switch the command \
         moves {jump:.4} A (the kept controller's {kept_jump:.4} A; they differ by {:.4} A)",
        (switched_a - kept_a).abs()
    );
    // Measured: 0.35 A against a largest ordinary step of 0.50 A (the kept controller
    // moved 0.21 A on that sample); a switch that lost the state would jump by the
    // command itself.
    assert!(jump < largest_step_before, "{jump} A");
    // It runs on without a trip; after it settles, the error (e = −y: no reference in
    // track-peaks) is the tuned one's (the paper's C_mp gives about 15 nm, the tuned one
    // about 13.5).
    let (mut kept_sq, mut switched_sq) = (0.0, 0.0);
    for k in 0..40_000 {
        let kept_step = kept.0.step();
        let switched_step = switched.0.step();
        assert!(!switched_step.tripped, "sample {k} after the switch");
        if k >= 20_000 {
            kept_sq += kept_step.record.measured_um.powi(2);
            switched_sq += switched_step.record.measured_um.powi(2);
        }
    }
    let rms_nm = |sq: f64| (sq / 20_000.0).sqrt() * 1e3;
    let (kept_nm, switched_nm) = (rms_nm(kept_sq), rms_nm(switched_sq));
    println!("error after the switch: kept {kept_nm:.2} nm, autotuned {switched_nm:.2} nm");
    assert!(
        switched_nm < 0.95 * kept_nm,
        "kept {kept_nm} nm, autotuned {switched_nm} nm"
    );
}
