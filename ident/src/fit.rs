//! The model fit: eq. (1)-(2) on the ZOH plant, weighted least squares.
//!
//! # What is fitted
//!
//! The residual of line k is `e_k = ln(M(f_k)/P̂_k)` (its real part the
//! log-magnitude error, its imaginary part the phase error in rad), divided
//! by the line's ε_P: magnitude and phase have the same relative standard
//! error, so both components weigh 1/ε_P². `M` is the candidate plant as
//! the measurement sees it: `P_zoh(e^{jωT}) · e^{−jω(τ−T)}`
//! ([`crate::model::ZohModel`], the closed form of `Plant::zoh(T)` then
//! `StateSpace::eval`). A continuous model would not do: the ZOH alone is
//! worth about 1 dB and its aliasing some degrees at 5 kHz.
//!
//! Parameters (unconstrained, so the optimiser cannot leave the domain):
//! `ln G_p`; `τ/T` (the delay in samples); `ln s`, one scale on the
//! configured low-pass corners (their ratio kept, see below); and per mode
//! `ln f_i` and `u_i` with `ζ_i = 10⁻⁴ + (0.95 − 10⁻⁴)·sigmoid(u_i)` (ζ in
//! (10⁻⁴, 0.95): a mode stays a resonant pair, and no sharper than any
//! line spacing could show). Whether a mode is a pole pair, an LHP or an RHP zero
//! pair is the structure, decided by search (below), not a parameter.
//!
//! # Identifiability of the delay and the low-passes
//!
//! Below 5 kHz a first-order low-pass at f_j is, in phase, a delay of
//! `1/(2π f_j)` (29 µs at 5.5 kHz, 14 µs at 11 kHz) plus a term in f³,
//! and in magnitude a roll-off in f² (−2.6 and −0.8 dB at 5 kHz). The
//! delay and two free corners are therefore nearly collinear; a single
//! effective low-pass would fit the magnitude but put 11 µs of the
//! low-passes' phase into the delay (22 % of it). What is fitted
//! ([`LowPassFit`], default `ScaledWithPrior`): the delay, and one scale
//! `s` on both corners (f_j = s · f_j,configured: the sensor's and the
//! amplifier's bandwidths are component data, their ratio is kept), with a
//! weak log-normal prior `ln s ~ N(0, 0.2²)` that only matters where the
//! data cannot tell. The report gives the correlation of τ and s.
//!
//! # Starting guess, from the data only
//!
//! * G_p from |P̂|ω² on the lowest lines (divided by the default low-pass
//!   magnitude), the delay from their phase beyond the mass line's −180°,
//!   the ZOH's half sample and the default low-passes;
//! * every peak of |P̂|ω² ([`crate::features`]) a pole pair, placed by a
//!   grid search of (f, ζ) between the peak's neighbouring lines with the
//!   rest of the model in place (strongest peak first), then all refined
//!   together;
//! * then forward selection: candidate zero pairs at every dip and at the
//!   line the current model overestimates most, a pole pair where it
//!   underestimates most; each candidate is placed by a grid search and
//!   refined, for a zero pair on both sides (LHP and RHP); the best is
//!   kept if it lowers χ² by at least `candidate_acceptance` times the
//!   residual variance, and the search repeats. A dip that is only the
//!   valley between two resonances brings nothing and is left out.
//! * Finally every zero pair's side is tested again on the final model
//!   (both refitted, the lower χ² kept; [`ZeroSignTest`]).
//!
//! The low-pass corners start at the configured ones (the documented
//! default: component data), never at Table I's modes.
//!
//! # Confidence intervals
//!
//! From the Jacobian J of the weighted residuals at the optimum:
//! `cov θ = s² (JᵀJ)⁻¹` with `s² = χ²/(m − n)` (the residual scale: if the
//! ε_P are right s ≈ 1), mapped to the physical parameters by the delta
//! method; the 95 % intervals are `θ ± 1.96σ` mapped back (asymmetric for
//! the log-parametrised ones).

use crate::IdentError;
use crate::config::{FitConfig, LowPassFit};
use crate::estimate::LinePoint;
use crate::features::{Feature, FeatureKind, Sample, find_features};
use crate::lm;
use crate::model::{ModalPair, ModelParams, PairKind, ZohBasis, ZohModel};
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::TAU;

/// ζ's upper bound in the parametrisation.
const ZETA_MAX: f64 = 0.95;
/// ζ's lower bound: Q = 5000, beyond anything 1 Hz bins resolve at 5 kHz;
/// a refit that runs into it is refused (an unresolved mode, or one that
/// only fits one line).
const ZETA_MIN: f64 = 1e-4;
/// Iterations of a candidate's trial refinement.
const TRIAL_ITERATIONS: usize = 40;
/// z of the two-sided 95 % interval.
const Z95: f64 = 1.959_964;

/// The measured lines the fit uses, sorted by frequency.
#[derive(Clone, Debug, PartialEq)]
pub struct FitData {
    /// Frequencies (Hz).
    pub f_hz: Vec<f64>,
    /// P̂.
    pub p_hat: Vec<Complex64>,
    /// ε_P.
    pub rel_sigma: Vec<f64>,
}

