//! The notes' disturbance model (`shared/reference/paper-notes.md`,
//! "Disturbance model for the plant simulator"), seeded and allocation-free
//! per sample.
//!
//! Every disturbance enters as an equivalent displacement `d` at the plant
//! output (`z = P u + d`), and the sensor adds white noise `n`
//! (`y = z + n`). Units: µm.
//!
//! | component | shape |
//! |---|---|
//! | floor | white → first-order HP (1 Hz) → second-order LP (30 Hz, ζ 0.4) |
//! | broadband | white → 2nd-order Butterworth HP (100 Hz) → 2nd-order Butterworth LP (1 kHz) |
//! | robot lines | `A sin(2π f t + φ)`, `A = √2 · rms`, random φ; servo on only |
//! | sensor noise | white Gaussian |
//!
//! The shaping filters are discretised to biquads at the sample rate by
//! pole-zero matching (the paper's method; the shapes are a model of the
//! floor, not a controller, so the controllers' configured method does not
//! change them) and scaled *analytically*: the stationary output variance of
//! the discrete filter for unit-variance white input is the solution of its
//! discrete Lyapunov equation `P = A P Aᵀ + B Bᵀ`, `σ² = C P Cᵀ + D²`
//! ([`white_noise_variance`]), computed once at build time. Each filter
//! starts in a state drawn from its stationary distribution `N(0, P)`, so the
//! record has no start-up transient.
//!
//! Each random component draws from its own ChaCha8 stream of the one seed
//! ([`component_rng`] with the `STREAM_*` numbers), and every component draws
//! on every sample whatever its rms or the servo switch: enabling, scaling or
//! switching one component never changes the samples of another.

use crate::biquad::{Biquad, BiquadState};
use crate::blocks::{high_pass, second_order_high_pass, second_order_low_pass};
use crate::config::{ConfigError, SensorSettings, Settings};
use crate::discretise::{DiscretiseError, Method, discretise};
use crate::section::Section;
use crate::state_space::StateSpace;
use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::f64::consts::{FRAC_1_SQRT_2, SQRT_2, TAU};

/// ChaCha stream of the floor vibration.
pub const STREAM_FLOOR: u64 = 1;
/// ChaCha stream of the broadband vibration.
pub const STREAM_BROADBAND: u64 = 2;
/// ChaCha stream of the robot lines' phases.
pub const STREAM_LINES: u64 = 3;
/// ChaCha stream of the sensor noise.
pub const STREAM_SENSOR: u64 = 4;

/// The generator of one component: ChaCha8 keyed by `seed` (expanded by
/// `seed_from_u64`) on stream `stream`. Streams of one key are independent.
pub fn component_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// Why a disturbance model (or a shaped noise) cannot be built.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DisturbanceError {
    /// The settings are invalid.
    #[error("{0}")]
    Config(ConfigError),
    /// A shaping filter cannot be built.
    #[error("disturbance component `{component}`: {reason}")]
    Filter {
        /// `floor`, `broadband`, ...
        component: String,
        /// What is wrong.
        reason: String,
    },
}

impl From<ConfigError> for DisturbanceError {
    fn from(e: ConfigError) -> Self {
        Self::Config(e)
    }
}

fn filter_error(component: &str, reason: impl std::fmt::Display) -> DisturbanceError {
    DisturbanceError::Filter {
        component: component.to_owned(),
        reason: reason.to_string(),
    }
}

/// Continuous shaping sections to biquads by pole-zero matching.
pub fn discretise_shape(
    sections: &[Section],
    sample_period_s: f64,
) -> Result<Vec<Biquad>, DiscretiseError> {
    sections
        .iter()
        .map(|s| discretise(s, sample_period_s, Method::PoleZeroMatching))
        .collect()
}

