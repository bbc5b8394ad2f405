//! A small dense Levenberg–Marquardt solver for weighted nonlinear least
//! squares, `min ½‖r(θ)‖²` with the residuals already divided by their
//! standard deviations.
//!
//! Marquardt's scaled damping `(JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr` (invariant to
//! the parameters' scales: log frequencies next to a delay in samples) with
//! Nielsen's update of λ from the gain ratio; the Jacobian by forward
//! differences (the residuals are cheap: a closed-form ZOH model). Why LM:
//! a smooth least-squares problem of a dozen or two parameters and a few
//! hundred residuals with a good start from the data: Gauss–Newton's
//! quadratic convergence near the optimum, gradient descent's robustness
//! away from it, and the Jacobian at the optimum is what the covariance
//! needs.

use nalgebra::{DMatrix, DVector};

/// The outcome of a minimisation.
#[derive(Clone, Debug)]
pub struct LmResult {
    /// The parameters at the optimum.
    pub theta: DVector<f64>,
    /// `‖r‖²` there (χ² for weighted residuals).
    pub chi2: f64,
    /// The Jacobian of the residuals there.
    pub jacobian: DMatrix<f64>,
    /// Iterations taken.
    pub iterations: usize,
    /// Stopped on a convergence criterion (not the iteration limit).
    pub converged: bool,
}

/// `‖r‖²`, infinite for a residual vector with a non-finite entry or none.
fn chi2_of(r: &Option<DVector<f64>>) -> f64 {
    match r {
        Some(r) if r.iter().all(|v| v.is_finite()) => r.norm_squared(),
        _ => f64::INFINITY,
    }
}

/// Forward-difference Jacobian (a central one costs twice as much and
/// changes nothing at these step sizes: `1e-7` relative).
pub fn jacobian(
    residuals: &dyn Fn(&DVector<f64>) -> Option<DVector<f64>>,
    theta: &DVector<f64>,
    r0: &DVector<f64>,
) -> DMatrix<f64> {
    let n = theta.len();
    let m = r0.len();
    let mut j = DMatrix::zeros(m, n);
    let mut probe = theta.clone();
    for k in 0..n {
        let h = 1e-7 * theta[k].abs().max(1.0);
        probe[k] = theta[k] + h;
        match residuals(&probe) {
            Some(rp) if rp.len() == m => j.set_column(k, &((rp - r0) / h)),
            _ => {
                probe[k] = theta[k] - h;
                if let Some(rm) = residuals(&probe).filter(|rm| rm.len() == m) {
                    j.set_column(k, &((r0 - rm) / h));
                }
            }
        }
        probe[k] = theta[k];
    }
    j
}

/// Minimises `‖residuals(θ)‖²` from `theta0`. `residuals` returns `None`
/// (or non-finite values) where the model cannot be evaluated; such a step
/// is rejected like one that increases the cost.
pub fn minimise(
    residuals: &dyn Fn(&DVector<f64>) -> Option<DVector<f64>>,
    theta0: DVector<f64>,
    max_iterations: usize,
) -> Option<LmResult> {
    let mut theta = theta0;
    let mut r = residuals(&theta)?;
    let mut chi2 = chi2_of(&Some(r.clone()));
    if !chi2.is_finite() {
        return None;
    }
    let mut j = jacobian(residuals, &theta, &r);
    let mut lambda: Option<f64> = None;
    let mut nu = 2.0;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let a = j.transpose() * &j;
        let g = j.transpose() * &r;
        if g.amax() < 1e-12 * chi2.max(1e-300) {
            converged = true;
            break;
        }
        let diag: Vec<f64> = (0..a.nrows())
            .map(|i| a[(i, i)].max(1e-12 * a.diagonal().amax().max(1e-300)))
            .collect();
        let lam = *lambda.get_or_insert(1e-3);
        let mut damped = a.clone();
        for (i, d) in diag.iter().enumerate() {
            damped[(i, i)] += lam * d;
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&(-&g))) else {
            lambda = Some(lam * nu);
            nu *= 2.0;
            continue;
        };
        let candidate = &theta + &step;
        let r_new = residuals(&candidate);
        let chi2_new = chi2_of(&r_new);
        // Predicted reduction of ½‖r‖² by the linear model.
        let predicted = -(step.dot(&g) + 0.5 * step.dot(&(&a * &step)));
        let actual = 0.5 * (chi2 - chi2_new);
        if chi2_new.is_finite() && actual > 0.0 {
            let rho = if predicted > 0.0 {
                actual / predicted
            } else {
                0.0
            };
            let small_step = step.norm() <= 1e-10 * (theta.norm() + 1e-10);
            let small_gain = actual <= 1e-10 * chi2;
            theta = candidate;
            r = r_new.expect("finite");
            chi2 = chi2_new;
            j = jacobian(residuals, &theta, &r);
            lambda = Some(lam * (1.0 / 3.0f64).max(1.0 - (2.0 * rho - 1.0).powi(3)));
            nu = 2.0;
            if small_step || small_gain {
                converged = true;
                break;
            }
        } else {
            if step.norm() <= 1e-12 * (theta.norm() + 1e-12) {
                converged = true;
                break;
            }
            lambda = Some(lam * nu);
            nu *= 2.0;
            if lam > 1e16 {
                converged = true;
                break;
            }
        }
    }
    Some(LmResult {
        theta,
        chi2,
        jacobian: j,
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_an_exponential_decay() {
        // y = a e^{−b t} + c, exact data.
        let t: Vec<f64> = (0..40).map(|i| f64::from(i) * 0.1).collect();
        let (a, b, c) = (2.5, 1.3, 0.4);
        let y: Vec<f64> = t.iter().map(|t| a * (-b * t).exp() + c).collect();
        let res = |p: &DVector<f64>| {
            Some(DVector::from_iterator(
                t.len(),
                t.iter()
                    .zip(&y)
                    .map(|(t, y)| p[0] * (-p[1] * t).exp() + p[2] - y),
            ))
        };
        let out = minimise(&res, DVector::from_vec(vec![1.0, 0.3, 0.0]), 200).unwrap();
        assert!(out.converged);
        assert!((out.theta[0] - a).abs() < 1e-8, "{}", out.theta);
        assert!((out.theta[1] - b).abs() < 1e-8);
        assert!((out.theta[2] - c).abs() < 1e-8);
        assert!(out.chi2 < 1e-20);
    }
}
