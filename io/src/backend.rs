//! The physical side of the I/O process: what a hardware driver replaces.
//!
//! [`crate::IoLoop`] implements the whole bus contract (sample clock, choice
//! and validation of the command, hold, command timeout and safe state, flags,
//! status, timing); the backend only applies a current and samples the sensor.
//! plant-sim's `SimBackend` does this with the exact-ZOH plant simulator of
//! `control`; a hardware driver implements [`IoBackend`] with its DAC write and
//! ADC read and runs behind the same loop, so rt-loop cannot tell them apart
//! (except for [`bus::SensorFlags::SIMULATED`]).

use bus::SensorFlags;

/// One sensor sample as the backend reports it: what every backend, hardware
/// or simulated, knows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// The sensor's reading (µm), clamped to its range.
    pub measured_um: f64,
    /// The distance is outside the sensor's range (`measured_um` is clamped).
    pub out_of_range: bool,
    /// The current actually applied over this sample period (A), read back.
    pub applied_a: f64,
}

impl From<&control::plant_sim::SensorReading> for Reading {
    /// What a backend built on `control`'s plant model (the simulator, a replay) reports of
    /// one of its samples: the model's truth stays apart, in [`ModelTruth`].
    #[inline]
    fn from(sample: &control::plant_sim::SensorReading) -> Self {
        Self {
            measured_um: sample.measured_um,
            out_of_range: sample.out_of_range,
            applied_a: sample.applied_a,
        }
    }
}

/// What only a model of the plant knows about the last sample (the simulator,
/// a replay): recorded by `--record` beside the reading, NaN for hardware.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelTruth {
    /// The true position (µm).
    pub z_um: f64,
    /// The output disturbance at the sensor (µm): what the sensor would read
    /// with the plant at rest and 0 A, before range and quantisation (the
    /// simulator: `d + n`, vibration plus sensor noise). `io-replay` plays it
    /// back.
    pub disturbance_um: f64,
}

impl ModelTruth {
    /// Nothing known (a hardware backend).
    pub const UNKNOWN: Self = Self {
        z_um: f64::NAN,
        disturbance_um: f64::NAN,
    };
}

/// Applies the actuator current and samples the sensor, once per tick.
///
/// Must not allocate, block or fail: it runs on the real-time path. Faults are
/// reported through [`IoBackend::extra_flags`] (e.g. `SENSOR_FAULT`).
pub trait IoBackend {
    /// Applies `command_a` (held until the next call) with the robot servo
    /// switched `servo_on` and returns this sample's reading.
    ///
    /// The contract of call `k` is the one of
    /// [`PlantSimulator::step`](control::plant_sim::PlantSimulator::step): the
    /// command given is the controller's answer to reading `k − 1`; it acts from
    /// this sample on and first shows in reading `k + 1`.
    fn sample(&mut self, command_a: f64, servo_on: bool) -> Reading;

    /// Drives the actuator to 0 A at once (shutdown, fault). The simulator has
    /// nothing to do (the current is only applied at the next `sample`); a
    /// hardware driver writes 0 to its DAC here.
    fn drive_zero(&mut self);

    /// Flags every sample of this backend carries ([`SensorFlags::SIMULATED`]
    /// for the simulator) plus any fault flags of the last sample.
    fn extra_flags(&self) -> SensorFlags;

    /// What a model knows about the last sample beyond the reading; a
    /// hardware driver knows nothing of it and keeps the default.
    #[inline]
    fn model_truth(&self) -> ModelTruth {
        ModelTruth::UNKNOWN
    }
}
