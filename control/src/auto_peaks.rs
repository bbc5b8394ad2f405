//! Peak filters designed from measured lines (issue 22, item 3): the rule of
//! Sec. IV-B to IV-D applied to lines found in the estimated disturbance
//! d̂, every candidate gated on its sampled loop, and the tracking error
//! each controller would leave predicted from d̂.
//!
//! For each line (frequency f_p, rms of d̂, own width, drift):
//!
//! * **Zeros** by [`zeros_by_rule`]: LHP up to `lhp_up_to_crossover_ratio ·
//!   f_c`, RHP above (Sec. IV-B; f_c the gain crossover of C_m's sampled
//!   loop, the loop the filters join). If the rule's choice fails the gate
//!   the other location is tried, as [`crate::peak_design`] does; a caller
//!   may force one ([`LineSpec::zeros`]), and then only that one is tried.
//! * **Height d_p** = the attenuation wanted ([`AutoPeakRules::attenuation`]).
//!   At ω_p the filter of eq. (11) has gain d_p and phase 0, so
//!   L_mp(jω_p) = d_p L_m(jω_p) and, where |L_m| ≫ 1, eq. (14) gives
//!   |δS(jω_p)| ≈ 1/d_p: "enhance the disturbance rejection … by about 20 dB,
//!   equalling a factor of 10, which is determined by the peak height d_p"
//!   (Sec. V-B). The exact |δS| at the line is reported
//!   ([`FilterDetail::delta_s_at_line_db`]).
//! * **Width ζ_p** from the line's width and drift. Near ω_p,
//!   |C_pf|² = (Δ² + ζ_p²ω_p²)/(Δ² + (ζ_p/d_p)²ω_p²) for a detuning Δ, so the
//!   gain stays within 3 dB of d_p for |Δ| ≤ ζ_p ω_p / √(d_p² − 2). The
//!   filter's −3 dB band must hold the line: half its own width plus its
//!   drift (how far the frequency may be off or wander), hence
//!   `ζ_p = max(ζ_min, √(d_p² − 2) · (width/2 + drift) / f_p)`, refused above
//!   ζ_max. A steady line (width and drift within the paper's filter's band:
//!   ±0.05 Hz at 100 Hz) gets ζ_min, Table III's 0.005.
//! * **Gate** ([`gate_sampled_loop`]): the candidate C_mp = C_m · Π C_pf,i
//!   (eq. (15)) is discretised and its sampled loop must be stable and meet
//!   the modulus margin, |S| peak and gain-margin limits.
//! * **Prediction**: the error's rms with a controller is
//!   `√(∫ |S(f)|² d̂_floor(f) df + Σ_i |S(f_i)|² rms_i²)` on the sampled
//!   loop, the broadband part of d̂ integrated on the analysis grid refined
//!   at every filter (d̂ interpolated linearly between the caller's points)
//!   and each line taken at its own frequency. The lines are taken apart
//!   because a Welch lobe (several Hz) is far wider than the notch a peak
//!   filter puts into S (a fraction of a Hz): integrating the lobe against
//!   that notch would hide most of the rejection.
//!
//! Several lines: the one whose residual |S_m(f_i)| rms_i is largest is
//! designed first, then each next on top of the filters kept so far. A line
//! whose filter fails the gate at both zero locations, needs a ζ_p above
//! ζ_max, or would not lower the predicted rms is refused with the reason
//! and left out; the others are kept. Every kept filter was gated together
//! with all kept before it, so the final controller passed the gate as a
//! whole (its figures are [`AutoPeakDesign::gate`]).

use crate::analysis::{DiscreteLoop, analysis_grid, loop_features};
use crate::blocks::{PeakZeros, peak_filter};
use crate::config::{PeakSettings, Settings};
use crate::controller::{Block, BlockError, ControllerDesign};
use crate::disturbance::output_noise_density;
use crate::peak_design::{GateLimits, GateReport, gate_sampled_loop, zeros_by_rule};
use num_complex::Complex64;
use serde::Serialize;

