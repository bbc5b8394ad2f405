//! P̂ with its uncertainty at every line of a pass.
//!
//! From the recorded excitation r and measurement y of one pass (after its
//! settling periods, a whole number of periods), the H1 estimate of
//! `T = y/r` over segments of one period (boxcar, no overlap: every line on
//! one bin, no leakage), its coherence γ² and the number of periods n give
//! per line (Bendat & Piersol, `spectra::frf::FrfPoint::random_error`):
//!
//! * the relative standard error of T, `ε_T = √((1 − γ²)/(2 n γ²))` (of |T|
//!   relative, and of ∠T in rad);
//! * `P̂ = z · T/(C (1 − T))` (`plant_from_t`, then `remove_delay` by one
//!   sample: the computation delay of the sampled loop), whose relative
//!   error is `ε_P = ε_T / |1 − T|` (`dP/P = dT/(T (1 − T))`).
//!
//! A line whose coherence is below [`IdentConfig::poor_coherence`](crate::IdentConfig)
//! is marked (`poor_coherence`), not dropped: the fit weights it by its
//! (large) ε_P like every other line.

use crate::IdentError;
use crate::plan::LinePlan;
use control::DiscreteController;
use num_complex::Complex64;
use serde::Serialize;
use spectra::frf;
use spectra::{WelchConfig, Window};

/// The smallest relative standard error assigned to a line: a coherence
/// of 1 to rounding would otherwise give it an infinite weight.
pub const MIN_REL_SIGMA: f64 = 1e-4;

/// One measured line.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct LinePoint {
    /// The pass that measured it (0 = first).
    pub pass: usize,
    /// Its frequency (Hz), a bin of the pass's period.
    pub f_hz: f64,
    /// T̂ = y/r (H1).
    #[serde(serialize_with = "crate::serialize_complex")]
    pub t: Complex64,
    /// γ² of r and y at the line.
    pub coherence: f64,
    /// Periods averaged.
    pub periods: usize,
    /// ε_T, relative standard error of T̂ (magnitude, and phase in rad).
    pub t_rel_sigma: f64,
    /// P̂ = z T̂/(C (1 − T̂)): the ZOH plant with the computation delay removed.
    #[serde(serialize_with = "crate::serialize_complex")]
    pub p_hat: Complex64,
    /// ε_P = ε_T/|1 − T̂|.
    pub p_rel_sigma: f64,
    /// γ² below the configured threshold (kept, with its weight).
    pub poor_coherence: bool,
}

impl LinePoint {
    /// 1σ of 20 log10 |P̂| (dB).
    pub fn p_sigma_db(&self) -> f64 {
        20.0 / std::f64::consts::LN_10 * self.p_rel_sigma
    }

    /// 1σ of ∠P̂ (degrees).
    pub fn p_sigma_deg(&self) -> f64 {
        self.p_rel_sigma.to_degrees()
    }
}

/// The lines of `plan` estimated from its record: `r` the excitation as
/// the loop added it to the reference, `y` the sensor reading, both from
/// the end of the pass's settling on (at least one period; a whole number
/// of periods is used, a trailing partial period is dropped).
pub fn estimate_lines(
    plan: &LinePlan,
    r: &[f64],
    y: &[f64],
    c60: &DiscreteController,
    poor_coherence: f64,
) -> Result<Vec<LinePoint>, IdentError> {
    let config = WelchConfig {
        fs_hz: plan.sample_rate_hz,
        nperseg: plan.period,
        noverlap: 0,
        window: Window::Boxcar,
    };
    let est = frf::h1(r, y, &config).map_err(|e| IdentError::Estimate(e.to_string()))?;
    let n = est.spectra.segments;
    let fs = plan.sample_rate_hz;
    Ok(est
        .at_bins(&plan.bins)
        .iter()
        .map(|p| {
            let t = p.h;
            let g2 = p.coherence.clamp(0.0, 1.0);
            let t_rel_sigma = ((1.0 - g2) / (2.0 * n as f64 * g2))
                .sqrt()
                .max(MIN_REL_SIGMA);
            let p_hat =
                frf::remove_delay(frf::plant_from_t(t, c60.response(p.f_hz)), p.f_hz, fs, 1.0);
            let s = (Complex64::new(1.0, 0.0) - t).norm();
            LinePoint {
                pass: plan.pass,
                f_hz: p.f_hz,
                t,
                coherence: p.coherence,
                periods: n,
                t_rel_sigma,
                p_hat,
                p_rel_sigma: t_rel_sigma / s,
                poor_coherence: p.coherence.is_nan() || p.coherence < poor_coherence,
            }
        })
        .collect())
}
