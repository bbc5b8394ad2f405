//! Peak filters that follow a moving line (issue 22, item 4).
//!
//! A sweeping disturbance line (a robot joint speeding up, a drifting grid
//! frequency) leaves a fixed peak filter behind within a fraction of a hertz:
//! the paper's filters (eq. (11), d_p = 10, ζ_p = 0.005) keep their full gain
//! only within ±ζ_p/d_p·f_p of their centre (±0.05 Hz at 100 Hz). Swapping
//! whole biquads a few times a second does not follow such a line: each swap
//! starts the resonator's stored oscillation again from a new state. Here:
//!
//! * [`CoupledPeak`]: the pole-zero matched eq. (11) filter realised as a
//!   direct feed-through plus a **coupled-form resonator** whose state is a
//!   phasor rotated by `r·R(θ)` each sample. A frequency change only changes
//!   the rotation: the stored oscillation keeps its amplitude and phase, so
//!   the frequency can move sample by sample without a transient. At a fixed
//!   frequency its transfer function *is* the matched biquad of
//!   [`crate::blocks::peak_filter`] (tests: coefficients, impulse response).
//!   The coupled form is also the better-conditioned realisation of a pole
//!   pair near z = 1 (θ = 0.03 rad at 100 Hz and 20 kHz).
//! * [`LineEstimator`]: a frequency-locked loop on the **command** (the
//!   controller's output), not the error. Under the loop's high gain below
//!   crossover the command is C·S·(−d) ≈ −d/P: smooth across the filter's
//!   own frequency, where the error e = S·d has the filter's notch and the
//!   two humps of |S| beside it. An estimator on e would see the humps and
//!   move the filter after them: it would chase its own notch. The line is
//!   mixed down by a numerically controlled oscillator, low-passed twice, and
//!   the rotation of the baseband phasor from one sample to the next is the
//!   frequency offset; a type-2 loop (proportional and integral on the
//!   offset) removes it, so a linear sweep is followed without a lag. Below
//!   `min_amplitude_a` (the line gone into the floor) the estimate is held.
//! * [`TrackingPeak`]: one filter and its estimator, with **hysteresis**: the
//!   filter moves only once the estimate is more than `dead_band_hz` away, then
//!   slews towards it at most `max_rate_hz_per_s` and stops within a quarter
//!   of the dead band; never outside `range_hz`, the interval whose loops were
//!   proven (stable, modulus margin) before the filter was switched in.
//!
//! Everything here is allocation-free and `Copy`: the real-time thread steps
//! it; it is built and checked on the control thread.

use crate::biquad::Biquad;
use crate::blocks::PeakZeros;
use num_complex::Complex64;
use std::f64::consts::TAU;

/// The most tracked filters (as `bus::request_limits::MAX_PEAK_FILTERS`).
pub const MAX_TRACKED: usize = 8;

/// Why a tracking filter could not be built.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
pub enum TrackingError {
    /// A parameter out of its domain.
    #[error("tracking peak filter: {field} = {value} ({why})")]
    Parameter {
        /// The parameter (`zeta_p`).
        field: &'static str,
        /// Its value.
        value: f64,
        /// The domain.
        why: &'static str,
    },
    /// More than [`MAX_TRACKED`] filters.
    #[error("{0} tracking peak filters (at most {MAX_TRACKED})")]
    TooMany(usize),
}

fn parameter(
    field: &'static str,
    value: f64,
    ok: bool,
    why: &'static str,
) -> Result<(), TrackingError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(TrackingError::Parameter { field, value, why })
    }
}

/// Eq. (11) at one frequency, pole-zero matched, as feed-through `d` plus a
/// coupled-form resonator: `y = x₀ + d·u`, `x ← r·R(θ)·x + b·u`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoupledPeak {
    /// r·cos θ, r·sin θ of the poles r·e^{±jθ}.
    rc: f64,
    rs: f64,
    /// Input vector.
    b: [f64; 2],
    /// Feed-through (the matched gain K).
    d: f64,
}

