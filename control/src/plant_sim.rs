//! The plant simulator: the exact ZOH plant ([`crate::Plant::zoh`]), the one-sample
//! computation delay, the notes' disturbance model and the sensor.
//!
//! # One step, precisely
//!
//! Call `k` (k = 0, 1, 2, ...) of [`PlantSimulator::step`] is given
//! `command_a`, the controller's answer to reading `k − 1` (for k = 0 the
//! initial command, normally 0). It then, in this order:
//!
//! 1. draws the disturbance sample `d_k`, `n_k` ([`DisturbanceModel::next`]);
//! 2. `u_applied_k = command_a`: the command that answered sample `k − 1`,
//!    held (ZOH) over `[kT, (k+1)T)`;
//! 3. `z_k = C x_k + D u_applied_k + d_k` (the plant of eq. (1)-(2) is
//!    strictly proper, `D = 0`, so `z_k` does not depend on `command_a`);
//! 4. `measured_k = quantise(clamp(z_k + n_k))` and the out-of-range flag
//!    ([`Sensor::read`]);
//! 5. `x_{k+1} = A x_k + B u_applied_k`;
//!
//! and returns reading `k`. The command computed from reading `k` is
//! therefore passed to call `k + 1`, acts from sample `k + 1` on, and first
//! shows in reading `k + 2`: the loop's one-sample delay `z⁻¹` (the `T_s` of
//! eq. (1)) is the hold between a reading and the next call, so the loop
//! `r = sim.step(u); u = C(−r.measured)` is exactly the sampled loop
//! `L(z) = C(z) · z⁻¹ · P_zoh(z)` of [`crate::analysis::DiscreteLoop`]. No
//! further register is added (that would make it `z⁻²`).
//!
//! No current limit is applied here: the controller limits the command; the
//! simulator integrates whatever it is given (a non-finite command makes the
//! state non-finite, and every later reading is flagged out of range).
//!
//! The step path uses plain loops over flat buffers allocated at
//! construction: no allocation per step.

use crate::config::Settings;
use crate::disturbance::{DisturbanceError, DisturbanceModel, DisturbanceSample, Sensor};
use crate::state_space::StateSpace;

/// Why a simulator cannot be built.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SimulatorError {
    /// The disturbance model (or the settings) was refused.
    #[error("{0}")]
    Disturbance(DisturbanceError),
    /// The discrete plant has a non-finite entry.
    #[error("plant simulator: {0}")]
    Plant(String),
}

impl From<DisturbanceError> for SimulatorError {
    fn from(e: DisturbanceError) -> Self {
        Self::Disturbance(e)
    }
}

/// What call `k` of [`PlantSimulator::step`] returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorReading {
    /// `k`, the sample index (0 for the first call).
    pub seq: u64,
    /// True position `z_k = P u + d` (µm), before noise and quantisation.
    pub z_um: f64,
    /// The sensor's reading (µm): `quantise(clamp(z_k + n_k))`.
    pub measured_um: f64,
    /// `|z_k + n_k|` exceeded half the range (the reading is clamped).
    pub out_of_range: bool,
    /// The command held over `[kT, (k+1)T)` (A): the argument of this call.
    pub applied_a: f64,
    /// The disturbance components of this sample.
    pub disturbance: DisturbanceSample,
}

impl SensorReading {
    /// What the controller takes of it ([`crate::loop_controller::Reading`]).
    pub fn reading(&self) -> crate::loop_controller::Reading {
        crate::loop_controller::Reading::of(self.measured_um, self.out_of_range)
    }
}

/// The exact ZOH plant with delay, disturbance and sensor.
#[derive(Clone, Debug)]
pub struct PlantSimulator {
    n: usize,
    /// A_d, column-major n × n (column j at `j * n..`): the state update runs down the
    /// columns, every row's sum still in the order j = 0, 1, … (the same value to the
    /// bit as row by row), with the rows independent lanes the compiler vectorises.
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
    d: f64,
    x: Vec<f64>,
    x_next: Vec<f64>,
    disturbance: DisturbanceModel,
    sensor: Sensor,
    seq: u64,
}

