//! The whole loop in one process, in exactly the order the two processes
//! run it in lockstep (plant-sim publishes reading k, rt-loop answers it,
//! plant-sim applies the answer from sample k+1). The process-level
//! determinism test compares plant-sim + rt-loop against this, bit for bit.

use crate::config::Settings;
use crate::controller::BlockError;
use crate::excitation::Excitation;
use crate::loop_controller::{LoopController, Mode, ModeChange};
use crate::plant_sim::{PlantSimulator, SimulatorError};

/// One sample of a simulated run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Record {
    /// Sample number (from 1, as on the bus).
    pub seq: u64,
    /// The sensor reading y (µm): the tracking error's negative.
    pub measured_um: f64,
    /// The command computed from this reading (A).
    pub command_a: f64,
}

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum SimulationError {
    /// The plant or its disturbance could not be built.
    #[error("{0}")]
    Simulator(SimulatorError),
    /// A controller could not be built.
    #[error("{0}")]
    Controller(BlockError),
}

/// The plant and the controller stepped together, one sample at a time, in the order of
/// lockstep: the reading of sample k, its answer, applied from sample k+1.
pub struct ClosedLoop {
    /// The simulated plant (its disturbance, sensor and servo).
    pub plant: PlantSimulator,
    /// The controller.
    pub controller: LoopController,
    /// The answer to the last reading, applied at the next sample (A).
    pub command_a: f64,
    seq: u64,
}

impl core::fmt::Debug for ClosedLoop {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ClosedLoop")
            .field("seq", &self.seq)
            .field("command_a", &self.command_a)
            .field("mode", &self.controller.mode())
            .finish_non_exhaustive()
    }
}

/// One sample of a [`ClosedLoop`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The sample: its number, its reading, the command computed from it.
    pub record: Record,
    /// The step tripped the controller to the safe state.
    pub tripped: bool,
}

impl ClosedLoop {
    /// The loop in `mode` from its first sample, the robot servo as given.
    pub fn new(settings: &Settings, mode: Mode, servo_on: bool) -> Result<Self, SimulationError> {
        let mut plant = PlantSimulator::new(settings).map_err(SimulationError::Simulator)?;
        plant.set_servo(servo_on);
        let mut controller = LoopController::new(settings).map_err(SimulationError::Controller)?;
        controller.change_mode(ModeChange {
            mode,
            excitation: Excitation::Off,
        });
        Ok(Self {
            plant,
            controller,
            command_a: 0.0,
            seq: 0,
        })
    }

    /// One sample.
    #[inline]
    pub fn step(&mut self) -> Step {
        let reading = self.plant.step(self.command_a);
        let out = self.controller.step(reading.reading());
        self.command_a = out.command_a;
        self.seq += 1;
        Step {
            record: Record {
                seq: self.seq,
                measured_um: reading.measured_um,
                command_a: out.command_a,
            },
            tripped: out.tripped.is_some(),
        }
    }

    /// rms of y (nm) over `counted` samples after `skipped`.
    pub fn rms_nm(&mut self, skipped: usize, counted: usize) -> f64 {
        for _ in 0..skipped {
            self.step();
        }
        let sum: f64 = (0..counted)
            .map(|_| self.step().record.measured_um.powi(2))
            .sum();
        (sum / counted.max(1) as f64).sqrt() * 1e3
    }
}

/// Runs `samples` samples with `mode` from the first sample on, the robot
/// servo as given.
pub fn lockstep(
    settings: &Settings,
    mode: Mode,
    servo_on: bool,
    samples: u64,
) -> Result<Vec<Record>, SimulationError> {
    let mut closed = ClosedLoop::new(settings, mode, servo_on)?;
    Ok((0..samples).map(|_| closed.step().record).collect())
}

/// rms of the readings from `skip` on, in nm.
pub fn rms_nm(records: &[Record], skip: usize) -> f64 {
    let tail = &records[skip.min(records.len())..];
    let sum: f64 = tail.iter().map(|r| r.measured_um * r.measured_um).sum();
    (sum / tail.len().max(1) as f64).sqrt() * 1e3
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tracking_with_peak_filters_is_near_15_nm() {
        let s = Settings::paper();
        let records = lockstep(&s, Mode::TrackPeaks, true, 20_000 * 6).unwrap();
        let rms = rms_nm(&records, 20_000);
        assert!((rms - 15.0).abs() < 1.5, "{rms} nm");
        assert_eq!(records[0].seq, 1);
    }
}