/// The realisation whose state is exactly the cascade's transposed-DF-II
/// registers `[s₀[0], s₀[1], s₁[0], s₁[1], ...]` (see
/// [`StateSpace::from_biquad`]).
fn realisation(sections: &[Biquad]) -> StateSpace {
    sections
        .iter()
        .map(StateSpace::from_biquad)
        .fold(StateSpace::gain(1.0), |acc, s| acc.series(&s))
}

fn is_stable(sections: &[Biquad]) -> bool {
    sections
        .iter()
        .all(|q| q.is_finite() && q.poles().iter().all(|p| p.norm() < 1.0 - 1e-12))
}

/// The stationary state covariance `P = A P Aᵀ + B Bᵀ` of a cascade driven
/// by unit-variance white noise, in the register order of
/// [`StateSpace::from_biquad`] chained in series. Solved exactly (to
/// rounding) as `(I − A ⊗ A) vec P = vec(B Bᵀ)`. `None` if a section is
/// unstable or not finite. Allocates: build time only.
pub fn stationary_covariance(sections: &[Biquad]) -> Option<DMatrix<f64>> {
    if !is_stable(sections) {
        return None;
    }
    let ss = realisation(sections);
    let n = ss.order();
    if n == 0 {
        return Some(DMatrix::zeros(0, 0));
    }
    let m = DMatrix::<f64>::identity(n * n, n * n) - ss.a.kronecker(&ss.a);
    let q = &ss.b * ss.b.transpose();
    // Column-major vec: vec(A P Aᵀ) = (A ⊗ A) vec P.
    let rhs = nalgebra::DVector::from_column_slice(q.as_slice());
    let solution = m.lu().solve(&rhs)?;
    let p = DMatrix::from_column_slice(n, n, solution.as_slice());
    let p = (&p + p.transpose()) * 0.5;
    p.iter().all(|v| v.is_finite()).then_some(p)
}

/// The stationary output variance of a cascade for unit-variance white
/// input: `C P Cᵀ + D²` with `P` from [`stationary_covariance`].
pub fn white_noise_variance(sections: &[Biquad]) -> Option<f64> {
    let p = stationary_covariance(sections)?;
    let ss = realisation(sections);
    let cpc = if ss.order() == 0 {
        0.0
    } else {
        (ss.c.transpose() * &p * &ss.c)[(0, 0)]
    };
    Some(cpc + ss.d * ss.d)
}

/// White Gaussian noise through a biquad cascade, scaled so that the
/// stationary rms of the output is exactly `rms` (analytically, see the
/// module doc), started in a state drawn from the stationary distribution.
/// Allocation-free per sample.
#[derive(Clone, Debug)]
pub struct ShapedNoise {
    sections: Vec<Biquad>,
    state: Vec<BiquadState>,
    gain: f64,
    rms: f64,
    rng: ChaCha8Rng,
}

impl ShapedNoise {
    /// Builds the generator; the stationary initial state consumes the first
    /// `2 · sections.len()` normal draws of `rng`.
    pub fn new(sections: Vec<Biquad>, rms: f64, mut rng: ChaCha8Rng) -> Result<Self, String> {
        if !(rms.is_finite() && rms >= 0.0) {
            return Err(format!("rms must be finite and >= 0 (got {rms})"));
        }
        let p = stationary_covariance(&sections)
            .ok_or_else(|| "shaping filter is unstable or not finite".to_owned())?;
        let variance = white_noise_variance(&sections)
            .ok_or_else(|| "shaping filter is unstable or not finite".to_owned())?;
        if !(variance.is_finite() && variance > 0.0) {
            return Err(format!(
                "shaping filter passes no power (unit-input variance {variance})"
            ));
        }
        let gain = rms / variance.sqrt();
        // x₀ ~ N(0, P): P = V Λ Vᵀ, x₀ = V √Λ w. P is only positive
        // semi-definite (a first-order section's second register is always
        // zero), hence the eigen-decomposition rather than Cholesky.
        let n = p.nrows();
        let eigen = p.symmetric_eigen();
        let w: Vec<f64> = (0..n)
            .map(|i| eigen.eigenvalues[i].max(0.0).sqrt() * rng.sample::<f64, _>(StandardNormal))
            .collect();
        let x0 = &eigen.eigenvectors * nalgebra::DVector::from_vec(w);
        let state = (0..sections.len())
            .map(|i| BiquadState {
                s: [x0[2 * i], x0[2 * i + 1]],
            })
            .collect();
        Ok(Self {
            sections,
            state,
            gain,
            rms,
            rng,
        })
    }

