//! The identification's own settings, with the defaults this crate was
//! sized for (the paper's loop, noise and limits). Not part of
//! `config/paper.toml`: everything about the plant and the loop comes from
//! `control::Settings`; this only says how to measure and fit it.

use serde::{Deserialize, Serialize};

/// How the identification measures and fits. [`IdentConfig::default`] is
/// the plan of the crate documentation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IdentConfig {
    /// The band identified and compared (Hz): lines are placed in it and the
    /// deviation is reported over it.
    pub band_hz: [f64; 2],
    /// Sample time for the whole identification (s): every pass's settling
    /// and record together.
    pub budget_s: f64,
    /// The first, log-spaced pass.
    pub first_pass: FirstPassConfig,
    /// The passes that concentrate lines around the modes found.
    pub refine_pass: RefinePassConfig,
    /// The excitation's peak current (through C·S of the identification
    /// loop) may use this fraction of `actuator.current_limit_a`; the rest
    /// is left for the loop's own disturbance rejection.
    pub current_fraction: f64,
    /// The excitation's peak at the sensor (through T) may use this
    /// fraction of half the sensor range; the rest is left for the
    /// disturbance.
    pub output_fraction: f64,
    /// A line with γ² below this is marked `poor_coherence` (kept in the
    /// fit with its weight). 0.5: the noise carries as much power as the
    /// excitation's response in one period.
    pub poor_coherence: f64,
    /// Seed of the random phases the crest-factor reduction starts from.
    pub phase_seed: u64,
    /// How the model is fitted.
    pub fit: FitConfig,
    /// How notches are proposed from the fitted modes.
    pub notch_rule: NotchRuleConfig,
}

/// The notch rule of Sec. IV-A calibrated on Table II against Table I
/// (`crate::notches`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NotchRuleConfig {
    /// Only resonances above this multiple of the crossover of the
    /// configured C_m (on the fitted plant) are notched: the parasitic
    /// dynamics "beyond 2 kHz" of a 270-290 Hz loop.
    pub above_crossover_ratio: f64,
    /// A resonance with ζ below this gets a notch of its own (Table I:
    /// 4500 Hz, ζ 0.003; the 0.02-0.03 modes are grouped).
    pub sharp_zeta: f64,
    /// Other resonances within this ratio of a group's lowest are one
    /// group (Table I: 2750/2250 = 1.22).
    pub cluster_ratio: f64,
    /// A group's notch is at least this many times as wide (ζ_n) as the
    /// group's farthest resonance's relative distance from its centre.
    pub cluster_cover: f64,
    /// A group's notch at this factor times the geometric mean of its
    /// lowest and highest resonance (Table II: 2550/√(2250·2750) = 1.025).
    pub cluster_centre_factor: f64,
    /// ζ_n of a group's notch (Table II: 0.2).
    pub cluster_zeta: f64,
    /// η_n of a group's notch (Table II: 0.05).
    pub cluster_eta: f64,
    /// A lone resonance's notch at this factor times its frequency (Table
    /// II: 5000/4500).
    pub single_centre_factor: f64,
    /// ζ_n of a lone resonance's notch (Table II: 0.5).
    pub single_zeta: f64,
    /// η_n of a lone resonance's notch (Table II: 0.1).
    pub single_eta: f64,
    /// The modulus-margin floor of a proposal; `None`: the settings'
    /// `peak_design.min_modulus_margin`.
    pub min_modulus_margin: Option<f64>,
}

/// The first pass: log-spaced lines over the band.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FirstPassConfig {
    /// Number of log-spaced lines.
    pub lines: usize,
    /// Multisine period (samples); 4000 at 20 kHz = 0.2 s, 5 Hz bins, as
    /// the experiment's identification.
    pub period: usize,
    /// Periods dropped before the record (the loop's transient).
    pub settle_periods: usize,
    /// Periods recorded and averaged.
    pub record_periods: usize,
    /// Design relative standard error of T̂ per line (before the current and
    /// sensor limits): sets the amplitudes.
    pub target_rel_sigma: f64,
}

