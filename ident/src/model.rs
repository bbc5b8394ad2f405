//! The plant model of eq. (1)-(2) with identifiable parameters, evaluated as
//! the closed-loop measurement sees it: the exact ZOH discretisation of the
//! rational part at the sample rate, `P_zoh(e^{jωT})`, times the residual
//! delay `e^{−jω(τ−T)}` (the one-sample computation delay `T` of the sampled
//! loop is what `spectra::frf::remove_delay(.., 1)` takes off the estimate).
//!
//! Two evaluations of the same function:
//!
//! * [`ModelParams::response_exact`]: `control::Plant::zoh(T)` (matrix
//!   exponential) then `StateSpace::eval(e^{jωT})`, exactly what
//!   `control::analysis::DiscreteLoop::plant_response` computes;
//! * [`ZohModel`]: the same ZOH transfer function in closed form from the
//!   partial fractions of `P(s)/s` (step invariance), `O(poles)` per
//!   frequency instead of a matrix exponential per model and an `n × n`
//!   complex solve per frequency. The fit evaluates the model tens of
//!   thousands of times; the two agree to rounding (`1e-12` relative,
//!   tested against `DiscreteLoop::plant_response`).
//!
//! # The closed form
//!
//! With `P(s) = G_p/s² · R(s)`, `R(0) = 1` strictly proper with simple poles
//! `p_i` (the modes' and the low-passes'; none at 0):
//!
//! `G_p R(s)/s³ = G_p [1/s³ + R'(0)/s² + R''(0)/(2s) + Σ_i r_i/(p_i³ (s − p_i))]`
//!
//! (`r_i` the residues of `R`), and the step-invariant transform
//! `P_zoh(z) = (1 − z⁻¹) Z{P(s)/s}` with `Z{1/s³} = T² z(z+1)/(2(z−1)³)`,
//! `Z{1/s²} = T z/(z−1)²`, `Z{1/s} = z/(z−1)`, `Z{1/(s−p)} = z/(z − e^{pT})`
//! gives
//!
//! `P_zoh(z) = G_p [T²(z+1)/(2(z−1)²) + R'(0) T/(z−1) + R''(0)/2
//!             + Σ_i r_i/p_i³ · (z−1)/(z − e^{p_i T})]`.

use control::plant::{Mode, ModeKind, Plant};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::TAU;

/// What a mode pair of eq. (2) is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PairKind {
    /// p = +1: a resonance (a stable pole pair).
    Pole,
    /// p = −1 with ω > 0: an anti-resonance, zeros in the left half-plane.
    LhpZero,
    /// p = −1 with ω < 0 (Table I's "literal" sign): zeros in the right
    /// half-plane, same magnitude as the LHP pair, 360° more phase lag
    /// across it.
    RhpZero,
}

impl PairKind {
    /// `p_i` of eq. (2).
    pub fn p(self) -> i32 {
        match self {
            Self::Pole => 1,
            Self::LhpZero | Self::RhpZero => -1,
        }
    }

    /// A zero pair (either side).
    pub fn is_zero(self) -> bool {
        !matches!(self, Self::Pole)
    }

    /// Short name for reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pole => "pole pair",
            Self::LhpZero => "zero pair (LHP)",
            Self::RhpZero => "zero pair (RHP)",
        }
    }
}

/// One mode pair of eq. (2): `(ω²/(s² + 2ζωs + ω²))^{±1}`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ModalPair {
    /// Pole pair, LHP or RHP zero pair.
    pub kind: PairKind,
    /// |ω_{s,i}|/2π (Hz), > 0.
    pub freq_hz: f64,
    /// ζ_i, in (0, 1).
    pub zeta: f64,
}

impl ModalPair {
    /// The signed ω (rad/s) as `control::plant::Mode` takes it.
    pub fn mode(&self) -> Mode {
        let w = TAU * self.freq_hz;
        match self.kind {
            PairKind::Pole => Mode {
                zeta: self.zeta,
                w_rad_s: w,
                kind: ModeKind::Pole,
            },
            PairKind::LhpZero => Mode {
                zeta: self.zeta,
                w_rad_s: w,
                kind: ModeKind::Zero,
            },
            PairKind::RhpZero => Mode {
                zeta: self.zeta,
                w_rad_s: -w,
                kind: ModeKind::Zero,
            },
        }
    }

