//! Disturbance-aware autotuning (issue 20): within the paper's own controller structure —
//! the tamed PID of eq. (4)-(7) set by its crossover ω_c and γ, the notches of eq. (10),
//! the peak filters of eq. (11) on the measured lines — choose the ω_c and γ that minimise
//! the predicted error rms, subject to the sampled loop being stable, its modulus margin,
//! gain and phase margins above floors, and the current within the limit.
//!
//! # The prediction
//! With d̂ the disturbance at the plant output (its broadband density without the lines,
//! plus each line at its own frequency), the error under a candidate with sensitivity S is
//! `e_rms² = ∫ |S|² d̂ df + Σ_i |S(f_i)|² rms_i²`, and its current
//! `i_rms² = ∫ |C S|² d̂ df + Σ_i |C S(f_i)|² rms_i²` (the same prediction as
//! `auto_peaks`). The candidate's peak filters are the lines' (d_p and ζ_p by the
//! `auto_peaks` rules, the zeros by the rule of Sec. IV-B to IV-D at the candidate's own
//! crossover).
//!
//! # The optimiser
//! A grid over (f_c, γ), then a finer grid around the best point: two parameters, each
//! evaluation a few thousand complex products (the plant's response on the grids is
//! computed once), constraints that are not smooth (a margin jumps where the phase
//! crossings change), and a cost with more than one local minimum across the notches — an
//! exhaustive coarse grid cannot be trapped, and 600 evaluations take well under a second.
//! The stability of the sampled loop (its closed-loop poles) is the costliest check: it is
//! made in order of predicted rms until the best stable candidate is found. The chosen
//! candidate then passes the full gate of `peak_design::gate_sampled_loop`.

use crate::analysis::DiscreteLoop;
use crate::auto_peaks::{AutoPeakRules, DisturbanceSpectrum, LineSpec};
use crate::blocks::PidGains;
use crate::config::{PeakSettings, PidGainSettings, Settings};
use crate::controller::DiscreteController;
use crate::peak_design::{GateLimits, GateReport, gate_sampled_loop, zeros_by_rule};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::TAU;

/// What the search may choose and the floors it must respect.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AutotuneRules {
    /// The crossovers searched (Hz).
    pub crossover_hz: [f64; 2],
    /// The γ searched.
    pub gamma: [f64; 2],
    /// min |1 + L| at least this (issue 20: 0.5 by default; the paper's C_mp has 0.47).
    pub min_modulus_margin: f64,
    /// Every gain margin at least this (dB).
    pub min_gain_margin_db: f64,
    /// The phase margin at least this (degrees).
    pub min_phase_margin_deg: f64,
    /// The predicted current rms times this stays within the current limit.
    pub current_crest: f64,
}

impl Default for AutotuneRules {
    fn default() -> Self {
        Self {
            crossover_hz: [150.0, 500.0],
            gamma: [1.5, 10.0],
            min_modulus_margin: 0.5,
            min_gain_margin_db: 6.0,
            min_phase_margin_deg: 30.0,
            current_crest: 4.0,
        }
    }
}

/// Why the search failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum AutotuneError {
    /// A rule is out of range.
    #[error("autotune: {0}")]
    Rule(String),
    /// No candidate met every floor.
    #[error("autotune: no candidate met the floors ({0})")]
    NoCandidate(String),
    /// The chosen candidate could not be built.
    #[error("autotune: {0}")]
    Build(String),
}

/// One evaluated candidate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Candidate {
    /// The design crossover of eq. (4)-(7) (Hz).
    pub crossover_hz: f64,
    /// γ of eq. (4)-(7).
    pub gamma: f64,
    /// The PID gains eq. (4)-(7) give.
    pub pid: PidGainSettings,
    /// The peak filters on the lines.
    pub peak_filters: Vec<PeakSettings>,
    /// Predicted error rms (nm).
    pub predicted_nm: f64,
    /// Predicted current rms (A).
    pub current_rms_a: f64,
    /// min |1 + L| on the search grid.
    pub modulus_margin: f64,
    /// The smallest gain margin on the search grid (dB; `None`: no phase crossing).
    pub gain_margin_db: Option<f64>,
    /// The phase margin at the first gain crossover (degrees).
    pub phase_margin_deg: Option<f64>,
}

