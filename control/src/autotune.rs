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

use crate::analysis::{DiscreteLoop, PlantTable};
use crate::auto_peaks::{AutoPeakRules, DisturbanceSpectrum, LineSpec};
use crate::biquad::z_inverse;
use crate::blocks::PidGains;
use crate::config::{PeakSettings, PidGainSettings, Settings};
use crate::controller::DiscreteController;
use crate::peak_design::{GateLimits, GateReport, gate_sampled_loop, zeros_by_rule};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::TAU;
use std::sync::Arc;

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

impl AutotuneRules {
    /// The rules of the settings' `[autotune]` section (validated with the settings).
    pub fn from_settings(settings: &Settings) -> Self {
        let a = &settings.autotune;
        Self {
            crossover_hz: a.crossover_hz,
            gamma: a.gamma,
            min_modulus_margin: a.min_modulus_margin,
            min_gain_margin_db: a.min_gain_margin_db,
            min_phase_margin_deg: a.min_phase_margin_deg,
            current_crest: a.current_crest,
        }
    }
}

/// The paper's settings' `[autotune]` (config/paper.toml), for tests and benchmarks.
impl Default for AutotuneRules {
    fn default() -> Self {
        Self::from_settings(&Settings::paper())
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
    /// The broadband power d̂ puts at each point (µm²: the density integrated over the
    /// point's share of the band); 0 for the points that only serve the margins.
    power: Vec<f64>,
    /// The point is on the log grid the margins are read from.
    margin: Vec<bool>,
    /// P(z)·z⁻¹ at each point: the plant with the computation delay.
    plant_delayed: Vec<Complex64>,
    /// z⁻¹ at each point, computed once: every candidate's cascade is evaluated on it
    /// (the exponentials were most of a candidate's cost).
    zinv: Vec<Complex64>,
    /// The lines: (index into the grid, rms µm).
    lines: Vec<(usize, f64)>,
}

/// Points of the margins' log grid, from 1 Hz to just below Nyquist.
const MARGIN_POINTS: usize = 1200;

impl Grid {
    /// The fine grid: every bin of d̂ a point of its own, beside the margins' log grid
    /// and the lines: the prediction reported.
    fn new(settings: &Settings, spectrum: &DisturbanceSpectrum, lines: &[LineSpec]) -> Self {
        let t = settings.sample_period_s();
        let nyquist = 0.5 / t;
        let mut f_hz = Vec::new();
        let mut power = Vec::new();
        let mut margin = Vec::new();
        // Margins need the loop on a log grid (the density grid is linear and coarse at
        // low frequency).
        let log_top = (0.999 * nyquist).log10();
        for i in 0..MARGIN_POINTS {
            f_hz.push(10f64.powf(log_top * i as f64 / (MARGIN_POINTS - 1) as f64));
            power.push(0.0);
            margin.push(true);
        }
        let n = spectrum.f_hz.len();
        for k in 0..n {
            let f = spectrum.f_hz[k];
            if f <= 0.0 || f >= nyquist {
                continue;
            }
            let lo = if k > 0 { spectrum.f_hz[k - 1] } else { f };
            let hi = if k + 1 < n { spectrum.f_hz[k + 1] } else { f };
            f_hz.push(f);
            power.push(spectrum.density[k] * 0.5 * (hi - lo));
            margin.push(false);
        }
        let mut line_points = Vec::new();
        let mut all_lines: Vec<(f64, f64)> = lines.iter().map(|l| (l.freq_hz, l.rms_um)).collect();
        all_lines.extend(spectrum.other_lines.iter().copied());
        for (f, rms) in all_lines {
            line_points.push((f_hz.len(), rms));
            f_hz.push(f);
            power.push(0.0);
            margin.push(false);
        }
        let controllers = settings
            .discrete_controllers()
            .expect("settings validated by the caller");
        let sampled = DiscreteLoop::new(&controllers.c_m, &settings.plant());
        let plant_delayed = f_hz
            .iter()
            .map(|&f| sampled.plant_response(f) / Complex64::from_polar(1.0, TAU * f * t))
            .collect();
        let zinv = f_hz.iter().map(|&f| z_inverse(f, t)).collect();
        Self {
            f_hz,
            power,
            margin,
            plant_delayed,
            zinv,
            lines: line_points,
        }
    }

