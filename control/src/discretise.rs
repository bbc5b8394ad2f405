//! Continuous sections to discrete biquads: pole-zero matching (the paper's
//! method, Sec. IV) and Tustin with pre-warping (the alternative a user can
//! select).

use crate::biquad::Biquad;
use crate::section::{Section, degree, eval_poly};
use num_complex::Complex64;
use serde::{Deserialize, Serialize};

/// How a continuous section becomes a discrete one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Matched Z transform: every pole and zero maps by z = e^{sT}; the gain
    /// is matched at DC, or on the integrator residue for a section with a
    /// pole at s = 0 (the PID).
    PoleZeroMatching,
    /// Bilinear transform `s = ω₀/tan(ω₀T/2) · (z−1)/(z+1)`, pre-warped at
    /// the section's characteristic frequency so that it is exact there.
    TustinPrewarp,
}

impl Method {
    /// The config spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::PoleZeroMatching => "pole-zero-matching",
            Self::TustinPrewarp => "tustin-prewarp",
        }
    }
}

/// Why a section cannot be discretised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DiscretiseError {
    /// More zeros than poles: no causal discrete equivalent.
    #[error("section is improper (more zeros than poles)")]
    Improper,
    /// A coefficient is NaN or infinite.
    #[error("section has a NaN or infinite coefficient")]
    NonFinite,
    /// A resonant pole or zero pair lies at or above the Nyquist frequency,
    /// or the gain cannot be matched.
    #[error("a pole or zero lies at or above the Nyquist frequency")]
    AboveNyquist,
    /// The sample period is not positive and finite.
    #[error("sample period must be positive and finite")]
    BadSamplePeriod,
    /// More than one pole at the origin (not a block of this design).
    #[error("a section may have at most one pole at s = 0")]
    DoubleIntegrator,
    /// The block would be section number [`crate::MAX_SECTIONS`] + 1 of its
    /// controller's cascade.
    #[error(
        "it is beyond the most sections a controller has ({})",
        crate::MAX_SECTIONS
    )]
    BeyondMaxSections,
}

/// Discretises one section with the chosen method.
pub fn discretise(
    section: &Section,
    sample_period_s: f64,
    method: Method,
) -> Result<Biquad, DiscretiseError> {
    if !(sample_period_s.is_finite() && sample_period_s > 0.0) {
        return Err(DiscretiseError::BadSamplePeriod);
    }
    if !section.is_finite() {
        return Err(DiscretiseError::NonFinite);
    }
    if !section.is_proper() {
        return Err(DiscretiseError::Improper);
    }
    let nyquist = std::f64::consts::PI / sample_period_s;
    if section
        .poles()
        .iter()
        .chain(section.zeros().iter())
        .any(|r| r.im != 0.0 && r.norm() >= nyquist)
    {
        return Err(DiscretiseError::AboveNyquist);
    }
    match method {
        Method::PoleZeroMatching => matched(section, sample_period_s),
        Method::TustinPrewarp => Ok(tustin(section, sample_period_s)),
    }
}

/// Monic polynomial in z⁻¹ from its roots in z: `Π (1 − r z⁻¹)`, padded to
/// `[c0, c1, c2]`. Conjugate pairs give real coefficients; the imaginary
/// residue is rounding and dropped.
fn monic_from_roots(roots: &[Complex64]) -> [f64; 3] {
    match roots {
        [] => [1.0, 0.0, 0.0],
        [r] => [1.0, -r.re, 0.0],
        [r1, r2] => [1.0, -(r1 + r2).re, (r1 * r2).re],
        _ => unreachable!("sections have at most two roots"),
    }
}

fn matched(section: &Section, t: f64) -> Result<Biquad, DiscretiseError> {
    let integrators = section.integrators();
    if integrators > 1 {
        return Err(DiscretiseError::DoubleIntegrator);
    }
    let order = degree(&section.den);
    let mut zeros: Vec<Complex64> = section.zeros().iter().map(|s| (s * t).exp()).collect();
    // Zeros at infinity go to z = −1 (the Nyquist frequency), the usual
    // matched-Z rule, so the discrete section has as many zeros as poles.
    zeros.resize(order.max(zeros.len()), Complex64::new(-1.0, 0.0));
    let poles: Vec<Complex64> = section.poles().iter().map(|s| (s * t).exp()).collect();
    let num = monic_from_roots(&zeros);
    let den = monic_from_roots(&poles);
    // In powers of z the section is k · z^{-n} Π(z − z_i)/Π(z − p_i) scaled
    // the same in numerator and denominator, so evaluating the z⁻¹ forms at
    // z = 1 is evaluating the z forms at z = 1.
    let at_one = |p: &[f64; 3]| p[0] + p[1] + p[2];
    let gain = if integrators == 1 {
        // Residue matching: lim_{z→1} (z−1)/T · H(z) = lim_{s→0} s · H(s).
        // With den = (1 − z⁻¹)(1 − p₂ z⁻¹), (z−1)/T · H(z) at z = 1 is
        // k · num(1) / (T · (1 − p₂)).
        let continuous_residue = section.num[2] / section.den[1];
        let other_pole = if section.den[0] != 0.0 {
            -(section.den[1] / section.den[0]) // the nonzero root of d2 s² + d1 s
        } else {
            f64::NAN
        };
        let reduced = if other_pole.is_nan() {
            1.0
        } else {
            1.0 - (other_pole * t).exp()
        };
        continuous_residue * t * reduced / at_one(&num)
    } else {
        let dc = section.num[2] / section.den[2];
        if dc != 0.0 {
            dc * at_one(&den) / at_one(&num)
        } else {
            // A zero at the origin: match the magnitude at the
            // characteristic frequency instead.
            let w = section.characteristic_frequency().unwrap_or(0.1 / t);
            let continuous = section.eval(Complex64::new(0.0, w)).norm();
            let probe = Biquad {
                b: num,
                a: [den[1], den[2]],
            };
            continuous / probe.response(w / std::f64::consts::TAU, t).norm()
        }
    };
    if !gain.is_finite() {
        return Err(DiscretiseError::AboveNyquist);
    }
    Ok(Biquad {
        b: [gain * num[0], gain * num[1], gain * num[2]],
        a: [den[1], den[2]],
    })
}