/// Why a design cannot be attempted (not a refusal of a filter: those are
/// in [`AutoPeakDesign::refused`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum AutoPeakError {
    /// A rule is out of its domain.
    #[error("auto peaks: rule `{field}`: {reason}")]
    Rule {
        /// The field of [`AutoPeakRules`].
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// A line is out of its domain.
    #[error("auto peaks: line {index}: `{field}`: {reason}")]
    Line {
        /// Its index in the input.
        index: usize,
        /// The field of [`LineSpec`].
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The disturbance spectrum is malformed.
    #[error("auto peaks: disturbance spectrum: {0}")]
    Spectrum(String),
    /// C_m itself cannot be discretised or has no gain crossover.
    #[error("auto peaks: the base loop: {0}")]
    Base(String),
}

/// One line to reject, as found in d̂ (e.g. from `spectra::lines`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LineSpec {
    /// Frequency (Hz).
    pub freq_hz: f64,
    /// rms of d̂ in the line (µm).
    pub rms_um: f64,
    /// The line's own −3 dB width (Hz), 0 for a steady sinusoid.
    pub width_hz: f64,
    /// How far the frequency may be off or wander (Hz): the estimate's
    /// uncertainty plus any drift.
    pub drift_hz: f64,
    /// Force this zero location instead of the rule's (no fallback).
    pub zeros: Option<PeakZeros>,
    /// Force this height instead of [`AutoPeakRules::attenuation`].
    pub d_p: Option<f64>,
}

impl LineSpec {
    /// A steady line (no width, no drift), zeros and height by the rules.
    pub fn steady(freq_hz: f64, rms_um: f64) -> Self {
        Self {
            freq_hz,
            rms_um,
            width_hz: 0.0,
            drift_hz: 0.0,
            zeros: None,
            d_p: None,
        }
    }
}

/// The design rules.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AutoPeakRules {
    /// LHP zeros up to this multiple of f_c (`peak_design`).
    pub lhp_up_to_crossover_ratio: f64,
    /// The gate's limits (`peak_design.min_modulus_margin` and the |S| and
    /// gain-margin limits it implies, unless tightened).
    pub gate: GateLimits,
    /// The attenuation wanted at each line, the height d_p (≥ 2).
    pub attenuation: f64,
    /// The narrowest ζ_p.
    pub min_zeta_p: f64,
    /// The widest ζ_p; a line that needs more is refused.
    pub max_zeta_p: f64,
}

impl AutoPeakRules {
    /// From the settings: `[peak_design]`, and the height and the narrowest
    /// width of the configured peak filters (Table III: d_p 10, ζ_p 0.005;
    /// these values also when none is configured). ζ_max is 20 × ζ_min
    /// (0.1): ±1 Hz at 100 Hz for d_p = 10, and beyond it a "peak" filter
    /// lifts the loop gain over tens of Hz.
    pub fn from_settings(settings: &Settings) -> Self {
        const TABLE_III_D_P: f64 = 10.0;
        const TABLE_III_ZETA_P: f64 = 0.005;
        let filters = &settings.tracking.peak_filters;
        let (attenuation, min_zeta_p) = if filters.is_empty() {
            (TABLE_III_D_P, TABLE_III_ZETA_P)
        } else {
            (
                filters.iter().map(|p| p.d_p).fold(f64::MIN, f64::max),
                filters.iter().map(|p| p.zeta_p).fold(f64::MAX, f64::min),
            )
        };
        Self {
            lhp_up_to_crossover_ratio: settings.peak_design.lhp_up_to_crossover_ratio,
            gate: GateLimits::from_modulus_margin(settings.peak_design.min_modulus_margin),
            attenuation,
            min_zeta_p,
            max_zeta_p: 20.0 * min_zeta_p,
        }
    }