    /// The configured stationary rms of the output.
    pub fn rms(&self) -> f64 {
        self.rms
    }

    /// The biquads (unit-gain shape; the output is `gain ·` their output).
    pub fn sections(&self) -> &[Biquad] {
        &self.sections
    }

    /// The scale applied to the unit-input filter's output.
    pub fn gain(&self) -> f64 {
        self.gain
    }

    /// The next sample. No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        let mut y: f64 = self.rng.sample(StandardNormal);
        for (q, s) in self.sections.iter().zip(self.state.iter_mut()) {
            y = q.step(s, y);
        }
        self.gain * y
    }
}

/// The tracking sensor: quantisation to `resolution_um` (round to nearest)
/// and a range of `±range_um/2` around the working point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sensor {
    half_range_um: f64,
    resolution_um: f64,
    /// The largest multiple of the resolution within the range: the extreme
    /// reading.
    limit_um: f64,
}

impl Sensor {
    /// From `[sensor]` (the noise is the disturbance model's).
    pub fn new(settings: &SensorSettings) -> Self {
        let half = settings.range_um / 2.0;
        let res = settings.resolution_um;
        // The 1e-9 guards a range that is a multiple of the step up to rounding.
        let limit = (half / res + 1e-9).floor() * res;
        Self {
            half_range_um: half,
            resolution_um: res,
            limit_um: limit,
        }
    }

    /// Half the measuring range (µm).
    pub fn half_range_um(&self) -> f64 {
        self.half_range_um
    }

    /// The quantisation step (µm).
    pub fn resolution_um(&self) -> f64 {
        self.resolution_um
    }

    /// `(reading, out_of_range)` for a true input `value_um` (position plus
    /// noise): the value clamped to the range and rounded to the nearest
    /// step; readings never exceed `±limit` (the largest step inside the
    /// range). Out of range when `|value| > range/2`, or not finite (a
    /// diverged simulation; the reading is then NaN).
    #[inline]
    pub fn read(&self, value_um: f64) -> (f64, bool) {
        if !value_um.is_finite() {
            return (f64::NAN, true);
        }
        let out_of_range = value_um.abs() > self.half_range_um;
        let clamped = value_um.clamp(-self.half_range_um, self.half_range_um);
        let q = (clamped / self.resolution_um).round() * self.resolution_um;
        (q.clamp(-self.limit_um, self.limit_um), out_of_range)
    }
}

/// One sample of the disturbance model (µm).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DisturbanceSample {
    /// `d` at the plant output: floor + broadband + lines.
    pub d_um: f64,
    /// Sensor noise `n` (added to the measurement only).
    pub noise_um: f64,
    /// The floor vibration.
    pub floor_um: f64,
    /// The broadband vibration.
    pub broadband_um: f64,
    /// The sum of the robot lines (0 while the servo is off).
    pub lines_um: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Line {
    amplitude_um: f64,
    /// f·T in cycles per sample.
    increment: f64,
    /// A sweeping line: f·T where the sweep ends (`increment` when it does not sweep).
    increment_end: f64,
    /// What `increment` changes by on each sample with the servo on.
    increment_step: f64,
    /// Samples with the servo on left before the sweep begins.
    sweep_delay: u64,
    /// Current phase in cycles, in [0, 1).
    phase: f64,
}