impl FitData {
    /// From measured lines (any passes; lines on the same frequency are
    /// kept as separate measurements).
    pub fn from_points(points: &[LinePoint]) -> Self {
        let mut sorted: Vec<&LinePoint> = points
            .iter()
            .filter(|p| p.p_hat.is_finite() && p.p_rel_sigma.is_finite() && p.p_rel_sigma > 0.0)
            .collect();
        sorted.sort_by(|a, b| a.f_hz.total_cmp(&b.f_hz));
        Self {
            f_hz: sorted.iter().map(|p| p.f_hz).collect(),
            p_hat: sorted.iter().map(|p| p.p_hat).collect(),
            rel_sigma: sorted.iter().map(|p| p.p_rel_sigma).collect(),
        }
    }

    /// Number of lines.
    pub fn len(&self) -> usize {
        self.f_hz.len()
    }

    /// No lines.
    pub fn is_empty(&self) -> bool {
        self.f_hz.is_empty()
    }

    /// One sample per distinct frequency (repeated measurements averaged
    /// with inverse-variance weights), for the feature search.
    fn merged(&self) -> Vec<(f64, Complex64, f64)> {
        let mut out: Vec<(f64, Complex64, f64)> = Vec::new();
        let mut acc: Option<(f64, Complex64, f64)> = None; // f, Σ w p, Σ w
        for k in 0..self.len() {
            let w = self.rel_sigma[k].powi(-2);
            match &mut acc {
                Some((f, sp, sw)) if *f == self.f_hz[k] => {
                    *sp += self.p_hat[k] * w;
                    *sw += w;
                }
                _ => {
                    if let Some((f, sp, sw)) = acc.take() {
                        out.push((f, sp / sw, sw.powf(-0.5)));
                    }
                    acc = Some((self.f_hz[k], self.p_hat[k] * w, w));
                }
            }
        }
        if let Some((f, sp, sw)) = acc {
            out.push((f, sp / sw, sw.powf(-0.5)));
        }
        out
    }
}

/// Wraps an angle to (−π, π].
fn wrap(x: f64) -> f64 {
    if x > -std::f64::consts::PI && x <= std::f64::consts::PI {
        return x;
    }
    let w = (x + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + TAU
    } else {
        w
    }
}

/// The data with what the residuals need of each line precomputed.
struct Prepared<'a> {
    data: &'a FitData,
    basis: Vec<ZohBasis>,
    inv_p: Vec<Complex64>,
    omega: Vec<f64>,
}

impl<'a> Prepared<'a> {
    fn new(data: &'a FitData, sample_period_s: f64) -> Self {
        Self {
            data,
            basis: data
                .f_hz
                .iter()
                .map(|&f| ZohBasis::new(f, sample_period_s))
                .collect(),
            inv_p: data.p_hat.iter().map(|p| p.inv()).collect(),
            omega: data.f_hz.iter().map(|f| TAU * f).collect(),
        }
    }
}

/// The parametrisation of one model structure.
#[derive(Clone, Debug, PartialEq)]
struct Layout {
    kinds: Vec<PairKind>,
    low_pass: LowPassFit,
    base_low_pass_hz: Vec<f64>,
    prior_sigma: f64,
    sample_period_s: f64,
}

/// u of ζ = ζ_min + (ζ_max − ζ_min)·sigmoid(u).
fn logit_zeta(zeta: f64) -> f64 {
    let x = ((zeta - ZETA_MIN) / (ZETA_MAX - ZETA_MIN)).clamp(1e-12, 1.0 - 1e-12);
    (x / (1.0 - x)).ln()
}

fn zeta_of(u: f64) -> f64 {
    ZETA_MIN + (ZETA_MAX - ZETA_MIN) / (1.0 + (-u).exp())
}

/// dζ/du.
fn dzeta_du(u: f64) -> f64 {
    let x = 1.0 / (1.0 + (-u).exp());
    (ZETA_MAX - ZETA_MIN) * x * (1.0 - x)
}

impl Layout {
    fn scaled(&self) -> bool {
        self.low_pass != LowPassFit::Fixed && !self.base_low_pass_hz.is_empty()
    }

    fn first_mode(&self) -> usize {
        if self.scaled() { 3 } else { 2 }
    }

    fn len(&self) -> usize {
        self.first_mode() + 2 * self.kinds.len()
    }

    fn params(&self, theta: &DVector<f64>) -> ModelParams {
        let scale = if self.scaled() { theta[2].exp() } else { 1.0 };
        let m0 = self.first_mode();
        ModelParams {
            gain_um_per_a_s2: theta[0].exp(),
            delay_s: theta[1] * self.sample_period_s,
            low_pass_hz: self.base_low_pass_hz.iter().map(|f| f * scale).collect(),
            modes: self
                .kinds
                .iter()
                .enumerate()
                .map(|(i, &kind)| ModalPair {
                    kind,
                    freq_hz: theta[m0 + 2 * i].exp(),
                    zeta: zeta_of(theta[m0 + 2 * i + 1]),
                })
                .collect(),
        }
    }

    /// θ of `params`, whose modes must have this layout's kinds (in order)
    /// and whose low-passes are a common scale of the base ones.
    fn theta(&self, params: &ModelParams) -> DVector<f64> {
        let mut v = vec![
            params.gain_um_per_a_s2.ln(),
            params.delay_s / self.sample_period_s,
        ];
        if self.scaled() {
            let s = params
                .low_pass_hz
                .first()
                .zip(self.base_low_pass_hz.first())
                .map(|(a, b)| a / b)
                .unwrap_or(1.0);
            v.push(s.ln());
        }
        for m in &params.modes {
            v.push(m.freq_hz.ln());
            v.push(logit_zeta(m.zeta));
        }
        DVector::from_vec(v)
    }

