//! Frequency-response estimates from an excitation r and a response y: the
//! H1 estimate `Ĥ = P_ry / P_rr` (Welch-averaged cross-spectrum over the
//! input auto-spectrum, the same segments, windows and scaling as
//! [`crate::welch`], i.e. `scipy.signal.csd`) with the
//! magnitude-squared coherence `γ² = |P_ry|² / (P_rr P_yy)`, and the
//! closed-loop algebra of the identification experiment.
//!
//! # Closed-loop identification (Sec. III-B of the paper)
//!
//! In identify mode the excitation r is added to the reference; the loop
//! computes `e = r − y` and `u = C(z) e`, and the sampled plant answers
//! `y = z⁻¹ P_zoh(z) u + d + n`. Hence
//!
//! * `T = y / r = L / (1 + L)` with `L = C(z) z⁻¹ P_zoh(z)` (the sampled
//!   loop gain of `control::analysis::DiscreteLoop::response`),
//! * `S = e / r = 1 − T`,
//! * `L = T / (1 − T)` and the plant as the loop sees it,
//!   `z⁻¹ P_zoh = T / (C (1 − T))` ([`plant_from_t`]); multiplying by `z`
//!   ([`remove_delay`]) removes the one-sample computation delay and gives
//!   `P_zoh`, comparable with `DiscreteLoop::plant_response`.
//!
//! This is exact; the paper's eq. (9), `P ≈ T / (K_p + K_d/K_t)`, neglects
//! the loop gain and the controller's remaining frequency dependence
//! ([`plant_from_t_eq9`], for comparison).
//!
//! # Multisines
//!
//! With a periodic excitation whose period is the segment length (and no
//! overlap, boxcar window) every line falls on one FFT bin and every segment
//! holds whole periods of every line: the estimate at the line bins has no
//! leakage and no bias, only noise. [`detect_period`] finds the period of a
//! recorded excitation, [`Frf::excited_bins`] the lines.

use crate::{SegmentFft, SpectraError, WelchConfig};
use num_complex::Complex64;

/// Welch-averaged auto- and cross-spectra of an input x and an output y
/// (one-sided densities, `P_xy = mean(conj(X) Y) · weight` as scipy's
/// `csd(x, y)`).
#[derive(Clone, Debug, PartialEq)]
pub struct CrossSpectra {
    /// The estimate's parameters.
    pub config: WelchConfig,
    /// Segments averaged.
    pub segments: usize,
    /// Bin frequencies (Hz).
    pub f_hz: Vec<f64>,
    /// Input auto-spectrum P_xx (unit_x²/Hz).
    pub pxx: Vec<f64>,
    /// Output auto-spectrum P_yy (unit_y²/Hz).
    pub pyy: Vec<f64>,
    /// Cross-spectrum P_xy (unit_x unit_y/Hz).
    pub pxy: Vec<Complex64>,
}

/// The Welch-averaged auto- and cross-spectra of `x` (input) and `y`
/// (output).
pub fn cross_spectra(
    x: &[f64],
    y: &[f64],
    config: &WelchConfig,
) -> Result<CrossSpectra, SpectraError> {
    if x.len() != y.len() {
        return Err(SpectraError::LengthMismatch {
            first: x.len(),
            second: y.len(),
        });
    }
    config.validate()?;
    for s in [x, y] {
        if s.len() < config.nperseg {
            return Err(SpectraError::TooShort {
                len: s.len(),
                nperseg: config.nperseg,
            });
        }
        if let Some(index) = s.iter().position(|v| !v.is_finite()) {
            return Err(SpectraError::NonFinite { index });
        }
    }
    let mut fft = SegmentFft::new(config)?;
    let bins = config.bins();
    let segments = config.segments(x.len());
    let step = config.step();
    let mut fx = vec![Complex64::default(); bins];
    let mut fy = vec![Complex64::default(); bins];
    let mut pxx = vec![0.0; bins];
    let mut pyy = vec![0.0; bins];
    let mut pxy = vec![Complex64::default(); bins];
    for s in 0..segments {
        let range = s * step..s * step + config.nperseg;
        fft.transform(&x[range.clone()], &mut fx);
        fft.transform(&y[range], &mut fy);
        for k in 0..bins {
            let w = fft.weights()[k];
            pxx[k] += fx[k].norm_sqr() * w;
            pyy[k] += fy[k].norm_sqr() * w;
            pxy[k] += fx[k].conj() * fy[k] * w;
        }
    }
    let m = segments as f64;
    pxx.iter_mut().for_each(|v| *v /= m);
    pyy.iter_mut().for_each(|v| *v /= m);
    pxy.iter_mut().for_each(|v| *v /= m);
    Ok(CrossSpectra {
        config: *config,
        segments,
        f_hz: config.frequencies(),
        pxx,
        pyy,
        pxy,
    })
}

