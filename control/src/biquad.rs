//! Discrete biquads and cascades: coefficients immutable, state separate
//! (the idsp pattern), so one controller design can drive many states and a
//! design swap never touches a running state.

use num_complex::Complex64;

/// `H(z) = (b0 + b1 z⁻¹ + b2 z⁻²) / (1 + a1 z⁻¹ + a2 z⁻²)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Biquad {
    /// Numerator `[b0, b1, b2]`.
    pub b: [f64; 3],
    /// Denominator `[a1, a2]` (a0 = 1).
    pub a: [f64; 2],
}

/// Transposed direct form II state of one biquad: two numbers, the form with
/// the best numerical behaviour for floating point.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BiquadState {
    /// The two delay registers.
    pub s: [f64; 2],
}

/// z⁻¹ = e^{-j 2π f T} on the unit circle at `f_hz` for the sample period `sample_period_s`.
pub fn z_inverse(f_hz: f64, sample_period_s: f64) -> Complex64 {
    Complex64::from_polar(1.0, -std::f64::consts::TAU * f_hz * sample_period_s)
}

impl Biquad {
    /// The identity section.
    pub const IDENTITY: Self = Self {
        b: [1.0, 0.0, 0.0],
        a: [0.0, 0.0],
    };

    /// One sample through the section (transposed direct form II).
    #[inline(always)]
    pub fn step(&self, state: &mut BiquadState, x: f64) -> f64 {
        let y = self.b[0] * x + state.s[0];
        state.s[0] = self.b[1] * x - self.a[0] * y + state.s[1];
        state.s[1] = self.b[2] * x - self.a[1] * y;
        y
    }

    /// Response at `f_hz` for a sample period `sample_period_s`.
    pub fn response(&self, f_hz: f64, sample_period_s: f64) -> Complex64 {
        self.response_at(z_inverse(f_hz, sample_period_s))
    }

    /// Response at the point `zinv` = z⁻¹ = e^{-jωT} (from [`z_inverse`]): a search that
    /// evaluates many controllers on one frequency grid computes the exponentials once.
    #[inline]
    pub fn response_at(&self, zinv: Complex64) -> Complex64 {
        let num = self.b[0] + zinv * (self.b[1] + zinv * self.b[2]);
        let den = 1.0 + zinv * (self.a[0] + zinv * self.a[1]);
        num / den
    }

    /// Gain at z = 1 (DC); infinite when the section integrates.
    pub fn dc_gain(&self) -> f64 {
        (self.b[0] + self.b[1] + self.b[2]) / (1.0 + self.a[0] + self.a[1])
    }

    /// True when the section has a pole at z = 1 (an integrator).
    pub fn integrates(&self) -> bool {
        (1.0 + self.a[0] + self.a[1]).abs() < 1e-12
    }

    /// Poles (roots of `z² + a1 z + a2`).
    pub fn poles(&self) -> Vec<Complex64> {
        crate::section::roots(&[1.0, self.a[0], self.a[1]])
    }

    /// Sets the state so that, for input `x` held, the section's last output
    /// was `y` and the next output is `y + b0 (x_next − x)`: the output
    /// continues without a step. For a non-integrating section at its DC
    /// steady state (`y = dc_gain · x`) the state is exactly stationary.
    pub fn initialise(&self, state: &mut BiquadState, x: f64, y: f64) {
        state.s[1] = self.b[2] * x - self.a[1] * y;
        state.s[0] = y - self.b[0] * x;
    }

    /// All coefficients finite.
    pub fn is_finite(&self) -> bool {
        self.b.iter().chain(self.a.iter()).all(|c| c.is_finite())
    }
}

/// The most sections a [`Cascade`] has: the paper's C_mp has six (the
/// tamed PID's two, two notches, two peak filters); the rest is room for
/// the notches and peak filters that identification and automatic peak
/// filters add. It sizes [`CascadeState`], so that any state fits any cascade.
pub const MAX_SECTIONS: usize = 16;

/// A cascade of more than [`MAX_SECTIONS`] sections was asked for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("a cascade of {sections} sections (at most {MAX_SECTIONS})")]
pub struct TooManySections {
    /// Sections asked for.
    pub sections: usize,
}

/// A cascade of biquads, e.g. C_mp = PID · notch₁ · notch₂ · peak₁ · peak₂.
#[derive(Clone, Debug, PartialEq)]
pub struct Cascade {
    sections: Vec<Biquad>,
}

