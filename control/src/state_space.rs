//! State-space realisations (nalgebra): series connection, exact ZOH
//! discretisation by matrix exponential, frequency responses.

use crate::biquad::{Biquad, Cascade};
use crate::section::{Section, degree};
use nalgebra::{DMatrix, DVector};
use num_complex::Complex64;

/// A SISO state-space system `x' = A x + B u, y = C x + D u` (continuous) or
/// `x[k+1] = A x[k] + B u[k], y[k] = C x[k] + D u[k]` (discrete).
#[derive(Clone, Debug, PartialEq)]
pub struct StateSpace {
    /// State matrix.
    pub a: DMatrix<f64>,
    /// Input vector (n × 1).
    pub b: DVector<f64>,
    /// Output row (1 × n), stored as a vector.
    pub c: DVector<f64>,
    /// Feed-through.
    pub d: f64,
}

impl StateSpace {
    /// A static gain.
    pub fn gain(d: f64) -> Self {
        Self {
            a: DMatrix::zeros(0, 0),
            b: DVector::zeros(0),
            c: DVector::zeros(0),
            d,
        }
    }

    /// Number of states.
    pub fn order(&self) -> usize {
        self.a.nrows()
    }

    /// A balanced controllable-form realisation of a proper section. States
    /// are scaled by the natural frequency so that the matrix entries are of
    /// the size of ω, not ω², which keeps the matrix exponential accurate.
    ///
    /// # Panics
    /// If the section is improper or its denominator is zero.
    pub fn from_section(section: &Section) -> Self {
        assert!(section.is_proper(), "improper section {section:?}");
        let order = degree(&section.den);
        let lead = section.den[2 - order];
        assert!(lead != 0.0, "zero denominator");
        let n: Vec<f64> = section.num.iter().map(|c| c / lead).collect();
        let d: Vec<f64> = section.den.iter().map(|c| c / lead).collect();
        match order {
            0 => Self::gain(n[2]),
            1 => {
                // (n1 s + n0)/(s + a0) = n1 + (n0 − a0 n1)/(s + a0)
                let a0 = d[2];
                let scale = if a0.abs() > 0.0 { a0.abs() } else { 1.0 };
                Self {
                    a: DMatrix::from_element(1, 1, -a0),
                    b: DVector::from_element(1, scale),
                    c: DVector::from_element(1, (n[2] - a0 * n[1]) / scale),
                    d: n[1],
                }
            }
            _ => {
                // (n2 s² + n1 s + n0)/(s² + a1 s + a0): direct term n2, the
                // strictly proper rest (c1 s + c0)/(s² + a1 s + a0).
                let (a1, a0) = (d[1], d[2]);
                let c1 = n[1] - a1 * n[0];
                let c0 = n[2] - a0 * n[0];
                let w = if a0 > 0.0 { a0.sqrt() } else { 1.0 };
                // x1 = w·q, x2 = q', q'' = −a0 q − a1 q' + u, y = c0 q + c1 q'.
                Self {
                    a: DMatrix::from_row_slice(2, 2, &[0.0, w, -a0 / w, -a1]),
                    b: DVector::from_column_slice(&[0.0, 1.0]),
                    c: DVector::from_column_slice(&[c0 / w, c1]),
                    d: n[0],
                }
            }
        }
    }

    /// The transposed-direct-form-II realisation of a biquad, whose state is
    /// exactly [`crate::BiquadState`].
    pub fn from_biquad(q: &Biquad) -> Self {
        let [b0, b1, b2] = q.b;
        let [a1, a2] = q.a;
        Self {
            a: DMatrix::from_row_slice(2, 2, &[-a1, 1.0, -a2, 0.0]),
            b: DVector::from_column_slice(&[b1 - a1 * b0, b2 - a2 * b0]),
            c: DVector::from_column_slice(&[1.0, 0.0]),
            d: b0,
        }
    }

    /// A cascade of biquads.
    pub fn from_cascade(cascade: &Cascade) -> Self {
        cascade
            .sections()
            .iter()
            .map(Self::from_biquad)
            .fold(Self::gain(1.0), |acc, s| acc.series(&s))
    }

    /// A chain of proper sections.
    pub fn from_sections(sections: &[Section]) -> Self {
        sections
            .iter()
            .map(Self::from_section)
            .fold(Self::gain(1.0), |acc, s| acc.series(&s))
    }

