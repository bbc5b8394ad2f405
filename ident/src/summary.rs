//! What an identification hands on: the fitted table beside the configured
//! plant (Table I on the paper's settings) with confidence intervals, the
//! figures the experiment's JSON carries (issue 15: `fitted_modes`,
//! `fitted_delay_s`, `fit_max_db`, `fit_max_deg`, `lines`,
//! `proposed_notches`), the notch proposal with its loop figures, and the
//! fitted model as a `[plant]` settings fragment that
//! `control::Settings::with_plant_toml` loads.
//!
//! `fit_max_db` / `fit_max_deg` compare the fitted model with the measured
//! P̂ of the **last** pass over the band (its 1 Hz bins resolve the modes;
//! its long record makes it the finest measurement): the coarse first pass,
//! whose top lines have a 1σ of up to 2-3 dB, is what the modes were found
//! in, not what the model is judged on. The deviation from every line of
//! every pass is reported beside it, also in units of each line's own 1σ.

use crate::IdentError;
use crate::config::NotchRuleConfig;
use crate::fit::{Deviation, Estimate, FitReport};
use crate::model::{ModalPair, ModelParams, PairKind};
use crate::notches::{NotchProposal, propose_notches};
use crate::session::IdentReport;
use control::Settings;
use control::config::{ModeSettings, NotchSettings, PlantSettings};
use serde::Serialize;

/// A mode pair as the settings write it: `p = +1` a pole pair, `−1` a zero
/// pair; a negative `freq_hz` with `p = −1` is a right-half-plane zero pair
/// (Table I's printed sign, `mode_sign = "literal"`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ModeEntry {
    /// ω_{s,i}/2π (Hz), signed as in the settings.
    pub freq_hz: f64,
    /// ζ_i.
    pub zeta: f64,
    /// p_i of eq. (2).
    pub p: i32,
}

impl ModeEntry {
    /// The settings' form of a mode pair.
    pub fn of(m: &ModalPair) -> Self {
        Self {
            freq_hz: if m.kind == PairKind::RhpZero {
                -m.freq_hz
            } else {
                m.freq_hz
            },
            zeta: m.zeta,
            p: m.kind.p(),
        }
    }
}

/// One fitted mode beside the configured one it corresponds to (same kind,
/// nearest frequency), if any.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModeRow {
    /// Pole pair, LHP or RHP zero pair.
    pub kind: PairKind,
    /// The configured mode (Table I on the paper's settings).
    pub configured: Option<ModeEntry>,
    /// |ω|/2π with its 95 % interval (Hz).
    pub freq_hz: Estimate,
    /// ζ with its 95 % interval.
    pub zeta: Estimate,
    /// (fitted − configured)/configured of |f|.
    pub freq_error_rel: Option<f64>,
    /// (fitted − configured)/configured of ζ.
    pub zeta_error_rel: Option<f64>,
    /// Measured lines within ±ζf.
    pub lines_within_half_power: usize,
}

/// A scalar parameter beside its configured value.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ParamRow {
    /// The configured value.
    pub configured: f64,
    /// The fit, with its 95 % interval.
    pub fitted: Estimate,
    /// (fitted − configured)/configured.
    pub error_rel: f64,
}

impl ParamRow {
    fn new(configured: f64, fitted: &Estimate) -> Self {
        Self {
            configured,
            fitted: fitted.clone(),
            error_rel: fitted.value / configured - 1.0,
        }
    }
}

/// The fitted model of eq. (1)-(2) beside the configured one.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FittedTable {
    /// G_p (µm/(A s²)).
    pub gain_um_per_a_s2: ParamRow,
    /// τ (s).
    pub delay_s: ParamRow,
    /// The low-pass corners (Hz), where both have the same number.
    pub low_pass_hz: Vec<ParamRow>,
    /// The mode pairs, increasing in frequency.
    pub modes: Vec<ModeRow>,
    /// Configured modes no fitted mode corresponds to.
    pub unmatched_configured: Vec<ModeEntry>,
}