/// The matched-Z coefficients of eq. (11): `K (1 + n₁z⁻¹ + n₂z⁻²)/(1 + d₁z⁻¹ + d₂z⁻²)`,
/// and the poles' r, θ.
struct Matched {
    k: f64,
    n: [f64; 2],
    den: [f64; 2],
    r: f64,
    theta: f64,
}

/// z = e^{sT} of the pair `s² + 2ζω s + ω²` (ζ of either sign, |ζ| < 1): radius, angle.
fn matched_pair(zeta: f64, w: f64, t: f64) -> (f64, f64) {
    ((-zeta * w * t).exp(), w * (1.0 - zeta * zeta).sqrt() * t)
}

fn matched(freq_hz: f64, zeta_p: f64, d_p: f64, zeros: PeakZeros, t: f64) -> Matched {
    let w = TAU * freq_hz;
    let (r, theta) = matched_pair(zeta_p / d_p, w, t);
    let sign = match zeros {
        PeakZeros::Lhp => 1.0,
        PeakZeros::Rhp => -1.0,
    };
    let (rz, theta_z) = matched_pair(sign * zeta_p, w, t);
    let den = [-2.0 * r * theta.cos(), r * r];
    let n = [-2.0 * rz * theta_z.cos(), rz * rz];
    // Gain matched at DC: C_pf(0) = 1.
    let k = (1.0 + den[0] + den[1]) / (1.0 + n[0] + n[1]);
    Matched {
        k,
        n,
        den,
        r,
        theta,
    }
}

impl CoupledPeak {
    /// Eq. (11) at `freq_hz` for the sample period `t`. Checks the domain
    /// (0 < f < Nyquist, 0 < ζ_p < 1, d_p ≥ 1).
    pub fn new(
        freq_hz: f64,
        zeta_p: f64,
        d_p: f64,
        zeros: PeakZeros,
        t: f64,
    ) -> Result<Self, TrackingError> {
        parameter("sample_period_s", t, t > 0.0, "must be > 0")?;
        parameter(
            "freq_hz",
            freq_hz,
            freq_hz > 0.0 && freq_hz < 0.5 / t,
            "must be between 0 and Nyquist",
        )?;
        parameter(
            "zeta_p",
            zeta_p,
            zeta_p > 0.0 && zeta_p < 1.0,
            "must be in (0, 1)",
        )?;
        parameter("d_p", d_p, d_p >= 1.0, "must be >= 1")?;
        Ok(Self::at(freq_hz, zeta_p, d_p, zeros, t))
    }

    /// [`CoupledPeak::new`] without the checks: for the real-time thread, on
    /// parameters [`CoupledPeak::new`] has accepted and a frequency kept
    /// inside a checked range. No allocation.
    #[inline]
    pub fn at(freq_hz: f64, zeta_p: f64, d_p: f64, zeros: PeakZeros, t: f64) -> Self {
        let m = matched(freq_hz, zeta_p, d_p, zeros, t);
        let (s, c) = m.theta.sin_cos();
        let (rc, rs) = (m.r * c, m.r * s);
        // H − K = (β₁ z + β₀)/(z² + d₁ z + d₂); with C = [1, 0] the resonator
        // gives ((z − rc) b₀ − rs b₁)/(z² − 2rc z + r²).
        let beta1 = m.k * (m.n[0] - m.den[0]);
        let beta0 = m.k * (m.n[1] - m.den[1]);
        Self {
            rc,
            rs,
            b: [beta1, -(beta0 + rc * beta1) / rs],
            d: m.k,
        }
    }

    /// One sample. No allocation.
    #[inline(always)]
    pub fn step(&self, x: &mut [f64; 2], u: f64) -> f64 {
        let y = x[0] + self.d * u;
        let x0 = self.rc * x[0] - self.rs * x[1] + self.b[0] * u;
        let x1 = self.rs * x[0] + self.rc * x[1] + self.b[1] * u;
        *x = [x0, x1];
        y
    }