/// The outcome of the search.
#[derive(Clone, Debug, Serialize)]
pub struct Autotuned {
    /// The chosen candidate.
    pub chosen: Candidate,
    /// The configured controller (C_mp of the settings) under the same prediction.
    pub configured: Candidate,
    /// The full gate of the chosen controller's sampled loop.
    pub gate: GateReport,
    /// Candidates evaluated.
    pub evaluated: usize,
    /// The settings with the chosen PID and peak filters (the notches are kept).
    #[serde(skip)]
    pub settings: Settings,
}

/// A frequency grid with the plant's response on it, computed once.
struct Grid {
    f_hz: Vec<f64>,
    /// Integration weights (Hz) of the density grid; 0 for the margin-only points.
    weight_hz: Vec<f64>,
    /// The density at each point (µm²/Hz).
    density: Vec<f64>,
    /// P(z)·z⁻¹ at each point: the plant with the computation delay.
    plant_delayed: Vec<Complex64>,
    /// The lines: (index into the grid, rms µm).
    lines: Vec<(usize, f64)>,
}

impl Grid {
    fn new(settings: &Settings, spectrum: &DisturbanceSpectrum, lines: &[LineSpec]) -> Self {
        let t = settings.sample_period_s();
        let nyquist = 0.5 / t;
        let mut f_hz = Vec::new();
        let mut weight_hz = Vec::new();
        let mut density = Vec::new();
        let n = spectrum.f_hz.len();
        for k in 0..n {
            let f = spectrum.f_hz[k];
            if f <= 0.0 || f >= nyquist {
                continue;
            }
            let lo = if k > 0 { spectrum.f_hz[k - 1] } else { f };
            let hi = if k + 1 < n { spectrum.f_hz[k + 1] } else { f };
            f_hz.push(f);
            weight_hz.push(0.5 * (hi - lo));
            density.push(spectrum.density[k]);
        }
        // Margins need the loop on a log grid too (the density grid is linear and coarse
        // at low frequency).
        for i in 0..1200 {
            let f = 1.0 * (0.999 * nyquist).powf(f64::from(i) / 1199.0);
            f_hz.push(f);
            weight_hz.push(0.0);
            density.push(0.0);
        }
        let mut line_points = Vec::new();
        let mut all_lines: Vec<(f64, f64)> = lines.iter().map(|l| (l.freq_hz, l.rms_um)).collect();
        all_lines.extend(spectrum.other_lines.iter().copied());
        for (f, rms) in all_lines {
            line_points.push((f_hz.len(), rms));
            f_hz.push(f);
            weight_hz.push(0.0);
            density.push(0.0);
        }
        let controllers = settings
            .discrete_controllers()
            .expect("settings validated by the caller");
        let sampled = DiscreteLoop::new(&controllers.c_m, &settings.plant());
        let plant_delayed = f_hz
            .iter()
            .map(|&f| sampled.plant_response(f) / Complex64::from_polar(1.0, TAU * f * t))
            .collect();
        Self {
            f_hz,
            weight_hz,
            density,
            plant_delayed,
            lines: line_points,
        }
    }

