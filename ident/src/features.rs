//! Peaks and dips of a measured frequency response.
//!
//! The mass line is removed, `g = ln |P̂| + 2 ln ω` (flat at ln G_p below
//! the modes), and the local extrema of g over the lines (in frequency
//! order) are ranked by their topographic prominence: how far a peak
//! stands above the higher of the two lowest points that separate it from
//! higher ground on either side (a dip likewise, upside down). A feature
//! must stand out by `min_prominence_db` and by `min_prominence_sigmas` of
//! its own noise (the line's and its bases' ε_P combined). The first and
//! the last line are never features (they cannot be confirmed).
//!
//! A peak is a pole-pair candidate, a dip a zero-pair candidate; a dip may
//! also be only the valley between two resonances, which the fit decides
//! (`crate::fit`).

use serde::Serialize;
use std::f64::consts::TAU;

/// Peak or dip.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FeatureKind {
    /// A local maximum of |P̂|ω²: a resonance candidate.
    Peak,
    /// A local minimum: an anti-resonance candidate, or a valley.
    Dip,
}

/// One feature.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Feature {
    /// Peak or dip.
    pub kind: FeatureKind,
    /// Index of the extreme line in the sorted input.
    pub index: usize,
    /// Its frequency (Hz).
    pub f_hz: f64,
    /// The neighbouring lines' frequencies (Hz): the feature's true
    /// frequency lies between them.
    pub bracket_hz: (f64, f64),
    /// Prominence (dB, positive for both kinds).
    pub prominence_db: f64,
    /// Prominence in units of its noise.
    pub prominence_sigmas: f64,
    /// Damping from the half-power width, where the lines resolve it (the
    /// −3 dB points of a peak, +3 dB of a dip, interpolated between lines,
    /// with at least three lines between them): `ζ ≈ (f_b − f_a)/(2 f)`.
    pub zeta_from_width: Option<f64>,
    /// Damping from the height alone: `1/(2·10^{prominence/20})` (a peak
    /// of an isolated mode stands `1/(2ζ)` above its skirt; with lines off
    /// the crest this overestimates ζ).
    pub zeta_from_height: f64,
}

/// One line as the feature search sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Frequency (Hz).
    pub f_hz: f64,
    /// |P̂|.
    pub magnitude: f64,
    /// Relative 1σ of |P̂|.
    pub rel_sigma: f64,
}

