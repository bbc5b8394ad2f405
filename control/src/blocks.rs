//! The paper's continuous-time blocks, each one [`Section`].

use crate::section::Section;
use std::f64::consts::TAU;

/// Gains of the tamed PID of eq. (3), in A/µm (and seconds).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PidGains {
    /// Proportional gain K_p (A/µm).
    pub kp: f64,
    /// Integral gain K_i (A/(µm s)).
    pub ki: f64,
    /// Derivative gain K_d (A s/µm).
    pub kd: f64,
    /// Time constant K_t (s) that tames the derivative action.
    pub kt: f64,
}

impl PidGains {
    /// The design rule of eq. (4)-(7) for a crossover `crossover_hz` on the
    /// mass line `m̃ = m_p / K_m` (A s²/µm), with `γ` setting the integrator
    /// stop frequency ω_c/γ and the derivative's bandwidth ω_c γ.
    pub fn from_crossover(m_tilde: f64, crossover_hz: f64, gamma: f64) -> Self {
        let wc = TAU * crossover_hz;
        Self {
            ki: m_tilde * (wc / gamma).powi(3), // eq. (4)
            kp: m_tilde * wc * wc / gamma,      // eq. (5)
            kd: m_tilde * wc,                   // eq. (6)
            kt: 1.0 / (wc * gamma),             // eq. (7)
        }
    }

    /// Eq. (3) as one biquad:
    /// `[(K_p K_t + K_d) s² + (K_p + K_i K_t) s + K_i] / [K_t s² + s]`.
    pub fn section(&self) -> Section {
        Section {
            num: [
                self.kp * self.kt + self.kd,
                self.kp + self.ki * self.kt,
                self.ki,
            ],
            den: [self.kt, 1.0, 0.0],
        }
    }

    /// The high-frequency gain `K_p + K_d/K_t` that eq. (9) uses.
    pub fn high_frequency_gain(&self) -> f64 {
        self.kp + self.kd / self.kt
    }
}

/// Notch of eq. (10) with ω_n in the place where the paper prints it squared
/// (see the notes): `(s² + 2 ζ η ω s + ω²) / (s² + 2 ζ ω s + ω²)`.
/// `eta` is the depth (gain at ω_n), `zeta` the width.
pub fn notch(freq_hz: f64, zeta: f64, eta: f64) -> Section {
    let w = TAU * freq_hz;
    Section {
        num: [1.0, 2.0 * zeta * eta * w, w * w],
        den: [1.0, 2.0 * zeta * w, w * w],
    }
}

/// Where the peak filter's zeros lie. Named by location rather than by the
/// paper's `k`, whose labels contradict each other (Sec. IV-D vs Table III).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PeakZeros {
    /// Left-half-plane zeros: phase lead then lag; for disturbances below or
    /// near the crossover (Sec. IV-B).
    Lhp,
    /// Right-half-plane zeros: a phase lag of up to 360°; only for
    /// disturbances well above the crossover.
    Rhp,
}

impl PeakZeros {
    /// The other location.
    pub fn other(self) -> Self {
        match self {
            Self::Lhp => Self::Rhp,
            Self::Rhp => Self::Lhp,
        }
    }

    /// Lower-case name as used in the config.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Lhp => "lhp",
            Self::Rhp => "rhp",
        }
    }
}

/// Peak filter of eq. (11):
/// `(s² ± 2 ζ_p ω_p s + ω_p²) / (s² + 2 (ζ_p/d_p) ω_p s + ω_p²)`,
/// a gain of `d_p` at ω_p and unity far from it.
pub fn peak_filter(freq_hz: f64, zeta_p: f64, d_p: f64, zeros: PeakZeros) -> Section {
    let w = TAU * freq_hz;
    let sign = match zeros {
        PeakZeros::Lhp => 1.0,
        PeakZeros::Rhp => -1.0,
    };
    Section {
        num: [1.0, sign * 2.0 * zeta_p * w, w * w],
        den: [1.0, 2.0 * zeta_p / d_p * w, w * w],
    }
}