    /// `self` followed by `next` (the output of `self` drives `next`).
    pub fn series(&self, next: &Self) -> Self {
        let (n1, n2) = (self.order(), next.order());
        let n = n1 + n2;
        let mut a = DMatrix::zeros(n, n);
        a.view_mut((0, 0), (n1, n1)).copy_from(&self.a);
        a.view_mut((n1, n1), (n2, n2)).copy_from(&next.a);
        // x2' = A2 x2 + B2 (C1 x1 + D1 u)
        a.view_mut((n1, 0), (n2, n1))
            .copy_from(&(&next.b * self.c.transpose()));
        let mut b = DVector::zeros(n);
        b.rows_mut(0, n1).copy_from(&self.b);
        b.rows_mut(n1, n2).copy_from(&(&next.b * self.d));
        let mut c = DVector::zeros(n);
        c.rows_mut(0, n1).copy_from(&(&self.c * next.d));
        c.rows_mut(n1, n2).copy_from(&next.c);
        Self {
            a,
            b,
            c,
            d: self.d * next.d,
        }
    }

    /// Exact zero-order-hold discretisation: `exp([[A, B], [0, 0]] T)` holds
    /// `A_d` and `B_d` in its top rows. The input is held constant over each
    /// sample period, as the current amplifier's DAC holds it.
    pub fn zoh(&self, sample_period_s: f64) -> Self {
        let n = self.order();
        let mut m = DMatrix::zeros(n + 1, n + 1);
        m.view_mut((0, 0), (n, n))
            .copy_from(&(&self.a * sample_period_s));
        m.view_mut((0, n), (n, 1))
            .copy_from(&(&self.b * sample_period_s));
        let e = m.exp();
        Self {
            a: e.view((0, 0), (n, n)).into_owned(),
            b: e.view((0, n), (n, 1)).column(0).into_owned(),
            c: self.c.clone(),
            d: self.d,
        }
    }

    /// Transfer function value `C (λI − A)⁻¹ B + D` at a complex point λ
    /// (λ = jω for continuous systems, λ = e^{jωT} for discrete ones).
    ///
    /// Systems of up to [`STACK_ORDER`] states (every plant and loop of this
    /// project) are solved on the stack (`eval_on_stack`): nalgebra's LU with
    /// partial pivoting and its two triangular solves, the same operations in the
    /// same order, so the value is the same to the bit (unit test) without the
    /// heap matrix and the generic views that made this evaluation most of an
    /// autotuning search's time (BENCHMARKS.md). Larger systems take nalgebra's path.
    pub fn eval(&self, lambda: Complex64) -> Complex64 {
        let n = self.order();
        if n == 0 {
            return Complex64::new(self.d, 0.0);
        }
        if n <= STACK_ORDER {
            return eval_on_stack(self, lambda);
        }
        self.eval_nalgebra(lambda)
    }

    /// [`Self::eval`] through nalgebra's dynamic LU (any order).
    pub fn eval_nalgebra(&self, lambda: Complex64) -> Complex64 {
        let n = self.order();
        if n == 0 {
            return Complex64::new(self.d, 0.0);
        }
        let m = DMatrix::from_fn(n, n, |i, j| {
            let diag = if i == j {
                lambda
            } else {
                Complex64::new(0.0, 0.0)
            };
            diag - Complex64::new(self.a[(i, j)], 0.0)
        });
        let rhs = DVector::from_fn(n, |i, _| Complex64::new(self.b[i], 0.0));
        match m.lu().solve(&rhs) {
            Some(x) => {
                x.iter()
                    .zip(self.c.iter())
                    .map(|(xi, ci)| xi * *ci)
                    .sum::<Complex64>()
                    + self.d
            }
            None => Complex64::new(f64::INFINITY, 0.0),
        }
    }

    /// Eigenvalues of A.
    pub fn poles(&self) -> Vec<Complex64> {
        if self.order() == 0 {
            return Vec::new();
        }
        self.a
            .clone()
            .complex_eigenvalues()
            .iter()
            .copied()
            .collect()
    }

    /// The unity negative feedback loop around `self` (the loop gain L):
    /// `A − B C / (1 + D)`, the closed loop's state matrix.
    pub fn closed_loop_matrix(&self) -> DMatrix<f64> {
        &self.a - (&self.b * self.c.transpose()) / (1.0 + self.d)
    }

    /// A one-sample delay `z⁻¹`.
    pub fn unit_delay() -> Self {
        Self {
            a: DMatrix::zeros(1, 1),
            b: DVector::from_element(1, 1.0),
            c: DVector::from_element(1, 1.0),
            d: 0.0,
        }
    }