impl Line {
    /// The next step of a sweep: the frequency moves linearly while the robot moves,
    /// then stays at its end; the phase integrates it, so the sinusoid never jumps.
    #[inline]
    fn sweep(&mut self) {
        if self.sweep_delay > 0 {
            self.sweep_delay -= 1;
        } else if self.increment != self.increment_end {
            let next = self.increment + self.increment_step;
            let passed = (next - self.increment_end) * self.increment_step >= 0.0;
            self.increment = if passed { self.increment_end } else { next };
        }
    }
}

/// sin(2π·`turns`) for `turns` in [0, 1], in plain IEEE arithmetic: a robot line's value
/// from its phase in cycles.
///
/// Why not `f64::sin`: the platform's libm call was a quarter of the in-process
/// simulation's time (three lines a sample; issue 19's 500× real time), and its last bits
/// are the library's and the CPU's (glibc picks an FMA variant at run time), so a
/// disturbance stream could differ between machines. Here the reduction is exact (4·turns
/// is split into the nearest quadrant q and a remainder r in [−½, ½] with no rounding) and
/// sin or cos of θ = r·π/2, |θ| ≤ π/4, comes from fdlibm's kernel polynomials
/// (`__kernel_sin`, `__kernel_cos`, minimax on [−π/4, π/4]), both evaluated and the
/// quadrant's one selected without a branch. Against a reference as close as libm's own
/// sin and cos it differs by at most 2.2·10⁻¹⁶, an ulp near ±1 (the test holds it below
/// 4·10⁻¹⁶ over a million phases); on
/// the lines' 0.1 µm that is 2·10⁻¹⁷ µm, 10¹⁴ times below the sensor's 2 nm step, and the
/// loop's readings and commands over 200 s of each paper configuration are bit for bit
/// those of the libm sine (BENCHMARKS.md).
#[inline]
fn sin_of_turns(turns: f64) -> f64 {
    // Adding 1.5·2⁵² rounds 4·turns to an integer (to even on a tie) in the last bits of
    // the mantissa; subtracting it again gives that integer exactly.
    const ROUNDER: f64 = 6_755_399_441_055_744.0;
    // fdlibm's k_sin.c and k_cos.c, written as the shortest decimals of the same doubles
    // (the test below holds the polynomials' accuracy).
    const S1: f64 = -0.166_666_666_666_666_32;
    const S2: f64 = 0.008_333_333_333_322_49;
    const S3: f64 = -0.000_198_412_698_298_579_5;
    const S4: f64 = 2.755_731_370_707_006_8e-6;
    const S5: f64 = -2.505_076_025_340_686_3e-8;
    const S6: f64 = 1.589_690_995_211_55e-10;
    const C1: f64 = 0.041_666_666_666_666_6;
    const C2: f64 = -0.001_388_888_888_887_411;
    const C3: f64 = 2.480_158_728_947_673e-5;
    const C4: f64 = -2.755_731_435_139_066_3e-7;
    const C5: f64 = 2.087_572_321_298_175e-9;
    const C6: f64 = -1.135_964_755_778_819_5e-11;
    let quarter_turns = 4.0 * turns;
    let shifted = quarter_turns + ROUNDER;
    let quadrant = shifted.to_bits() & 3;
    let theta = (quarter_turns - (shifted - ROUNDER)) * std::f64::consts::FRAC_PI_2;
    let z = theta * theta;
    let sin = theta + theta * z * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
    let cos_tail = z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6)))));
    let half_z = 0.5 * z;
    let one_minus = 1.0 - half_z;
    // fdlibm's compensated 1 − z/2 + tail: the rounding of 1 − z/2 is added back.
    let cos = one_minus + (((1.0 - one_minus) - half_z) + cos_tail);
    let value = if quadrant & 1 == 0 { sin } else { cos };
    if quadrant & 2 == 0 { value } else { -value }
}