/// The state of a [`Cascade`]: [`MAX_SECTIONS`] sections' registers in a
/// fixed array, so that it cannot have the wrong length for any cascade
/// (the registers beyond a cascade's sections stay zero), costs no
/// allocation and is `Copy`.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct CascadeState {
    sections: [BiquadState; MAX_SECTIONS],
}

impl CascadeState {
    /// Zeroes every register.
    pub fn reset(&mut self) {
        self.sections.fill(BiquadState::default());
    }

    /// The per-section states (all [`MAX_SECTIONS`]; a cascade of `n`
    /// sections uses the first `n`).
    pub fn sections(&self) -> &[BiquadState] {
        &self.sections
    }
}

impl Cascade {
    /// A cascade of the given sections, in signal order; at most
    /// [`MAX_SECTIONS`].
    ///
    /// ```
    /// use control::{Biquad, Cascade};
    /// let cascade = Cascade::new(vec![Biquad::IDENTITY; 2]).unwrap();
    /// let mut state = cascade.new_state();
    /// assert_eq!(cascade.step(&mut state, 1.5), 1.5);
    /// assert!(Cascade::new(vec![Biquad::IDENTITY; 17]).is_err());
    /// ```
    pub fn new(sections: Vec<Biquad>) -> Result<Self, TooManySections> {
        if sections.len() > MAX_SECTIONS {
            return Err(TooManySections {
                sections: sections.len(),
            });
        }
        Ok(Self { sections })
    }

    /// The sections in signal order.
    pub fn sections(&self) -> &[Biquad] {
        &self.sections
    }

    /// A zeroed state. No allocation: it fits every cascade.
    pub fn new_state(&self) -> CascadeState {
        CascadeState::default()
    }

    /// One sample through every section. No allocation, no branch on data.
    #[inline]
    pub fn step(&self, state: &mut CascadeState, x: f64) -> f64 {
        let mut y = x;
        for (section, s) in self.sections.iter().zip(state.sections.iter_mut()) {
            y = section.step(s, y);
        }
        y
    }

    /// Response at `f_hz`.
    pub fn response(&self, f_hz: f64, sample_period_s: f64) -> Complex64 {
        self.response_at(z_inverse(f_hz, sample_period_s))
    }

    /// Response at z⁻¹ = `zinv` ([`Biquad::response_at`]).
    pub fn response_at(&self, zinv: Complex64) -> Complex64 {
        self.sections.iter().map(|s| s.response_at(zinv)).product()
    }

    /// Initialises `state` so that the cascade's output continues from
    /// `output` while the input is `input` (bumpless transfer into this
    /// controller, and anti-windup by back-calculation).
    ///
    /// The input is carried forward through the sections before the first
    /// integrating one by their DC gains, the output carried backward through
    /// the sections after it; the integrating section absorbs the difference.
    /// Without an integrating section the last section does. Each section is
    /// then set with [`Biquad::initialise`]. No allocation.
    pub fn initialise_for_output(&self, state: &mut CascadeState, input: f64, output: f64) {
        let n = self.sections.len();
        if n == 0 {
            return;
        }
        let pivot = self.sections[..n]
            .iter()
            .position(Biquad::integrates)
            .unwrap_or(n - 1);
        // Input of the pivot section.
        let mut x = input;
        for (section, s) in self.sections[..pivot]
            .iter()
            .zip(state.sections[..pivot].iter_mut())
        {
            let y = section.dc_gain() * x;
            section.initialise(s, x, y);
            x = y;
        }
        // Output of the pivot section: the target divided back through the
        // sections after it. Walk backward, initialising as we go.
        let mut y = output;
        for index in (pivot + 1..n).rev() {
            let section = &self.sections[index];
            let gain = section.dc_gain();
            let x_in = if gain.is_finite() && gain.abs() > 1e-300 {
                y / gain
            } else {
                y
            };
            section.initialise(&mut state.sections[index], x_in, y);
            y = x_in;
        }
        self.sections[pivot].initialise(&mut state.sections[pivot], x, y);
    }
}

/// A cascade and its state, made together: what the loop controller runs. The
/// coefficients stay immutable ([`Cascade`]), the state separate ([`CascadeState`],
/// which fits any cascade); this pairs them so that a controller's state is never
/// stepped with another controller's coefficients.
#[derive(Clone, Debug, PartialEq)]
pub struct CascadeFilter {
    cascade: Cascade,
    state: CascadeState,
}

