//! Notch filters of eq. (10) proposed from the fitted modes, with the loop
//! figures of C_m with them, refused when the loop would be unstable or
//! below the margin floor. A proposal is advice: nothing here changes the
//! settings the loop runs with.
//!
//! # The rule (Sec. IV-A, Table II)
//!
//! Sec. IV-A cascades the tamed PID with notches "to compensate" the
//! parasitic structural dynamics beyond 2 kHz, two of them for "the
//! resonances around 2.5 kHz and 4.5 kHz", and gives no formula; Table II
//! against Table I is the rule's only calibration, and this module takes
//! it as that:
//!
//! * the resonances (fitted pole pairs, `p = +1`) well above the crossover
//!   (`above_crossover_ratio` × the lowest gain crossover of the
//!   configured C_m on the fitted plant) are the ones compensated; zero pairs need no notch;
//! * a sharp resonance (ζ below `sharp_zeta`: 4500 Hz, ζ 0.003, whose
//!   peak stands 1/(2ζ) = 44 dB above the mass line) gets a notch of its
//!   own; the others, whose frequencies lie within `cluster_ratio` of the
//!   lowest one of a group, are one group (2250 and 2750 Hz, ζ 0.03 and
//!   0.02);
//! * a group of several resonances gets one wide, deep notch at its centre:
//!   `f_n = cluster_centre_factor · √(f_lo f_hi)` (Table II: 2550 Hz for
//!   2250-2750 Hz, 2.5 % above their geometric mean), `ζ_n = 0.2`,
//!   `η_n = 0.05`, widened where needed so that its −3 dB band
//!   `f_n (1 ± ζ_n)` holds the whole group (`cluster_cover`);
//! * a lone resonance gets a wider, shallower notch above it:
//!   `f_n = single_centre_factor · f` (Table II: 5000 Hz for 4500 Hz),
//!   `ζ_n = 0.5`, `η_n = 0.1`: about −13 dB at the mode, kept when the mode
//!   drifts by ±10 %, and its phase lag at the crossover (below the notch)
//!   smaller than a notch centred on the mode would give.
//!
//! On Table I the rule gives Table II (to rounding). A proposal is then
//! proven the way Sec. IV-B to IV-D prove a peak filter
//! (`control::peak_design`): the sampled and the continuous loop of C_m with
//! the proposed notches on the **fitted** plant must be stable and keep a
//! modulus margin of at least the floor (`peak_design.min_modulus_margin`
//! unless the rule overrides it); the configured notches are analysed on
//! the same plant beside it.

use crate::IdentError;
use crate::config::NotchRuleConfig;
use crate::model::{ModelParams, PairKind};
use control::Settings;
use control::analysis::{LoopAnalysis, analyse};
use control::config::NotchSettings;
use serde::Serialize;

/// Why a notch is proposed: the resonances it compensates.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NotchRationale {
    /// The notch (eq. (10), the settings' fields).
    pub notch: NotchSettings,
    /// The fitted resonances it covers (Hz).
    pub covers_hz: Vec<f64>,
    /// `"group"` (several resonances) or `"single"`.
    pub rule: &'static str,
}

/// The notches proposed from a fitted model, and the loop figures that
/// decide whether they may be used.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NotchProposal {
    /// The proposed notches, increasing in frequency, with the resonances
    /// each covers.
    pub notches: Vec<NotchRationale>,
    /// The lowest gain crossover (Hz) of the configured C_m on the fitted
    /// plant, which `above_crossover_ratio` is taken of.
    pub reference_crossover_hz: f64,
    /// C_m (the configured PID) with the proposed notches, on the fitted
    /// plant.
    pub proposed: LoopAnalysis,
    /// C_m with the configured notches, on the fitted plant.
    pub configured: LoopAnalysis,
    /// The floor the modulus margin was held to.
    pub min_modulus_margin: f64,
    /// Stable (both loops) and above the floor.
    pub accepted: bool,
    /// Why not, when refused.
    pub refused: Option<String>,
}

impl NotchProposal {
    /// The proposed notches as the settings' `tracking.notches` take them.
    pub fn settings(&self) -> Vec<NotchSettings> {
        self.notches.iter().map(|n| n.notch.clone()).collect()
    }
}

/// C_m of `settings` with `notches` instead of the configured ones, analysed
/// on `plant`.
fn c_m_figures(
    settings: &Settings,
    notches: &[NotchSettings],
    plant: &control::Plant,
) -> Result<LoopAnalysis, IdentError> {
    let mut s = settings.clone();
    s.tracking.notches = notches.to_vec();
    let design = s.controller_designs().c_m;
    let discrete = design
        .discretise(s.sample_period_s(), s.sampling.discretisation)
        .map_err(|e| IdentError::Notch(format!("C_m with the notches: {e}")))?;
    Ok(analyse(&design, &discrete, plant))
}