    /// Checks every rule.
    pub fn validate(&self) -> Result<(), AutoPeakError> {
        let rule = |field, reason: String| Err(AutoPeakError::Rule { field, reason });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.lhp_up_to_crossover_ratio) {
            return rule(
                "lhp_up_to_crossover_ratio",
                format!(
                    "must be finite and > 0 (got {})",
                    self.lhp_up_to_crossover_ratio
                ),
            );
        }
        if !(positive(self.gate.min_modulus_margin) && self.gate.min_modulus_margin < 1.0) {
            return rule(
                "gate.min_modulus_margin",
                format!("must lie in (0, 1) (got {})", self.gate.min_modulus_margin),
            );
        }
        if !self.gate.max_s_peak_db.is_finite() || self.gate.min_gain_margin_db.is_nan() {
            return rule(
                "gate",
                format!(
                    "the |S| peak and gain-margin limits must be numbers (got {} and {})",
                    self.gate.max_s_peak_db, self.gate.min_gain_margin_db
                ),
            );
        }
        if !(self.attenuation.is_finite() && self.attenuation >= 2.0) {
            return rule(
                "attenuation",
                format!(
                    "must be finite and >= 2 (got {}): the width rule needs a −3 dB band \
                     (d_p > √2), and a smaller peak rejects less than 6 dB",
                    self.attenuation
                ),
            );
        }
        if !positive(self.min_zeta_p) {
            return rule(
                "min_zeta_p",
                format!("must be finite and > 0 (got {})", self.min_zeta_p),
            );
        }
        if !(self.max_zeta_p.is_finite() && self.max_zeta_p >= self.min_zeta_p) {
            return rule(
                "max_zeta_p",
                format!(
                    "must be finite and >= min_zeta_p {} (got {})",
                    self.min_zeta_p, self.max_zeta_p
                ),
            );
        }
        Ok(())
    }

    /// ζ_p for a line (module doc): the filter's −3 dB band holds half the
    /// line's width plus its drift, at least ζ_min.
    pub fn zeta_p(&self, freq_hz: f64, d_p: f64, width_hz: f64, drift_hz: f64) -> f64 {
        let needed = (d_p * d_p - 2.0).sqrt() * (0.5 * width_hz + drift_hz) / freq_hz;
        needed.max(self.min_zeta_p)
    }
}

/// The one-sided density of d̂ without its lines (µm²/Hz) on a frequency
/// grid (Hz, increasing), and the lines of d̂ that are not offered for a
/// filter (e.g. one below the detection band): they count in every
/// prediction, each at its frequency, but get no filter.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DisturbanceSpectrum {
    /// Frequencies (Hz), strictly increasing.
    pub f_hz: Vec<f64>,
    /// Density (µm²/Hz) at each.
    pub density: Vec<f64>,
    /// Lines of d̂ without a filter: (frequency Hz, rms µm).
    pub other_lines: Vec<(f64, f64)>,
}