/// The whole disturbance model; one [`DisturbanceModel::next`] per
/// sample.
#[derive(Clone, Debug)]
pub struct DisturbanceModel {
    floor: ShapedNoise,
    broadband: ShapedNoise,
    lines: Vec<Line>,
    initial_phases_rad: Vec<f64>,
    noise_rms_um: f64,
    noise_rng: ChaCha8Rng,
    servo: bool,
    samples: u64,
}

impl DisturbanceModel {
    /// Builds the model from `[disturbance]`, `[sensor]` and `[sampling]`.
    /// The robot servo starts **off**; see [`DisturbanceModel::set_servo`].
    pub fn new(settings: &Settings) -> Result<Self, DisturbanceError> {
        settings.validate()?;
        let t = settings.sample_period_s();
        let d = &settings.disturbance;
        let seed = d.seed;
        let floor_shape = discretise_shape(
            &[
                high_pass(d.floor.high_pass_hz),
                second_order_low_pass(d.floor.low_pass_hz, d.floor.low_pass_zeta),
            ],
            t,
        )
        .map_err(|e| filter_error("floor", e))?;
        let floor = ShapedNoise::new(
            floor_shape,
            d.floor.rms_um,
            component_rng(seed, STREAM_FLOOR),
        )
        .map_err(|e| filter_error("floor", e))?;
        let broadband_shape = discretise_shape(
            &[
                second_order_high_pass(d.broadband.high_pass_hz, FRAC_1_SQRT_2),
                second_order_low_pass(d.broadband.low_pass_hz, FRAC_1_SQRT_2),
            ],
            t,
        )
        .map_err(|e| filter_error("broadband", e))?;
        let broadband = ShapedNoise::new(
            broadband_shape,
            d.broadband.rms_um,
            component_rng(seed, STREAM_BROADBAND),
        )
        .map_err(|e| filter_error("broadband", e))?;
        let mut phase_rng = component_rng(seed, STREAM_LINES);
        let initial_phases_rad: Vec<f64> = d
            .robot_lines
            .iter()
            .map(|_| phase_rng.random::<f64>() * TAU)
            .collect();
        let lines = d
            .robot_lines
            .iter()
            .zip(&initial_phases_rad)
            .map(|(l, &phi)| {
                let increment = l.freq_hz * t;
                let (increment_end, increment_step) = match (l.sweep_to_hz, l.sweep_s) {
                    (Some(to), Some(s)) => (to * t, (to - l.freq_hz) * t / (s / t).max(1.0)),
                    _ => (increment, 0.0),
                };
                Line {
                    amplitude_um: SQRT_2 * l.rms_um,
                    increment,
                    increment_end,
                    increment_step,
                    sweep_delay: (l.sweep_start_s.unwrap_or(0.0) / t).round() as u64,
                    phase: phi / TAU,
                }
            })
            .collect();
        Ok(Self {
            floor,
            broadband,
            lines,
            initial_phases_rad,
            noise_rms_um: settings.sensor.noise_rms_um,
            noise_rng: component_rng(seed, STREAM_SENSOR),
            servo: false,
            samples: 0,
        })
    }

    /// The robot servo switch: the lines are added to `d` only while it is
    /// on. The lines' phases keep running while it is off (a line switched
    /// on at sample k has the value it would have had at k), and no random
    /// stream is touched, so one seed gives the same floor, broadband and
    /// noise samples whatever the switch does.
    pub fn set_servo(&mut self, on: bool) {
        self.servo = on;
    }

    /// The servo switch.
    pub fn servo(&self) -> bool {
        self.servo
    }

    /// Samples produced so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The frequency of each robot line now (Hz), in config order: a sweeping line's
    /// moves while the servo is on.
    pub fn line_frequencies_hz(&self, sample_period_s: f64) -> Vec<f64> {
        self.lines
            .iter()
            .map(|l| l.increment / sample_period_s)
            .collect()
    }

