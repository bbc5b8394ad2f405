//! The peak-filter design method of Sec. IV-B to IV-D.
//!
//! For each narrow-band disturbance: pick the zero location by the
//! disturbance's place relative to the crossover (LHP zeros below or
//! slightly above ω_c, RHP zeros only well above it, Sec. IV-B), verify the
//! closed loop (discrete and continuous poles, modulus margin), fall back to
//! the other location if the rule's choice fails, and report where |δS| of
//! eq. (14) amplifies (Sec. IV-C, Fig. 8).

use crate::analysis::{self, DiscreteLoop, analysis_grid, loop_features};
use crate::blocks::{PeakZeros, peak_filter};
use crate::controller::{Block, BlockError, ControllerDesign};
use crate::discretise::Method;
use crate::plant::Plant;
use serde::Serialize;

/// One disturbance line to reject.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PeakRequest {
    /// Disturbance frequency ω_p/2π (Hz).
    pub freq_hz: f64,
    /// Height d_p.
    pub d_p: f64,
    /// Width ζ_p.
    pub zeta_p: f64,
}

/// The thresholds of the method.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PeakRules {
    /// LHP zeros for `freq ≤ ratio · f_c`.
    pub lhp_up_to_crossover_ratio: f64,
    /// Minimum acceptable modulus margin of the sampled loop.
    pub min_modulus_margin: f64,
}

/// A band where |δS| > 1: the filter makes rejection worse there.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Amplification {
    /// Lower edge (Hz).
    pub lo_hz: f64,
    /// Upper edge (Hz).
    pub hi_hz: f64,
    /// Largest |δS| in the band (dB).
    pub peak_db: f64,
    /// Where (Hz).
    pub peak_hz: f64,
}

/// One evaluated zero location.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PeakCandidate {
    /// Zero location tried.
    pub zeros: PeakZeros,
    /// Sampled loop stable.
    pub discrete_stable: bool,
    /// Largest closed-loop pole magnitude of the sampled loop.
    pub discrete_worst_pole: f64,
    /// Continuous loop (Padé delay) stable.
    pub continuous_stable: bool,
    /// Modulus margin of the sampled loop.
    pub modulus_margin: f64,
    /// |δS| at the disturbance frequency (dB, negative = better).
    pub delta_s_at_peak_db: f64,
    /// The amplification band around the peak (the largest |δS|).
    pub amplification: Option<Amplification>,
    /// Why it was refused, if it was.
    pub refused: Option<String>,
}

/// The outcome for one request.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PeakChoice {
    /// What was asked.
    pub request: PeakRequest,
    /// Crossover of the loop the filter joins (Hz).
    pub crossover_hz: f64,
    /// The zero location the rule of Sec. IV-B gives.
    pub rule_zeros: PeakZeros,
    /// The rule in words.
    pub rule: String,
    /// The accepted location, if any.
    pub chosen: Option<PeakZeros>,
    /// Candidates in the order tried.
    pub candidates: Vec<PeakCandidate>,
}

/// The report of [`design_peak_filters`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PeakDesignReport {
    /// One per request, in order.
    pub choices: Vec<PeakChoice>,
    /// Every request got a filter.
    pub accepted: bool,
    /// The resulting controller (base plus every accepted filter).
    #[serde(skip)]
    pub design: ControllerDesign,
}

fn amplification_band(grid: &[f64], delta: &[f64]) -> Option<Amplification> {
    let (peak_index, &peak) = delta.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if peak <= 1.0 {
        return None;
    }
    let mut lo = peak_index;
    while lo > 0 && delta[lo - 1] > 1.0 {
        lo -= 1;
    }
    let mut hi = peak_index;
    while hi + 1 < delta.len() && delta[hi + 1] > 1.0 {
        hi += 1;
    }
    Some(Amplification {
        lo_hz: grid[lo],
        hi_hz: grid[hi],
        peak_db: 20.0 * peak.log10(),
        peak_hz: grid[peak_index],
    })
}