impl DisturbanceSpectrum {
    /// Checks the grid and the values.
    pub fn new(f_hz: Vec<f64>, density: Vec<f64>) -> Result<Self, AutoPeakError> {
        if f_hz.len() != density.len() || f_hz.len() < 2 {
            return Err(AutoPeakError::Spectrum(format!(
                "{} frequencies and {} values (at least 2 of each, as many of one as of the \
                 other)",
                f_hz.len(),
                density.len()
            )));
        }
        if let Some(i) = f_hz.iter().position(|f| !(f.is_finite() && *f >= 0.0)) {
            return Err(AutoPeakError::Spectrum(format!(
                "frequency {i} is {}, not finite and >= 0",
                f_hz[i]
            )));
        }
        if let Some(i) = (1..f_hz.len()).find(|&i| f_hz[i] <= f_hz[i - 1]) {
            return Err(AutoPeakError::Spectrum(format!(
                "frequencies not strictly increasing at index {i} ({} after {})",
                f_hz[i],
                f_hz[i - 1]
            )));
        }
        if let Some(i) = density.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(AutoPeakError::Spectrum(format!(
                "density {i} is {}, not finite and >= 0",
                density[i]
            )));
        }
        Ok(Self {
            f_hz,
            density,
            other_lines: Vec::new(),
        })
    }

    /// With a line of d̂ that gets no filter but counts in the predictions.
    pub fn with_other_line(mut self, freq_hz: f64, rms_um: f64) -> Result<Self, AutoPeakError> {
        if !(freq_hz.is_finite() && freq_hz > 0.0 && rms_um.is_finite() && rms_um >= 0.0) {
            return Err(AutoPeakError::Spectrum(format!(
                "other line at {freq_hz} Hz with {rms_um} µm: frequency must be > 0 and rms \
                 >= 0"
            )));
        }
        self.other_lines.push((freq_hz, rms_um));
        Ok(self)
    }

    /// The notes' disturbance model without its lines, d + n as d̂ = e/S
    /// holds it (floor, broadband, sensor noise and quantisation:
    /// [`output_noise_density`] with |S| = 1), on `f_hz`.
    pub fn from_model(settings: &Settings, f_hz: Vec<f64>) -> Result<Self, AutoPeakError> {
        let density = f_hz
            .iter()
            .map(|&f| output_noise_density(settings, 1.0, f))
            .collect();
        Self::new(f_hz, density)
    }

    /// Linear interpolation, 0 outside the grid.
    fn at(&self, f: f64) -> f64 {
        let i = self.f_hz.partition_point(|&x| x <= f);
        if i == 0 || i == self.f_hz.len() {
            return if i > 0 && f == self.f_hz[i - 1] {
                self.density[i - 1]
            } else {
                0.0
            };
        }
        let (f0, f1) = (self.f_hz[i - 1], self.f_hz[i]);
        let t = (f - f0) / (f1 - f0);
        self.density[i - 1] * (1.0 - t) + self.density[i] * t
    }
}

/// The model's lines (`[[disturbance.robot_lines]]`) as steady line specs.
pub fn model_lines(settings: &Settings) -> Vec<LineSpec> {
    settings
        .disturbance
        .robot_lines
        .iter()
        .map(|l| LineSpec::steady(l.freq_hz, l.rms_um))
        .collect()
}

/// How one kept filter was chosen.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FilterDetail {
    /// The line.
    pub line: LineSpec,
    /// The zero rule in words, or that the zeros were forced.
    pub rule: String,
    /// The line's residual with the controller before this filter (nm).
    pub residual_before_nm: f64,
    /// With it (nm).
    pub residual_after_nm: f64,
    /// |δS| of eq. (14) at the line, this filter against the controller
    /// before it (dB).
    pub delta_s_at_line_db: f64,
    /// Zero locations tried that failed the gate, with the reasons.
    pub tried: Vec<String>,
}

/// A line left without a filter.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Refusal {
    /// The line's frequency (Hz).
    pub freq_hz: f64,
    /// Why: the failed check and by how much.
    pub reason: String,
}

/// The result of [`design_auto_peaks`]. Serialises to the keys
/// (`filters` of {`freq_hz`, `d_p`, `zeta_p`, `zeros`}, `gate`,
/// `predicted_nm`, `refused`, plus `baseline_nm`, `configured_nm`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AutoPeakDesign {
    /// Gain crossover of C_m's sampled loop (Hz), where the zero rule is
    /// judged.
    pub crossover_hz: f64,
    /// The filters kept, in design order (as `[[tracking.peak_filters]]`).
    pub filters: Vec<PeakSettings>,
    /// How each was chosen, in the same order.
    pub details: Vec<FilterDetail>,
    /// The gate's figures of the final controller (C_m alone if no filter
    /// was kept).
    pub gate: GateReport,
    /// Predicted error rms with the final controller (nm).
    pub predicted_nm: f64,
    /// Predicted with C_m (nm).
    pub baseline_nm: f64,
    /// Predicted with the configured C_mp (nm).
    pub configured_nm: f64,
    /// The lines refused, with the reason.
    pub refused: Vec<Refusal>,
    /// The final controller C_m · Π C_pf,i (eq. (15)), named `C_auto`.
    #[serde(skip)]
    pub design: ControllerDesign,
}

