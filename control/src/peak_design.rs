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
        let (rule_zeros, rule) = zeros_by_rule(
            request.freq_hz,
            crossover_hz,
            rules.lhp_up_to_crossover_ratio,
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

/// The zero location of Sec. IV-B for a line at `freq_hz` in a loop that
/// crosses over at `crossover_hz`: LHP zeros "below or slightly above ω_c"
/// (up to `lhp_up_to_crossover_ratio · f_c`), RHP zeros above; with the rule
/// in words. A NaN crossover (a loop without one) gives RHP.
pub fn zeros_by_rule(
    freq_hz: f64,
    crossover_hz: f64,
    lhp_up_to_crossover_ratio: f64,
) -> (PeakZeros, String) {
    let limit = lhp_up_to_crossover_ratio * crossover_hz;
    let zeros = if freq_hz <= limit {
        PeakZeros::Lhp
    } else {
        PeakZeros::Rhp
    };
    let rule = format!(
        "{:.1} Hz is {} {:.2} × f_c = {:.1} Hz: {} zeros (Sec. IV-B)",
        freq_hz,
        if zeros == PeakZeros::Lhp {
            "at or below"
        } else {
            "above"
        },
        lhp_up_to_crossover_ratio,
        limit,
        zeros.as_str().to_uppercase(),
    );
    (zeros, rule)
}

/// What a sampled loop must show before it may run (issue 22, item 3):
/// the limits of [`gate_sampled_loop`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct GateLimits {
    /// min |1 + L| at least this (`peak_design.min_modulus_margin`).
    pub min_modulus_margin: f64,
    /// max |S| at most this (dB).
    pub max_s_peak_db: f64,
    /// Every phase crossover at least this far from 0 dB (|GM|, dB).
    pub min_gain_margin_db: f64,
}

impl GateLimits {
    /// The limits a modulus margin `m` implies: |S| ≤ 1/m, and, since
    /// |1 + L| ≥ m where L is real and negative, |GM| ≥ 20 log10(1 + m)
    /// (the smaller of the two sides' bounds, −20 log10(1 − m) above and
    /// 20 log10(1 + m) below). With these defaults the modulus margin is the
    /// check that decides; a caller may tighten the other two.
    pub fn from_modulus_margin(min_modulus_margin: f64) -> Self {
        Self {
            min_modulus_margin,
            max_s_peak_db: -20.0 * min_modulus_margin.log10(),
            min_gain_margin_db: 20.0 * (1.0 + min_modulus_margin).log10(),
        }
    }
}

/// The figures of a gated sampled loop, and which checks it failed.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GateReport {
    /// All closed-loop poles inside the unit circle.
    pub stable: bool,
    /// The largest closed-loop pole magnitude |z|.
    pub worst_pole: f64,
    /// min |1 + L|.
    pub modulus_margin: f64,
    /// Where (Hz).
    pub modulus_margin_hz: f64,
    /// max 20 log10 |S| (dB).
    pub s_peak_db: f64,
    /// The phase crossover's gain margin closest to 0 dB (dB), if any.
    pub gain_margin_db: Option<f64>,
    /// Where (Hz).
    pub gain_margin_hz: Option<f64>,
    /// The gain crossover with the smallest phase margin (Hz).
    pub crossover_hz: Option<f64>,
    /// Its phase margin (°).
    pub phase_margin_deg: Option<f64>,
    /// Each failed check, naming it and by how much; empty if it passed.
    pub failed: Vec<String>,
}

impl GateReport {
    /// No check failed.
    pub fn passed(&self) -> bool {
        self.failed.is_empty()
    }
}

/// Gates the sampled loop of `design` on `plant` (controller, one-sample
/// delay, ZOH plant: what runs; the same loop [`crate::Settings::build`]
/// proves): stable, modulus margin, |S| peak and gain margins against
/// `limits`, on the analysis grid refined at every resonance of the loop
/// (and at `features`, e.g. the lines a peak filter is placed on).
pub fn gate_sampled_loop(
    design: &ControllerDesign,
    plant: &Plant,
    sample_period_s: f64,
    method: Method,
    limits: &GateLimits,
    features: &[f64],
    plant_table: Option<&std::sync::Arc<crate::analysis::PlantTable>>,
) -> Result<(GateReport, DiscreteLoop), BlockError> {
    let discrete = design.discretise(sample_period_s, method)?;
    let mut all_features = loop_features(design, plant);
    all_features.extend_from_slice(features);
    let grid = analysis_grid(
        analysis::F_MIN_HZ,
        0.5 / sample_period_s * 0.9999,
        &all_features,
    );
    // The plant's response on the grid once (a complex LU per point is most of the
    // cost): the caller's table where it has one (its grid holds this one's points),
    // else this grid's; crossings refined between grid points compute theirs.
    let table = plant_table.map_or_else(
        || {
            std::sync::Arc::new(crate::analysis::PlantTable::new(
                plant,
                sample_period_s,
                grid.clone(),
            ))
        },
        std::sync::Arc::clone,
    );
    let sampled = DiscreteLoop::new(&discrete, plant).with_plant_table(table);
    let (stable, worst_pole) = sampled.stability();
    let figures = analysis::frequency_figures(|f| sampled.response(f), &grid);
    let mut failed = Vec::new();
    if !stable {
        failed.push(format!(
            "sampled loop unstable: worst closed-loop pole |z| = {worst_pole:.6} (must be < 1, \
             over by {:.2e})",
            worst_pole - 1.0
        ));
    }
    if figures.modulus_margin < limits.min_modulus_margin {
        failed.push(format!(
            "modulus margin {:.3} at {:.1} Hz below the minimum {:.3} (short by {:.3})",
            figures.modulus_margin,
            figures.modulus_margin_hz,
            limits.min_modulus_margin,
            limits.min_modulus_margin - figures.modulus_margin
        ));
    }
    if figures.s_peak_db > limits.max_s_peak_db {
        failed.push(format!(
            "|S| peak {:.2} dB at {:.1} Hz above the maximum {:.2} dB (over by {:.2} dB)",
            figures.s_peak_db,
            figures.modulus_margin_hz,
            limits.max_s_peak_db,
            figures.s_peak_db - limits.max_s_peak_db
        ));
    }
    for crossing in &figures.phase_crossovers {
        if crossing.gain_margin_db.abs() < limits.min_gain_margin_db {
            failed.push(format!(
                "gain margin {:.2} dB at {:.1} Hz within ±{:.2} dB of 0 dB (short by {:.2} dB)",
                crossing.gain_margin_db,
                crossing.hz,
                limits.min_gain_margin_db,
                limits.min_gain_margin_db - crossing.gain_margin_db.abs()
            ));
        }
    }
    Ok((
        GateReport {
            stable,
            worst_pole,
            modulus_margin: figures.modulus_margin,
            modulus_margin_hz: figures.modulus_margin_hz,
            s_peak_db: figures.s_peak_db,
            gain_margin_db: figures.gain_margin_db,
            gain_margin_hz: figures.gain_margin_hz,
            crossover_hz: figures.crossover_hz,
            phase_margin_deg: figures.phase_margin_deg,
            failed,
        },
        sampled,
    ))
}

fn base_peak_count(base: &ControllerDesign) -> usize {
    base.blocks
        .iter()
        .filter(|b| b.name.starts_with("peak"))
        .count()
}