    /// The pair's two roots in s (poles or zeros).
    fn roots(&self) -> [Complex64; 2] {
        let w = TAU * self.freq_hz;
        let z = self.zeta;
        let (re, im) = if z < 1.0 {
            (-z * w, w * (1.0 - z * z).sqrt())
        } else {
            // Overdamped: two real roots (distinct for ζ > 1).
            (-z * w, 0.0)
        };
        let pair = if z < 1.0 {
            [Complex64::new(re, im), Complex64::new(re, -im)]
        } else {
            let d = w * (z * z - 1.0).sqrt().max(1e-9);
            [Complex64::new(re + d, 0.0), Complex64::new(re - d, 0.0)]
        };
        match self.kind {
            PairKind::RhpZero => pair.map(|r| Complex64::new(-r.re, r.im)),
            _ => pair,
        }
    }
}

/// The parameters of eq. (1)-(2) the identification estimates, in the
/// config's units (µm, A, s, Hz).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelParams {
    /// G_p (µm/(A s²)).
    pub gain_um_per_a_s2: f64,
    /// The total delay τ (s) of eq. (1); in the sampled loop one sample
    /// (`T`) of it is the computation delay, the rest `τ − T` a residual.
    pub delay_s: f64,
    /// First-order low-passes ω_j/2π (Hz).
    pub low_pass_hz: Vec<f64>,
    /// Mode pairs in increasing frequency.
    pub modes: Vec<ModalPair>,
}

impl ModelParams {
    /// The model as a `control::Plant` (the mass line G_p/s², no
    /// suspension: the design model of eq. (1)-(2)).
    pub fn plant(&self) -> Plant {
        Plant {
            gain: self.gain_um_per_a_s2,
            suspension: None,
            modes: self.modes.iter().map(ModalPair::mode).collect(),
            low_pass_hz: self.low_pass_hz.clone(),
            delay_s: self.delay_s,
        }
    }

    /// The model's parameters from a `control::Plant` (its suspension, if
    /// any, is ignored: it is negligible above 50 Hz).
    pub fn from_plant(plant: &Plant) -> Self {
        let mut modes: Vec<ModalPair> = plant
            .modes
            .iter()
            .map(|m| ModalPair {
                kind: match (m.kind, m.w_rad_s < 0.0) {
                    (ModeKind::Pole, _) => PairKind::Pole,
                    (ModeKind::Zero, false) => PairKind::LhpZero,
                    (ModeKind::Zero, true) => PairKind::RhpZero,
                },
                freq_hz: m.w_rad_s.abs() / TAU,
                zeta: m.zeta,
            })
            .collect();
        modes.sort_by(|a, b| a.freq_hz.total_cmp(&b.freq_hz));
        Self {
            gain_um_per_a_s2: plant.gain,
            delay_s: plant.delay_s,
            low_pass_hz: plant.low_pass_hz.clone(),
            modes,
        }
    }

    /// `P_zoh(e^{jωT}) · e^{−jω(τ−T)}` the reference way:
    /// `Plant::zoh(T)` then `StateSpace::eval` (what
    /// `DiscreteLoop::plant_response` does), times the residual delay.
    /// Allocates and runs a matrix exponential per call: for reports and
    /// tests; the fit uses [`ZohModel`].
    pub fn response_exact(&self, f_hz: &[f64], sample_period_s: f64) -> Vec<Complex64> {
        let zoh = self.plant().zoh(sample_period_s);
        f_hz.iter()
            .map(|&f| {
                let theta = TAU * f * sample_period_s;
                zoh.eval(Complex64::from_polar(1.0, theta))
                    * residual_delay(f, self.delay_s - sample_period_s)
            })
            .collect()
    }
}

fn residual_delay(f_hz: f64, delay_s: f64) -> Complex64 {
    Complex64::from_polar(1.0, -TAU * f_hz * delay_s)
}