/// A refining pass: lines concentrated around each mode of the preliminary
/// fit, plus a sparse log-spaced background.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefinePassConfig {
    /// Multisine period (samples): 20 000 at 20 kHz = 1 s, 1 Hz bins. The
    /// period is lengthened (whole multiples) if the narrowest mode's
    /// half-power half-width ζf is below `min_bins_per_half_width` bins.
    pub period: usize,
    /// Periods dropped before the record (the transient after the switch).
    pub settle_periods: usize,
    /// Log-spaced background lines over the band (the mass line, the delay
    /// and the low-passes between the modes).
    pub background_lines: usize,
    /// Lines around each mode at these offsets from its frequency, in units
    /// of its half-power half-width ζf (0 and ± each value); the dense part
    /// (|u| ≤ 1) is widened to ±3σ of the preliminary frequency when that
    /// is uncertain.
    pub offsets: Vec<f64>,
    /// The target: at least this many lines within ±ζf of every mode.
    pub min_lines_in_half_power: usize,
    /// Lengthen the period until ζf is at least this many bins.
    pub min_bins_per_half_width: f64,
    /// Design relative standard error of T̂ per line.
    pub target_rel_sigma: f64,
    /// Where the limits cap the lines, none is left above this relative
    /// standard error of T̂; the others' common cap pays for it. The fit is
    /// judged to 1 dB / 5° against every line of this pass, some 90 lines,
    /// so against the largest of ~180 noisy components, which lands near
    /// 3σ: 0.03 (1.7°) put that at 5° and failed about one run in eight
    /// (6.0° seen in CI); 0.02 (0.17 dB / 1.15°) puts 5° at 4.3σ (study:
    /// `cargo run --release -p ident --example fit_spread`).
    pub max_rel_sigma: f64,
    /// Further refining passes at most (the first is always planned if the
    /// budget allows).
    pub max_passes: usize,
    /// A refining pass is planned only if at least this many periods fit in
    /// the remaining budget.
    pub min_record_periods: usize,
}

/// Low-pass and delay treatment in the fit (identifiability).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LowPassFit {
    /// The low-passes are the configured ones (component data), not fitted.
    Fixed,
    /// One scale factor on all low-pass corners (their ratios as
    /// configured) is fitted with a weak log-normal prior around the
    /// configured corners (`low_pass_prior_sigma`).
    ScaledWithPrior,
    /// As `ScaledWithPrior` without the prior.
    Scaled,
}

/// How the model of eq. (1)-(2) is fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitConfig {
    /// What is fitted of the low-passes.
    pub low_pass: LowPassFit,
    /// 1σ of ln(corner scale) in the prior: 0.2 is ±20 %.
    pub low_pass_prior_sigma: f64,
    /// A peak or dip is a feature if it stands out of |P̂|ω² by this much
    /// (dB) and by `min_prominence_sigmas` of its noise.
    pub min_prominence_db: f64,
    /// See `min_prominence_db`.
    pub min_prominence_sigmas: f64,
    /// A candidate mode (a zero pair at a dip, or a mode where the model
    /// misses most) is kept if it lowers χ² by at least this many times the
    /// residual variance `max(1, χ²/dof)` (two new parameters would lower
    /// it by about 2 by chance).
    pub candidate_acceptance: f64,
    /// Levenberg–Marquardt iterations at most per fit.
    pub max_iterations: usize,
}

impl Default for IdentConfig {
    fn default() -> Self {
        Self {
            band_hz: [200.0, 5000.0],
            budget_s: 60.0,
            first_pass: FirstPassConfig {
                lines: 60,
                period: 4000,
                settle_periods: 2,
                record_periods: 50,
                target_rel_sigma: 0.02,
            },
            refine_pass: RefinePassConfig {
                period: 20_000,
                settle_periods: 1,
                background_lines: 30,
                offsets: vec![0.35, 0.7, 1.0, 1.5, 2.2, 3.2, 4.5],
                min_lines_in_half_power: 3,
                min_bins_per_half_width: 2.0,
                target_rel_sigma: 0.0125,
                max_rel_sigma: 0.02,
                max_passes: 1,
                min_record_periods: 10,
            },
            current_fraction: 0.8,
            output_fraction: 0.4,
            poor_coherence: 0.5,
            phase_seed: 7,
            fit: FitConfig {
                low_pass: LowPassFit::ScaledWithPrior,
                low_pass_prior_sigma: 0.2,
                min_prominence_db: 1.0,
                min_prominence_sigmas: 5.0,
                candidate_acceptance: 30.0,
                max_iterations: 100,
            },
            notch_rule: NotchRuleConfig {
                above_crossover_ratio: 3.0,
                sharp_zeta: 0.01,
                cluster_ratio: 1.6,
                cluster_cover: 1.2,
                cluster_centre_factor: 2550.0 / (2250.0f64 * 2750.0).sqrt(),
                cluster_zeta: 0.2,
                cluster_eta: 0.05,
                single_centre_factor: 5000.0 / 4500.0,
                single_zeta: 0.5,
                single_eta: 0.1,
                min_modulus_margin: None,
            },
        }
    }
}