    /// The state at rest under a constant input `u` (the output is then `u`:
    /// unity gain at DC). Used to switch the filter in without a step.
    pub fn steady_state(&self, u: f64) -> [f64; 2] {
        // x = (I − A)⁻¹ b u.
        let (p, q) = (1.0 - self.rc, self.rs);
        let det = p * p + q * q;
        [
            (p * self.b[0] * u - q * self.b[1] * u) / det,
            (q * self.b[0] * u + p * self.b[1] * u) / det,
        ]
    }

    /// The same transfer function as a biquad (what [`crate::blocks::peak_filter`]
    /// discretised by pole-zero matching gives).
    pub fn biquad(freq_hz: f64, zeta_p: f64, d_p: f64, zeros: PeakZeros, t: f64) -> Biquad {
        let m = matched(freq_hz, zeta_p, d_p, zeros, t);
        Biquad {
            b: [m.k, m.k * m.n[0], m.k * m.n[1]],
            a: m.den,
        }
    }
}

/// How a tracked line is estimated and followed.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackingConfig {
    /// Bandwidth of each of the two baseband low-passes (Hz): the estimator
    /// hears the command within about this of its frequency.
    pub baseband_hz: f64,
    /// Crossover of the frequency loop (rad/s): how fast the estimate
    /// follows.
    pub loop_rad_s: f64,
    /// The integral corner of the frequency loop as a fraction of
    /// `loop_rad_s` (type 2: a linear sweep is followed without a lag).
    pub integral_fraction: f64,
    /// The filter moves once the estimate is more than this away (Hz); it
    /// stops within a quarter of it.
    pub dead_band_hz: f64,
    /// The filter's fastest move (Hz/s).
    pub max_rate_hz_per_s: f64,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            baseband_hz: 4.0,
            loop_rad_s: 8.0,
            integral_fraction: 0.25,
            dead_band_hz: 0.01,
            max_rate_hz_per_s: 20.0,
        }
    }
}

/// One line's frequency estimator (a type-2 frequency-locked loop). State
/// only; the gains are in [`TrackingPeak`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineEstimator {
    /// e^{jφ} of the oscillator.
    phasor: Complex64,
    /// The two baseband low-passes.
    low1: Complex64,
    low2: Complex64,
    /// The second low-pass one sample ago.
    last: Complex64,
    /// The estimate (rad/s) and its rate (rad/s²).
    omega: f64,
    rate: f64,
    /// The line's amplitude in the command (A).
    amplitude: f64,
    locked: bool,
}

impl LineEstimator {
    fn new(freq_hz: f64) -> Self {
        Self {
            phasor: Complex64::new(1.0, 0.0),
            low1: Complex64::default(),
            low2: Complex64::default(),
            last: Complex64::default(),
            omega: TAU * freq_hz,
            rate: 0.0,
            amplitude: 0.0,
            locked: false,
        }
    }
}

/// What a tracked filter is asked to do.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct TrackingSpec {
    /// Where it starts (Hz).
    pub freq_hz: f64,
    /// Height d_p of eq. (11).
    pub d_p: f64,
    /// Width ζ_p of eq. (11).
    pub zeta_p: f64,
    /// Zero location.
    pub zeros: PeakZeros,
    /// Where it may move (Hz): the interval proven beforehand.
    pub range_hz: [f64; 2],
    /// Below this amplitude of the line in the command (A) the estimate is
    /// held.
    pub min_amplitude_a: f64,
}

/// A peak filter of eq. (11) that follows its line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackingPeak {
    spec: TrackingSpec,
    t: f64,
    /// The filter's frequency now (Hz) and its realisation there.
    filter_hz: f64,
    filter: CoupledPeak,
    state: [f64; 2],
    moving: bool,
    estimator: LineEstimator,
    /// Gains per sample.
    alpha: f64,
    k_p: f64,
    k_i: f64,
    dead_band_hz: f64,
    max_step_hz: f64,
}