    fn residuals(&self, theta: &DVector<f64>, data: &Prepared<'_>) -> Option<DVector<f64>> {
        let params = self.params(theta);
        if params
            .modes
            .iter()
            .any(|m| !(m.freq_hz.is_finite() && m.zeta > 0.0))
        {
            return None;
        }
        let model = ZohModel::new(&params, self.sample_period_s);
        let tau = model.residual_delay_s();
        let prior = self.low_pass == LowPassFit::ScaledWithPrior && self.scaled();
        let n = data.basis.len();
        let m = 2 * n + usize::from(prior);
        let mut r = DVector::zeros(m);
        for k in 0..n {
            // ln(M/P̂) with M = P_zoh e^{−jωτ'}: the delay enters the phase
            // directly, wrapped with it to (−π, π].
            let e = (model.zoh_at(&data.basis[k]) * data.inv_p[k]).ln();
            let s = data.data.rel_sigma[k];
            r[2 * k] = e.re / s;
            r[2 * k + 1] = wrap(e.im - data.omega[k] * tau) / s;
        }
        if prior {
            r[m - 1] = theta[2] / self.prior_sigma;
        }
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn chi2(&self, theta: &DVector<f64>, data: &Prepared<'_>) -> f64 {
        self.residuals(theta, data)
            .map_or(f64::INFINITY, |r| r.norm_squared())
    }

    fn with_mode(&self, kind: PairKind) -> Self {
        let mut next = self.clone();
        next.kinds.push(kind);
        next
    }
}

/// One estimated parameter.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Estimate {
    /// The value.
    pub value: f64,
    /// Its standard error (delta method).
    pub std: f64,
    /// The 95 % confidence interval.
    pub ci95: [f64; 2],
}

/// A fitted mode pair.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FittedMode {
    /// Pole pair, LHP or RHP zero pair.
    pub kind: PairKind,
    /// |ω|/2π (Hz).
    pub freq_hz: Estimate,
    /// ζ.
    pub zeta: Estimate,
    /// Measured lines within ±ζf of the frequency.
    pub lines_within_half_power: usize,
}

/// Both sides of a zero pair, refitted on the final model.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ZeroSignTest {
    /// The zero pair's frequency (Hz) in the kept model.
    pub freq_hz: f64,
    /// χ² with the pair in the left half-plane.
    pub chi2_lhp: f64,
    /// χ² with the pair in the right half-plane.
    pub chi2_rhp: f64,
    /// The side kept (the lower χ²).
    pub kept: PairKind,
}

/// A candidate mode the forward selection tried.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CandidateTrial {
    /// What was tried.
    pub kind: PairKind,
    /// Where it ended after the refit (Hz).
    pub freq_hz: f64,
    /// Decrease of χ² it brought (in units of the residual variance).
    pub improvement: f64,
    /// Kept.
    pub accepted: bool,
}

/// The fitted model's deviation from the measured P̂.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Deviation {
    /// Lines compared.
    pub lines: usize,
    /// max |20 log10 |M/P̂|| (dB).
    pub max_db: f64,
    /// Where (Hz).
    pub max_db_at_hz: f64,
    /// max |∠(M/P̂)| (degrees).
    pub max_deg: f64,
    /// Where (Hz).
    pub max_deg_at_hz: f64,
    /// max |e_k|/ε_P over both components: the worst line in units of its
    /// own noise.
    pub max_sigmas: f64,
}

impl Deviation {
    /// The deviation of `model` from the lines of `data` in `band_hz`,
    /// the model evaluated the reference way (`Plant::zoh` then `eval`).
    pub fn of(
        model: &ModelParams,
        data: &FitData,
        band_hz: [f64; 2],
        sample_period_s: f64,
    ) -> Self {
        let idx: Vec<usize> = (0..data.len())
            .filter(|&k| data.f_hz[k] >= band_hz[0] - 1e-9 && data.f_hz[k] <= band_hz[1] + 1e-9)
            .collect();
        let f: Vec<f64> = idx.iter().map(|&k| data.f_hz[k]).collect();
        let m = model.response_exact(&f, sample_period_s);
        let mut out = Self {
            lines: idx.len(),
            max_db: 0.0,
            max_db_at_hz: f64::NAN,
            max_deg: 0.0,
            max_deg_at_hz: f64::NAN,
            max_sigmas: 0.0,
        };
        for (i, &k) in idx.iter().enumerate() {
            let e = (m[i] / data.p_hat[k]).ln();
            let db = e.re * 20.0 / std::f64::consts::LN_10;
            let deg = e.im.to_degrees();
            if db.abs() > out.max_db {
                out.max_db = db.abs();
                out.max_db_at_hz = f[i];
            }
            if deg.abs() > out.max_deg {
                out.max_deg = deg.abs();
                out.max_deg_at_hz = f[i];
            }
            out.max_sigmas = out
                .max_sigmas
                .max(e.re.abs().max(e.im.abs()) / data.rel_sigma[k]);
        }
        out
    }
}