impl AutoPeakDesign {
    /// The filters as `[[tracking.peak_filters]]` entries.
    pub fn peak_settings(&self) -> Vec<PeakSettings> {
        self.filters.clone()
    }

    /// `settings` with `[[tracking.peak_filters]]` replaced by these
    /// filters: what [`Settings::build`] proves and rt-loop runs as C_mp.
    pub fn apply_to(&self, settings: &Settings) -> Settings {
        let mut out = settings.clone();
        out.tracking.peak_filters = self.peak_settings();
        out
    }
}

/// The frequency grid and the plant's response on it, shared by every
/// prediction of one design.
struct Predictor<'a> {
    grid: Vec<f64>,
    weights: Vec<f64>,
    plant_over_z: Vec<Complex64>,
    density: Vec<f64>,
    lines: &'a [LineSpec],
    other_lines: &'a [(f64, f64)],
    sample_period_s: f64,
}

impl<'a> Predictor<'a> {
    fn new(
        settings: &Settings,
        sampled: &DiscreteLoop,
        disturbance: &'a DisturbanceSpectrum,
        lines: &'a [LineSpec],
        features: &[f64],
    ) -> Self {
        let t = settings.sample_period_s();
        let nyquist = 0.5 / t;
        let lo = disturbance
            .f_hz
            .iter()
            .copied()
            .find(|&f| f > 0.0)
            .unwrap_or(crate::analysis::F_MIN_HZ)
            .max(crate::analysis::F_MIN_HZ * 0.1);
        let hi = disturbance.f_hz[disturbance.f_hz.len() - 1].min(nyquist * 0.9999);
        let mut grid = analysis_grid(lo, hi, features);
        grid.extend(
            disturbance
                .f_hz
                .iter()
                .copied()
                .filter(|&f| f >= lo && f <= hi),
        );
        grid.sort_by(f64::total_cmp);
        grid.dedup();
        // Trapezoid weights.
        let n = grid.len();
        let weights = (0..n)
            .map(|i| {
                let left = if i > 0 { grid[i] - grid[i - 1] } else { 0.0 };
                let right = if i + 1 < n {
                    grid[i + 1] - grid[i]
                } else {
                    0.0
                };
                0.5 * (left + right)
            })
            .collect();
        let plant_over_z = grid
            .iter()
            .map(|&f| {
                let z = Complex64::from_polar(1.0, std::f64::consts::TAU * f * t);
                sampled.plant_response(f) / z
            })
            .collect();
        let density = grid.iter().map(|&f| disturbance.at(f)).collect();
        Self {
            grid,
            weights,
            plant_over_z,
            density,
            lines,
            other_lines: &disturbance.other_lines,
            sample_period_s: t,
        }
    }

    /// Predicted error rms (µm) with `sampled`: the broadband integral plus
    /// the lines, each at its frequency.
    fn rms_um(&self, sampled: &DiscreteLoop, controller: &crate::Cascade) -> f64 {
        let broadband: f64 = self
            .grid
            .iter()
            .zip(&self.weights)
            .zip(&self.plant_over_z)
            .zip(&self.density)
            .map(|(((&f, w), p), d)| {
                let l = controller.response(f, self.sample_period_s) * p;
                w * d / (l + 1.0).norm_sqr()
            })
            .sum();
        let lines: f64 = self
            .lines
            .iter()
            .map(|line| line_residual_um(sampled, line).powi(2))
            .chain(
                self.other_lines
                    .iter()
                    .map(|&(f, rms)| (rms / (sampled.response(f) + 1.0).norm()).powi(2)),
            )
            .sum();
        (broadband + lines).sqrt()
    }
}