impl TrackingPeak {
    /// Checks `spec` and `config`; the filter starts at `spec.freq_hz` at rest.
    pub fn new(
        spec: TrackingSpec,
        config: &TrackingConfig,
        sample_period_s: f64,
    ) -> Result<Self, TrackingError> {
        let t = sample_period_s;
        let [lo, hi] = spec.range_hz;
        parameter(
            "range_hz[0]",
            lo,
            lo > 0.0 && lo <= spec.freq_hz,
            "must be in (0, freq_hz]",
        )?;
        parameter(
            "range_hz[1]",
            hi,
            hi >= spec.freq_hz && hi < 0.5 / t,
            "must be in [freq_hz, Nyquist)",
        )?;
        parameter(
            "min_amplitude_a",
            spec.min_amplitude_a,
            spec.min_amplitude_a >= 0.0,
            "must be >= 0",
        )?;
        parameter(
            "baseband_hz",
            config.baseband_hz,
            config.baseband_hz > 0.0,
            "must be > 0",
        )?;
        parameter(
            "loop_rad_s",
            config.loop_rad_s,
            config.loop_rad_s > 0.0,
            "must be > 0",
        )?;
        parameter(
            "integral_fraction",
            config.integral_fraction,
            (0.0..1.0).contains(&config.integral_fraction),
            "must be in [0, 1)",
        )?;
        parameter(
            "dead_band_hz",
            config.dead_band_hz,
            config.dead_band_hz > 0.0,
            "must be > 0",
        )?;
        parameter(
            "max_rate_hz_per_s",
            config.max_rate_hz_per_s,
            config.max_rate_hz_per_s > 0.0,
            "must be > 0",
        )?;
        let filter = CoupledPeak::new(spec.freq_hz, spec.zeta_p, spec.d_p, spec.zeros, t)?;
        Ok(Self {
            spec,
            t,
            filter_hz: spec.freq_hz,
            filter,
            state: [0.0; 2],
            moving: false,
            estimator: LineEstimator::new(spec.freq_hz),
            alpha: 1.0 - (-TAU * config.baseband_hz * t).exp(),
            // ω̂' = K (Δω + ω_i ∫ Δω), Δω the offset (rad/s): per sample ω̂ gains
            // k_p·Δω + rate·T and the rate k_i·Δω, k_p = K·T, k_i = K·ω_i·T.
            k_p: config.loop_rad_s * t,
            k_i: config.loop_rad_s * config.integral_fraction * config.loop_rad_s * t,
            dead_band_hz: config.dead_band_hz,
            max_step_hz: config.max_rate_hz_per_s * t,
        })
    }

    /// The spec it was built from.
    pub fn spec(&self) -> &TrackingSpec {
        &self.spec
    }

    /// The filter's frequency now (Hz).
    pub fn filter_hz(&self) -> f64 {
        self.filter_hz
    }

    /// The line's estimated frequency (Hz).
    pub fn estimate_hz(&self) -> f64 {
        self.estimator.omega / TAU
    }

    /// The line's amplitude in the command (A).
    pub fn amplitude_a(&self) -> f64 {
        self.estimator.amplitude
    }

    /// The estimator hears its line (amplitude above `min_amplitude_a`).
    pub fn locked(&self) -> bool {
        self.estimator.locked
    }

    /// The filter, one sample: `u` in, out. No allocation.
    #[inline]
    pub fn filter(&mut self, u: f64) -> f64 {
        self.filter.step(&mut self.state, u)
    }

    /// The filter's state at rest under a constant input `u` (output `u`).
    pub fn settle(&mut self, u: f64) {
        self.state = self.filter.steady_state(u);
    }

