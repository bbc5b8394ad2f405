//! Loop analysis of L = C·P: margins, sensitivity, stability.
//!
//! The frequency-domain figures are found on a dense logarithmic grid, made
//! denser around every resonance of the loop, and every crossing is refined
//! by bisection on the exact response, so narrow peak filters (bandwidth
//! 2 ζ_p/d_p · ω_p ≈ 0.1 Hz at 100 Hz) are not missed.

use crate::controller::{ControllerDesign, DiscreteController};
use crate::plant::Plant;
use crate::state_space::StateSpace;
use num_complex::Complex64;
use serde::Serialize;
use std::sync::Arc;

/// Lowest frequency analysed (Hz).
pub const F_MIN_HZ: f64 = 0.1;
/// Highest frequency analysed for the continuous loop (Hz), the same range
/// as the discrete loop at 20 kHz so the two are comparable.
pub const F_MAX_CONTINUOUS_HZ: f64 = 9999.0;
/// Order of the Padé approximant that stands in for the delay when the
/// continuous loop's poles are computed.
pub const PADE_ORDER: usize = 5;

/// A phase crossover: Im L = 0 with Re L < 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PhaseCrossing {
    /// Where.
    pub hz: f64,
    /// −20 log10 |L| there: how much the gain may rise (positive) or fall
    /// (negative) before the loop touches −1.
    pub gain_margin_db: f64,
}

/// The figures of one loop, continuous or discrete.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LoopFigures {
    /// The gain crossover with the smallest phase margin.
    pub crossover_hz: Option<f64>,
    /// Phase margin there, wrapped to (−180°, 180°].
    pub phase_margin_deg: Option<f64>,
    /// The phase crossing whose gain margin is closest to 0 dB.
    pub gain_margin_db: Option<f64>,
    /// Its frequency.
    pub gain_margin_hz: Option<f64>,
    /// min |1 + L| = 1 / max |S| (the vector margin).
    pub modulus_margin: f64,
    /// Frequency of the modulus margin.
    pub modulus_margin_hz: f64,
    /// Lowest frequency where |S| rises through 0 dB.
    pub s_unity_hz: Option<f64>,
    /// max 20 log10 |S|.
    pub s_peak_db: f64,
    /// Every gain crossover.
    pub gain_crossovers_hz: Vec<f64>,
    /// Every phase crossover.
    pub phase_crossovers: Vec<PhaseCrossing>,
    /// All closed-loop poles strictly stable.
    pub stable: bool,
    /// Largest real part (continuous, 1/s) or largest magnitude (discrete).
    pub worst_pole: f64,
}

/// Frequencies (Hz) to evaluate on: a log grid from `f_min` to `f_max`
/// plus dense local grids around each `features` frequency.
pub fn analysis_grid(f_min: f64, f_max: f64, features: &[f64]) -> Vec<f64> {
    const BASE_POINTS: usize = 20_000;
    const LOCAL_POINTS: usize = 2_000;
    let (l0, l1) = (f_min.ln(), f_max.ln());
    let mut grid: Vec<f64> = (0..BASE_POINTS)
        .map(|i| (l0 + (l1 - l0) * i as f64 / (BASE_POINTS - 1) as f64).exp())
        .collect();
    for &f in features {
        if !(f > f_min && f < f_max) {
            continue;
        }
        // ±5 % around the feature, log spaced.
        let (a, b) = ((f * 0.95).max(f_min).ln(), (f * 1.05).min(f_max).ln());
        grid.extend(
            (0..LOCAL_POINTS).map(|i| (a + (b - a) * i as f64 / (LOCAL_POINTS - 1) as f64).exp()),
        );
    }
    grid.sort_by(f64::total_cmp);
    grid.dedup();
    grid
}

fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    let mut f_lo = f(lo);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        let f_mid = f(mid);
        if (f_mid > 0.0) == (f_lo > 0.0) {
            lo = mid;
            f_lo = f_mid;
        } else {
            hi = mid;
        }
        if (hi - lo) <= 1e-13 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Golden-section search for the minimum of `f` on `[lo, hi]`.