/// An H1 frequency-response estimate with its coherence.
#[derive(Clone, Debug, PartialEq)]
pub struct Frf {
    /// The spectra it is made of.
    pub spectra: CrossSpectra,
    /// `Ĥ_k = P_xy / P_xx` (NaN where the input has no power).
    pub h: Vec<Complex64>,
    /// `γ²_k = |P_xy|² / (P_xx P_yy)` in [0, 1] (NaN where undefined).
    pub coherence: Vec<f64>,
}

/// The estimate at one bin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrfPoint {
    /// Bin index.
    pub bin: usize,
    /// Its frequency (Hz).
    pub f_hz: f64,
    /// Ĥ.
    pub h: Complex64,
    /// γ².
    pub coherence: f64,
    /// The input's density there.
    pub input_psd: f64,
    /// Segments averaged.
    pub segments: usize,
}

impl FrfPoint {
    /// The normalised random error of |Ĥ| (Bendat & Piersol):
    /// `√(1 − γ²) / (|γ| √(2 n_d))`, a relative standard deviation that
    /// also bounds the phase's (in rad).
    pub fn random_error(&self) -> f64 {
        let g2 = self.coherence.clamp(0.0, 1.0);
        ((1.0 - g2) / (2.0 * self.segments as f64 * g2)).sqrt()
    }
}

/// H1 from `input` to `output` with the coherence.
pub fn h1(input: &[f64], output: &[f64], config: &WelchConfig) -> Result<Frf, SpectraError> {
    let spectra = cross_spectra(input, output, config)?;
    let h = spectra
        .pxx
        .iter()
        .zip(&spectra.pxy)
        .map(|(&pxx, &pxy)| {
            if pxx > 0.0 {
                pxy / pxx
            } else {
                Complex64::new(f64::NAN, f64::NAN)
            }
        })
        .collect();
    let coherence = spectra
        .pxx
        .iter()
        .zip(&spectra.pyy)
        .zip(&spectra.pxy)
        .map(|((&pxx, &pyy), &pxy)| {
            let d = pxx * pyy;
            if d > 0.0 {
                (pxy.norm_sqr() / d).min(1.0)
            } else {
                f64::NAN
            }
        })
        .collect();
    Ok(Frf {
        spectra,
        h,
        coherence,
    })
}

impl Frf {
    /// The bin nearest `f_hz` (clamped to the one-sided range).
    pub fn bin_of(&self, f_hz: f64) -> usize {
        let k = (f_hz / self.spectra.config.df_hz()).round();
        (k.max(0.0) as usize).min(self.h.len() - 1)
    }

    /// The estimate at a bin.
    ///
    /// # Panics
    /// If `bin` is beyond Nyquist.
    pub fn point(&self, bin: usize) -> FrfPoint {
        FrfPoint {
            bin,
            f_hz: self.spectra.f_hz[bin],
            h: self.h[bin],
            coherence: self.coherence[bin],
            input_psd: self.spectra.pxx[bin],
            segments: self.spectra.segments,
        }
    }