fn tustin(section: &Section, t: f64) -> Biquad {
    let order = degree(&section.num).max(degree(&section.den));
    let c = match section.characteristic_frequency() {
        Some(w0) if w0 * t / 2.0 < std::f64::consts::FRAC_PI_2 * 0.999 => w0 / (w0 * t / 2.0).tan(),
        _ => 2.0 / t,
    };
    // Substitute s = c (1 − z⁻¹)/(1 + z⁻¹) and multiply through by
    // (1 + z⁻¹)^order.
    let map = |p: &[f64; 3]| -> [f64; 3] {
        match order {
            2 => {
                let (n2, n1, n0) = (p[0] * c * c, p[1] * c, p[2]);
                [n2 + n1 + n0, 2.0 * (n0 - n2), n2 - n1 + n0]
            }
            1 => {
                let (n1, n0) = (p[1] * c, p[2]);
                [n1 + n0, n0 - n1, 0.0]
            }
            _ => [p[2], 0.0, 0.0],
        }
    };
    let num = map(&section.num);
    let den = map(&section.den);
    Biquad {
        b: [num[0] / den[0], num[1] / den[0], num[2] / den[0]],
        a: [den[1] / den[0], den[2] / den[0]],
    }
}

/// Checks the mapped coefficients against the continuous section at a
/// frequency: `|H(e^{jωT})| / |H(jω)|` (1 for an exact match). Used by the
/// tests; cheap enough to call at build time.
pub fn gain_ratio_at(section: &Section, biquad: &Biquad, t: f64, f_hz: f64) -> f64 {
    let s = Complex64::new(0.0, std::f64::consts::TAU * f_hz);
    let continuous = eval_poly(&section.num, s) / eval_poly(&section.den, s);
    biquad.response(f_hz, t).norm() / continuous.norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::{PeakZeros, PidGains, low_pass, notch, peak_filter};

    const T: f64 = 1.0 / 20_000.0;

    #[test]
    fn matched_pid_keeps_the_integrator_residue() {
        let g = PidGains {
            kp: 5.64,
            ki: 1.38e3,
            kd: 7.7e-3,
            kt: 1.52e-4,
        };
        let q = discretise(&g.section(), T, Method::PoleZeroMatching).unwrap();
        assert!(q.integrates());
        // (z − 1)/T · C(z) at z → 1: evaluate near DC.
        let f = 1e-3;
        let z = Complex64::from_polar(1.0, std::f64::consts::TAU * f * T);
        let residue = (z - 1.0) / T * q.response(f, T);
        assert!((residue.re - g.ki).abs() / g.ki < 1e-4, "{residue}");
    }

    #[test]
    fn matched_keeps_dc_gain_and_maps_poles_inside() {
        for s in [
            notch(2550.0, 0.2, 0.05),
            peak_filter(150.0, 0.005, 10.0, PeakZeros::Lhp),
            low_pass(5500.0),
        ] {
            let q = discretise(&s, T, Method::PoleZeroMatching).unwrap();
            assert!((q.dc_gain() - 1.0).abs() < 1e-12);
            assert!(q.poles().iter().all(|p| p.norm() < 1.0));
        }
    }

    #[test]
    fn tustin_is_exact_at_the_prewarp_frequency() {
        let s = peak_filter(150.0, 0.005, 10.0, PeakZeros::Lhp);
        let q = discretise(&s, T, Method::TustinPrewarp).unwrap();
        assert!((gain_ratio_at(&s, &q, T, 150.0) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn bad_input_is_refused() {
        let improper = Section {
            num: [1.0, 0.0, 1.0],
            den: [0.0, 1.0, 1.0],
        };
        assert_eq!(
            discretise(&improper, T, Method::PoleZeroMatching),
            Err(DiscretiseError::Improper)
        );
        assert_eq!(
            discretise(&notch(12_000.0, 0.2, 0.1), T, Method::PoleZeroMatching),
            Err(DiscretiseError::AboveNyquist)
        );
        assert_eq!(
            discretise(&notch(100.0, f64::NAN, 0.1), T, Method::TustinPrewarp),
            Err(DiscretiseError::NonFinite)
        );
        assert_eq!(
            discretise(&notch(100.0, 0.2, 0.1), 0.0, Method::TustinPrewarp),
            Err(DiscretiseError::BadSamplePeriod)
        );
    }
}