    /// The order-`n` Padé approximant of `e^{−sτ}`, realised in time-scaled
    /// form (σ = sτ) so that its coefficients are of order one.
    pub fn pade_delay(delay_s: f64, order: usize) -> Self {
        if delay_s == 0.0 || order == 0 {
            return Self::gain(1.0);
        }
        // c_k = (2n−k)! n! / ((2n)! k! (n−k)!), denominator Σ c_k σ^k,
        // numerator Σ (−1)^k c_k σ^k.
        let n = order;
        let mut c = vec![1.0f64; n + 1];
        for k in 1..=n {
            c[k] = c[k - 1] * (n - k + 1) as f64 / ((2 * n - k + 1) as f64 * k as f64);
        }
        let lead = c[n];
        // Controllable canonical form in σ, monic denominator.
        let den: Vec<f64> = c.iter().map(|x| x / lead).collect(); // ascending
        let num: Vec<f64> = c
            .iter()
            .enumerate()
            .map(|(k, x)| if k % 2 == 0 { x / lead } else { -x / lead })
            .collect();
        let d = num[n]; // leading coefficient ratio
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n - 1 {
            a[(i, i + 1)] = 1.0;
        }
        for j in 0..n {
            a[(n - 1, j)] = -den[j];
        }
        let mut b = DVector::zeros(n);
        b[n - 1] = 1.0;
        let cvec = DVector::from_fn(n, |j, _| num[j] - d * den[j]);
        Self {
            a: a / delay_s,
            b: b / delay_s,
            c: cvec,
            d,
        }
    }
}

/// The largest order [`StateSpace::eval`] solves on the stack.
pub const STACK_ORDER: usize = 16;