    /// Prediction and margins of a controller.
    fn evaluate(&self, controller: &DiscreteController) -> Figures {
        let mut e2 = 0.0;
        let mut i2 = 0.0;
        let mut modulus_margin = f64::INFINITY;
        let mut gain_margin_db: Option<f64> = None;
        let mut phase_margin_deg: Option<f64> = None;
        let mut margin_points: Vec<(f64, Complex64)> = Vec::new();
        for (k, &f) in self.f_hz.iter().enumerate() {
            let c = controller.response(f);
            let l = c * self.plant_delayed[k];
            let s = 1.0 / (1.0 + l);
            modulus_margin = modulus_margin.min((1.0 + l).norm());
            if self.weight_hz[k] > 0.0 {
                e2 += s.norm_sqr() * self.density[k] * self.weight_hz[k];
                i2 += (c * s).norm_sqr() * self.density[k] * self.weight_hz[k];
            } else if self.density[k] == 0.0 {
                margin_points.push((f, l));
            }
        }
        for &(k, rms) in &self.lines {
            let c = controller.response(self.f_hz[k]);
            let s = 1.0 / (1.0 + c * self.plant_delayed[k]);
            e2 += s.norm_sqr() * rms * rms;
            i2 += (c * s).norm_sqr() * rms * rms;
        }
        margin_points.sort_by(|a, b| a.0.total_cmp(&b.0));
        for w in margin_points.windows(2) {
            let (a, b) = (w[0].1, w[1].1);
            // A gain crossover: |L| falls through 1.
            if phase_margin_deg.is_none() && a.norm() >= 1.0 && b.norm() < 1.0 {
                let pm = (b.arg().to_degrees() + 180.0).rem_euclid(360.0);
                phase_margin_deg = Some(if pm > 180.0 { pm - 360.0 } else { pm });
            }
            // A phase crossover: L crosses the negative real axis.
            if a.im.signum() != b.im.signum() && a.re < 0.0 && b.re < 0.0 {
                let gm = -20.0 * ((a.norm() + b.norm()) / 2.0).log10();
                gain_margin_db = Some(gain_margin_db.map_or(gm.abs(), |g: f64| g.min(gm.abs())));
            }
        }
        Figures {
            predicted_nm: e2.sqrt() * 1e3,
            current_rms_a: i2.sqrt(),
            modulus_margin,
            gain_margin_db,
            phase_margin_deg,
        }
    }
}

struct Figures {
    predicted_nm: f64,
    current_rms_a: f64,
    modulus_margin: f64,
    gain_margin_db: Option<f64>,
    phase_margin_deg: Option<f64>,
}

/// The settings of a candidate: the PID of eq. (4)-(7) at (f_c, γ), the notches kept, a
/// peak filter on each line.
fn candidate_settings(
    settings: &Settings,
    crossover_hz: f64,
    gamma: f64,
    lines: &[LineSpec],
    peaks: &AutoPeakRules,
) -> (Settings, PidGainSettings) {
    let gains = PidGains::from_crossover(settings.m_tilde(), crossover_hz, gamma);
    let pid = PidGainSettings {
        kp: gains.kp,
        ki: gains.ki,
        kd: gains.kd,
        kt: gains.kt,
    };
    let mut s = settings.clone();
    s.tracking.pid = pid.clone();
    s.tracking.peak_filters = lines
        .iter()
        .map(|l| {
            let d_p = l.d_p.unwrap_or(peaks.attenuation);
            PeakSettings {
                freq_hz: l.freq_hz,
                d_p,
                zeta_p: peaks.zeta_p(l.freq_hz, d_p, l.width_hz, l.drift_hz),
                zeros: l.zeros.unwrap_or_else(|| {
                    zeros_by_rule(l.freq_hz, crossover_hz, peaks.lhp_up_to_crossover_ratio).0
                }),
            }
        })
        .collect();
    (s, pid)
}

fn passes(f: &Figures, rules: &AutotuneRules, limit_a: f64) -> bool {
    f.modulus_margin >= rules.min_modulus_margin
        && f.gain_margin_db
            .is_none_or(|g| g >= rules.min_gain_margin_db)
        && f.phase_margin_deg
            .is_some_and(|p| p >= rules.min_phase_margin_deg)
        && rules.current_crest * f.current_rms_a <= limit_a
}

