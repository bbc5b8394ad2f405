//! Tracking peak filters in the closed loop (issue 22, item 4), on the simulated plant in
//! lockstep order:
//!
//! * held at their frequencies, they **are** the paper's C_mp: the command of a loop whose
//!   track-peaks runs C_m's cascade followed by two tracking filters (estimators held)
//!   equals, sample by sample, that of the loop running the configured C_mp;
//! * on a line that sweeps 100 → 120 Hz in 10 s, they follow it: the error stays near what
//!   filters placed on the line give, where the fixed C_mp falls back to C_m.

use control::Settings;
use control::biquad::CascadeFilter;
use control::blocks::PeakZeros;
use control::loop_controller::Mode;
use control::simulation::ClosedLoop;
use control::tracking::{TrackingBank, TrackingConfig, TrackingPeak, TrackingSpec};

const FS: f64 = 20_000.0;

struct Loop {
    closed: ClosedLoop,
    sum_sq: f64,
    counted: usize,
}

impl Loop {
    fn new(settings: &Settings, tracking: Option<TrackingBank>) -> Self {
        let mut closed = ClosedLoop::new(settings, Mode::TrackPeaks, true).unwrap();
        if let Some(mut bank) = tracking {
            // C_mp without its peak filters (the PID and the notches), then the bank.
            let mut no_peaks = settings.clone();
            no_peaks.tracking.peak_filters.clear();
            let mut cascade =
                CascadeFilter::new(no_peaks.discrete_controllers().unwrap().c_mp.cascade);
            closed
                .controller
                .replace_track_peaks_tracking(&mut cascade, &mut bank);
        }
        Self {
            closed,
            sum_sq: 0.0,
            counted: 0,
        }
    }

    fn step(&mut self, counted: bool) -> f64 {
        let step = self.closed.step();
        assert!(!step.tripped, "tripped at {}", step.record.seq);
        if counted {
            self.sum_sq += step.record.measured_um * step.record.measured_um;
            self.counted += 1;
        }
        step.record.command_a
    }

    fn rms_nm(&self) -> f64 {
        (self.sum_sq / self.counted as f64).sqrt() * 1e3
    }
}

/// The configured peak filters as tracking filters within ±`fraction` of their frequency,
/// held below `min_amplitude_a`.
fn bank(settings: &Settings, fraction: f64, min_amplitude_a: f64) -> TrackingBank {
    let filters: Vec<TrackingPeak> = settings
        .tracking
        .peak_filters
        .iter()
        .map(|p| {
            TrackingPeak::new(
                TrackingSpec {
                    freq_hz: p.freq_hz,
                    d_p: p.d_p,
                    zeta_p: p.zeta_p,
                    zeros: p.zeros,
                    range_hz: [p.freq_hz * (1.0 - fraction), p.freq_hz * (1.0 + fraction)],
                    min_amplitude_a,
                },
                &TrackingConfig::default(),
                1.0 / FS,
            )
            .unwrap()
        })
        .collect();
    TrackingBank::new(&filters).unwrap()
}

#[test]
fn held_at_their_frequencies_the_tracking_filters_are_the_configured_c_mp() {
    let settings = Settings::paper();
    assert!(
        settings
            .tracking
            .peak_filters
            .iter()
            .all(|p| p.zeros == PeakZeros::Lhp)
    );
    let mut fixed = Loop::new(&settings, None);
    // An amplitude floor no line reaches: the estimators hold, the filters stay.
    let mut tracking = Loop::new(&settings, Some(bank(&settings, 0.2, 1e9)));
    let mut worst = 0.0f64;
    let mut largest = 0.0f64;
    for _ in 0..(2.0 * FS) as usize {
        let a = fixed.step(true);
        let b = tracking.step(true);
        worst = worst.max((a - b).abs());
        largest = largest.max(a.abs());
    }
    println!(
        "2 s: |Δcommand| ≤ {worst:.2e} A of {largest:.2} A; {:.3} vs {:.3} nm",
        fixed.rms_nm(),
        tracking.rms_nm()
    );
    assert!(worst < 1e-9 * largest.max(1.0), "{worst}");
}

/// The rms (nm) of C_m, the fixed C_mp and the tracking C_mp over a sweep of the 100 Hz
/// line to `to_hz` in `sweep_s` and 1 s after it, and the tracking filters at the end.
fn sweep(to_hz: f64, sweep_s: f64) -> ([f64; 3], Vec<(f64, f64, bool)>) {
    let mut settings = Settings::paper();
    let line = &mut settings.disturbance.robot_lines[1];
    assert_eq!(line.freq_hz, 100.0);
    line.sweep_to_hz = Some(to_hz);
    line.sweep_s = Some(sweep_s);
    // C_m, the fixed C_mp, and C_mp tracking within ±25 % (held below 0.02 A: the line
    // is ~0.12 A in the command).
    let mut cm_settings = settings.clone();
    cm_settings.tracking.peak_filters.clear();
    let mut cm = Loop::new(&cm_settings, None);
    let mut fixed = Loop::new(&settings, None);
    let mut tracking = Loop::new(&settings, Some(bank(&settings, 0.25, 0.02)));
    // The sweep and 1 s at its end, the first 0.2 s (the loops' start) not counted.
    let n = ((sweep_s + 1.0) * FS) as usize;
    for k in 0..n {
        let counted = k as f64 >= 0.2 * FS;
        cm.step(counted);
        fixed.step(counted);
        tracking.step(counted);
    }
    let filters = tracking
        .closed
        .controller
        .tracking()
        .filters()
        .map(|f| (f.filter_hz(), f.estimate_hz(), f.locked()))
        .collect();
    ([cm.rms_nm(), fixed.rms_nm(), tracking.rms_nm()], filters)
}

#[test]
fn on_a_line_sweeping_100_to_120_hz_the_tracking_filters_follow_it() {
    let ([cm, fixed, tracking], filters) = sweep(120.0, 10.0);
    println!(
        "sweep 100 → 120 Hz in 10 s: C_m {cm:.2} nm, fixed C_mp {fixed:.2} nm, tracking {tracking:.2} nm; filters now {filters:?}"
    );
    assert!(
        (filters[0].0 - 120.0).abs() < 0.05,
        "the 100 Hz filter followed its line to 120 Hz: {filters:?}"
    );
    assert!(
        (filters[1].0 - 150.0).abs() < 0.05,
        "the 150 Hz filter stayed on its line: {filters:?}"
    );
    assert!(tracking <= 18.0, "{tracking}");
    assert!(tracking < fixed - 3.0, "{tracking} vs fixed {fixed}");
}

#[test]
fn on_a_line_sweeping_at_5_hz_per_second_the_tracking_filters_still_follow_it() {
    let ([cm, fixed, tracking], filters) = sweep(125.0, 5.0);
    println!(
        "sweep 100 → 125 Hz in 5 s: C_m {cm:.2} nm, fixed C_mp {fixed:.2} nm, tracking {tracking:.2} nm; filters now {filters:?}"
    );
    assert!((filters[0].0 - 125.0).abs() < 0.05, "{filters:?}");
    assert!(tracking < fixed, "{tracking} vs fixed {fixed}");
}