/// The result of a fit.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FitReport {
    /// The fitted parameters (modes in increasing frequency).
    pub model: ModelParams,
    /// G_p (µm/(A s²)).
    pub gain_um_per_a_s2: Estimate,
    /// τ (s).
    pub delay_s: Estimate,
    /// The low-pass corners (Hz); `std` 0 where fixed.
    pub low_pass_hz: Vec<Estimate>,
    /// The modes in increasing frequency.
    pub modes: Vec<FittedMode>,
    /// How the low-passes were treated.
    pub low_pass_fit: LowPassFit,
    /// Correlation of τ with the low-pass scale (None if fixed).
    pub delay_low_pass_correlation: Option<f64>,
    /// Weighted cost at the optimum.
    pub chi2: f64,
    /// Residual degrees of freedom m − n.
    pub dof: usize,
    /// `√(χ²/dof)`: 1 if the lines' ε_P describe the scatter.
    pub residual_scale: f64,
    /// Lines fitted.
    pub lines: usize,
    /// Levenberg–Marquardt iterations of the final refinement.
    pub iterations: usize,
    /// The deviation from the fitted lines over the band.
    pub deviation: Deviation,
    /// Every zero pair's side test.
    pub zero_sign_tests: Vec<ZeroSignTest>,
    /// The forward selection's trials.
    pub candidates: Vec<CandidateTrial>,
}

impl FitReport {
    /// The fitted plant (the mass line G_p/s², no suspension).
    pub fn plant(&self) -> control::Plant {
        self.model.plant()
    }
}

/// A structure with its optimum.
#[derive(Clone, Debug)]
struct Solution {
    layout: Layout,
    theta: DVector<f64>,
    chi2: f64,
    iterations: usize,
}

/// Everything the search needs.
struct Fitter<'a> {
    data: &'a FitData,
    prepared: Prepared<'a>,
    config: &'a FitConfig,
    sample_period_s: f64,
    default_low_pass_hz: &'a [f64],
    f_range: (f64, f64),
}

