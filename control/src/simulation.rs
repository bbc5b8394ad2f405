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

/// Runs `samples` samples with `mode` from the first sample on, the robot
/// servo as given.
pub fn lockstep(
    settings: &Settings,
    mode: Mode,
    servo_on: bool,
    samples: u64,
) -> Result<Vec<Record>, SimulationError> {
    let mut plant = PlantSimulator::new(settings).map_err(SimulationError::Simulator)?;
    plant.set_servo(servo_on);
    let mut controller = LoopController::new(settings).map_err(SimulationError::Controller)?;
    controller.change_mode(ModeChange {
        mode,
        excitation: Excitation::Off,
    });
    let mut command_a = 0.0;
    let mut records = Vec::with_capacity(samples as usize);
    for seq in 1..=samples {
        let reading = plant.step(command_a);
        let out = controller.step(reading.reading());
        command_a = out.command_a;
        records.push(Record {
            seq,
            measured_um: reading.measured_um,
            command_a,
        });
    }
    Ok(records)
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
