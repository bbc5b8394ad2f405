//! Continuous-time second-order sections, the building block of every
//! transfer function in this crate.
//!
//! Each block of the paper (tamed PID eq. (3), notch eq. (10), peak filter
//! eq. (11), the plant's modes and low-passes eq. (1)-(2)) is a ratio of two
//! polynomials of degree at most two. Keeping transfer functions *factored*
//! into such sections, instead of multiplying them out, keeps the numbers
//! well conditioned: the plant's coefficients multiplied out would span
//! 1e0..1e48 at these frequencies.

use num_complex::Complex64;

/// `num(s) / den(s)` with coefficients in descending powers: `[s², s¹, s⁰]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Section {
    /// Numerator coefficients `[s², s¹, s⁰]`.
    pub num: [f64; 3],
    /// Denominator coefficients `[s², s¹, s⁰]`.
    pub den: [f64; 3],
}

/// Degree of a polynomial given as `[s², s¹, s⁰]` (the degree of `0` is 0).
pub fn degree(p: &[f64; 3]) -> usize {
    if p[0] != 0.0 {
        2
    } else if p[1] != 0.0 {
        1
    } else {
        0
    }
}

/// Evaluates `p[0] s² + p[1] s + p[2]` at a complex point.
pub fn eval_poly(p: &[f64; 3], s: Complex64) -> Complex64 {
    (s * p[0] + p[1]) * s + p[2]
}

/// Finite roots of `[s², s¹, s⁰]`, computed without cancellation
/// (the "citardauq" form for the smaller real root).
pub fn roots(p: &[f64; 3]) -> Vec<Complex64> {
    match degree(p) {
        0 => Vec::new(),
        1 => vec![Complex64::new(-p[2] / p[1], 0.0)],
        _ => {
            let (a, b, c) = (p[0], p[1], p[2]);
            let disc = b * b - 4.0 * a * c;
            if disc >= 0.0 {
                let q = -0.5 * (b + b.signum() * disc.sqrt());
                if q == 0.0 {
                    // b == 0 and c == 0: double root at the origin.
                    vec![Complex64::new(0.0, 0.0), Complex64::new(0.0, 0.0)]
                } else {
                    vec![Complex64::new(q / a, 0.0), Complex64::new(c / q, 0.0)]
                }
            } else {
                let re = -b / (2.0 * a);
                let im = (-disc).sqrt() / (2.0 * a).abs();
                vec![Complex64::new(re, im), Complex64::new(re, -im)]
            }
        }
    }
}

impl Section {
    /// A constant gain.
    pub fn gain(k: f64) -> Self {
        Self {
            num: [0.0, 0.0, k],
            den: [0.0, 0.0, 1.0],
        }
    }

    /// Value of the section at the complex frequency `s`.
    pub fn eval(&self, s: Complex64) -> Complex64 {
        eval_poly(&self.num, s) / eval_poly(&self.den, s)
    }

    /// Frequency response at `f_hz` (s = j 2π f).
    pub fn response(&self, f_hz: f64) -> Complex64 {
        self.eval(Complex64::new(0.0, std::f64::consts::TAU * f_hz))
    }

    /// Finite zeros.
    pub fn zeros(&self) -> Vec<Complex64> {
        roots(&self.num)
    }

    /// Finite poles.
    pub fn poles(&self) -> Vec<Complex64> {
        roots(&self.den)
    }

    /// True when the numerator degree does not exceed the denominator's.
    pub fn is_proper(&self) -> bool {
        degree(&self.num) <= degree(&self.den)
    }

    /// Number of poles at the origin (integrators).
    pub fn integrators(&self) -> usize {
        if self.den[2] != 0.0 {
            0
        } else if self.den[1] != 0.0 {
            1
        } else {
            2
        }
    }

    /// The frequency (rad/s) that characterises the section: the natural
    /// frequency of its numerator (`sqrt(n0/n2)`), else of its denominator,
    /// else the corner of a first-order section. Tustin pre-warps here.
    pub fn characteristic_frequency(&self) -> Option<f64> {
        let natural = |p: &[f64; 3]| {
            if p[0] != 0.0 && p[2] / p[0] > 0.0 {
                Some((p[2] / p[0]).sqrt())
            } else {
                None
            }
        };
        natural(&self.num)
            .or_else(|| natural(&self.den))
            .or_else(|| {
                (self.den[0] == 0.0 && self.den[1] != 0.0 && self.den[2] != 0.0)
                    .then(|| (self.den[2] / self.den[1]).abs())
            })
    }

    /// Every coefficient is finite.
    pub fn is_finite(&self) -> bool {
        self.num
            .iter()
            .chain(self.den.iter())
            .all(|c| c.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roots_of_complex_and_real_quadratics() {
        let r = roots(&[1.0, 2.0, 5.0]);
        assert!((r[0] - Complex64::new(-1.0, 2.0)).norm() < 1e-15);
        assert!((r[1] - Complex64::new(-1.0, -2.0)).norm() < 1e-15);
        let r = roots(&[1.0, -3.0, 2.0]);
        let mut re: Vec<f64> = r.iter().map(|z| z.re).collect();
        re.sort_by(f64::total_cmp);
        assert_eq!(re, vec![1.0, 2.0]);
        // Widely separated real roots keep full relative precision.
        let r = roots(&[1.0, 1e8, 1.0]);
        let small = r.iter().map(|z| z.re.abs()).fold(f64::INFINITY, f64::min);
        assert!((small - 1e-8).abs() / 1e-8 < 1e-12);
    }

    #[test]
    fn characteristic_frequency_prefers_numerator() {
        let s = Section {
            num: [1.0, 0.1, 4.0],
            den: [1.0, 1.0, 9.0],
        };
        assert_eq!(s.characteristic_frequency(), Some(2.0));
        let lp = Section {
            num: [0.0, 0.0, 5.0],
            den: [0.0, 1.0, 5.0],
        };
        assert_eq!(lp.characteristic_frequency(), Some(5.0));
    }
}