/// `C (λI − A)⁻¹ B + D` for `0 < order ≤ STACK_ORDER`, by the operations of
/// nalgebra 0.35's `LU::new` (pivot: the first largest |re| + |im| of the column;
/// a zero pivot column skipped), `solve_lower_triangular_with_diag_mut` (unit
/// diagonal) and `solve_upper_triangular_mut`, each update written as nalgebra's
/// `axpy` computes it (`a · x · 1 + 1 · y`), so that rounding is the same.
fn eval_on_stack(system: &StateSpace, lambda: Complex64) -> Complex64 {
    let n = system.order();
    debug_assert!((1..=STACK_ORDER).contains(&n));
    let zero = Complex64::new(0.0, 0.0);
    let one = Complex64::new(1.0, 0.0);
    let norm1 = |z: Complex64| z.re.abs() + z.im.abs();
    let mut m = [[zero; STACK_ORDER]; STACK_ORDER];
    for (i, row) in m.iter_mut().enumerate().take(n) {
        for (j, entry) in row.iter_mut().enumerate().take(n) {
            let diag = if i == j { lambda } else { zero };
            *entry = diag - Complex64::new(system.a[(i, j)], 0.0);
        }
    }
    let mut swaps = [(0usize, 0usize); STACK_ORDER];
    let mut swap_count = 0;
    for i in 0..n {
        let mut pivot = i;
        let mut largest = norm1(m[i][i]);
        for (r, row) in m.iter().enumerate().take(n).skip(i + 1) {
            let value = norm1(row[i]);
            if value > largest {
                largest = value;
                pivot = r;
            }
        }
        let diag = m[pivot][i];
        if diag == zero {
            continue;
        }
        if pivot != i {
            swaps[swap_count] = (i, pivot);
            swap_count += 1;
            m.swap(i, pivot);
        }
        let inv_diag = one / diag;
        for row in m.iter_mut().take(n).skip(i + 1) {
            row[i] *= inv_diag;
        }
        let (upper, lower) = m.split_at_mut(i + 1);
        let pivot_row = &upper[i];
        for row in lower.iter_mut().take(n - i - 1) {
            let coeff = row[i];
            for k in i + 1..n {
                row[k] += -pivot_row[k] * coeff;
            }
        }
    }
    let mut x = [zero; STACK_ORDER];
    for (xi, bi) in x.iter_mut().zip(system.b.iter()) {
        *xi = Complex64::new(*bi, 0.0);
    }
    for &(i, p) in &swaps[..swap_count] {
        x.swap(i, p);
    }
    for i in 0..n - 1 {
        let coeff = x[i] / one;
        for r in i + 1..n {
            x[r] -= coeff * m[r][i];
        }
    }
    for i in (0..n).rev() {
        let diag = m[i][i];
        if diag == zero {
            return Complex64::new(f64::INFINITY, 0.0);
        }
        let coeff = x[i] / diag;
        x[i] = coeff;
        for r in 0..i {
            x[r] -= coeff * m[r][i];
        }
    }
    x[..n]
        .iter()
        .zip(system.c.iter())
        .map(|(xi, ci)| xi * *ci)
        .sum::<Complex64>()
        + system.d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::{low_pass, notch};

    /// The stack solve is nalgebra's LU to the bit: on the paper's plant (continuous
    /// and ZOH-sampled, which has the mover's double pole at z = 1) from 0.1 Hz to
    /// Nyquist, on its sampled loop with C_mp, and on random systems of every
    /// order up to [`STACK_ORDER`], with zero pivots and exact singularity included.
    #[test]
    fn the_stack_solve_is_nalgebras_lu_to_the_bit() {
        use rand::{Rng, SeedableRng};
        let settings = crate::config::Settings::paper();
        let t = settings.sample_period_s();
        let plant = settings.plant();
        let continuous = plant.state_space();
        let sampled = plant.zoh(t);
        let c_mp = settings.discrete_controllers().unwrap().c_mp;
        let open_loop = StateSpace::from_cascade(&c_mp.cascade)
            .series(&StateSpace::unit_delay())
            .series(&sampled);
        let same = |system: &StateSpace, lambda: Complex64| {
            let (fast, reference) = (system.eval(lambda), system.eval_nalgebra(lambda));
            assert!(
                fast.re.to_bits() == reference.re.to_bits()
                    && fast.im.to_bits() == reference.im.to_bits(),
                "order {} at {lambda}: {fast} against {reference}",
                system.order()
            );
        };
        for k in 0..4000 {
            let f = 0.1 * (1e5_f64).powf(f64::from(k) / 4000.0);
            let w = std::f64::consts::TAU * f;
            same(&continuous, Complex64::new(0.0, w));
            let z = Complex64::from_polar(1.0, w * t);
            same(&sampled, z);
            same(&open_loop, z);
        }
        same(&sampled, Complex64::new(1.0, 0.0));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20);
        for order in 1..=STACK_ORDER {
            for _ in 0..20 {
                let sparse = rng.random_bool(0.3);
                let a = DMatrix::from_fn(order, order, |_, _| {
                    if sparse && rng.random_bool(0.5) {
                        0.0
                    } else {
                        rng.random_range(-2.0..2.0)
                    }
                });
                let system = StateSpace {
                    a,
                    b: DVector::from_fn(order, |_, _| rng.random_range(-1.0..1.0)),
                    c: DVector::from_fn(order, |_, _| rng.random_range(-1.0..1.0)),
                    d: rng.random_range(-1.0..1.0),
                };
                for _ in 0..10 {
                    let lambda =
                        Complex64::new(rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
                    same(&system, lambda);
                }
                same(&system, Complex64::new(0.0, 0.0));
            }
        }
    }

    #[test]
    fn section_realisation_matches_the_transfer_function() {
        for s in [notch(2550.0, 0.2, 0.05), low_pass(5500.0)] {
            let ss = StateSpace::from_section(&s);
            for f in [10.0, 1000.0, 2550.0, 9000.0] {
                let jw = Complex64::new(0.0, std::f64::consts::TAU * f);
                let want = s.eval(jw);
                assert!((ss.eval(jw) - want).norm() / want.norm() < 1e-12);
            }
        }
    }

    #[test]
    fn biquad_realisation_matches_its_response() {
        let q = Biquad {
            b: [0.3, -0.1, 0.05],
            a: [-1.2, 0.5],
        };
        let ss = StateSpace::from_biquad(&q);
        let t = 1.0 / 20_000.0;
        for f in [1.0, 500.0, 7000.0] {
            let z = Complex64::from_polar(1.0, std::f64::consts::TAU * f * t);
            assert!((ss.eval(z) - q.response(f, t)).norm() < 1e-12);
        }
    }

    #[test]
    fn pade_is_close_to_the_delay_at_low_frequency() {
        let tau = 50e-6;
        let p = StateSpace::pade_delay(tau, 5);
        let f = 1000.0;
        let w = std::f64::consts::TAU * f;
        let got = p.eval(Complex64::new(0.0, w));
        let want = Complex64::from_polar(1.0, -w * tau);
        assert!((got - want).norm() < 1e-9, "{got} vs {want}");
    }

    #[test]
    fn zoh_of_an_integrator_is_exact() {
        // 1/s: A = 0 → A_d = 1, B_d = T.
        let s = Section {
            num: [0.0, 0.0, 1.0],
            den: [0.0, 1.0, 0.0],
        };
        let d = StateSpace::from_section(&s).zoh(0.5);
        assert!((d.a[(0, 0)] - 1.0).abs() < 1e-15);
        assert!((d.b[0] * d.c[0] - 0.5).abs() < 1e-15);
    }
}