    /// φ of each robot line (rad), drawn from the seed, in config order.
    pub fn line_phases_rad(&self) -> &[f64] {
        &self.initial_phases_rad
    }

    /// The floor component's generator.
    pub fn floor(&self) -> &ShapedNoise {
        &self.floor
    }

    /// The broadband component's generator.
    pub fn broadband(&self) -> &ShapedNoise {
        &self.broadband
    }

    /// The next sample: every component advances by one sample. No
    /// allocation, no branch on the random data.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> DisturbanceSample {
        let floor_um = self.floor.next();
        let broadband_um = self.broadband.next();
        let mut lines_sum = 0.0;
        for line in &mut self.lines {
            if self.servo {
                lines_sum += line.amplitude_um * sin_of_turns(line.phase);
            }
            line.phase += line.increment;
            // `phase − ⌊phase⌋`; ⌊phase⌋ is 0 in [0, 1), so only a phase that left it
            // pays for the library's floor, and every bit is what the floor gives.
            if !(0.0..1.0).contains(&line.phase) {
                line.phase -= line.phase.floor();
            }
            if self.servo {
                line.sweep();
            }
        }
        let lines_um = if self.servo { lines_sum } else { 0.0 };
        let noise_um = self.noise_rms_um * self.noise_rng.sample::<f64, _>(StandardNormal);
        self.samples += 1;
        DisturbanceSample {
            d_um: floor_um + broadband_um + lines_um,
            noise_um,
            floor_um,
            broadband_um,
            lines_um,
        }
    }
}