fn golden_min(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> (f64, f64) {
    let r = (5f64.sqrt() - 1.0) / 2.0;
    let mut x1 = hi - r * (hi - lo);
    let mut x2 = lo + r * (hi - lo);
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..200 {
        if (hi - lo) <= 1e-12 * hi {
            break;
        }
        if f1 < f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - r * (hi - lo);
            f1 = f(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + r * (hi - lo);
            f2 = f(x2);
        }
    }
    let x = 0.5 * (lo + hi);
    (x, f(x))
}

/// Wraps degrees to (−180, 180].
pub fn wrap_deg(deg: f64) -> f64 {
    let w = deg.rem_euclid(360.0);
    if w > 180.0 { w - 360.0 } else { w }
}

/// The frequency-domain figures of a loop gain `l(f_hz)` (stability is added
/// by the caller from the state matrix).
pub fn frequency_figures(l: impl Fn(f64) -> Complex64, grid: &[f64]) -> LoopFigures {
    let values: Vec<Complex64> = grid.iter().map(|&f| l(f)).collect();
    // |L| and |1 + L| once per point (each was computed two or three times).
    let magnitude: Vec<f64> = values.iter().map(|v| v.norm()).collect();
    let distance: Vec<f64> = values.iter().map(|v| (v + 1.0).norm()).collect();
    let mut gain_crossovers = Vec::new();
    let mut phase_crossovers = Vec::new();
    let mut s_unity = None;
    let (mut best_mm_index, mut best_mm) = (0, f64::INFINITY);
    for i in 0..grid.len() {
        let d = distance[i];
        if d < best_mm {
            best_mm = d;
            best_mm_index = i;
        }
        if i == 0 {
            continue;
        }
        let (f0, f1) = (grid[i - 1], grid[i]);
        let (v0, v1) = (values[i - 1], values[i]);
        if (magnitude[i - 1] - 1.0) * (magnitude[i] - 1.0) < 0.0 {
            gain_crossovers.push(bisect(f0, f1, |f| l(f).norm() - 1.0));
        }
        if v0.im * v1.im < 0.0 && (v0.re < 0.0 || v1.re < 0.0) {
            let f = bisect(f0, f1, |f| l(f).im);
            let at = l(f);
            if at.re < 0.0 {
                phase_crossovers.push(PhaseCrossing {
                    hz: f,
                    gain_margin_db: -20.0 * at.norm().log10(),
                });
            }
        }
        // |S| = 1 ⇔ |1 + L| = 1.
        let s0 = distance[i - 1] - 1.0;
        let s1 = distance[i] - 1.0;
        if s_unity.is_none() && s0 > 0.0 && s1 <= 0.0 {
            s_unity = Some(bisect(f0, f1, |f| (l(f) + 1.0).norm() - 1.0));
        }
    }
    let lo = grid[best_mm_index.saturating_sub(1)];
    let hi = grid[(best_mm_index + 1).min(grid.len() - 1)];
    let (mm_hz, mm) = golden_min(lo, hi, |f| (l(f) + 1.0).norm());
    let (mm_hz, mm) = if mm <= best_mm {
        (mm_hz, mm)
    } else {
        (grid[best_mm_index], best_mm)
    };
    let phase_margin = |f: f64| wrap_deg(l(f).arg().to_degrees() + 180.0);
    let crossover = gain_crossovers
        .iter()
        .map(|&f| (f, phase_margin(f)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let gain_margin = phase_crossovers
        .iter()
        .min_by(|a, b| a.gain_margin_db.abs().total_cmp(&b.gain_margin_db.abs()));
    LoopFigures {
        crossover_hz: crossover.map(|c| c.0),
        phase_margin_deg: crossover.map(|c| c.1),
        gain_margin_db: gain_margin.map(|g| g.gain_margin_db),
        gain_margin_hz: gain_margin.map(|g| g.hz),
        modulus_margin: mm,
        modulus_margin_hz: mm_hz,
        s_unity_hz: s_unity,
        s_peak_db: -20.0 * mm.log10(),
        gain_crossovers_hz: gain_crossovers,
        phase_crossovers,
        stable: false,
        worst_pole: f64::NAN,
    }
}

/// The sampled loop: controller, one-sample delay, ZOH plant (negative unity
/// feedback), with its frequency response and closed-loop state matrix.
#[derive(Clone, Debug)]
pub struct DiscreteLoop {
    controller: StateSpace,
    cascade: crate::biquad::Cascade,
    plant_zoh: StateSpace,
    sample_period_s: f64,
    /// P_zoh already evaluated on a grid (shared by the loops of one design).
    plant_table: Option<Arc<PlantTable>>,
}

/// P_zoh(e^{jωT}) of one plant and sample period on a sorted grid, evaluated once
/// and shared by the loops that are proven on the same grid: the C_m and C_mp of a
/// design and its gate evaluate the plant at the same 20 000 log points and at the
/// same points around shared features, and the plant's evaluation (an LU per point)
/// is most of a proof's time. A frequency off the grid is evaluated as before, so a
/// loop with a table gives the same values to the bit as one without (unit test).
#[derive(Clone, Debug, PartialEq)]
pub struct PlantTable {
    sample_period_s: f64,
    grid: Vec<f64>,
    values: Vec<Complex64>,
}

impl PlantTable {
    /// P_zoh of `plant` at every frequency of `grid` (sorted, as [`analysis_grid`]
    /// returns it).
    pub fn new(plant: &Plant, sample_period_s: f64, grid: Vec<f64>) -> Self {
        let zoh = plant.zoh(sample_period_s);
        let values = grid
            .iter()
            .map(|&f| zoh.eval(unit_circle(f, sample_period_s)))
            .collect();
        Self {
            sample_period_s,
            grid,
            values,
        }
    }

    /// The table for proving the loops of `designs` on `plant`: every point of
    /// their [`discrete_figures`] grids and of a gate's with `extra_features`.
    pub fn for_designs(
        designs: &[&ControllerDesign],
        plant: &Plant,
        sample_period_s: f64,
        extra_features: &[f64],
    ) -> Self {
        let mut features: Vec<f64> = designs
            .iter()
            .flat_map(|d| loop_features(d, plant))
            .chain(extra_features.iter().copied())
            .collect();
        features.sort_by(f64::total_cmp);
        features.dedup();
        let nyquist = 0.5 / sample_period_s;
        Self::new(
            plant,
            sample_period_s,
            analysis_grid(F_MIN_HZ, nyquist * 0.9999, &features),
        )
    }

    /// The tabulated value at exactly `f_hz`, if it is on the grid.
    pub fn get(&self, f_hz: f64) -> Option<Complex64> {
        self.grid
            .binary_search_by(|g| g.total_cmp(&f_hz))
            .ok()
            .map(|i| self.values[i])
    }
}

/// e^{j 2π f T}.
fn unit_circle(f_hz: f64, sample_period_s: f64) -> Complex64 {
    Complex64::from_polar(1.0, std::f64::consts::TAU * f_hz * sample_period_s)
}

impl DiscreteLoop {
    /// Builds the loop (allocates; not for the hot path).
    pub fn new(controller: &DiscreteController, plant: &Plant) -> Self {
        Self {
            controller: StateSpace::from_cascade(&controller.cascade),
            cascade: controller.cascade.clone(),
            plant_zoh: plant.zoh(controller.sample_period_s),
            sample_period_s: controller.sample_period_s,
            plant_table: None,
        }
    }

    /// The loop with P_zoh taken from `table` where it has the frequency. A table
    /// of another sample period is not used.
    pub fn with_plant_table(mut self, table: Arc<PlantTable>) -> Self {
        if table.sample_period_s == self.sample_period_s {
            self.plant_table = Some(table);
        }
        self
    }

    /// L(e^{jωT}) = C(z) · z⁻¹ · P_zoh(z).
    pub fn response(&self, f_hz: f64) -> Complex64 {
        let z = unit_circle(f_hz, self.sample_period_s);
        self.cascade.response(f_hz, self.sample_period_s) * self.plant_response(f_hz) / z
    }

    /// P_zoh(e^{jωT}) (without the delay).
    pub fn plant_response(&self, f_hz: f64) -> Complex64 {
        if let Some(value) = self.plant_table.as_ref().and_then(|t| t.get(f_hz)) {
            return value;
        }
        self.plant_zoh.eval(unit_circle(f_hz, self.sample_period_s))
    }

    /// Closed-loop poles (eigenvalues of the loop's state matrix).
    pub fn closed_loop_poles(&self) -> Vec<Complex64> {
        let open = self
            .controller
            .series(&StateSpace::unit_delay())
            .series(&self.plant_zoh);
        let a = open.closed_loop_matrix();
        a.complex_eigenvalues().iter().copied().collect()
    }

    /// How long the loop needs to recover from a stall: the time (s) after
    /// which its response to a stall has decayed, for good, below `fraction`
    /// of its peak.
    ///
    /// A stall holds the actuator on an old command for a few periods: for the
    /// plant that is an input disturbance pulse (the held command minus the
    /// fresh ones). After it the closed loop's modes carry the transient away;
    /// the slowest of them as the pulse excites it sets how long the tracking
    /// error is not the loop's steady state. This runs the sampled loop
    /// (controller, one-sample delay, ZOH plant) from rest with a 4-period
    /// pulse (the shortest stall the I/O side turns into a held command) and
    /// returns the last time |y| exceeds `fraction` of the peak, within
    /// `horizon_s`. For C_m the slowest mode is the 4.5 kHz resonance and the
    /// transient is gone in about 13 ms (2 %); for C_mp the peak filters'
    /// closed-loop poles at 100 and 150 Hz (time constants 0.24 and 0.15 s)
    /// keep a small ringing for about 60 ms on the design model (0.14 s on
    /// the simulated plant with its suspension).
    pub fn stall_settling_s(&self, fraction: f64, horizon_s: f64) -> f64 {
        const PULSE_PERIODS: usize = 4;
        let samples = (horizon_s / self.sample_period_s).ceil() as usize;
        let mut state = self.cascade.new_state();
        let zoh = &self.plant_zoh;
        let mut x = nalgebra::DVector::<f64>::zeros(zoh.order());
        let mut u_applied = 0.0;
        let mut peak = 0.0f64;
        let mut last_above = 0usize;
        let mut y_abs = Vec::with_capacity(samples);
        for k in 0..samples {
            let y = zoh.c.dot(&x) + zoh.d * u_applied;
            y_abs.push(y.abs());
            peak = peak.max(y.abs());
            // The answer to y_k acts from sample k + 1 (z⁻¹), plus the pulse.
            let u = self.cascade.step(&mut state, -y);
            let pulse = if k < PULSE_PERIODS { 1.0 } else { 0.0 };
            x = &zoh.a * &x + &zoh.b * (u_applied + pulse);
            u_applied = u;
        }
        for (k, &v) in y_abs.iter().enumerate() {
            if v > fraction * peak {
                last_above = k;
            }
        }
        (last_above + 1) as f64 * self.sample_period_s
    }

    /// Stable and the largest pole magnitude.
    pub fn stability(&self) -> (bool, f64) {
        let worst = self
            .closed_loop_poles()
            .iter()
            .map(|p| p.norm())
            .fold(0.0, f64::max);
        (worst < 1.0, worst)
    }
}

/// Continuous-loop poles with the delay replaced by its Padé approximant.
pub fn continuous_closed_loop_poles(design: &ControllerDesign, plant: &Plant) -> Vec<Complex64> {
    let open = StateSpace::from_sections(&design.sections())
        .series(&plant.state_space())
        .series(&StateSpace::pade_delay(plant.delay_s, PADE_ORDER));
    open.closed_loop_matrix()
        .complex_eigenvalues()
        .iter()
        .copied()
        .collect()
}

/// The resonances of a loop: characteristic frequencies of every section of
/// the controller and the plant (Hz), where the grid is refined.
pub fn loop_features(design: &ControllerDesign, plant: &Plant) -> Vec<f64> {
    design
        .sections()
        .iter()
        .chain(plant.sections().iter())
        .flat_map(|s| s.poles().into_iter().chain(s.zeros()))
        .filter(|r| r.im != 0.0)
        .map(|r| r.norm() / std::f64::consts::TAU)
        .collect()
}

/// Both loops of one controller: continuous (C(s) P(s) with the delay) and
/// discrete (the sampled loop).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LoopAnalysis {
    /// The continuous loop.
    pub continuous: LoopFigures,
    /// The sampled loop.
    pub discrete: LoopFigures,
}

/// Analyses a controller on a plant.
pub fn analyse(
    design: &ControllerDesign,
    discrete: &DiscreteController,
    plant: &Plant,
) -> LoopAnalysis {
    let features = loop_features(design, plant);
    let grid_c = analysis_grid(F_MIN_HZ, F_MAX_CONTINUOUS_HZ, &features);
    let mut continuous = frequency_figures(|f| design.response(f) * plant.response(f), &grid_c);
    let poles = continuous_closed_loop_poles(design, plant);
    continuous.worst_pole = poles.iter().map(|p| p.re).fold(f64::NEG_INFINITY, f64::max);
    continuous.stable = continuous.worst_pole < 0.0;

    let sampled = DiscreteLoop::new(discrete, plant);
    LoopAnalysis {
        continuous,
        discrete: discrete_figures(&sampled, &features),
    }
}

/// The figures of the sampled loop alone (the `discrete` part of [`analyse`]), on the grid
/// refined at `features` ([`loop_features`]): for the proofs that need no continuous
/// figures (`Settings::build`).
pub fn discrete_figures(sampled: &DiscreteLoop, features: &[f64]) -> LoopFigures {
    let nyquist = 0.5 / sampled.sample_period_s;
    let grid_d = analysis_grid(F_MIN_HZ, nyquist * 0.9999, features);
    let mut figures = frequency_figures(|f| sampled.response(f), &grid_d);
    let (stable, worst) = sampled.stability();
    figures.stable = stable;
    figures.worst_pole = worst;
    figures
}

/// |S| in dB at `f_hz` for a loop gain.
pub fn sensitivity_db(l: Complex64) -> f64 {
    -20.0 * (l + 1.0).norm().log10()
}

/// |δS| of eq. (14): |(1 + L_np) / (1 + L_wp)|, the change of the sensitivity
/// that added filters cause (below 1: better rejection).
pub fn delta_s(l_without: Complex64, l_with: Complex64) -> f64 {
    ((l_without + 1.0) / (l_with + 1.0)).norm()
}

#[cfg(test)]
mod settling_tests {
    use super::*;
    use crate::config::Settings;

    /// A loop proven with a shared plant table gives the figures of one without, to
    /// the bit, for each of the four controllers on the table of all four (and a
    /// frequency off the table is evaluated, not looked up).
    #[test]
    fn a_plant_table_changes_no_figure() {
        let settings = Settings::paper();
        let designs = settings.controller_designs();
        let set = settings.discrete_controllers().unwrap();
        let plant = settings.plant();
        let t = settings.sample_period_s();
        let table = Arc::new(PlantTable::for_designs(
            &[&designs.c_30, &designs.c_60, &designs.c_m, &designs.c_mp],
            &plant,
            t,
            &[123.4],
        ));
        for (design, controller) in [
            (&designs.c_30, &set.c_30),
            (&designs.c_60, &set.c_60),
            (&designs.c_m, &set.c_m),
            (&designs.c_mp, &set.c_mp),
        ] {
            let plain = DiscreteLoop::new(controller, &plant);
            let tabled = plain.clone().with_plant_table(Arc::clone(&table));
            assert!(tabled.plant_table.is_some());
            let features = loop_features(design, &plant);
            assert_eq!(
                discrete_figures(&plain, &features),
                discrete_figures(&tabled, &features),
                "{}",
                controller.name
            );
            let off_grid = 1_234.567_891;
            assert!(table.get(off_grid).is_none());
            assert_eq!(plain.response(off_grid), tabled.response(off_grid));
        }
        // A table of another sample period is not used.
        let other = Arc::new(PlantTable::new(&plant, 2.0 * t, vec![100.0]));
        let loop_c_m = DiscreteLoop::new(&set.c_m, &plant).with_plant_table(other);
        assert!(loop_c_m.plant_table.is_none());
    }

    #[test]
    fn a_stall_settles_fast_in_c_m_and_slower_in_c_mp() {
        let settings = Settings::paper();
        let set = settings.discrete_controllers().unwrap();
        let plant = settings.plant();
        let cm = DiscreteLoop::new(&set.c_m, &plant).stall_settling_s(0.02, 2.0);
        let cmp = DiscreteLoop::new(&set.c_mp, &plant).stall_settling_s(0.02, 2.0);
        // C_m: the 4.5 kHz mode (τ 10.7 ms) barely excited; C_mp: the
        // peak filters' 100/150 Hz poles ring for a fraction of a second.
        assert!((0.005..0.03).contains(&cm), "C_m {cm} s");
        assert!((0.04..0.4).contains(&cmp), "C_mp {cmp} s");
        assert!(cmp > 3.0 * cm, "C_mp {cmp} s against C_m {cm} s");
        // A stricter fraction can only take longer.
        let cmp_1 = DiscreteLoop::new(&set.c_mp, &plant).stall_settling_s(0.01, 2.0);
        assert!(cmp_1 >= cmp);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_of_a_simple_loop() {
        // L = 100/(s (s + 10))·... take L(jω) = k / (jω (jω/ω1 + 1)) with a
        // known crossover: k = 1 rad/s·... use an integrator: L = wc/(jω).
        let wc = std::f64::consts::TAU * 50.0;
        let l = |f: f64| Complex64::new(wc, 0.0) / Complex64::new(0.0, std::f64::consts::TAU * f);
        let grid = analysis_grid(0.1, 1e4, &[]);
        let fig = frequency_figures(l, &grid);
        assert!((fig.crossover_hz.unwrap() - 50.0).abs() < 1e-9);
        assert!((fig.phase_margin_deg.unwrap() - 90.0).abs() < 1e-9);
        assert!(fig.gain_margin_db.is_none());
        // |1 + wc/(jω)| ≥ 1 for all ω: the margin approaches 1 at high f.
        assert!((fig.modulus_margin - 1.0).abs() < 1e-3);
    }

    #[test]
    fn wrap() {
        assert_eq!(wrap_deg(-190.0), 170.0);
        assert_eq!(wrap_deg(180.0), 180.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert_eq!(wrap_deg(30.0), 30.0);
    }
}