impl Fitter<'_> {
    /// Levenberg–Marquardt from `theta`, at most `iterations`; the result
    /// and whether it is a valid structure of the data.
    fn optimise(
        &self,
        layout: Layout,
        theta: DVector<f64>,
        iterations: usize,
    ) -> Option<(Solution, bool)> {
        let data = &self.prepared;
        let res = |t: &DVector<f64>| layout.residuals(t, data);
        let out = lm::minimise(&res, theta, iterations)?;
        let valid = self.valid(&layout.params(&out.theta));
        Some((
            Solution {
                layout,
                theta: out.theta,
                chi2: out.chi2,
                iterations: out.iterations,
            },
            valid,
        ))
    }

    /// A mode that left the measured range, lost its resonance or ran into
    /// the sharpness bound is no mode of this data; nor are two pairs on
    /// top of each other (a pole cancelling a zero, or a mode split in two
    /// to fit one line).
    fn valid(&self, params: &ModelParams) -> bool {
        let (lo, hi) = self.f_range;
        if params.modes.iter().any(|m| {
            m.zeta > 0.8 || m.zeta < 1.5 * ZETA_MIN || m.freq_hz < 0.8 * lo || m.freq_hz > 1.25 * hi
        }) {
            return false;
        }
        for (i, a) in params.modes.iter().enumerate() {
            for b in &params.modes[i + 1..] {
                let hw = (a.zeta * a.freq_hz).min(b.zeta * b.freq_hz);
                if (a.freq_hz - b.freq_hz).abs() < 0.25 * hw {
                    return false;
                }
            }
        }
        true
    }

    /// A full refinement; `None` unless valid.
    fn refine(&self, layout: Layout, theta: DVector<f64>) -> Option<Solution> {
        self.optimise(layout, theta, self.config.max_iterations)
            .and_then(|(s, valid)| valid.then_some(s))
    }

    fn dof(&self, layout: &Layout) -> usize {
        (2 * self.data.len()).saturating_sub(layout.len()).max(1)
    }

    /// The background: gain and delay from the lowest lines.
    fn background(&self) -> (Layout, DVector<f64>) {
        let layout = Layout {
            kinds: Vec::new(),
            low_pass: self.config.low_pass,
            base_low_pass_hz: self.default_low_pass_hz.to_vec(),
            prior_sigma: self.config.low_pass_prior_sigma,
            sample_period_s: self.sample_period_s,
        };
        let d = self.data;
        let t = self.sample_period_s;
        let lp = |f: f64| -> Complex64 {
            self.default_low_pass_hz
                .iter()
                .map(|&fc| 1.0 / Complex64::new(1.0, f / fc))
                .product()
        };
        let low = d.len().clamp(1, 5);
        let (mut sg, mut sw, mut num, mut den) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..low {
            let f = d.f_hz[k];
            let w = TAU * f;
            let weight = d.rel_sigma[k].powi(-2);
            sg += weight * (d.p_hat[k].norm() * w * w / lp(f).norm()).ln();
            sw += weight;
            // Phase beyond −180°, the ZOH's half sample and the low-passes:
            // −ω (τ − T).
            let rest = -d.p_hat[k] * Complex64::from_polar(1.0, 0.5 * w * t) / lp(f);
            num += weight * w * rest.arg();
            den += weight * w * w;
        }
        let gain = (sg / sw).exp();
        let residual_delay = -num / den;
        let params = ModelParams {
            gain_um_per_a_s2: gain,
            delay_s: t + residual_delay,
            low_pass_hz: self.default_low_pass_hz.to_vec(),
            modes: Vec::new(),
        };
        let theta = layout.theta(&params);
        (layout, theta)
    }

    /// Grid search of a new mode of `kind` over `bracket` with the rest of
    /// `(layout, theta)` in place; returns the extended layout and θ.
    fn place(
        &self,
        layout: &Layout,
        theta: &DVector<f64>,
        kind: PairKind,
        bracket: (f64, f64),
        zeta_hint: Option<f64>,
    ) -> (Layout, DVector<f64>) {
        let next = layout.with_mode(kind);
        let mut zetas: Vec<f64> = match kind {
            PairKind::Pole => vec![0.001, 0.002, 0.004, 0.008, 0.016, 0.032, 0.064, 0.128],
            _ => vec![0.01, 0.02, 0.04, 0.08, 0.16, 0.32],
        };
        if let Some(z) = zeta_hint.filter(|z| z.is_finite() && *z > 0.0 && *z < 0.8) {
            zetas.push(z);
        }
        let (a, b) = (bracket.0.max(1.0), bracket.1.max(bracket.0 + 1.0));
        // The current model's complex log residuals ln(M/P̂) per line; a new
        // pair multiplies M by its continuous factor, which for the search
        // stands in for the exact ZOH of the extended model (the refit that
        // follows is exact): ~100 flops per line instead of a new closed
        // form per grid point.
        let d = &self.prepared;
        let Some(base) = self.complex_residuals(layout, theta) else {
            let mut candidate = theta.clone().resize_vertically(theta.len() + 2, 0.0);
            let n = candidate.len();
            candidate[n - 2] = (a * b).sqrt().ln();
            candidate[n - 1] = logit_zeta(zetas[0]);
            return (next, candidate);
        };
        let weights: Vec<f64> = d.data.rel_sigma.iter().map(|s| s.powi(-2)).collect();
        let sign = if kind == PairKind::Pole { -1.0 } else { 1.0 };
        let cost = |f: f64, z: f64| -> f64 {
            let w0 = TAU * f;
            let zeta_w = match kind {
                PairKind::RhpZero => -2.0 * z * w0,
                _ => 2.0 * z * w0,
            };
            let mut c = 0.0;
            for k in 0..base.len() {
                let w = d.omega[k];
                // ln of (s² + 2ζω₀s + ω₀²)/ω₀² at s = jω.
                let q = Complex64::new(1.0 - (w / w0).powi(2), zeta_w * w / (w0 * w0)).ln();
                let e = base[k] + q * sign;
                c += weights[k] * (e.re * e.re + wrap(e.im).powi(2));
            }
            c
        };
        let mut best = (f64::INFINITY, a, zetas[0]);
        let try_point = |f: f64, z: f64, best: &mut (f64, f64, f64)| {
            let c = cost(f, z);
            if c < best.0 {
                *best = (c, f, z);
            }
        };
        // Coarse: for each ζ of the grid, log steps of half its half-width
        // (ζ/2 relative, at least 0.1 %, at most 600 across the bracket);
        // fine: 16 steps between the coarse neighbours of the best, ζ within
        // a factor 2 of the best.
        let span = (b / a).ln();
        let mut best_step = 1e-3;
        for &z in &zetas {
            let step = (0.5 * z).max(1e-3).max(span / 600.0);
            let steps = (span / step).ceil().max(8.0) as usize;
            for i in 0..=steps {
                let f = a * (span * i as f64 / steps as f64).exp();
                let before = best.0;
                try_point(f, z, &mut best);
                if best.0 < before {
                    best_step = span / steps as f64;
                }
            }
        }
        let (f0, z0) = (best.1, best.2);
        const FINE: usize = 16;
        for i in 0..=FINE {
            let f = f0 * (best_step * (2.0 * i as f64 / FINE as f64 - 1.0)).exp();
            for k in -2..=2 {
                try_point(f, z0 * 2f64.powf(0.5 * f64::from(k)), &mut best);
            }
        }
        let mut candidate = theta.clone().resize_vertically(theta.len() + 2, 0.0);
        let n = candidate.len();
        candidate[n - 2] = best.1.ln();
        candidate[n - 1] = logit_zeta(best.2);
        (next, candidate)
    }

    /// `ln(M/P̂)` per line (no weights), the phase wrapped.
    fn complex_residuals(&self, layout: &Layout, theta: &DVector<f64>) -> Option<Vec<Complex64>> {
        let r = layout.residuals(theta, &self.prepared)?;
        let s = &self.data.rel_sigma;
        Some(
            (0..self.data.len())
                .map(|k| Complex64::new(r[2 * k] * s[k], r[2 * k + 1] * s[k]))
                .collect(),
        )
    }

    /// A structure's starting point: the background, the given pairs at
    /// their features' frequencies (ζ from the width or the height), then
    /// each pair placed again by grid search over its feature's bracket
    /// with all the others in place (two sweeps), then refined.
    fn start_structure(&self, pairs: &[(PairKind, &Feature)]) -> Option<(Solution, bool)> {
        let (background, theta0) = self.background();
        let mut layout = background.clone();
        let mut theta = theta0;
        for &(kind, feature) in pairs {
            layout = layout.with_mode(kind);
            let zeta = feature
                .zeta_from_width
                .unwrap_or(feature.zeta_from_height)
                .clamp(2e-4, 0.5);
            let n = theta.len();
            theta = theta.resize_vertically(n + 2, 0.0);
            theta[n] = feature.f_hz.ln();
            theta[n + 1] = logit_zeta(zeta);
        }
        let m0 = layout.first_mode();
        for _sweep in 0..2 {
            for (i, &(kind, feature)) in pairs.iter().enumerate() {
                let mut without = layout.clone();
                without.kinds.remove(i);
                let rest = theta.clone().remove_rows(m0 + 2 * i, 2);
                let (_, t) = self.place(&without, &rest, kind, feature.bracket_hz, None);
                // Back into position i.
                let n = t.len();
                let (f, u) = (t[n - 2], t[n - 1]);
                let mut back = t.remove_rows(n - 2, 2).insert_rows(m0 + 2 * i, 2, 0.0);
                back[m0 + 2 * i] = f;
                back[m0 + 2 * i + 1] = u;
                if layout.chi2(&back, &self.prepared) < layout.chi2(&theta, &self.prepared) {
                    theta = back;
                }
            }
        }
        self.optimise(layout, theta, self.config.max_iterations)
    }

    /// The starting model from the data: a pole pair at every peak, and at
    /// each of the (at most three most prominent) dips no pair, an LHP or
    /// an RHP zero pair: every combination is started and refined; the best
    /// valid one wins, each zero pair having to pay for itself by
    /// `candidate_acceptance` times the residual variance (a dip that is
    /// only the valley between two resonances does not).
    fn start(&self, features: &[Feature]) -> Option<Solution> {
        let peaks: Vec<&Feature> = features
            .iter()
            .filter(|x| x.kind == FeatureKind::Peak)
            .collect();
        let dips: Vec<&Feature> = features
            .iter()
            .filter(|x| x.kind == FeatureKind::Dip)
            .take(3)
            .collect();
        let mut tried: Vec<(Solution, usize)> = Vec::new();
        let mut fallback: Option<Solution> = None;
        for code in 0..3usize.pow(dips.len() as u32) {
            let mut pairs: Vec<(PairKind, &Feature)> =
                peaks.iter().map(|&p| (PairKind::Pole, p)).collect();
            let mut c = code;
            let mut zeros = 0;
            for &dip in &dips {
                match c % 3 {
                    1 => pairs.push((PairKind::LhpZero, dip)),
                    2 => pairs.push((PairKind::RhpZero, dip)),
                    _ => {}
                }
                zeros += usize::from(c % 3 != 0);
                c /= 3;
            }
            let Some((sol, valid)) = self.start_structure(&pairs) else {
                continue;
            };
            if valid {
                tried.push((sol, zeros));
            } else if fallback.as_ref().is_none_or(|f| sol.chi2 < f.chi2) {
                fallback = Some(sol);
            }
        }
        let best_chi2 = tried.iter().map(|t| t.0.chi2).fold(f64::INFINITY, f64::min);
        let Some(first) = tried.first() else {
            return fallback;
        };
        let variance = (best_chi2 / self.dof(&first.0.layout) as f64).max(1.0);
        let penalised = |t: &(Solution, usize)| {
            t.0.chi2 / variance + self.config.candidate_acceptance * t.1 as f64
        };
        tried
            .into_iter()
            .min_by(|a, b| penalised(a).total_cmp(&penalised(b)))
            .map(|t| t.0)
    }

    /// Zero and pole candidates for the forward selection: every dip, and
    /// the lines the model misses most either way.
    fn candidates(&self, current: &Solution, features: &[Feature]) -> Vec<(PairKind, (f64, f64))> {
        let mut out: Vec<(PairKind, (f64, f64))> = Vec::new();
        for dip in features.iter().filter(|x| x.kind == FeatureKind::Dip) {
            let (a, b) = dip.bracket_hz;
            out.push((PairKind::LhpZero, (a * 0.95, b * 1.05)));
        }
        if let Some(r) = current.layout.residuals(&current.theta, &self.prepared) {
            let d = self.data;
            let mag = |k: usize| r[2 * k];
            let n = d.len();
            let bracket = |k: usize| {
                (
                    d.f_hz[k.saturating_sub(2)] * 0.98,
                    d.f_hz[(k + 2).min(n - 1)] * 1.02,
                )
            };
            if let Some(k) = (0..n).max_by(|&a, &b| mag(a).total_cmp(&mag(b))) {
                // Model above the data: a zero pair is missing there.
                out.push((PairKind::LhpZero, bracket(k)));
            }
            if let Some(k) = (0..n).min_by(|&a, &b| mag(a).total_cmp(&mag(b))) {
                out.push((PairKind::Pole, bracket(k)));
            }
        }
        // Overlapping brackets of one kind are one candidate.
        out.sort_by(|a, b| {
            (a.0 == PairKind::Pole)
                .cmp(&(b.0 == PairKind::Pole))
                .then(a.1.0.total_cmp(&b.1.0))
        });
        let mut merged: Vec<(PairKind, (f64, f64))> = Vec::new();
        for c in out {
            match merged.last_mut() {
                Some(last) if last.0 == c.0 && c.1.0 <= last.1.1 => last.1.1 = last.1.1.max(c.1.1),
                _ => merged.push(c),
            }
        }
        merged
    }

    /// Forward selection from `current`.
    fn select(
        &self,
        mut current: Solution,
        features: &[Feature],
        trials: &mut Vec<CandidateTrial>,
    ) -> Solution {
        for _round in 0..4 {
            let mut best: Option<(f64, Solution)> = None;
            let mut tried: Vec<CandidateTrial> = Vec::new();
            for (kind, bracket) in self.candidates(&current, features) {
                let sides: &[PairKind] = if kind == PairKind::Pole {
                    &[PairKind::Pole]
                } else {
                    &[PairKind::LhpZero, PairKind::RhpZero]
                };
                for &side in sides {
                    let (layout, theta) =
                        self.place(&current.layout, &current.theta, side, bracket, None);
                    // A short refinement decides; the kept one is refined
                    // fully below.
                    let Some((sol, true)) = self.optimise(layout, theta, TRIAL_ITERATIONS) else {
                        continue;
                    };
                    let variance = (sol.chi2 / self.dof(&sol.layout) as f64).max(1.0);
                    let improvement = (current.chi2 - sol.chi2) / variance;
                    let params = sol.layout.params(&sol.theta);
                    tried.push(CandidateTrial {
                        kind: side,
                        freq_hz: params.modes.last().map_or(f64::NAN, |m| m.freq_hz),
                        improvement,
                        accepted: false,
                    });
                    if best.as_ref().is_none_or(|b| improvement > b.0) {
                        best = Some((improvement, sol));
                    }
                }
            }
            match best {
                Some((improvement, trial)) if improvement >= self.config.candidate_acceptance => {
                    let sol = self
                        .refine(trial.layout.clone(), trial.theta.clone())
                        .unwrap_or(trial);
                    let kept = sol
                        .layout
                        .params(&sol.theta)
                        .modes
                        .last()
                        .map(|m| m.freq_hz);
                    for t in &mut tried {
                        t.accepted = Some(t.freq_hz) == kept && t.improvement == improvement;
                    }
                    trials.extend(tried);
                    current = sol;
                }
                _ => {
                    trials.extend(tried);
                    break;
                }
            }
        }
        current
    }

    /// The index of the zero pair of `solution` nearest `f_hz`.
    fn zero_near(solution: &Solution, f_hz: f64) -> Option<usize> {
        let m0 = solution.layout.first_mode();
        let freq = |j: usize| solution.theta[m0 + 2 * j].exp();
        (0..solution.layout.kinds.len())
            .filter(|&j| solution.layout.kinds[j].is_zero())
            .min_by(|&a, &b| (freq(a) - f_hz).abs().total_cmp(&(freq(b) - f_hz).abs()))
    }

    /// Every zero pair refitted on the other side (flipped in place, and
    /// placed afresh around its frequency; the better of the two); the
    /// lower χ² is kept.
    fn test_zero_sides(&self, mut current: Solution) -> (Solution, Vec<ZeroSignTest>) {
        let m0 = current.layout.first_mode();
        let zeros: Vec<f64> = (0..current.layout.kinds.len())
            .filter(|&i| current.layout.kinds[i].is_zero())
            .map(|i| current.theta[m0 + 2 * i].exp())
            .collect();
        let mut tests = Vec::new();
        for f in zeros {
            let Some(i) = Self::zero_near(&current, f) else {
                continue;
            };
            let kind = current.layout.kinds[i];
            let other = if kind == PairKind::LhpZero {
                PairKind::RhpZero
            } else {
                PairKind::LhpZero
            };
            let mut flipped_layout = current.layout.clone();
            flipped_layout.kinds[i] = other;
            let mut without = current.layout.clone();
            without.kinds.remove(i);
            let theta_without = current.theta.clone().remove_rows(m0 + 2 * i, 2);
            let (placed, placed_theta) =
                self.place(&without, &theta_without, other, (0.8 * f, 1.25 * f), None);
            let iterations = self.config.max_iterations;
            let flipped = [
                self.optimise(flipped_layout, current.theta.clone(), iterations),
                self.optimise(placed, placed_theta, iterations),
            ]
            .into_iter()
            .flatten()
            .min_by(|a, b| a.0.chi2.total_cmp(&b.0.chi2));
            let chi2_other = flipped.as_ref().map_or(f64::INFINITY, |s| s.0.chi2);
            let (chi2_lhp, chi2_rhp) = if kind == PairKind::LhpZero {
                (current.chi2, chi2_other)
            } else {
                (chi2_other, current.chi2)
            };
            if let Some((better, true)) = flipped.filter(|s| s.0.chi2 < current.chi2) {
                current = better;
            }
            let j = Self::zero_near(&current, f).unwrap_or(i);
            tests.push(ZeroSignTest {
                freq_hz: current.theta[m0 + 2 * j].exp(),
                chi2_lhp,
                chi2_rhp,
                kept: current.layout.kinds[j],
            });
        }
        (current, tests)
    }
}