    /// The estimator and the filter's frequency, one sample, on the loop's
    /// command `command_a`. No allocation.
    #[inline]
    pub fn follow(&mut self, command_a: f64) {
        let e = &mut self.estimator;
        let mixed = e.phasor.conj() * command_a;
        e.low1 += (mixed - e.low1) * self.alpha;
        e.low2 += (e.low1 - e.low2) * self.alpha;
        // A cos(ωt + φ) mixes down to A/2 e^{jφ}.
        e.amplitude = 2.0 * e.low2.norm();
        // Lock with hysteresis: on above the floor, off below half of it.
        e.locked = if e.locked {
            e.amplitude >= 0.5 * self.spec.min_amplitude_a
        } else {
            e.amplitude >= self.spec.min_amplitude_a
        };
        let rotation = e.low2 * e.last.conj();
        e.last = e.low2;
        let [lo, hi] = self.spec.range_hz;
        if e.locked && rotation.norm_sqr() > 0.0 {
            // The baseband turns at ω_line − ω̂ (rad per sample).
            let offset = rotation.arg();
            e.rate += self.k_i * offset / self.t;
            e.omega += self.k_p * offset / self.t + e.rate * self.t;
            let (w_lo, w_hi) = (TAU * lo, TAU * hi);
            if e.omega <= w_lo || e.omega >= w_hi {
                e.omega = e.omega.clamp(w_lo, w_hi);
                e.rate = 0.0;
            }
        }
        let step = Complex64::from_polar(1.0, e.omega * self.t);
        e.phasor *= step;
        // Keep |e^{jφ}| = 1 against rounding (one Newton step).
        e.phasor *= 0.5 * (3.0 - e.phasor.norm_sqr());
        // The filter follows the estimate with hysteresis, slew-limited.
        let target = e.omega / TAU;
        let gap = target - self.filter_hz;
        if self.moving {
            self.moving = gap.abs() > 0.25 * self.dead_band_hz;
        } else {
            self.moving = gap.abs() > self.dead_band_hz;
        }
        if self.moving {
            self.filter_hz =
                (self.filter_hz + gap.clamp(-self.max_step_hz, self.max_step_hz)).clamp(lo, hi);
            self.filter = CoupledPeak::at(
                self.filter_hz,
                self.spec.zeta_p,
                self.spec.d_p,
                self.spec.zeros,
                self.t,
            );
        }
    }
}

/// Up to [`MAX_TRACKED`] tracking filters in series, after the rest of C_mp
/// (PID and notches). A bank of none is the identity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackingBank {
    filters: [Option<TrackingPeak>; MAX_TRACKED],
    count: usize,
}

impl Default for TrackingBank {
    fn default() -> Self {
        Self::EMPTY
    }
}

impl TrackingBank {
    /// No filter: the identity.
    pub const EMPTY: Self = Self {
        filters: [None; MAX_TRACKED],
        count: 0,
    };

    /// A bank of `filters`.
    pub fn new(filters: &[TrackingPeak]) -> Result<Self, TrackingError> {
        if filters.len() > MAX_TRACKED {
            return Err(TrackingError::TooMany(filters.len()));
        }
        let mut bank = Self::EMPTY;
        for (slot, f) in bank.filters.iter_mut().zip(filters) {
            *slot = Some(*f);
        }
        bank.count = filters.len();
        Ok(bank)
    }

    /// Filters in the bank.
    pub fn len(&self) -> usize {
        self.count
    }

    /// No filter.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The filters.
    pub fn filters(&self) -> impl Iterator<Item = &TrackingPeak> {
        self.filters.iter().flatten()
    }

    /// The bank, one sample. No allocation.
    #[inline]
    pub fn filter(&mut self, u: f64) -> f64 {
        self.filters
            .iter_mut()
            .flatten()
            .fold(u, |x, f| f.filter(x))
    }

    /// Every filter at rest under a constant input `u` (the bank's output is
    /// then `u`).
    pub fn settle(&mut self, u: f64) {
        for f in self.filters.iter_mut().flatten() {
            f.settle(u);
        }
    }

    /// Every estimator, and the filters' frequencies, one sample on the
    /// loop's command. No allocation.
    #[inline]
    pub fn follow(&mut self, command_a: f64) {
        for f in self.filters.iter_mut().flatten() {
            f.follow(command_a);
        }
    }
}