/// Searches (f_c, γ) for the controller with the smallest predicted rms (module doc).
pub fn autotune(
    settings: &Settings,
    lines: &[LineSpec],
    spectrum: &DisturbanceSpectrum,
    rules: &AutotuneRules,
) -> Result<Autotuned, AutotuneError> {
    let ordered = |r: [f64; 2]| r[0].is_finite() && r[1].is_finite() && 0.0 < r[0] && r[0] < r[1];
    if !ordered(rules.crossover_hz) || !ordered(rules.gamma) {
        return Err(AutotuneError::Rule(format!(
            "crossover_hz {:?} and gamma {:?} must be 0 < lo < hi",
            rules.crossover_hz, rules.gamma
        )));
    }
    let peaks = AutoPeakRules::from_settings(settings);
    let grid = Grid::new(settings, spectrum, lines);
    let t = settings.sample_period_s();
    let method = settings.sampling.discretisation;
    let limit_a = settings.actuator.current_limit_a;
    let mut evaluated = 0;
    let mut evaluate = |fc: f64, gamma: f64| -> Option<(Candidate, Settings)> {
        let (s, pid) = candidate_settings(settings, fc, gamma, lines, &peaks);
        let design = s.controller_designs().c_mp;
        let discrete = design.discretise(t, method).ok()?;
        evaluated += 1;
        let f = grid.evaluate(&discrete);
        Some((
            Candidate {
                crossover_hz: fc,
                gamma,
                pid,
                peak_filters: s.tracking.peak_filters.clone(),
                predicted_nm: f.predicted_nm,
                current_rms_a: f.current_rms_a,
                modulus_margin: f.modulus_margin,
                gain_margin_db: f.gain_margin_db,
                phase_margin_deg: f.phase_margin_deg,
            },
            s,
        ))
        .filter(|_| passes(&f, rules, limit_a))
    };
    let span = |r: [f64; 2], n: usize| -> Vec<f64> {
        (0..n)
            .map(|i| r[0] * (r[1] / r[0]).powf(i as f64 / (n - 1) as f64))
            .collect()
    };
    let mut candidates: Vec<(Candidate, Settings)> = Vec::new();
    for fc in span(rules.crossover_hz, 25) {
        for gamma in span(rules.gamma, 17) {
            candidates.extend(evaluate(fc, gamma));
        }
    }
    let coarse_best = candidates
        .iter()
        .min_by(|a, b| a.0.predicted_nm.total_cmp(&b.0.predicted_nm))
        .map(|c| (c.0.crossover_hz, c.0.gamma));
    if let Some((fc, gamma)) = coarse_best {
        // A finer grid over the neighbouring coarse cells.
        let step_fc = (rules.crossover_hz[1] / rules.crossover_hz[0]).powf(1.0 / 24.0);
        let step_g = (rules.gamma[1] / rules.gamma[0]).powf(1.0 / 16.0);
        let within = |r: [f64; 2], x: f64, step: f64| [(x / step).max(r[0]), (x * step).min(r[1])];
        for fc in span(within(rules.crossover_hz, fc, step_fc), 9) {
            for gamma in span(within(rules.gamma, gamma, step_g), 9) {
                candidates.extend(evaluate(fc, gamma));
            }
        }
    }
    let evaluated = evaluated;
    candidates.sort_by(|a, b| a.0.predicted_nm.total_cmp(&b.0.predicted_nm));
    let plant = settings.plant();
    let limits = GateLimits {
        min_modulus_margin: rules.min_modulus_margin,
        ..GateLimits::from_modulus_margin(rules.min_modulus_margin)
    };
    let features: Vec<f64> = lines.iter().map(|l| l.freq_hz).collect();
    let mut last_failure = String::from("every candidate failed a margin or the current limit");
    for (candidate, s) in candidates.into_iter().take(40) {
        let design = s.controller_designs().c_mp;
        let (gate, _) = gate_sampled_loop(&design, &plant, t, method, &limits, &features)
            .map_err(|e| AutotuneError::Build(e.to_string()))?;
        if !gate.passed() {
            last_failure = gate.failed.join("; ");
            continue;
        }
        if s.build().is_err() {
            continue;
        }
        let configured = {
            let discrete = settings
                .controller_designs()
                .c_mp
                .discretise(t, method)
                .map_err(|e| AutotuneError::Build(e.to_string()))?;
            let f = grid.evaluate(&discrete);
            Candidate {
                crossover_hz: f64::NAN,
                gamma: settings.pid_design.gamma,
                pid: settings.tracking.pid.clone(),
                peak_filters: settings.tracking.peak_filters.clone(),
                predicted_nm: f.predicted_nm,
                current_rms_a: f.current_rms_a,
                modulus_margin: f.modulus_margin,
                gain_margin_db: f.gain_margin_db,
                phase_margin_deg: f.phase_margin_deg,
            }
        };
        return Ok(Autotuned {
            chosen: candidate,
            configured,
            gate,
            evaluated,
            settings: s,
        });
    }
    Err(AutotuneError::NoCandidate(last_failure))
}