impl CascadeFilter {
    /// The cascade with a zeroed state (allocates: start-up only).
    pub fn new(cascade: Cascade) -> Self {
        let state = cascade.new_state();
        Self { cascade, state }
    }

    /// The coefficients.
    pub fn cascade(&self) -> &Cascade {
        &self.cascade
    }

    /// The state.
    pub fn state(&self) -> &CascadeState {
        &self.state
    }

    /// One sample ([`Cascade::step`]). No allocation.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        self.cascade.step(&mut self.state, x)
    }

    /// [`Cascade::initialise_for_output`] on the own state. No allocation.
    pub fn initialise_for_output(&mut self, input: f64, output: f64) {
        self.cascade
            .initialise_for_output(&mut self.state, input, output);
    }

    /// Zeroes the state.
    pub fn reset(&mut self) {
        self.state.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_filter_steps_as_its_cascade_with_a_fresh_state() {
        let cascade = Cascade::new(vec![lowpass(), integrator()]).unwrap();
        let mut state = cascade.new_state();
        let mut filter = CascadeFilter::new(cascade.clone());
        for k in 0..50 {
            let x = (k as f64 * 0.3).sin();
            assert_eq!(
                filter.step(x).to_bits(),
                cascade.step(&mut state, x).to_bits()
            );
        }
        assert_eq!(filter.state(), &state);
        filter.initialise_for_output(0.2, 1.7);
        cascade.initialise_for_output(&mut state, 0.2, 1.7);
        assert_eq!(filter.state(), &state);
        filter.reset();
        assert_eq!(filter.state(), &cascade.new_state());
    }

    fn lowpass() -> Biquad {
        // A stable section with DC gain 1.
        Biquad {
            b: [0.1, 0.2, 0.1],
            a: [-0.8, 0.2],
        }
    }

    fn integrator() -> Biquad {
        Biquad {
            b: [0.5, 0.1, -0.3],
            a: [-1.3, 0.3],
        }
    }

    #[test]
    fn step_matches_difference_equation() {
        let q = lowpass();
        let mut st = BiquadState::default();
        let xs = [1.0, -0.5, 0.25, 2.0, 0.0, 0.0];
        let (mut x1, mut x2, mut y1, mut y2) = (0.0, 0.0, 0.0, 0.0);
        for &x in &xs {
            let want = q.b[0] * x + q.b[1] * x1 + q.b[2] * x2 - q.a[0] * y1 - q.a[1] * y2;
            let got = q.step(&mut st, x);
            assert!((want - got).abs() < 1e-15);
            (x2, x1, y2, y1) = (x1, x, y1, got);
        }
    }

    #[test]
    fn initialise_gives_a_bumpless_continuation() {
        let cascade = Cascade::new(vec![lowpass(), integrator(), lowpass()]).unwrap();
        let mut state = cascade.new_state();
        cascade.initialise_for_output(&mut state, 0.3, 1.7);
        // Same input held: the next output is the target itself (y + b0·(x −
        // x) for every section), to rounding; the integrator's slope shows
        // only from the step after.
        let first = cascade.step(&mut state, 0.3);
        assert!((first - 1.7).abs() < 1e-12, "{first}");
        // With zero input the integrating cascade holds its output.
        let mut state = cascade.new_state();
        cascade.initialise_for_output(&mut state, 0.0, -2.5);
        for _ in 0..50 {
            let y = cascade.step(&mut state, 0.0);
            assert!((y + 2.5).abs() < 1e-12, "{y}");
        }
    }

    #[test]
    fn stationary_initialisation_without_integrator() {
        let cascade = Cascade::new(vec![lowpass(), lowpass()]).unwrap();
        let mut state = cascade.new_state();
        cascade.initialise_for_output(&mut state, 2.0, 2.0);
        for _ in 0..20 {
            assert!((cascade.step(&mut state, 2.0) - 2.0).abs() < 1e-12);
        }
    }

    #[test]
    fn reset_zeroes() {
        let cascade = Cascade::new(vec![lowpass()]).unwrap();
        let mut state = cascade.new_state();
        cascade.step(&mut state, 1.0);
        state.reset();
        assert_eq!(state, cascade.new_state());
    }
}
