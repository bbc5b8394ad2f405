//! The plant P(s) of eq. (1)-(2): mass line, structural modes, the sensor's
//! and the current amplifier's low-passes, and the one-sample delay.

use crate::blocks::{low_pass, mode_pole_pair, mode_zero_pair};
use crate::section::Section;
use crate::state_space::StateSpace;
use num_complex::Complex64;

/// Whether a mode of eq. (2) is a pole pair (p = +1) or a zero pair (p = −1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModeKind {
    /// p = +1: a resonance.
    Pole,
    /// p = −1: an anti-resonance.
    Zero,
}

/// One structural mode of eq. (2).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mode {
    /// ζ_i.
    pub zeta: f64,
    /// ω_{s,i} in rad/s. Signed: Table I prints mode 2 negative; keeping the
    /// sign gives a right-half-plane zero pair ("literal").
    pub w_rad_s: f64,
    /// p_i.
    pub kind: ModeKind,
}

/// The mover's flexure suspension (Sec. II-A, Fig. 3b: spring k, damper d):
/// the mass line G_p/s² of eq. (2) becomes G_p/(s² + 2ζω_s s + ω_s²).
///
/// The paper's model leaves it out, rightly for the controller design: at
/// 5 Hz it is far below every crossover and the loop gain there is huge.
/// The simulated hardware must carry it, because it is what brings the mover
/// back to rest when the actuator is at 0 A (after a trip): without it the
/// mover of G_p/s² drifts away at whatever velocity it had and never comes
/// back into the sensor's range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Suspension {
    /// ω_s in rad/s.
    pub w_rad_s: f64,
    /// Its damping ratio ζ.
    pub zeta: f64,
}

/// P(s) = G_p/s² · Π modes · Π ω_j/(s + ω_j) · e^{−T_s s}  (eq. (1)-(2), with
/// the delay's sign corrected as the notes explain), optionally with the
/// flexure suspension in place of the pure mass line ([`Suspension`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Plant {
    /// G_p in µm/(A s²).
    pub gain: f64,
    /// `None`: the paper's mass line G_p/s² (the design model of eq. (2));
    /// `Some`: the mass on its flexure suspension (the simulated hardware).
    pub suspension: Option<Suspension>,
    /// Structural modes.
    pub modes: Vec<Mode>,
    /// Corner frequencies of the first-order low-passes (Hz).
    pub low_pass_hz: Vec<f64>,
    /// The delay T_s (s); in the sampled loop this is the one-sample
    /// computation delay.
    pub delay_s: f64,
}

impl Plant {
    /// The rational part of P(s) (everything but the delay) as a chain of
    /// proper sections. Each zero pair (p = −1) is merged with a pole section
    /// whose numerator is a constant, so every section is proper and
    /// realisable on its own.
    pub fn sections(&self) -> Vec<Section> {
        let mass_line = match self.suspension {
            None => [1.0, 0.0, 0.0],
            Some(Suspension { w_rad_s, zeta }) => [1.0, 2.0 * zeta * w_rad_s, w_rad_s * w_rad_s],
        };
        let mut sections = vec![Section {
            num: [0.0, 0.0, self.gain],
            den: mass_line,
        }];
        let mut zero_pairs = Vec::new();
        for mode in &self.modes {
            match mode.kind {
                ModeKind::Pole => sections.push(mode_pole_pair(mode.w_rad_s, mode.zeta)),
                ModeKind::Zero => zero_pairs.push(mode_zero_pair(mode.w_rad_s, mode.zeta)),
            }
        }
        sections.extend(self.low_pass_hz.iter().map(|&f| low_pass(f)));
        for zero in zero_pairs {
            // The first section of degree two whose numerator is a constant
            // takes the zero pair; else one of degree one or more.
            let host = sections
                .iter()
                .position(|s| s.num[0] == 0.0 && s.num[1] == 0.0 && s.den[0] != 0.0)
                .or_else(|| {
                    sections
                        .iter()
                        .position(|s| s.num[0] == 0.0 && s.num[1] == 0.0 && s.den[1] != 0.0)
                });
            match host {
                Some(index) => {
                    let k = sections[index].num[2];
                    sections[index].num = zero.num.map(|c| c * k);
                }
                // No room: keep it as is (improper); realisation will refuse.
                None => sections.push(zero),
            }
        }
        sections
    }

    /// P(jω) at `f_hz`, delay included.
    pub fn response(&self, f_hz: f64) -> Complex64 {
        let s = Complex64::new(0.0, std::f64::consts::TAU * f_hz);
        self.rational_response(f_hz) * (-s * self.delay_s).exp()
    }