/// What the closed form needs of one frequency, independent of the
/// parameters: `z = e^{jωT}`, `z − 1`, `1/(z − 1)` and the mass line's
/// `T²(z + 1)/(2(z − 1)²)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ZohBasis {
    z: Complex64,
    zm1: Complex64,
    inv_zm1: Complex64,
    mass: Complex64,
}

impl ZohBasis {
    /// The basis at `f_hz` for the sample period `sample_period_s`.
    pub fn new(f_hz: f64, sample_period_s: f64) -> Self {
        let t = sample_period_s;
        let z = Complex64::from_polar(1.0, TAU * f_hz * t);
        let zm1 = z - 1.0;
        let inv_zm1 = zm1.inv();
        Self {
            z,
            zm1,
            inv_zm1,
            mass: (z + 1.0) * (0.5 * t * t) * inv_zm1 * inv_zm1,
        }
    }
}

/// The ZOH plant of a [`ModelParams`] in closed form (see the module doc):
/// built once per parameter set, then `O(poles)` per frequency.
#[derive(Clone, Debug, PartialEq)]
pub struct ZohModel {
    gain: f64,
    t: f64,
    residual_delay_s: f64,
    /// R'(0) T.
    c1: f64,
    /// R''(0)/2.
    c0: f64,
    /// e^{p_i T}.
    z_poles: Vec<Complex64>,
    /// r_i / p_i³.
    coeffs: Vec<Complex64>,
}

impl ZohModel {
    /// Precomputes the partial fractions. The poles must be simple (modes
    /// with distinct frequencies, low-passes with distinct corners); the
    /// fit never makes two coincide.
    pub fn new(params: &ModelParams, sample_period_s: f64) -> Self {
        let mut poles: Vec<Complex64> = Vec::with_capacity(2 * params.modes.len() + 2);
        let mut zeros: Vec<Complex64> = Vec::with_capacity(2 * params.modes.len());
        for m in &params.modes {
            let r = m.roots();
            if m.kind == PairKind::Pole {
                poles.extend(r);
            } else {
                zeros.extend(r);
            }
        }
        poles.extend(
            params
                .low_pass_hz
                .iter()
                .map(|&f| Complex64::new(-TAU * f, 0.0)),
        );
        // R(s) = K Π(s − z)/Π(s − p) with R(0) = 1.
        let k = poles.iter().map(|p| -p).product::<Complex64>()
            / zeros.iter().map(|z| -z).product::<Complex64>();
        let l1: Complex64 = poles.iter().map(|p| p.inv()).sum::<Complex64>()
            - zeros.iter().map(|z| z.inv()).sum::<Complex64>();
        let l2: Complex64 = poles.iter().map(|p| p.inv().powi(2)).sum::<Complex64>()
            - zeros.iter().map(|z| z.inv().powi(2)).sum::<Complex64>();
        let coeffs = poles
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let num: Complex64 = zeros.iter().map(|&z| p - z).product();
                let den: Complex64 = poles
                    .iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, &q)| p - q)
                    .product();
                k * num / den / (p * p * p)
            })
            .collect();
        let t = sample_period_s;
        Self {
            gain: params.gain_um_per_a_s2,
            t,
            residual_delay_s: params.delay_s - t,
            c1: l1.re * t,
            c0: 0.5 * (l2.re + (l1 * l1).re),
            z_poles: poles.iter().map(|p| (p * t).exp()).collect(),
            coeffs,
        }
    }

    /// `P_zoh(e^{jωT})` (no residual delay).
    pub fn zoh_response(&self, f_hz: f64) -> Complex64 {
        self.zoh_at(&ZohBasis::new(f_hz, self.t))
    }

    /// `P_zoh(e^{jωT})` at a frequency's precomputed basis (built with this
    /// model's sample period).
    pub fn zoh_at(&self, b: &ZohBasis) -> Complex64 {
        let mut sum = b.mass + self.c1 * b.inv_zm1 + self.c0;
        for (c, zp) in self.coeffs.iter().zip(&self.z_poles) {
            sum += c * b.zm1 / (b.z - zp);
        }
        sum * self.gain
    }

    /// The residual delay `τ − T` (s).
    pub fn residual_delay_s(&self) -> f64 {
        self.residual_delay_s
    }

    /// `P_zoh(e^{jωT}) · e^{−jω(τ−T)}`: what `remove_delay(plant_from_t(..), .., 1)`
    /// estimates.
    pub fn response(&self, f_hz: f64) -> Complex64 {
        self.zoh_response(f_hz) * residual_delay(f_hz, self.residual_delay_s)
    }
}

