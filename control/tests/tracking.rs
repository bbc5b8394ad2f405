//! The tracking peak filter (issue 22, item 4): at a fixed frequency it is the paper's
//! eq. (11) filter discretised by pole-zero matching (coefficients and impulse response);
//! a frequency change keeps the resonator's stored oscillation (amplitude and phase); the
//! estimator on the command locks on a line, follows a sweep, holds below its floor, and
//! never leaves the proven range.

use control::biquad::{Biquad, BiquadState};
use control::blocks::{PeakZeros, peak_filter};
use control::discretise::{Method, discretise};
use control::tracking::{CoupledPeak, TrackingConfig, TrackingPeak, TrackingSpec};
use std::f64::consts::TAU;

const T: f64 = 1.0 / 20_000.0;

fn reference(freq_hz: f64, zeta_p: f64, d_p: f64, zeros: PeakZeros) -> Biquad {
    discretise(
        &peak_filter(freq_hz, zeta_p, d_p, zeros),
        T,
        Method::PoleZeroMatching,
    )
    .unwrap()
}

const CASES: [(f64, f64, f64, PeakZeros); 5] = [
    (100.0, 0.005, 10.0, PeakZeros::Lhp),
    (150.0, 0.005, 10.0, PeakZeros::Lhp),
    (63.7, 0.02, 4.0, PeakZeros::Lhp),
    (1800.0, 0.01, 10.0, PeakZeros::Rhp),
    (290.0, 0.1, 2.0, PeakZeros::Rhp),
];

#[test]
fn at_a_fixed_frequency_the_coefficients_are_those_of_eq_11_pole_zero_matched() {
    for (f, zeta, d, zeros) in CASES {
        let ours = CoupledPeak::biquad(f, zeta, d, zeros, T);
        let theirs = reference(f, zeta, d, zeros);
        for (a, b) in ours
            .b
            .iter()
            .chain(&ours.a)
            .zip(theirs.b.iter().chain(&theirs.a))
        {
            assert!((a - b).abs() < 1e-12, "{f} Hz: {ours:?} vs {theirs:?}");
        }
    }
}

#[test]
fn at_a_fixed_frequency_the_coupled_form_has_the_impulse_and_step_response_of_eq_11() {
    for (f, zeta, d, zeros) in CASES {
        let biquad = reference(f, zeta, d, zeros);
        let coupled = CoupledPeak::new(f, zeta, d, zeros, T).unwrap();
        let (mut bs, mut cs) = (BiquadState::default(), [0.0; 2]);
        let mut worst = 0.0f64;
        // An impulse, then a step from sample 10 000: 1 s.
        for k in 0..20_000 {
            let u = if k == 0 {
                1.0
            } else if k >= 10_000 {
                0.3
            } else {
                0.0
            };
            let y_ref = biquad.step(&mut bs, u);
            let y = coupled.step(&mut cs, u);
            worst = worst.max((y - y_ref).abs());
        }
        assert!(worst < 1e-10, "{f} Hz: {worst}");
    }
}

#[test]
fn at_rest_under_a_constant_input_the_output_is_the_input() {
    let coupled = CoupledPeak::new(100.0, 0.005, 10.0, PeakZeros::Lhp, T).unwrap();
    let mut x = coupled.steady_state(0.7);
    for _ in 0..1000 {
        let y = coupled.step(&mut x, 0.7);
        assert!((y - 0.7).abs() < 1e-9, "{y}");
    }
}

#[test]
fn a_frequency_change_keeps_the_stored_oscillation_amplitude_and_phase() {
    // Ring the filter up on its line at 100 Hz, let it ring freely (input 0), and move it
    // to 100.5 Hz mid-ring. The resonator's state is a phasor rotated by r·R(θ): the move
    // only changes the rotation, so the ringing goes on with its amplitude and phase,
    // where the hand-off of a whole new biquad set starts it again from rest.
    let (f0, f1) = (100.0, 100.5);
    let before = CoupledPeak::new(f0, 0.005, 10.0, PeakZeros::Lhp, T).unwrap();
    let after = CoupledPeak::new(f1, 0.005, 10.0, PeakZeros::Lhp, T).unwrap();
    let mut x = [0.0; 2];
    for k in 0..40_000 {
        before.step(&mut x, (TAU * f0 * k as f64 * T).cos());
    }
    let period = (1.0 / (f0 * T)) as usize;
    // One period of free ringing at f0, then the move, then one period at f1.
    let ring = |filter: &CoupledPeak, x: &mut [f64; 2]| -> Vec<f64> {
        (0..period).map(|_| filter.step(x, 0.0)).collect()
    };
    let ringing_before = ring(&before, &mut x);
    let ringing_after = ring(&after, &mut x);
    let peak = |y: &[f64]| y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let (a0, a1) = (peak(&ringing_before), peak(&ringing_after));
    // Rung up for 2 s (its time constant 1/(ζ_p/d_p·ω) is 3.2 s); the decay over one
    // period at ζ_p/d_p = 0.0005 is 0.3 %.
    assert!(a0 > 3.0, "rung up: {a0}");
    assert!((a1 / a0 - 1.0).abs() < 0.01, "{a0} → {a1}");
    // No step at the move: the first sample after it continues the last before it as a
    // sinusoid at 100 Hz would (second difference within the ringing's own).
    let last = ringing_before[period - 1];
    let second_last = ringing_before[period - 2];
    let predicted = 2.0 * (TAU * f0 * T).cos() * last - second_last;
    assert!(
        (ringing_after[0] - predicted).abs() < 0.01 * a0,
        "{} vs {predicted}",
        ringing_after[0]
    );
}