/// Fits eq. (1)-(2) to `points`. `default_low_pass_hz`: the low-pass
/// corners to start from (and the prior's centre): the configured ones.
/// `start`: a model to start from instead of the data-driven guess (e.g.
/// the preliminary fit of the earlier passes); the data-driven guess is the
/// fallback if it cannot be refined. Either way the forward selection then
/// looks for modes the start lacks.
pub fn fit(
    points: &[LinePoint],
    sample_period_s: f64,
    default_low_pass_hz: &[f64],
    band_hz: [f64; 2],
    config: &FitConfig,
    start: Option<&ModelParams>,
) -> Result<FitReport, IdentError> {
    let data = FitData::from_points(points);
    if data.len() < 8 {
        return Err(IdentError::Fit(format!(
            "{} usable lines; at least 8 are needed",
            data.len()
        )));
    }
    let fitter = Fitter {
        data: &data,
        prepared: Prepared::new(&data, sample_period_s),
        config,
        sample_period_s,
        default_low_pass_hz,
        f_range: (data.f_hz[0], data.f_hz[data.len() - 1]),
    };
    let merged = data.merged();
    let samples: Vec<Sample> = merged
        .iter()
        .map(|&(f, p, s)| Sample {
            f_hz: f,
            magnitude: p.norm(),
            rel_sigma: s,
        })
        .collect();
    let features = find_features(
        &samples,
        config.min_prominence_db,
        config.min_prominence_sigmas,
    );
    let mut trials = Vec::new();
    let first = match start {
        // A given start (the preliminary fit of the earlier passes, itself
        // found in the data) is refined; the data-driven start is the
        // fallback.
        Some(p) => {
            let layout = Layout {
                kinds: p.modes.iter().map(|m| m.kind).collect(),
                low_pass: config.low_pass,
                base_low_pass_hz: default_low_pass_hz.to_vec(),
                prior_sigma: config.low_pass_prior_sigma,
                sample_period_s,
            };
            let theta = layout.theta(p);
            fitter.refine(layout, theta)
        }
        None => None,
    };
    let first = match first {
        Some(s) => Some(s),
        None => fitter.start(&features),
    };
    let best = first
        .map(|s| fitter.select(s, &features, &mut trials))
        .ok_or_else(|| IdentError::Fit("no structure could be fitted".into()))?;
    let (best, zero_sign_tests) = fitter.test_zero_sides(best);
    let report = report(&fitter, best, zero_sign_tests, trials, band_hz);
    Ok(report)
}