impl PlantSimulator {
    /// The simulated plant of `[plant]` ([`Settings::simulated_plant`]: the
    /// paper's P(s) with the mover on its flexure suspension), discretised
    /// with the exact ZOH at the configured sample rate, with the
    /// disturbance model and sensor of the same settings. The state starts
    /// at zero, the servo off.
    pub fn new(settings: &Settings) -> Result<Self, SimulatorError> {
        let disturbance = DisturbanceModel::new(settings)?;
        let zoh = settings.simulated_plant().zoh(settings.sample_period_s());
        Self::from_parts(&zoh, disturbance, Sensor::new(&settings.sensor))
    }

    /// A simulator of any discrete plant (e.g. `Plant::zoh` of a variant).
    pub fn from_parts(
        plant_zoh: &StateSpace,
        disturbance: DisturbanceModel,
        sensor: Sensor,
    ) -> Result<Self, SimulatorError> {
        let n = plant_zoh.order();
        if plant_zoh.a.ncols() != n || plant_zoh.b.len() != n || plant_zoh.c.len() != n {
            return Err(SimulatorError::Plant("inconsistent dimensions".into()));
        }
        let mut a = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                a.push(plant_zoh.a[(i, j)]);
            }
        }
        let b: Vec<f64> = plant_zoh.b.iter().copied().collect();
        let c: Vec<f64> = plant_zoh.c.iter().copied().collect();
        if !a
            .iter()
            .chain(&b)
            .chain(&c)
            .chain(std::iter::once(&plant_zoh.d))
            .all(|v| v.is_finite())
        {
            return Err(SimulatorError::Plant(
                "the discrete plant has a non-finite entry".into(),
            ));
        }
        Ok(Self {
            n,
            a,
            b,
            c,
            d: plant_zoh.d,
            x: vec![0.0; n],
            x_next: vec![0.0; n],
            disturbance,
            sensor,
            seq: 0,
        })
    }

    /// One sample; see the module doc for the exact order. No allocation.
    #[inline]
    pub fn step(&mut self, command_a: f64) -> SensorReading {
        let disturbance = self.disturbance.next();
        self.step_with(command_a, disturbance)
    }

    /// One sample with a disturbance given from outside instead of drawn
    /// from the model (steps 2-5 of the module doc; the model is not
    /// advanced). A replay of recorded vibration passes the recorded
    /// disturbance at the sensor as `d_um` with `noise_um = 0`, so the reading
    /// is `quantise(clamp(P u + d_recorded))`. No allocation.
    #[inline]
    pub fn step_with(&mut self, command_a: f64, disturbance: DisturbanceSample) -> SensorReading {
        let u = command_a;
        let mut plant_um = self.d * u;
        for (ci, xi) in self.c.iter().zip(&self.x) {
            plant_um += ci * xi;
        }
        let z_um = plant_um + disturbance.d_um;
        let (measured_um, out_of_range) = self.sensor.read(z_um + disturbance.noise_um);
        let n = self.n;
        for (next, bi) in self.x_next.iter_mut().zip(&self.b) {
            *next = bi * u;
        }
        for (column, xj) in self.a.chunks_exact(n.max(1)).zip(&self.x) {
            for (next, aij) in self.x_next.iter_mut().zip(column) {
                *next += aij * xj;
            }
        }
        std::mem::swap(&mut self.x, &mut self.x_next);
        let seq = self.seq;
        self.seq += 1;
        SensorReading {
            seq,
            z_um,
            measured_um,
            out_of_range,
            applied_a: u,
            disturbance,
        }
    }

    /// The robot servo switch of the disturbance model.
    pub fn set_servo(&mut self, on: bool) {
        self.disturbance.set_servo(on);
    }

    /// The disturbance model.
    pub fn disturbance(&self) -> &DisturbanceModel {
        &self.disturbance
    }

    /// The disturbance model, e.g. to switch the servo.
    pub fn disturbance_mut(&mut self) -> &mut DisturbanceModel {
        &mut self.disturbance
    }

    /// The sensor.
    pub fn sensor(&self) -> &Sensor {
        &self.sensor
    }

    /// The plant state `x_k` (before the next call).
    pub fn state(&self) -> &[f64] {
        &self.x
    }

    /// Number of plant states.
    pub fn order(&self) -> usize {
        self.n
    }

    /// The index of the next reading.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// Zeroes the plant state (the disturbance streams run on).
    pub fn reset_plant_state(&mut self) {
        self.x.fill(0.0);
        self.x_next.fill(0.0);
    }
}