/// The modelled one-sided density (µm²/Hz) of what the measured output y
/// holds besides the excitation, at `f_hz`, in a loop whose sensitivity has
/// magnitude `sensitivity_abs` there: floor and broadband vibration and
/// sensor noise through S (e = −S(d + n)), plus the quantisation
/// (q²/12 spread over the band). Robot lines are narrow and not included.
/// This sizes identification excitations (Sec. III-B; the notes' section on
/// what the noise allows).
pub fn output_noise_density(settings: &Settings, sensitivity_abs: f64, f_hz: f64) -> f64 {
    use std::f64::consts::FRAC_1_SQRT_2;
    // Density of a white noise shaped by `sections`, scaled to `rms`: the
    // shape's |H|² normalised by its integral over 0.01 Hz .. 10 kHz.
    let shaped = |sections: &[Section], rms: f64| {
        let shape = |f: f64| {
            sections
                .iter()
                .map(|s| s.response(f))
                .product::<num_complex::Complex64>()
                .norm_sqr()
        };
        let grid: Vec<f64> = (0..6000)
            .map(|i| 10f64.powf(-2.0 + 6.0 * f64::from(i) / 5999.0))
            .collect();
        let integral: f64 = grid
            .windows(2)
            .map(|w| 0.5 * (shape(w[0]) + shape(w[1])) * (w[1] - w[0]))
            .sum();
        rms * rms * shape(f_hz) / integral
    };
    let fl = &settings.disturbance.floor;
    let floor = shaped(
        &[
            high_pass(fl.high_pass_hz),
            second_order_low_pass(fl.low_pass_hz, fl.low_pass_zeta),
        ],
        fl.rms_um,
    );
    let b = &settings.disturbance.broadband;
    let broadband = shaped(
        &[
            second_order_high_pass(b.high_pass_hz, FRAC_1_SQRT_2),
            second_order_low_pass(b.low_pass_hz, FRAC_1_SQRT_2),
        ],
        b.rms_um,
    );
    let nyquist = settings.sampling.fs_hz / 2.0;
    let sensor = settings.sensor.noise_rms_um.powi(2) / nyquist;
    let q = settings.sensor.resolution_um;
    sensitivity_abs * sensitivity_abs * (floor + broadband + sensor) + q * q / 12.0 / nyquist
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: f64 = 1.0 / 20_000.0;

    fn impulse_energy(sections: &[Biquad], samples: usize) -> f64 {
        let mut state = vec![BiquadState::default(); sections.len()];
        let mut energy = 0.0;
        for k in 0..samples {
            let mut y = if k == 0 { 1.0 } else { 0.0 };
            for (q, s) in sections.iter().zip(state.iter_mut()) {
                y = q.step(s, y);
            }
            energy += y * y;
        }
        energy
    }

    /// sin(2π·turns) as close as the library's sin and cos (within an ulp): 2π·turns split
    /// exactly into a double x and its rounding δ (`mul_add` is the correctly rounded fused
    /// multiply-add; 2π's own rounding is the second constant), then sin(x + δ) =
    /// sin x + δ·cos x, whose dropped δ² term is below 10⁻³¹. Without δ the argument's own
    /// rounding (up to 4·10⁻¹⁶) would dominate the comparison.
    fn reference_sin_of_turns(turns: f64) -> f64 {
        const TAU_ROUNDING: f64 = 2.449_293_598_294_706_4e-16;
        let x = TAU * turns;
        let delta = TAU.mul_add(turns, -x) + TAU_ROUNDING * turns;
        x.sin() + delta * x.cos()
    }

    #[test]
    fn sin_of_turns_is_within_an_ulp_or_two_of_the_sine() {
        // Exact at the quadrant points (the library's sin(2π·½) is 1.2·10⁻¹⁶, not 0).
        assert_eq!(sin_of_turns(0.0), 0.0);
        assert_eq!(sin_of_turns(0.25), 1.0);
        assert_eq!(sin_of_turns(0.5), 0.0);
        assert_eq!(sin_of_turns(0.75), -1.0);
        assert_eq!(sin_of_turns(1.0), 0.0);
        // A dense grid, the quadrants' edges (where the reduction switches polynomial)
        // and a million seeded phases.
        let mut rng = ChaCha8Rng::seed_from_u64(19);
        let grid = (0..=100_000).map(|k| f64::from(k) / 100_000.0);
        let edges = (0..=8).flat_map(|k| {
            let edge = f64::from(k) / 8.0;
            [edge, edge.next_up(), edge.next_down()]
        });
        let random = (0..1_000_000).map(|_| rng.random::<f64>());
        let mut worst = (0.0f64, 0.0f64);
        for turns in grid
            .chain(edges)
            .chain(random)
            .filter(|t| (0.0..=1.0).contains(t))
        {
            let error = (sin_of_turns(turns) - reference_sin_of_turns(turns)).abs();
            if error > worst.0 {
                worst = (error, turns);
            }
        }
        assert!(worst.0 < 4e-16, "error {:e} at {} turns", worst.0, worst.1);
    }

    #[test]
    fn lyapunov_variance_equals_the_impulse_response_energy() {
        let floor =
            discretise_shape(&[high_pass(1.0), second_order_low_pass(30.0, 0.4)], T).unwrap();
        let broadband = discretise_shape(
            &[
                second_order_high_pass(100.0, FRAC_1_SQRT_2),
                second_order_low_pass(1000.0, FRAC_1_SQRT_2),
            ],
            T,
        )
        .unwrap();
        for sections in [floor, broadband] {
            let lyap = white_noise_variance(&sections).unwrap();
            // 1 Hz high-pass: time constant 3183 samples; 40 of them.
            let sum = impulse_energy(&sections, 130_000);
            assert!((lyap / sum - 1.0).abs() < 1e-9, "{lyap} vs {sum}");
        }
    }

    /// The paper's settings with one line, 50 nm rms, sweeping 100 → 120 Hz in 10 s after
    /// `start_s` of robot motion.
    fn one_sweeping_line(start_s: Option<f64>) -> Settings {
        let mut settings = Settings::paper();
        settings.disturbance.robot_lines = vec![crate::config::LineSettings {
            freq_hz: 100.0,
            rms_um: 0.05,
            sweep_to_hz: Some(120.0),
            sweep_s: Some(10.0),
            sweep_start_s: start_s,
        }];
        settings
    }

    #[test]
    fn a_sweeping_line_moves_while_the_robot_moves_then_stays_and_never_jumps() {
        let settings = one_sweeping_line(None);
        let mut model = DisturbanceModel::new(&settings).unwrap();
        let freq = |m: &DisturbanceModel| m.line_frequencies_hz(T)[0];
        // Servo off: the robot does not move, neither does the line.
        for _ in 0..20_000 {
            model.next();
        }
        assert_eq!(freq(&model), 100.0);
        model.set_servo(true);
        let amplitude = SQRT_2 * 0.05;
        let mut last = model.next().lines_um;
        let mut largest_step: f64 = 0.0;
        for k in 1..(12 * 20_000) {
            let now = model.next().lines_um;
            largest_step = largest_step.max((now - last).abs());
            last = now;
            if k == 5 * 20_000 {
                assert!((freq(&model) - 110.0).abs() < 0.01, "{}", freq(&model));
            }
        }
        assert_eq!(freq(&model), 120.0, "stays at the end of the sweep");
        // Continuous phase: no step beyond the largest slope of the sinusoid.
        let bound = amplitude * TAU * 120.0 * T;
        assert!(largest_step <= bound * 1.001, "{largest_step} vs {bound}");
        // Half-given sweeps are refused, naming the line.
        let mut bad = settings.clone();
        bad.disturbance.robot_lines[0].sweep_s = None;
        let err = DisturbanceModel::new(&bad).unwrap_err().to_string();
        assert!(
            err.contains("robot_lines[0]") && err.contains("sweep_s"),
            "{err}"
        );
    }

    #[test]
    fn a_delayed_sweep_holds_its_frequency_for_its_start_then_sweeps() {
        let settings = one_sweeping_line(Some(3.0));
        let mut model = DisturbanceModel::new(&settings).unwrap();
        model.set_servo(true);
        let freq = |m: &DisturbanceModel| m.line_frequencies_hz(T)[0];
        for _ in 0..3 * 20_000 {
            model.next();
        }
        assert_eq!(freq(&model), 100.0, "3 s of motion at the first speed");
        for _ in 0..5 * 20_000 {
            model.next();
        }
        assert!((freq(&model) - 110.0).abs() < 0.01, "{}", freq(&model));
        // A start without a sweep is refused, naming the field.
        let mut bad = settings.clone();
        bad.disturbance.robot_lines[0].sweep_to_hz = None;
        bad.disturbance.robot_lines[0].sweep_s = None;
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("robot_lines[0].sweep_start_s"), "{err}");
        bad = settings.clone();
        bad.disturbance.robot_lines[0].sweep_start_s = Some(-1.0);
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("robot_lines[0].sweep_start_s"), "{err}");
    }

    #[test]
    fn unstable_shapes_are_refused() {
        let unstable = Biquad {
            b: [1.0, 0.0, 0.0],
            a: [-2.1, 1.1],
        };
        assert!(white_noise_variance(&[unstable]).is_none());
        assert!(ShapedNoise::new(vec![unstable], 1.0, component_rng(0, 0)).is_err());
    }

    #[test]
    fn sensor_quantises_and_clamps() {
        let s = Sensor::new(&SensorSettings {
            range_um: 2.5,
            resolution_um: 0.002,
            noise_rms_um: 0.0,
        });
        assert_eq!(s.read(0.0031), (0.004, false));
        assert_eq!(s.read(-0.0009), (-0.0, false));
        assert!(!s.read(1.2491).1);
        let (v, oor) = s.read(1.3);
        assert!(oor && (v - 1.25).abs() < 1e-12, "{v}");
        let (v, oor) = s.read(-7.0);
        assert!(oor && (v + 1.25).abs() < 1e-12, "{v}");
        assert!(s.read(f64::NAN).1);
    }
}