/// |S(f_i)| rms_i of one line in a sampled loop (µm).
fn line_residual_um(sampled: &DiscreteLoop, line: &LineSpec) -> f64 {
    line.rms_um / (sampled.response(line.freq_hz) + 1.0).norm()
}

fn validate_lines(lines: &[LineSpec], nyquist: f64) -> Result<(), AutoPeakError> {
    for (index, l) in lines.iter().enumerate() {
        let fail = |field, reason: String| {
            Err(AutoPeakError::Line {
                index,
                field,
                reason,
            })
        };
        if !(l.freq_hz.is_finite() && l.freq_hz > 0.0 && l.freq_hz < nyquist) {
            return fail(
                "freq_hz",
                format!("must lie in (0, {nyquist}) Hz (got {})", l.freq_hz),
            );
        }
        for (field, v) in [
            ("rms_um", l.rms_um),
            ("width_hz", l.width_hz),
            ("drift_hz", l.drift_hz),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return fail(field, format!("must be finite and >= 0 (got {v})"));
            }
        }
        if let Some(d) = l.d_p
            && !(d.is_finite() && d >= 2.0)
        {
            return fail("d_p", format!("must be finite and >= 2 (got {d})"));
        }
    }
    Ok(())
}

/// Designs peak filters for `lines` on the settings' C_m by the rules, gates
/// each, and predicts the error with C_m, the configured C_mp and the
/// result from `disturbance` (d̂ without its lines) and the lines (module
/// doc). Allocates and evaluates tens of thousands of loop responses per
/// candidate: not for a real-time thread.
pub fn design_auto_peaks(
    settings: &Settings,
    lines: &[LineSpec],
    disturbance: &DisturbanceSpectrum,
    rules: &AutoPeakRules,
) -> Result<AutoPeakDesign, AutoPeakError> {
    rules.validate()?;
    let t = settings.sample_period_s();
    let method = settings.sampling.discretisation;
    validate_lines(lines, 0.5 / t)?;
    let plant = settings.plant();
    let designs = settings.controller_designs();
    let base = designs.c_m.clone();
    let freqs: Vec<f64> = lines.iter().map(|l| l.freq_hz).collect();
    let base_error = |e: BlockError| AutoPeakError::Base(e.to_string());
    let (base_gate, base_loop) =
        gate_sampled_loop(&base, &plant, t, method, &rules.gate, &freqs, None)
            .map_err(base_error)?;
    let crossover_hz = base_gate.crossover_hz.ok_or_else(|| {
        AutoPeakError::Base("C_m's sampled loop has no gain crossover".to_owned())
    })?;

    let mut features = loop_features(&designs.c_mp, &plant);
    features.extend_from_slice(&freqs);
    let predictor = Predictor::new(settings, &base_loop, disturbance, lines, &features);
    let cascade_of = |d: &ControllerDesign| d.discretise(t, method).map(|c| c.cascade);
    let baseline_nm = 1e3 * predictor.rms_um(&base_loop, &cascade_of(&base).map_err(base_error)?);
    let configured = designs.c_mp.discretise(t, method).map_err(base_error)?;
    let configured_nm =
        1e3 * predictor.rms_um(&DiscreteLoop::new(&configured, &plant), &configured.cascade);

    // The largest residual under C_m first.
    let mut order: Vec<usize> = (0..lines.len()).collect();
    let residual = |i: usize| line_residual_um(&base_loop, &lines[i]);
    order.sort_by(|&a, &b| residual(b).total_cmp(&residual(a)));

    let mut current = base.with_blocks("C_auto", []);
    let mut current_loop = base_loop;
    let mut current_gate = base_gate;
    let mut current_nm = baseline_nm;
    let mut filters = Vec::new();
    let mut details = Vec::new();
    let mut refused = Vec::new();
    for i in order {
        let line = lines[i];
        let d_p = line.d_p.unwrap_or(rules.attenuation);
        let zeta_p = rules.zeta_p(line.freq_hz, d_p, line.width_hz, line.drift_hz);
        if zeta_p > rules.max_zeta_p {
            refused.push(Refusal {
                freq_hz: line.freq_hz,
                reason: format!(
                    "the line's width {:.3} Hz and drift {:.3} Hz need ζ_p = {zeta_p:.4}, \
                     above max_zeta_p {:.4} (by {:.4})",
                    line.width_hz,
                    line.drift_hz,
                    rules.max_zeta_p,
                    zeta_p - rules.max_zeta_p
                ),
            });
            continue;
        }
        let (rule_zeros, rule_text) =
            zeros_by_rule(line.freq_hz, crossover_hz, rules.lhp_up_to_crossover_ratio);
        let (tries, rule) = match line.zeros {
            Some(z) => (
                vec![z],
                format!("{} zeros forced by the caller", z.as_str()),
            ),
            None => (vec![rule_zeros, rule_zeros.other()], rule_text),
        };
        let mut tried = Vec::new();
        let mut kept = None;
        for zeros in tries {
            let block = Block {
                name: format!("peak{}", filters.len() + 1),
                section: peak_filter(line.freq_hz, zeta_p, d_p, zeros),
            };
            let candidate = current.with_blocks("C_auto", [block]);
            let outcome =
                gate_sampled_loop(&candidate, &plant, t, method, &rules.gate, &freqs, None)
                    .and_then(|(gate, sampled)| {
                        cascade_of(&candidate).map(|cascade| (gate, sampled, cascade))
                    });
            let (gate, sampled, cascade) = match outcome {
                Ok(v) => v,
                Err(e) => {
                    tried.push(format!("{} zeros: {e}", zeros.as_str()));
                    continue;
                }
            };
            if !gate.passed() {
                tried.push(format!(
                    "{} zeros fail the gate: {}",
                    zeros.as_str(),
                    gate.failed.join("; ")
                ));
                continue;
            }
            let predicted_nm = 1e3 * predictor.rms_um(&sampled, &cascade);
            if predicted_nm >= current_nm {
                tried.push(format!(
                    "{} zeros pass the gate but would not lower the predicted rms \
                     ({current_nm:.2} nm → {predicted_nm:.2} nm)",
                    zeros.as_str()
                ));
                continue;
            }
            kept = Some((zeros, candidate, gate, sampled, predicted_nm));
            break;
        }
        match kept {
            Some((zeros, candidate, gate, sampled, predicted_nm)) => {
                let before = current_loop.response(line.freq_hz);
                let after = sampled.response(line.freq_hz);
                details.push(FilterDetail {
                    line,
                    rule,
                    residual_before_nm: 1e3 * line_residual_um(&current_loop, &line),
                    residual_after_nm: 1e3 * line_residual_um(&sampled, &line),
                    delta_s_at_line_db: 20.0 * crate::analysis::delta_s(before, after).log10(),
                    tried,
                });
                filters.push(PeakSettings {
                    freq_hz: line.freq_hz,
                    d_p,
                    zeta_p,
                    zeros,
                });
                current = candidate;
                current_loop = sampled;
                current_gate = gate;
                current_nm = predicted_nm;
            }
            None => refused.push(Refusal {
                freq_hz: line.freq_hz,
                reason: format!("{rule}; refused: {}", tried.join(" | ")),
            }),
        }
    }
    Ok(AutoPeakDesign {
        crossover_hz,
        filters,
        details,
        gate: current_gate,
        predicted_nm: current_nm,
        baseline_nm,
        configured_nm,
        refused,
        design: current,
    })
}
