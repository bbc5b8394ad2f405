//! Seeded test signals without a dependency: the same numbers on every machine and in
//! every build, so a test's thresholds were chosen on the signal it always gets.

use std::f64::consts::TAU;

/// Standard normal samples: splitmix64 uniforms in (0, 1) through Box–Muller. The
/// seed is the generator's state.
#[derive(Clone, Debug)]
pub struct Gaussian(pub u64);

impl Gaussian {
    /// The next uniform in (0, 1) (never 0, so its logarithm is finite).
    pub fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    /// The next standard normal sample (two uniforms each).
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (TAU * v).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_samples_are_standard_normal_and_repeat_with_the_seed() {
        let mut g = Gaussian(42);
        let x: Vec<f64> = (0..200_000).map(|_| g.next()).collect();
        let mean = x.iter().sum::<f64>() / x.len() as f64;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
        let mut again = Gaussian(42);
        assert!(
            x[..100]
                .iter()
                .all(|&v| v.to_bits() == again.next().to_bits())
        );
    }
}
