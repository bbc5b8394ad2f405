//! The simulated plant as the I/O process's backend: the exact-ZOH plant
//! simulator of `control` (eq. (1)-(2) with the suspension, the seeded floor
//! and robot vibrations, sensor noise, range and quantisation) behind
//! [`nanotrack_io::IoBackend`]; everything else of the I/O contract is
//! `nanotrack_io`'s.

use bus::SensorFlags;
use control::plant_sim::PlantSimulator;
use nanotrack_io::{IoBackend, ModelTruth, Reading};

/// The plant simulator as I/O backend.
#[derive(Debug, Clone)]
pub struct SimBackend {
    sim: PlantSimulator,
    /// The true position and disturbance of the last sample.
    truth: ModelTruth,
}

impl SimBackend {
    /// Wraps a simulator.
    pub fn new(sim: PlantSimulator) -> Self {
        Self {
            sim,
            truth: ModelTruth::UNKNOWN,
        }
    }

    /// The simulator.
    pub fn simulator(&self) -> &PlantSimulator {
        &self.sim
    }
}

impl IoBackend for SimBackend {
    #[inline]
    fn sample(&mut self, command_a: f64, servo_on: bool) -> Reading {
        self.sim.set_servo(servo_on);
        let r = self.sim.step(command_a);
        self.truth = ModelTruth {
            z_um: r.z_um,
            disturbance_um: r.disturbance.d_um + r.disturbance.noise_um,
        };
        Reading::from(&r)
    }

    #[inline]
    fn model_truth(&self) -> ModelTruth {
        self.truth
    }

    fn drive_zero(&mut self) {}

    #[inline]
    fn extra_flags(&self) -> SensorFlags {
        SensorFlags::SIMULATED
    }
}