fn spec(freq_hz: f64, range_hz: [f64; 2], min_amplitude_a: f64) -> TrackingSpec {
    TrackingSpec {
        freq_hz,
        d_p: 10.0,
        zeta_p: 0.005,
        zeros: PeakZeros::Lhp,
        range_hz,
        min_amplitude_a,
    }
}

/// A deterministic noise (xorshift), uniform in ±1.
struct Noise(u64);
impl Noise {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// Runs `peak` on a command that is a line of amplitude 0.2 A at `freq(t)` plus noise;
/// returns the worst |estimate − line| and |filter − line| over the last `judged_s`.
fn run(
    peak: &mut TrackingPeak,
    seconds: f64,
    judged_s: f64,
    freq: impl Fn(f64) -> f64,
) -> (f64, f64) {
    let mut noise = Noise(0x9e37_79b9_7f4a_7c15);
    let mut phase = 0.0;
    let n = (seconds / T) as usize;
    let judged_from = n - (judged_s / T) as usize;
    let (mut worst_est, mut worst_filter) = (0.0f64, 0.0f64);
    for k in 0..n {
        let f = freq(k as f64 * T);
        phase += TAU * f * T;
        let command = 0.2 * phase.cos() + 0.05 * noise.next();
        peak.follow(command);
        if k >= judged_from {
            worst_est = worst_est.max((peak.estimate_hz() - f).abs());
            worst_filter = worst_filter.max((peak.filter_hz() - f).abs());
        }
    }
    (worst_est, worst_filter)
}

#[test]
fn the_estimator_locks_on_a_line_off_its_start_and_the_filter_settles_on_it() {
    let config = TrackingConfig::default();
    let mut peak = TrackingPeak::new(spec(100.0, [90.0, 130.0], 0.05), &config, T).unwrap();
    let (est, filter) = run(&mut peak, 3.0, 1.0, |_| 100.8);
    println!("fixed 100.8 Hz: estimate within {est:.4} Hz, filter within {filter:.4} Hz");
    assert!(peak.locked());
    // Within a third of the ±0.05 Hz where the filter keeps its full gain (the noise is
    // a quarter of the line in amplitude).
    assert!(est < 0.03, "{est}");
    assert!(filter < 0.03, "{filter}");
    assert!(
        (peak.amplitude_a() - 0.2).abs() < 0.02,
        "{}",
        peak.amplitude_a()
    );
}

#[test]
fn the_filter_follows_a_sweep_of_2_hz_per_second_without_a_lag() {
    let config = TrackingConfig::default();
    let mut peak = TrackingPeak::new(spec(100.0, [90.0, 130.0], 0.05), &config, T).unwrap();
    let sweep = |t: f64| 100.0 + 2.0 * (t - 1.0).clamp(0.0, 10.0);
    // Judged over the last 6 s of the sweep (the type-2 loop has taken up the rate).
    let (est, filter) = run(&mut peak, 11.0, 6.0, sweep);
    println!("2 Hz/s: estimate within {est:.4} Hz, filter within {filter:.4} Hz");
    assert!(est < 0.03, "{est}");
    assert!(filter < 0.05, "{filter}");
}

#[test]
fn below_its_floor_the_estimate_is_held_and_it_never_leaves_the_range() {
    let config = TrackingConfig::default();
    // A line far weaker than the floor: held at the start.
    let mut held = TrackingPeak::new(spec(100.0, [90.0, 130.0], 5.0), &config, T).unwrap();
    run(&mut held, 2.0, 1.0, |_| 100.8);
    assert!(!held.locked());
    assert_eq!(held.estimate_hz(), 100.0);
    assert_eq!(held.filter_hz(), 100.0);
    // A line that sweeps past the range's end: the filter stops at the end.
    let mut clamped = TrackingPeak::new(spec(100.0, [95.0, 105.0], 0.05), &config, T).unwrap();
    run(&mut clamped, 10.0, 1.0, |t| 100.0 + 2.0 * t);
    assert!(clamped.filter_hz() <= 105.0 && clamped.estimate_hz() <= 105.0);
    assert!(clamped.filter_hz() > 104.9, "{}", clamped.filter_hz());
}

#[test]
fn bad_parameters_are_refused_naming_the_field() {
    let config = TrackingConfig::default();
    for (s, field) in [
        (spec(100.0, [101.0, 130.0], 0.05), "range_hz[0]"),
        (spec(100.0, [90.0, 99.0], 0.05), "range_hz[1]"),
        (spec(100.0, [90.0, 130.0], -1.0), "min_amplitude_a"),
        (
            TrackingSpec {
                zeta_p: 1.5,
                ..spec(100.0, [90.0, 130.0], 0.05)
            },
            "zeta_p",
        ),
    ] {
        let err = TrackingPeak::new(s, &config, T).unwrap_err().to_string();
        assert!(err.contains(field), "{err}");
    }
}