/// The result of an identification as the tools and the experiment report
/// it (the JSON keys of issue 15 first).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct IdentSummary {
    /// The fitted mode pairs, increasing in |f|.
    pub fitted_modes: Vec<ModeEntry>,
    /// The fitted total delay τ (s).
    pub fitted_delay_s: f64,
    /// max |dB| of the fitted model against the last pass's P̂ over the band.
    pub fit_max_db: f64,
    /// max |°| likewise.
    pub fit_max_deg: f64,
    /// Lines measured (every pass).
    pub lines: usize,
    /// The proposed notches (eq. (10), Table II's fields), whether or not
    /// accepted; never switched in.
    pub proposed_notches: Vec<NotchSettings>,
    /// The proposal's loop is stable and above the margin floor.
    pub notches_accepted: bool,
    /// Why the proposal was refused.
    pub notches_refused: Option<String>,
    /// Sample time the passes took, settling included (s).
    pub sample_time_s: f64,
    /// The band compared (Hz).
    pub band_hz: [f64; 2],
    /// Lines with poor coherence (kept in the fit with their weight).
    pub poor_coherence_lines: usize,
    /// The fitted model against every line of every pass.
    pub fit_all_lines: Deviation,
    /// The fitted model against the last pass (what `fit_max_*` are).
    pub fit_last_pass: Deviation,
    /// √(χ²/dof) of the fit: about 1 when the lines' uncertainties describe
    /// the scatter.
    pub residual_scale: f64,
    /// Every mode holds the planned number of lines within ±ζf.
    pub coverage_met: bool,
    /// The fitted table beside the configured plant.
    pub table: FittedTable,
    /// The notch proposal with the loop figures of C_m with the proposed
    /// and with the configured notches.
    pub notch_proposal: NotchProposal,
    /// The fitted model as a `[plant]` settings fragment.
    pub plant_toml: String,
}