    /// The coarse grid of this fine one, for ranking the candidates: its margin points
    /// (1200, 0.8 % apart) with the density bins' power summed onto the nearest (in log
    /// frequency), and its lines; a fifth of the points, within 0.3 % of the fine
    /// prediction on the paper's loops (`the_coarse_grid_ranks_as_the_fine_one`). The
    /// plant's response is not computed again.
    fn coarse(&self) -> Self {
        let margin_points = self.margin.iter().take_while(|m| **m).count();
        let log_top = self.f_hz[margin_points - 1].log10();
        let mut power = vec![0.0; margin_points];
        let line_start = self.lines.first().map_or(self.f_hz.len(), |l| l.0);
        for k in margin_points..line_start {
            let i = (self.f_hz[k].log10() / log_top * (margin_points - 1) as f64)
                .round()
                .clamp(0.0, (margin_points - 1) as f64) as usize;
            power[i] += self.power[k];
        }
        let keep: Vec<usize> = (0..margin_points)
            .chain(line_start..self.f_hz.len())
            .collect();
        power.extend(std::iter::repeat_n(0.0, self.f_hz.len() - line_start));
        Self {
            f_hz: keep.iter().map(|&k| self.f_hz[k]).collect(),
            power,
            margin: keep.iter().map(|&k| self.margin[k]).collect(),
            plant_delayed: keep.iter().map(|&k| self.plant_delayed[k]).collect(),
            zinv: keep.iter().map(|&k| self.zinv[k]).collect(),
            lines: self
                .lines
                .iter()
                .map(|&(k, rms)| (k - line_start + margin_points, rms))
                .collect(),
        }
    }