/// The notches of the rule (module doc) for the resonances of `model`
/// above `min_hz`.
pub fn notches_by_rule(
    model: &ModelParams,
    min_hz: f64,
    rule: &NotchRuleConfig,
) -> Vec<NotchRationale> {
    let mut resonances: Vec<(f64, f64)> = model
        .modes
        .iter()
        .filter(|m| m.kind == PairKind::Pole && m.freq_hz > min_hz)
        .map(|m| (m.freq_hz, m.zeta))
        .collect();
    resonances.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut groups: Vec<Vec<f64>> = Vec::new();
    let mut sharp: Vec<Vec<f64>> = Vec::new();
    for (f, zeta) in resonances {
        if zeta < rule.sharp_zeta {
            sharp.push(vec![f]);
            continue;
        }
        match groups.last_mut() {
            Some(g) if f <= rule.cluster_ratio * g[0] => g.push(f),
            _ => groups.push(vec![f]),
        }
    }
    groups.extend(sharp);
    groups.sort_by(|a, b| a[0].total_cmp(&b[0]));
    groups
        .into_iter()
        .map(|g| {
            let (lo, hi) = (g[0], g[g.len() - 1]);
            let (notch, kind) = if g.len() > 1 {
                let freq_hz = rule.cluster_centre_factor * (lo * hi).sqrt();
                // Wide enough that the group lies inside its −3 dB band
                // with the margin `cluster_cover` (Table II's 0.2 holds
                // 2250-2750 Hz with room to spare).
                let reach = (1.0 - lo / freq_hz).max(hi / freq_hz - 1.0);
                (
                    NotchSettings {
                        freq_hz,
                        zeta: rule.cluster_zeta.max(rule.cluster_cover * reach),
                        eta: rule.cluster_eta,
                    },
                    "group",
                )
            } else {
                (
                    NotchSettings {
                        freq_hz: rule.single_centre_factor * lo,
                        zeta: rule.single_zeta,
                        eta: rule.single_eta,
                    },
                    "single",
                )
            };
            NotchRationale {
                notch,
                covers_hz: g,
                rule: kind,
            }
        })
        .collect()
}

/// Proposes notches for the fitted `model` by the rule and analyses C_m
/// with them against the configured notches, both on the fitted plant.
/// Refused (with the reason) when a notch would sit at or above Nyquist,
/// either loop is unstable, or the sampled loop's modulus margin is below
/// the floor. `settings` supplies the PID, the configured notches, the
/// sampling and the floor; it is not changed.
pub fn propose_notches(
    settings: &Settings,
    model: &ModelParams,
    rule: &NotchRuleConfig,
) -> Result<NotchProposal, IdentError> {
    let plant = model.plant();
    let configured = c_m_figures(settings, &settings.tracking.notches, &plant)?;
    // The loop's bandwidth: its lowest gain crossover (on a plant the
    // configured notches do not fit, the resonances add crossovers of
    // their own, kHz up, which are what is to be notched).
    let reference_crossover_hz = configured
        .discrete
        .gain_crossovers_hz
        .iter()
        .copied()
        .reduce(f64::min)
        .ok_or_else(|| {
            IdentError::Notch("the configured C_m has no crossover on the fitted plant".into())
        })?;
    let notches = notches_by_rule(
        model,
        rule.above_crossover_ratio * reference_crossover_hz,
        rule,
    );
    let floor = rule
        .min_modulus_margin
        .unwrap_or(settings.peak_design.min_modulus_margin);
    let nyquist = 0.5 * settings.sampling.fs_hz;
    let too_high = notches
        .iter()
        .find(|n| n.notch.freq_hz * (1.0 + n.notch.zeta) >= nyquist);
    let proposed_settings: Vec<NotchSettings> = notches.iter().map(|n| n.notch.clone()).collect();
    let proposed = c_m_figures(settings, &proposed_settings, &plant)?;
    let d = &proposed.discrete;
    let refused = if let Some(n) = too_high {
        Some(format!(
            "the notch at {:.0} Hz (ζ {}) reaches Nyquist ({nyquist:.0} Hz)",
            n.notch.freq_hz, n.notch.zeta
        ))
    } else if !d.stable {
        Some(format!(
            "sampled loop unstable (worst pole |z| = {:.6})",
            d.worst_pole
        ))
    } else if !proposed.continuous.stable {
        Some(format!(
            "continuous loop unstable (worst pole Re = {:.3} 1/s)",
            proposed.continuous.worst_pole
        ))
    } else if d.modulus_margin < floor {
        Some(format!(
            "modulus margin {:.3} (at {:.0} Hz) below the minimum {floor:.3}",
            d.modulus_margin, d.modulus_margin_hz
        ))
    } else {
        None
    };
    Ok(NotchProposal {
        notches,
        reference_crossover_hz,
        proposed,
        configured,
        min_modulus_margin: floor,
        accepted: refused.is_none(),
        refused,
    })
}