/// Fitted and configured modes paired by kind and nearest frequency
/// (each configured mode used once, the closest pairs first).
fn match_modes(fitted: &[ModalPair], configured: &[ModalPair]) -> Vec<Option<usize>> {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (i, f) in fitted.iter().enumerate() {
        for (j, c) in configured.iter().enumerate() {
            if f.kind.p() == c.kind.p() {
                pairs.push(((f.freq_hz / c.freq_hz).ln().abs(), i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut out = vec![None; fitted.len()];
    let mut used = vec![false; configured.len()];
    for (_, i, j) in pairs {
        if out[i].is_none() && !used[j] {
            out[i] = Some(j);
            used[j] = true;
        }
    }
    out
}

/// The fitted table beside `configured`.
pub fn fitted_table(fit: &FitReport, configured: &ModelParams) -> FittedTable {
    let fitted_pairs: Vec<ModalPair> = fit
        .modes
        .iter()
        .map(|m| ModalPair {
            kind: m.kind,
            freq_hz: m.freq_hz.value,
            zeta: m.zeta.value,
        })
        .collect();
    let matches = match_modes(&fitted_pairs, &configured.modes);
    let modes: Vec<ModeRow> = fit
        .modes
        .iter()
        .zip(&matches)
        .map(|(m, j)| {
            let c = j.map(|j| configured.modes[j]);
            ModeRow {
                kind: m.kind,
                configured: c.as_ref().map(ModeEntry::of),
                freq_hz: m.freq_hz.clone(),
                zeta: m.zeta.clone(),
                freq_error_rel: c.map(|c| m.freq_hz.value / c.freq_hz - 1.0),
                zeta_error_rel: c.map(|c| m.zeta.value / c.zeta - 1.0),
                lines_within_half_power: m.lines_within_half_power,
            }
        })
        .collect();
    let unmatched_configured = (0..configured.modes.len())
        .filter(|j| !matches.contains(&Some(*j)))
        .map(|j| ModeEntry::of(&configured.modes[j]))
        .collect();
    let low_pass_hz = if fit.low_pass_hz.len() == configured.low_pass_hz.len() {
        fit.low_pass_hz
            .iter()
            .zip(&configured.low_pass_hz)
            .map(|(e, &c)| ParamRow::new(c, e))
            .collect()
    } else {
        Vec::new()
    };
    FittedTable {
        gain_um_per_a_s2: ParamRow::new(configured.gain_um_per_a_s2, &fit.gain_um_per_a_s2),
        delay_s: ParamRow::new(configured.delay_s, &fit.delay_s),
        low_pass_hz,
        modes,
        unmatched_configured,
    }
}

/// `[plant]` of `base` with the fitted model in it: gain, delay, low-passes
/// and the mode pairs (RHP zero pairs with a negative frequency and
/// `mode_sign = "literal"`); the mover's data and suspension, which the fit
/// does not see, kept from `base`.
pub fn plant_settings(model: &ModelParams, base: &PlantSettings) -> PlantSettings {
    PlantSettings {
        gain_um_per_a_s2: model.gain_um_per_a_s2,
        delay_s: model.delay_s,
        mode_sign: control::config::ModeSign::Literal,
        modes: model
            .modes
            .iter()
            .map(|m| {
                let e = ModeEntry::of(m);
                ModeSettings {
                    zeta: e.zeta,
                    freq_hz: e.freq_hz,
                    p: e.p,
                }
            })
            .collect(),
        low_pass_hz: model.low_pass_hz.clone(),
        ..base.clone()
    }
}

/// The fitted model as a `[plant]` TOML fragment
/// (`control::Settings::with_plant_toml` loads it back).
pub fn plant_toml(model: &ModelParams, base: &PlantSettings) -> Result<String, IdentError> {
    #[derive(Serialize)]
    struct Fragment {
        plant: PlantSettings,
    }
    let body = toml::to_string(&Fragment {
        plant: plant_settings(model, base),
    })
    .map_err(|e| IdentError::Fit(format!("the [plant] fragment: {e}")))?;
    Ok(format!(
        "# nanotrack: plant identified in closed loop (issue 15), eq. (1)-(2).\n\
         # Load with Settings::with_plant_toml; nothing is switched in automatically.\n{body}"
    ))
}

impl IdentSummary {
    /// The summary of `report` on `settings` (the configured plant is the
    /// reference column; its PID and notches the C_m the proposal is
    /// compared with), with notches proposed by `rule`.
    pub fn new(
        settings: &Settings,
        report: &IdentReport,
        rule: &NotchRuleConfig,
    ) -> Result<Self, IdentError> {
        let fit = &report.fit;
        let model = &fit.model;
        let proposal = propose_notches(settings, model, rule)?;
        let configured = ModelParams::from_plant(&settings.plant());
        Ok(Self {
            fitted_modes: model.modes.iter().map(ModeEntry::of).collect(),
            fitted_delay_s: model.delay_s,
            fit_max_db: report.deviation_last_pass.max_db,
            fit_max_deg: report.deviation_last_pass.max_deg,
            lines: report.points.len(),
            proposed_notches: proposal.settings(),
            notches_accepted: proposal.accepted,
            notches_refused: proposal.refused.clone(),
            sample_time_s: report.sample_time_s,
            band_hz: report.band_hz,
            poor_coherence_lines: report.points.iter().filter(|p| p.poor_coherence).count(),
            fit_all_lines: fit.deviation.clone(),
            fit_last_pass: report.deviation_last_pass.clone(),
            residual_scale: fit.residual_scale,
            coverage_met: report.coverage_met,
            table: fitted_table(fit, &configured),
            notch_proposal: proposal,
            plant_toml: plant_toml(model, &settings.plant)?,
        })
    }

    /// The fitted table beside the configured one, and the notch proposal
    /// with its loop figures, as plain text.
    pub fn table_text(&self) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let ci = |e: &Estimate, scale: f64, digits: usize| {
            format!(
                "{:.d$} [{:.d$}, {:.d$}]",
                e.value * scale,
                e.ci95[0] * scale,
                e.ci95[1] * scale,
                d = digits
            )
        };
        let pct = |x: Option<f64>| x.map_or("-".to_owned(), |x| format!("{:+.2} %", 100.0 * x));
        let _ = writeln!(
            out,
            "{:<16} {:>10} {:>7}   {:<30} {:<30} {:>9} {:>9} {:>5}",
            "mode", "config Hz", "ζ", "fitted Hz [95 %]", "fitted ζ [95 %]", "Δf", "Δζ", "lines"
        );
        for r in &self.table.modes {
            let (cf, cz) = r.configured.map_or(("-".to_owned(), "-".to_owned()), |c| {
                (format!("{:.0}", c.freq_hz), format!("{:.3}", c.zeta))
            });
            let _ = writeln!(
                out,
                "{:<16} {:>10} {:>7}   {:<30} {:<30} {:>9} {:>9} {:>5}",
                r.kind.as_str(),
                cf,
                cz,
                ci(&r.freq_hz, 1.0, 1),
                ci(&r.zeta, 1.0, 5),
                pct(r.freq_error_rel),
                pct(r.zeta_error_rel),
                r.lines_within_half_power
            );
        }
        for c in &self.table.unmatched_configured {
            let _ = writeln!(out, "not found        {:>10.0} {:>7.3}", c.freq_hz, c.zeta);
        }
        let t = &self.table;
        let _ = writeln!(
            out,
            "G_p (µm/(A s²))  {:>10.4e} fitted {} ({})",
            t.gain_um_per_a_s2.configured,
            ci(&t.gain_um_per_a_s2.fitted, 1.0, 0),
            pct(Some(t.gain_um_per_a_s2.error_rel))
        );
        let _ = writeln!(
            out,
            "delay (µs)       {:>10.2} fitted {} ({})",
            t.delay_s.configured * 1e6,
            ci(&t.delay_s.fitted, 1e6, 2),
            pct(Some(t.delay_s.error_rel))
        );
        for lp in &t.low_pass_hz {
            let _ = writeln!(
                out,
                "low-pass (Hz)    {:>10.0} fitted {} ({})",
                lp.configured,
                ci(&lp.fitted, 1.0, 0),
                pct(Some(lp.error_rel))
            );
        }
        let _ = writeln!(
            out,
            "fit vs last pass P̂, {:.0}-{:.0} Hz: max {:.2} dB, {:.2}° ({} lines); vs every line: {:.2} dB, {:.2}° ({:.1} σ)",
            self.band_hz[0],
            self.band_hz[1],
            self.fit_max_db,
            self.fit_max_deg,
            self.fit_last_pass.lines,
            self.fit_all_lines.max_db,
            self.fit_all_lines.max_deg,
            self.fit_all_lines.max_sigmas
        );
        let _ = writeln!(
            out,
            "lines {} ({} poor coherence), sample time {:.1} s",
            self.lines, self.poor_coherence_lines, self.sample_time_s
        );
        let p = &self.notch_proposal;
        for n in &p.notches {
            let _ = writeln!(
                out,
                "proposed notch {:.0} Hz ζ {} η {} ({}: {:?} Hz)",
                n.notch.freq_hz, n.notch.zeta, n.notch.eta, n.rule, n.covers_hz
            );
        }
        let row = |name: &str, a: &control::analysis::LoopAnalysis| {
            let d = &a.discrete;
            format!(
                "C_m {name:<11} crossover {} Hz, PM {}°, GM {} dB, modulus margin {:.3}, stable {}",
                d.crossover_hz.map_or("-".into(), |v| format!("{v:.1}")),
                d.phase_margin_deg.map_or("-".into(), |v| format!("{v:.1}")),
                d.gain_margin_db.map_or("-".into(), |v| format!("{v:.1}")),
                d.modulus_margin,
                d.stable && a.continuous.stable
            )
        };
        let _ = writeln!(out, "{}", row("proposed", &p.proposed));
        let _ = writeln!(out, "{}", row("configured", &p.configured));
        let _ = match &p.refused {
            None => writeln!(
                out,
                "proposal accepted (modulus margin ≥ {:.2}); not switched in",
                p.min_modulus_margin
            ),
            Some(why) => writeln!(out, "proposal refused: {why}"),
        };
        out
    }
}