    /// The rational part at `f_hz` (no delay).
    pub fn rational_response(&self, f_hz: f64) -> Complex64 {
        self.sections().iter().map(|s| s.response(f_hz)).product()
    }

    /// Continuous state-space realisation of the rational part.
    pub fn state_space(&self) -> StateSpace {
        StateSpace::from_sections(&self.sections())
    }

    /// Exact ZOH discretisation of the rational part (the delay is the
    /// separate one-sample shift of the sampled loop). This is what
    /// plant-sim runs.
    pub fn zoh(&self, sample_period_s: f64) -> StateSpace {
        self.state_space().zoh(sample_period_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    pub(crate) fn paper_plant(literal: bool) -> Plant {
        let sign = if literal { -1.0 } else { 1.0 };
        Plant {
            gain: 0.21e6,
            suspension: None,
            modes: vec![
                Mode {
                    zeta: 0.030,
                    w_rad_s: TAU * 2250.0,
                    kind: ModeKind::Pole,
                },
                Mode {
                    zeta: 0.090,
                    w_rad_s: sign * TAU * 2350.0,
                    kind: ModeKind::Zero,
                },
                Mode {
                    zeta: 0.020,
                    w_rad_s: TAU * 2750.0,
                    kind: ModeKind::Pole,
                },
                Mode {
                    zeta: 0.003,
                    w_rad_s: TAU * 4500.0,
                    kind: ModeKind::Pole,
                },
            ],
            low_pass_hz: vec![5500.0, 11000.0],
            delay_s: 50e-6,
        }
    }

    #[test]
    fn sections_are_proper_and_the_response_is_the_product_of_factors() {
        let p = paper_plant(true);
        assert!(p.sections().iter().all(Section::is_proper));
        let f = 1234.0;
        let s = Complex64::new(0.0, TAU * f);
        let mut want = Complex64::new(0.21e6, 0.0) / (s * s);
        for m in &p.modes {
            let w2 = m.w_rad_s * m.w_rad_s;
            let q = s * s + 2.0 * m.zeta * m.w_rad_s * s + w2;
            want *= match m.kind {
                ModeKind::Pole => w2 / q,
                ModeKind::Zero => q / w2,
            };
        }
        for f_lp in [5500.0, 11000.0] {
            want *= TAU * f_lp / (s + TAU * f_lp);
        }
        let got = p.rational_response(f);
        assert!((got - want).norm() / want.norm() < 1e-12);
        // Literal sign: the zero pair is in the right half-plane.
        let zeros: Vec<_> = p.sections().iter().flat_map(|s| s.zeros()).collect();
        assert!(zeros.iter().any(|z| z.re > 0.0));
    }

    #[test]
    fn the_suspension_replaces_the_mass_line_and_returns_the_mover_to_rest() {
        let free = paper_plant(true);
        let suspended = Plant {
            suspension: Some(Suspension {
                w_rad_s: TAU * 5.0,
                zeta: 0.1,
            }),
            ..free.clone()
        };
        // Far above 5 Hz the two agree (the design model holds there) ...
        for f in [300.0, 2000.0] {
            let ratio = suspended.rational_response(f) / free.rational_response(f);
            let w = TAU * f;
            let s = Complex64::new(0.0, w);
            let want = s * s / (s * s + 2.0 * 0.1 * TAU * 5.0 * s + (TAU * 5.0).powi(2));
            assert!((ratio - want).norm() < 1e-12, "{f} Hz: {ratio}");
            assert!(
                (ratio.norm() - 1.0).abs() < 1e-3,
                "{f} Hz: {}",
                ratio.norm()
            );
        }
        // ... and at DC the suspended mover has the finite compliance G_p/ω_s².
        let dc = suspended.rational_response(0.0);
        let want = 0.21e6 / (TAU * 5.0).powi(2);
        assert!((dc.re - want).abs() / want < 1e-9, "{dc}");
        // Free response from a displaced state at 0 A: the discrete plant's
        // poles are all inside the unit circle, so the mover comes to rest.
        let zoh = suspended.zoh(50e-6);
        assert!(zoh.poles().iter().all(|p| p.norm() < 1.0));
        // (a double pole at z = 1: found to about √ε)
        assert!(
            free.zoh(50e-6)
                .poles()
                .iter()
                .any(|p| (p.norm() - 1.0).abs() < 1e-6)
        );
    }

    #[test]
    fn state_space_matches_the_sections() {
        let p = paper_plant(false);
        let ss = p.state_space();
        assert_eq!(ss.order(), 10);
        for f in [10.0, 2350.0, 4500.0] {
            let jw = Complex64::new(0.0, TAU * f);
            let want = p.rational_response(f);
            assert!((ss.eval(jw) - want).norm() / want.norm() < 1e-9);
        }
    }
}