    /// The estimate at each bin.
    pub fn at_bins(&self, bins: &[usize]) -> Vec<FrfPoint> {
        bins.iter().map(|&k| self.point(k)).collect()
    }

    /// The estimate at the bins nearest each frequency (for multisine
    /// lines, whose frequencies are bins when the segment is the period).
    pub fn at_frequencies(&self, f_hz: &[f64]) -> Vec<FrfPoint> {
        f_hz.iter().map(|&f| self.point(self.bin_of(f))).collect()
    }

    /// The bins (DC excluded) where the input's density is at least
    /// `relative` times its maximum: the lines of a multisine (use a tiny
    /// threshold such as 1e-9: between the lines of a periodic excitation
    /// analysed over its period there is only rounding), or the band of a
    /// broadband excitation.
    pub fn excited_bins(&self, relative: f64) -> Vec<usize> {
        let max = self
            .spectra
            .pxx
            .iter()
            .skip(1)
            .fold(0.0f64, |m, &v| m.max(v));
        if max <= 0.0 {
            return Vec::new();
        }
        (1..self.spectra.pxx.len())
            .filter(|&k| self.spectra.pxx[k] >= relative * max)
            .collect()
    }
}

/// The smallest period `p` (samples, `min_period ≤ p ≤ x.len()/2`) with
/// `|x[k + p] − x[k]| ≤ 1e-12 · max|x|` for every k: the period of a
/// tabulated multisine. `None` for a constant or aperiodic signal.
pub fn detect_period(x: &[f64], min_period: usize) -> Option<usize> {
    let peak = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if !(peak > 0.0 && peak.is_finite()) {
        return None;
    }
    let tol = 1e-12 * peak;
    let first = x.first()?;
    let constant = x.iter().all(|v| (v - first).abs() <= tol);
    if constant {
        return None;
    }
    (min_period.max(1)..=x.len() / 2).find(|&p| {
        x[p..]
            .iter()
            .zip(x)
            .all(|(later, earlier)| (later - earlier).abs() <= tol)
    })
}

/// `S = 1 − T` (e/r in identify mode).
pub fn sensitivity_from_t(t: Complex64) -> Complex64 {
    Complex64::new(1.0, 0.0) - t
}

/// `L = T / (1 − T)`.
pub fn loop_gain_from_t(t: Complex64) -> Complex64 {
    t / sensitivity_from_t(t)
}

/// The plant as the loop sees it (with the one-sample computation delay):
/// `z⁻¹ P_zoh = T / (C (1 − T))`, exact for the sampled loop.
pub fn plant_from_t(t: Complex64, controller: Complex64) -> Complex64 {
    t / (controller * sensitivity_from_t(t))
}

/// The paper's eq. (9): `P ≈ T / (K_p + K_d/K_t)`, valid where |L| ≪ 1 and
/// the controller is flat.
pub fn plant_from_t_eq9(t: Complex64, high_frequency_gain: f64) -> Complex64 {
    t / high_frequency_gain
}

/// `h · z^samples` at `f_hz` (`z = e^{j 2π f / f_s}`): removes a delay of
/// `samples` samples from a measured response.
pub fn remove_delay(h: Complex64, f_hz: f64, fs_hz: f64, samples: f64) -> Complex64 {
    h * Complex64::from_polar(1.0, std::f64::consts::TAU * f_hz / fs_hz * samples)
}

/// `20 log10 |h|`.
pub fn db(h: Complex64) -> f64 {
    20.0 * h.norm().log10()
}

/// Phase of `h` in degrees, (−180°, 180°].
pub fn phase_deg(h: Complex64) -> f64 {
    let d = h.arg().to_degrees();
    if d <= -180.0 { d + 360.0 } else { d }
}