    /// Prediction and margins of a controller.
    fn evaluate(&self, controller: &DiscreteController) -> Figures {
        let mut e2 = 0.0;
        let mut i2 = 0.0;
        // min |1 + L|² (its square root once at the end: `norm` is libm's hypot, a
        // quarter of a ranking's time when called at every point).
        let mut modulus_margin_sq = f64::INFINITY;
        let mut gain_margin_db: Option<f64> = None;
        let mut phase_margin_deg: Option<f64> = None;
        let mut previous: Option<Complex64> = None;
        let line_start = self.lines.first().map_or(self.f_hz.len(), |l| l.0);
        for k in 0..line_start {
            let c = controller.cascade.response_at(self.zinv[k]);
            let l = c * self.plant_delayed[k];
            let one_plus_l = 1.0 + l;
            let one_plus_l_sq = one_plus_l.norm_sqr();
            modulus_margin_sq = modulus_margin_sq.min(one_plus_l_sq);
            if self.power[k] > 0.0 {
                let s_sq = 1.0 / one_plus_l_sq;
                e2 += s_sq * self.power[k];
                i2 += c.norm_sqr() * s_sq * self.power[k];
            }
            if !self.margin[k] {
                continue;
            }
            // The margin points come first, in increasing frequency.
            if let Some(a) = previous {
                let b = l;
                // A gain crossover: |L| falls through 1.
                if phase_margin_deg.is_none() && a.norm_sqr() >= 1.0 && b.norm_sqr() < 1.0 {
                    let pm = (b.arg().to_degrees() + 180.0).rem_euclid(360.0);
                    phase_margin_deg = Some(if pm > 180.0 { pm - 360.0 } else { pm });
                }
                // A phase crossover: L crosses the negative real axis.
                if a.im.signum() != b.im.signum() && a.re < 0.0 && b.re < 0.0 {
                    let gm = -20.0 * ((a.norm() + b.norm()) / 2.0).log10();
                    gain_margin_db =
                        Some(gain_margin_db.map_or(gm.abs(), |g: f64| g.min(gm.abs())));
                }
            }
            previous = Some(l);
        }
        for &(k, rms) in &self.lines {
            let c = controller.cascade.response_at(self.zinv[k]);
            let one_plus_l = 1.0 + c * self.plant_delayed[k];
            modulus_margin_sq = modulus_margin_sq.min(one_plus_l.norm_sqr());
            let s = 1.0 / one_plus_l;
            e2 += s.norm_sqr() * rms * rms;
            i2 += (c * s).norm_sqr() * rms * rms;
        }
        Figures {
            predicted_nm: e2.sqrt() * 1e3,
            current_rms_a: i2.sqrt(),
            modulus_margin: modulus_margin_sq.sqrt(),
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

/// How the candidates of the grid fared against each floor: when none passes, the refusal
/// says which floor held them back and how close the best came.
#[derive(Clone, Copy, Debug)]
struct FloorTally {
    candidates: usize,
    modulus_failed: usize,
    best_modulus: f64,
    gain_failed: usize,
    phase_failed: usize,
    best_phase_deg: f64,
    current_failed: usize,
    least_current_a: f64,
}

impl FloorTally {
    fn new() -> Self {
        Self {
            candidates: 0,
            modulus_failed: 0,
            best_modulus: f64::NEG_INFINITY,
            gain_failed: 0,
            phase_failed: 0,
            best_phase_deg: f64::NEG_INFINITY,
            current_failed: 0,
            least_current_a: f64::INFINITY,
        }
    }

    fn count(&mut self, f: &Figures, rules: &AutotuneRules, limit_a: f64) {
        self.candidates += 1;
        self.best_modulus = self.best_modulus.max(f.modulus_margin);
        if f.modulus_margin < rules.min_modulus_margin {
            self.modulus_failed += 1;
        }
        if f.gain_margin_db
            .is_some_and(|g| g < rules.min_gain_margin_db)
        {
            self.gain_failed += 1;
        }
        let phase = f.phase_margin_deg.unwrap_or(f64::NEG_INFINITY);
        self.best_phase_deg = self.best_phase_deg.max(phase);
        if phase < rules.min_phase_margin_deg {
            self.phase_failed += 1;
        }
        let crest_current = rules.current_crest * f.current_rms_a;
        self.least_current_a = self.least_current_a.min(crest_current);
        if crest_current > limit_a {
            self.current_failed += 1;
        }
    }

    fn describe(&self, rules: &AutotuneRules, limit_a: f64) -> String {
        format!(
            "of {} candidates, {} below the modulus margin floor {} (best {:.3}), {} below the \
             gain margin floor {} dB, {} below the phase margin floor {}° (best {:.1}°), {} \
             above the current limit {} A at crest {} (least {:.2} A)",
            self.candidates,
            self.modulus_failed,
            rules.min_modulus_margin,
            self.best_modulus,
            self.gain_failed,
            rules.min_gain_margin_db,
            self.phase_failed,
            rules.min_phase_margin_deg,
            self.best_phase_deg,
            self.current_failed,
            limit_a,
            rules.current_crest,
            self.least_current_a
        )
    }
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
    // The search ranks on the coarse grid; what is reported comes from the fine one.
    let fine = Grid::new(settings, spectrum, lines);
    let grid = fine.coarse();
    let t = settings.sample_period_s();
    let method = settings.sampling.discretisation;
    let limit_a = settings.actuator.current_limit_a;
    let mut evaluated = 0;
    let mut tally = FloorTally::new();
    let mut evaluate = |fc: f64, gamma: f64| -> Option<(Candidate, Settings)> {
        let (s, pid) = candidate_settings(settings, fc, gamma, lines, &peaks);
        let design = s.controller_designs().c_mp;
        let discrete = design.discretise(t, method).ok()?;
        evaluated += 1;
        let f = grid.evaluate(&discrete);
        tally.count(&f, rules, limit_a);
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
    let tally = tally;
    candidates.sort_by(|a, b| a.0.predicted_nm.total_cmp(&b.0.predicted_nm));
    let plant = settings.plant();
    let limits = GateLimits {
        min_modulus_margin: rules.min_modulus_margin,
        ..GateLimits::from_modulus_margin(rules.min_modulus_margin)
    };
    let features: Vec<f64> = lines.iter().map(|l| l.freq_hz).collect();
    let mut last_failure = tally.describe(rules, limit_a);
    for (mut candidate, s) in candidates.into_iter().take(40) {
        let designs = s.controller_designs();
        // The plant on the grids of the gate and of both proofs, evaluated once for all three.
        let table = Arc::new(PlantTable::for_designs(
            &[&designs.c_m, &designs.c_mp],
            &plant,
            t,
            &features,
        ));
        let design = designs.c_mp;
        let (gate, _) =
            gate_sampled_loop(&design, &plant, t, method, &limits, &features, Some(&table))
                .map_err(|e| AutotuneError::Build(e.to_string()))?;
        if !gate.passed() {
            last_failure = gate.failed.join("; ");
            continue;
        }
        // What rt-loop's `Settings::build` will prove of it (C_30 and C_60 do not change).
        if s.prove_tracking_on(&table).is_err() {
            continue;
        }
        let discrete = design
            .discretise(t, method)
            .map_err(|e| AutotuneError::Build(e.to_string()))?;
        let f = fine.evaluate(&discrete);
        if !passes(&f, rules, limit_a) {
            last_failure = "a margin or the current limit, on the fine grid".to_owned();
            continue;
        }
        candidate.predicted_nm = f.predicted_nm;
        candidate.current_rms_a = f.current_rms_a;
        candidate.modulus_margin = f.modulus_margin;
        candidate.gain_margin_db = f.gain_margin_db;
        candidate.phase_margin_deg = f.phase_margin_deg;
        let configured = {
            let discrete = settings
                .controller_designs()
                .c_mp
                .discretise(t, method)
                .map_err(|e| AutotuneError::Build(e.to_string()))?;
            let f = fine.evaluate(&discrete);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::auto_peaks::model_lines;

    /// The coarse grid the search ranks on gives the fine grid's prediction within 0.3 %,
    /// and the same margins, for the paper's C_m and C_mp and a tuned-like candidate.
    #[test]
    fn the_coarse_grid_ranks_as_the_fine_one() {
        let settings = Settings::paper();
        let lines = model_lines(&settings);
        let grid: Vec<f64> = (1..5_000).map(|k| 2.0 * f64::from(k)).collect();
        let spectrum = DisturbanceSpectrum::from_model(&settings, grid).unwrap();
        let fine = Grid::new(&settings, &spectrum, &lines);
        let coarse = fine.coarse();
        assert!(coarse.f_hz.len() * 4 < fine.f_hz.len());
        let peaks = AutoPeakRules::from_settings(&settings);
        let t = settings.sample_period_s();
        let method = settings.sampling.discretisation;
        let controllers = settings.discrete_controllers().unwrap();
        let tuned = candidate_settings(&settings, 394.0, 10.0, &lines, &peaks)
            .0
            .controller_designs()
            .c_mp
            .discretise(t, method)
            .unwrap();
        for controller in [&controllers.c_m, &controllers.c_mp, &tuned] {
            let (c, f) = (coarse.evaluate(controller), fine.evaluate(controller));
            assert!(
                (c.predicted_nm / f.predicted_nm - 1.0).abs() < 0.003,
                "{}: coarse {} fine {}",
                controller.name,
                c.predicted_nm,
                f.predicted_nm
            );
            assert!((c.current_rms_a / f.current_rms_a - 1.0).abs() < 0.01);
            assert_eq!(c.phase_margin_deg, f.phase_margin_deg);
            assert_eq!(c.gain_margin_db, f.gain_margin_db);
            assert!((c.modulus_margin / f.modulus_margin - 1.0).abs() < 0.01);
        }
    }
}