/// Adds one peak filter per request to `base`, choosing the zero location
/// by the method of Sec. IV-B and verifying each step.
pub fn design_peak_filters(
    base: &ControllerDesign,
    plant: &Plant,
    sample_period_s: f64,
    method: Method,
    requests: &[PeakRequest],
    rules: &PeakRules,
) -> Result<PeakDesignReport, BlockError> {
    let mut current = base.clone();
    let mut choices = Vec::new();
    let nyquist = 0.5 / sample_period_s;
    for (index, request) in requests.iter().enumerate() {
        let before = current.discretise(sample_period_s, method)?;
        let before_loop = DiscreteLoop::new(&before, plant);
        let base_analysis = analysis::analyse(&current, &before, plant);
        let crossover_hz = base_analysis.discrete.crossover_hz.unwrap_or(f64::NAN);
        let limit = rules.lhp_up_to_crossover_ratio * crossover_hz;
        let rule_zeros = if request.freq_hz <= limit {
            PeakZeros::Lhp
        } else {
            PeakZeros::Rhp
        };
        let rule = format!(
            "{:.1} Hz is {} {:.2} × f_c = {:.1} Hz: {} zeros (Sec. IV-B)",
            request.freq_hz,
            if rule_zeros == PeakZeros::Lhp {
                "at or below"
            } else {
                "above"
            },
            rules.lhp_up_to_crossover_ratio,
            limit,
            rule_zeros.as_str().to_uppercase(),
        );
        let mut candidates = Vec::new();
        let mut chosen = None;
        for zeros in [rule_zeros, rule_zeros.other()] {
            let block = Block {
                name: format!("peak{}", index + 1 + base_peak_count(base)),
                section: peak_filter(request.freq_hz, request.zeta_p, request.d_p, zeros),
            };
            let candidate = current.with_blocks(&current.name, [block]);
            let discrete = candidate.discretise(sample_period_s, method)?;
            let figures = analysis::analyse(&candidate, &discrete, plant);
            let after_loop = DiscreteLoop::new(&discrete, plant);
            let mut features = loop_features(&candidate, plant);
            features.push(request.freq_hz);
            let grid = analysis_grid(analysis::F_MIN_HZ, nyquist * 0.9999, &features);
            let delta: Vec<f64> = grid
                .iter()
                .map(|&f| analysis::delta_s(before_loop.response(f), after_loop.response(f)))
                .collect();
            let at_peak = analysis::delta_s(
                before_loop.response(request.freq_hz),
                after_loop.response(request.freq_hz),
            );
            let refused = if !figures.discrete.stable {
                Some(format!(
                    "sampled loop unstable (worst pole |z| = {:.6})",
                    figures.discrete.worst_pole
                ))
            } else if !figures.continuous.stable {
                Some(format!(
                    "continuous loop unstable (worst pole Re = {:.3} 1/s)",
                    figures.continuous.worst_pole
                ))
            } else if figures.discrete.modulus_margin < rules.min_modulus_margin {
                Some(format!(
                    "modulus margin {:.3} below the minimum {:.3}",
                    figures.discrete.modulus_margin, rules.min_modulus_margin
                ))
            } else {
                None
            };
            let accepted = refused.is_none();
            candidates.push(PeakCandidate {
                zeros,
                discrete_stable: figures.discrete.stable,
                discrete_worst_pole: figures.discrete.worst_pole,
                continuous_stable: figures.continuous.stable,
                modulus_margin: figures.discrete.modulus_margin,
                delta_s_at_peak_db: 20.0 * at_peak.log10(),
                amplification: amplification_band(&grid, &delta),
                refused,
            });
            if accepted {
                chosen = Some(zeros);
                current = candidate;
                break;
            }
        }
        choices.push(PeakChoice {
            request: *request,
            crossover_hz,
            rule_zeros,
            rule,
            chosen,
            candidates,
        });
    }
    let accepted = choices.iter().all(|c| c.chosen.is_some());
    Ok(PeakDesignReport {
        choices,
        accepted,
        design: current,
    })
}

fn base_peak_count(base: &ControllerDesign) -> usize {
    base.blocks
        .iter()
        .filter(|b| b.name.starts_with("peak"))
        .count()
}