/// Deviation of an estimate from a model: `(20 log10 |est/model|`,
/// `∠(est/model)` in degrees, wrapped to (−180°, 180°]`)`.
pub fn deviation(estimate: Complex64, model: Complex64) -> (f64, f64) {
    let r = estimate / model;
    (db(r), phase_deg(r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Window;

    /// y[k] = 0.5 x[k] + 0.25 x[k−1]: H(z) = 0.5 + 0.25 z⁻¹.
    fn fir_pair(n: usize) -> (Vec<f64>, Vec<f64>) {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let x: Vec<f64> = (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .collect();
        let y = (0..n)
            .map(|k| 0.5 * x[k] + if k > 0 { 0.25 * x[k - 1] } else { 0.0 })
            .collect();
        (x, y)
    }

    #[test]
    fn h1_of_a_noise_free_fir_is_close_and_coherent() {
        let (x, y) = fir_pair(1 << 16);
        let cfg = WelchConfig::new(1000.0, 1024, Window::Hann);
        let frf = h1(&x, &y, &cfg).unwrap();
        for k in (10..500).step_by(37) {
            let z = Complex64::from_polar(1.0, std::f64::consts::TAU * k as f64 / 1024.0);
            let want = 0.5 + 0.25 / z;
            // A one-sample delay leaks a little between segments: bias
            // ~1/nperseg.
            assert!((frf.h[k] - want).norm() < 2e-3, "{k}: {} {want}", frf.h[k]);
            assert!(frf.coherence[k] > 0.99, "{}", frf.coherence[k]);
        }
    }

    #[test]
    fn periodic_input_over_its_period_is_exact() {
        let n = 256;
        let lines = [3usize, 17, 40, 101];
        let x: Vec<f64> = (0..n * 8)
            .map(|k| {
                lines
                    .iter()
                    .map(|&m| {
                        (std::f64::consts::TAU * (m * k % n) as f64 / n as f64 + m as f64).cos()
                    })
                    .sum()
            })
            .collect();
        // Circular (periodic) FIR: exact in steady state.
        let y: Vec<f64> = (0..x.len())
            .map(|k| 0.5 * x[k] + 0.25 * x[(k + x.len() - 1) % x.len()])
            .collect();
        assert_eq!(detect_period(&x, 2), Some(n));
        let cfg = WelchConfig {
            fs_hz: 1.0,
            nperseg: n,
            noverlap: 0,
            window: Window::Boxcar,
        };
        let frf = h1(&x, &y, &cfg).unwrap();
        assert_eq!(frf.excited_bins(1e-9), lines.to_vec());
        for p in frf.at_bins(&lines) {
            let z = Complex64::from_polar(1.0, std::f64::consts::TAU * p.f_hz);
            let want = 0.5 + 0.25 / z;
            assert!((p.h - want).norm() < 1e-12, "{} {}", p.h, want);
            assert!((p.coherence - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn closed_loop_algebra_inverts() {
        let l = Complex64::new(0.3, -0.7);
        let c = Complex64::new(1.6, 0.2);
        let t = l / (1.0 + l);
        assert!((loop_gain_from_t(t) - l).norm() < 1e-15);
        assert!((plant_from_t(t, c) - l / c).norm() < 1e-15);
        assert!((sensitivity_from_t(t) - 1.0 / (1.0 + l)).norm() < 1e-15);
        let h = Complex64::from_polar(2.0, 0.3);
        let back = remove_delay(remove_delay(h, 100.0, 1000.0, 1.0), 100.0, 1000.0, -1.0);
        assert!((back - h).norm() < 1e-15);
        let (d, p) = deviation(Complex64::new(0.0, 2.0), Complex64::new(1.0, 0.0));
        assert!((d - 6.020_599_913_279_624).abs() < 1e-12 && (p - 90.0).abs() < 1e-12);
        assert_eq!(phase_deg(Complex64::new(-1.0, -0.0)), 180.0);
    }

    #[test]
    fn period_detection_refuses_constant_and_aperiodic() {
        assert_eq!(detect_period(&[0.0; 100], 2), None);
        assert_eq!(detect_period(&[1.0; 100], 2), None);
        let (x, _) = fir_pair(1000);
        assert_eq!(detect_period(&x, 2), None);
    }
}