/// Peaks and dips of `samples` (sorted by frequency, distinct), strongest
/// first within each kind, peaks before dips.
pub fn find_features(
    samples: &[Sample],
    min_prominence_db: f64,
    min_prominence_sigmas: f64,
) -> Vec<Feature> {
    let n = samples.len();
    if n < 3 {
        return Vec::new();
    }
    let g: Vec<f64> = samples
        .iter()
        .map(|s| s.magnitude.ln() + 2.0 * (TAU * s.f_hz).ln())
        .collect();
    let db = 20.0 / std::f64::consts::LN_10;
    let mut out = Vec::new();
    for (kind, sign) in [(FeatureKind::Peak, 1.0), (FeatureKind::Dip, -1.0)] {
        let h: Vec<f64> = g.iter().map(|v| sign * v).collect();
        for k in 1..n - 1 {
            if !(h[k] > h[k - 1] && h[k] > h[k + 1]) {
                continue;
            }
            // Walk out until higher ground; the lowest point on the way is
            // the base on that side (the edge if there is none higher).
            let base = |range: &mut dyn Iterator<Item = usize>| -> (f64, usize) {
                let mut low = (h[k], k);
                for j in range {
                    if h[j] > h[k] {
                        break;
                    }
                    if h[j] < low.0 {
                        low = (h[j], j);
                    }
                }
                low
            };
            let (left, left_at) = base(&mut (0..k).rev());
            let (right, right_at) = base(&mut (k + 1..n));
            let (base_value, base_at) = if left > right {
                (left, left_at)
            } else {
                (right, right_at)
            };
            let prominence = h[k] - base_value;
            let sigma = (samples[k].rel_sigma.powi(2) + samples[base_at].rel_sigma.powi(2)).sqrt();
            let prominence_db = prominence * db;
            let prominence_sigmas = prominence / sigma.max(1e-12);
            if prominence_db < min_prominence_db || prominence_sigmas < min_prominence_sigmas {
                continue;
            }
            // Half-power points: where h falls ln √2 below the extreme.
            let level = h[k] - std::f64::consts::LN_2 / 2.0;
            let crossing = |range: &mut dyn Iterator<Item = usize>| -> Option<f64> {
                let mut prev = k;
                for j in range {
                    if h[j] <= level {
                        // Interpolate in log frequency between prev and j.
                        let (a, b) = (h[prev], h[j]);
                        let t = (a - level) / (a - b);
                        let (fa, fb) = (samples[prev].f_hz.ln(), samples[j].f_hz.ln());
                        return Some((fa + t * (fb - fa)).exp());
                    }
                    if h[j] > h[k] {
                        return None;
                    }
                    prev = j;
                }
                None
            };
            let lo = crossing(&mut (0..k).rev());
            let hi = crossing(&mut (k + 1..n));
            let f = samples[k].f_hz;
            // Resolved if at least three lines lie within the half-power
            // band (else the crossings are interpolated off one line).
            let zeta_from_width = match (lo, hi) {
                (Some(a), Some(b)) => {
                    let inside = samples
                        .iter()
                        .filter(|s| s.f_hz >= a && s.f_hz <= b)
                        .count();
                    (inside >= 3).then_some((b - a) / (2.0 * f))
                }
                _ => None,
            };
            out.push(Feature {
                kind,
                index: k,
                f_hz: f,
                bracket_hz: (samples[k - 1].f_hz, samples[k + 1].f_hz),
                prominence_db,
                prominence_sigmas,
                zeta_from_width,
                zeta_from_height: 0.5 * (-prominence).exp(),
            });
        }
    }
    out.sort_by(|a, b| {
        (a.kind == FeatureKind::Dip)
            .cmp(&(b.kind == FeatureKind::Dip))
            .then(b.prominence_db.total_cmp(&a.prominence_db))
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ModalPair, ModelParams, PairKind, ZohModel, paper_model};

    fn samples(params: &ModelParams, f: &[f64]) -> Vec<Sample> {
        let m = ZohModel::new(params, 50e-6);
        f.iter()
            .map(|&f| Sample {
                f_hz: f,
                magnitude: m.response(f).norm(),
                rel_sigma: 0.01,
            })
            .collect()
    }

    fn log_grid(lo: f64, hi: f64, n: usize) -> Vec<f64> {
        (0..n)
            .map(|i| (lo * (hi / lo).powf(i as f64 / (n - 1) as f64) / 5.0).round() * 5.0)
            .collect()
    }

    /// Golden: the paper's plant on the first pass's 60 log-spaced lines.
    /// Peaks at the lines next to 2250, 2750 and 4500 Hz; dips at the zero
    /// pair (2350 Hz, shallow: the pole pair next to it) and at the valley
    /// between 2750 and 4500 Hz, which is no zero pair (the fit decides).
    #[test]
    fn peaks_and_dips_of_the_paper_plant_on_log_spaced_lines() {
        let f = log_grid(200.0, 5000.0, 60);
        let features = find_features(&samples(&paper_model(), &f), 1.0, 5.0);
        let peaks: Vec<f64> = features
            .iter()
            .filter(|x| x.kind == FeatureKind::Peak)
            .map(|x| x.f_hz)
            .collect();
        let dips: Vec<f64> = features
            .iter()
            .filter(|x| x.kind == FeatureKind::Dip)
            .map(|x| x.f_hz)
            .collect();
        assert_eq!(peaks, vec![4485.0, 2745.0, 2205.0], "{features:#?}");
        assert_eq!(dips.len(), 2, "{features:#?}");
        assert!(dips.contains(&2460.0), "{dips:?}");
        assert!(
            dips.iter().any(|&d| (3400.0..4100.0).contains(&d)),
            "{dips:?}"
        );
        for x in &features {
            assert!(x.bracket_hz.0 < x.f_hz && x.f_hz < x.bracket_hz.1);
        }
    }

    /// On a fine grid the half-power width gives ζ of an isolated mode.
    #[test]
    fn the_half_power_width_gives_the_damping_of_a_resolved_mode() {
        let params = ModelParams {
            gain_um_per_a_s2: 0.2e6,
            delay_s: 50e-6,
            low_pass_hz: vec![5500.0, 11000.0],
            modes: vec![ModalPair {
                kind: PairKind::Pole,
                freq_hz: 3000.0,
                zeta: 0.01,
            }],
        };
        let f: Vec<f64> = (0..400).map(|i| 2800.0 + f64::from(i)).collect();
        let features = find_features(&samples(&params, &f), 1.0, 5.0);
        assert_eq!(features.len(), 1, "{features:?}");
        let x = features[0];
        assert_eq!(x.kind, FeatureKind::Peak);
        assert!((x.f_hz - 3000.0).abs() <= 1.0, "{x:?}");
        let z = x.zeta_from_width.expect("resolved");
        assert!((z / 0.01 - 1.0).abs() < 0.05, "{z}");
        // Noise: a feature must stand out of it.
        let mut noisy = samples(&params, &f);
        for s in &mut noisy {
            s.rel_sigma = 2.0;
        }
        assert!(find_features(&noisy, 1.0, 5.0).is_empty());
    }
}