/// First-order low-pass `ω/(s + ω)` (sensor and current amplifier, eq. (1)).
pub fn low_pass(freq_hz: f64) -> Section {
    let w = TAU * freq_hz;
    Section {
        num: [0.0, 0.0, w],
        den: [0.0, 1.0, w],
    }
}

/// First-order high-pass `s/(s + ω)`.
pub fn high_pass(freq_hz: f64) -> Section {
    let w = TAU * freq_hz;
    Section {
        num: [0.0, 1.0, 0.0],
        den: [0.0, 1.0, w],
    }
}

/// Second-order low-pass `ω²/(s² + 2 ζ ω s + ω²)` (a mode with p = +1 in
/// eq. (2), or a shaping filter).
pub fn second_order_low_pass(freq_hz: f64, zeta: f64) -> Section {
    let w = TAU * freq_hz;
    Section {
        num: [0.0, 0.0, w * w],
        den: [1.0, 2.0 * zeta * w, w * w],
    }
}

/// Second-order high-pass `s²/(s² + 2 ζ ω s + ω²)`.
pub fn second_order_high_pass(freq_hz: f64, zeta: f64) -> Section {
    let w = TAU * freq_hz;
    Section {
        num: [1.0, 0.0, 0.0],
        den: [1.0, 2.0 * zeta * w, w * w],
    }
}

/// The inverse of a mode (p = −1 in eq. (2)): `(s² + 2 ζ ω s + ω²)/ω²`.
/// Improper on its own; the plant pairs it with a pole section. `w_rad_s`
/// keeps its sign, so a negative value (Table I, "literal") gives a
/// right-half-plane zero pair.
pub fn mode_zero_pair(w_rad_s: f64, zeta: f64) -> Section {
    let w2 = w_rad_s * w_rad_s;
    Section {
        num: [1.0 / w2, 2.0 * zeta * w_rad_s / w2, 1.0],
        den: [0.0, 0.0, 1.0],
    }
}

/// A mode with p = +1 at a signed `w_rad_s`: `ω²/(s² + 2 ζ ω s + ω²)`.
pub fn mode_pole_pair(w_rad_s: f64, zeta: f64) -> Section {
    let w2 = w_rad_s * w_rad_s;
    Section {
        num: [0.0, 0.0, w2],
        den: [1.0, 2.0 * zeta * w_rad_s, w2],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn design_rule_reproduces_the_tracking_gains() {
        // The notes: K_p, K_d, K_t of C_m imply ω_c ≈ 2π·349 Hz, γ ≈ 3 and
        // m̃ ≈ 3.51e-6, for which eq. (4) gives K_i ≈ 1.38e3.
        let g = PidGains::from_crossover(3.51e-6, 349.0, 3.0);
        assert!((g.kp / 5.64 - 1.0).abs() < 0.01, "{g:?}");
        assert!((g.kd / 7.7e-3 - 1.0).abs() < 0.01, "{g:?}");
        assert!((g.kt / 1.52e-4 - 1.0).abs() < 0.01, "{g:?}");
        assert!((g.ki / 1.38e3 - 1.0).abs() < 0.01, "{g:?}");
    }

    #[test]
    fn peak_and_notch_gains_at_their_centre() {
        let p = peak_filter(100.0, 0.005, 10.0, PeakZeros::Lhp);
        assert!((p.response(100.0).norm() - 10.0).abs() < 1e-9);
        let r = peak_filter(100.0, 0.005, 10.0, PeakZeros::Rhp);
        assert!((r.response(100.0).norm() - 10.0).abs() < 1e-9);
        let n = notch(2550.0, 0.2, 0.05);
        assert!((n.response(2550.0).norm() - 0.05).abs() < 1e-12);
        assert!((n.response(0.0).norm() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn pid_section_matches_eq3() {
        let g = PidGains {
            kp: 5.64,
            ki: 1.38e3,
            kd: 7.7e-3,
            kt: 1.52e-4,
        };
        let s = num_complex::Complex64::new(0.0, TAU * 200.0);
        let direct = g.kp + g.ki / s + g.kd * s / (1.0 + g.kt * s);
        assert!((g.section().eval(s) - direct).norm() / direct.norm() < 1e-14);
    }
}