fn estimate_exp(theta: f64, sigma: f64) -> Estimate {
    let v = theta.exp();
    Estimate {
        value: v,
        std: v * sigma,
        ci95: [(theta - Z95 * sigma).exp(), (theta + Z95 * sigma).exp()],
    }
}

fn report(
    fitter: &Fitter<'_>,
    best: Solution,
    zero_sign_tests: Vec<ZeroSignTest>,
    candidates: Vec<CandidateTrial>,
    band_hz: [f64; 2],
) -> FitReport {
    let layout = &best.layout;
    let n = layout.len();
    let dof = fitter.dof(layout);
    let s2 = best.chi2 / dof as f64;
    // The Jacobian at the optimum (afresh: the search may end on a
    // solution that was not refined).
    let jacobian = {
        let data = &fitter.prepared;
        let res = |t: &DVector<f64>| layout.residuals(t, data);
        match res(&best.theta) {
            Some(r0) => lm::jacobian(&res, &best.theta, &r0),
            None => DMatrix::from_element(1, n, f64::NAN),
        }
    };
    let jtj = jacobian.transpose() * &jacobian;
    let cov = jtj
        .clone()
        .cholesky()
        .map(|c| c.inverse())
        .or_else(|| jtj.pseudo_inverse(1e-12).ok())
        .unwrap_or_else(|| DMatrix::from_element(n, n, f64::NAN))
        * s2;
    let sigma = |i: usize| cov[(i, i)].max(0.0).sqrt();
    let theta = &best.theta;
    let t = fitter.sample_period_s;
    let params = layout.params(theta);
    let delay = Estimate {
        value: theta[1] * t,
        std: sigma(1) * t,
        ci95: [
            (theta[1] - Z95 * sigma(1)) * t,
            (theta[1] + Z95 * sigma(1)) * t,
        ],
    };
    let (low_pass_hz, correlation) = if layout.scaled() {
        let e = estimate_exp(theta[2], sigma(2));
        (
            layout
                .base_low_pass_hz
                .iter()
                .map(|&b| Estimate {
                    value: b * e.value,
                    std: b * e.std,
                    ci95: [b * e.ci95[0], b * e.ci95[1]],
                })
                .collect(),
            Some(cov[(1, 2)] / (sigma(1) * sigma(2))),
        )
    } else {
        (
            layout
                .base_low_pass_hz
                .iter()
                .map(|&b| Estimate {
                    value: b,
                    std: 0.0,
                    ci95: [b, b],
                })
                .collect(),
            None,
        )
    };
    let m0 = layout.first_mode();
    let data = fitter.data;
    let mut modes: Vec<FittedMode> = layout
        .kinds
        .iter()
        .enumerate()
        .map(|(i, &kind)| {
            let (fi, zi) = (m0 + 2 * i, m0 + 2 * i + 1);
            let freq = estimate_exp(theta[fi], sigma(fi));
            let u = theta[zi];
            let z = zeta_of(u);
            let zeta = Estimate {
                value: z,
                std: dzeta_du(u) * sigma(zi),
                ci95: [zeta_of(u - Z95 * sigma(zi)), zeta_of(u + Z95 * sigma(zi))],
            };
            let hw = z * freq.value;
            let lines_within_half_power = data
                .f_hz
                .iter()
                .filter(|&&f| (f - freq.value).abs() <= hw)
                .count();
            FittedMode {
                kind,
                freq_hz: freq,
                zeta,
                lines_within_half_power,
            }
        })
        .collect();
    modes.sort_by(|a, b| a.freq_hz.value.total_cmp(&b.freq_hz.value));
    let mut model = params;
    model.modes.sort_by(|a, b| a.freq_hz.total_cmp(&b.freq_hz));
    let deviation = Deviation::of(&model, data, band_hz, t);
    FitReport {
        gain_um_per_a_s2: estimate_exp(theta[0], sigma(0)),
        delay_s: delay,
        low_pass_hz,
        modes,
        low_pass_fit: layout.low_pass,
        delay_low_pass_correlation: correlation,
        chi2: best.chi2,
        dof,
        residual_scale: s2.sqrt(),
        lines: data.len(),
        iterations: best.iterations,
        deviation,
        zero_sign_tests,
        candidates,
        model,
    }
}