/// The paper's plant (Table I, the notes' reading, "literal" sign) as
/// [`ModelParams`]: a reference for tests and examples, never a starting
/// guess of the fit.
pub fn paper_model() -> ModelParams {
    ModelParams {
        gain_um_per_a_s2: 0.21e6,
        delay_s: 50e-6,
        low_pass_hz: vec![5500.0, 11000.0],
        modes: vec![
            ModalPair {
                kind: PairKind::Pole,
                freq_hz: 2250.0,
                zeta: 0.030,
            },
            ModalPair {
                kind: PairKind::RhpZero,
                freq_hz: 2350.0,
                zeta: 0.090,
            },
            ModalPair {
                kind: PairKind::Pole,
                freq_hz: 2750.0,
                zeta: 0.020,
            },
            ModalPair {
                kind: PairKind::Pole,
                freq_hz: 4500.0,
                zeta: 0.003,
            },
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use control::Settings;
    use control::analysis::DiscreteLoop;

    #[test]
    fn the_paper_model_is_the_configured_plant() {
        let s = Settings::paper();
        assert_eq!(paper_model().plant(), s.plant());
        let back = ModelParams::from_plant(&s.plant());
        for (a, b) in back.modes.iter().zip(&paper_model().modes) {
            assert_eq!(a.kind, b.kind);
            assert!((a.freq_hz - b.freq_hz).abs() < 1e-9 && a.zeta == b.zeta);
        }
    }

    /// Golden: the closed form against `DiscreteLoop::plant_response`
    /// (`Plant::zoh` by matrix exponential, then `StateSpace::eval`), on the
    /// paper's plant (both zero signs) and a moved one, 10 Hz to Nyquist.
    #[test]
    fn the_closed_form_zoh_is_the_discrete_loops_plant_response() {
        let s = Settings::paper();
        let c60 = s.discrete_controllers().unwrap().c_60;
        let t = s.sample_period_s();
        let mut moved = paper_model();
        for m in &mut moved.modes {
            m.freq_hz *= 1.17;
        }
        moved.low_pass_hz = vec![4000.0, 9000.0];
        let mut lhp = paper_model();
        lhp.modes[1].kind = PairKind::LhpZero;
        for params in [paper_model(), lhp, moved] {
            let sampled = DiscreteLoop::new(&c60, &params.plant());
            let fast = ZohModel::new(&params, t);
            let mut worst = 0.0f64;
            for i in 0..400 {
                let f = 10.0 * (999.0f64).powf(f64::from(i) / 399.0);
                let want = sampled.plant_response(f);
                let got = fast.zoh_response(f);
                worst = worst.max((got - want).norm() / want.norm());
            }
            assert!(worst < 1e-9, "{worst:e}");
            // With the residual delay, the exact path agrees too.
            let f = [300.0, 2250.0, 4500.0, 4987.0];
            let exact = params.response_exact(&f, t);
            for (fi, e) in f.iter().zip(exact) {
                let got = fast.response(*fi);
                assert!((got - e).norm() / e.norm() < 1e-9, "{fi} Hz {got} {e}");
            }
        }
    }

    #[test]
    fn the_zoh_differs_from_the_continuous_plant_by_about_a_decibel_at_5_khz() {
        // Why the fit must use the ZOH model: P_zoh vs P(s) (delay removed
        // both ways as the measurement does).
        let s = Settings::paper();
        let t = s.sample_period_s();
        let plant = s.plant();
        let fast = ZohModel::new(&paper_model(), t);
        let f = 5000.0;
        let cont = plant.rational_response(f) * residual_delay(f, 0.5 * t);
        let ratio = fast.zoh_response(f) / cont;
        let db = 20.0 * ratio.norm().log10();
        assert!(db.abs() > 0.5, "{db} dB");
    }
}
