//! # io-replay: the loop against recorded vibration
//!
//! A second I/O process (the first is `plant-sim`): it runs
//! [`nanotrack_io::IoLoop`] (the whole I/O contract: sample clock, command choice
//! and validation, hold, timeout → 0 A, flags, heartbeat) around a
//! [`ReplayBackend`]. Sample `k` of the replay reads
//!
//! ```text
//! measured_k = quantise(clamp(y_k + d_rec[k]))
//! ```
//!
//! where `y_k` is the response of the identified plant (the exact-ZOH plant of
//! eq. (1)-(2), `control::plant_sim::PlantSimulator`, the same model and
//! one-sample delay as plant-sim) to the commands applied so far, `d_rec[k]`
//! sample `k` of the recorded trace (the output disturbance at the sensor),
//! and range and quantisation are the sensor's (`[sensor]`). The
//! disturbance model of the settings is not used.
//!
//! Replaying plant-sim's own `disturbance_um` column (`d + n` of the
//! disturbance model) therefore reproduces plant-sim's readings up to
//! floating-point rounding, and the loop figures with them.
//!
//! # Robot servo
//!
//! A trace is recorded with the robot servo off or on. With one trace it is
//! replayed whatever the servo; with a second one (`--trace-servo-on`) the
//! servo of the applied command (`CommandFlags::SERVO_ON`) chooses which one
//! is read. Both advance together, one sample per tick (as the disturbance
//! model's streams run on in plant-sim when the servo switches), so switching
//! continues the other trace at the same time index.
//!
//! # End of the trace
//!
//! [`AtEnd::Loop`] (default) starts a trace again at its first sample (a jump
//! in the disturbance, once per trace length); [`AtEnd::Stop`] ends the run
//! cleanly after the shorter trace's last sample (exit 0, like `--samples`).

pub mod trace;

use bus::SensorFlags;
use control::disturbance::DisturbanceSample;
use control::plant_sim::PlantSimulator;
use nanotrack_io::{IoBackend, ModelTruth, Reading};

/// What happens at the end of a trace.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AtEnd {
    /// Start again at the first sample.
    Loop,
    /// End the run after the last sample (exit 0).
    Stop,
}

/// A trace being played: its values and the next index.
#[derive(Debug, Clone)]
struct Cursor {
    values: Vec<f64>,
    next: usize,
}

impl Cursor {
    #[inline]
    fn take(&mut self) -> (f64, bool) {
        let v = self.values[self.next];
        self.next += 1;
        let wrapped = self.next == self.values.len();
        if wrapped {
            self.next = 0;
        }
        (v, wrapped)
    }
}

/// Why a replay backend cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ReplayError(pub String);

/// The plant model plus a recorded disturbance, as I/O backend.
#[derive(Debug, Clone)]
pub struct ReplayBackend {
    plant: PlantSimulator,
    servo_off: Cursor,
    servo_on: Option<Cursor>,
    samples: u64,
    wraps: u64,
    /// The model's position and the disturbance of the last sample.
    truth: ModelTruth,
}

impl ReplayBackend {
    /// The replay of `servo_off` (used for both servo states when
    /// `servo_on` is `None`) through `plant` (its disturbance model is not
    /// drawn from). Empty traces are refused.
    pub fn new(
        plant: PlantSimulator,
        servo_off: Vec<f64>,
        servo_on: Option<Vec<f64>>,
    ) -> Result<Self, ReplayError> {
        if servo_off.is_empty() || servo_on.as_ref().is_some_and(Vec::is_empty) {
            return Err(ReplayError("a trace has no samples".into()));
        }
        if let Some(v) = servo_off
            .iter()
            .chain(servo_on.iter().flatten())
            .find(|v| !v.is_finite())
        {
            return Err(ReplayError(format!("a trace value is not finite ({v})")));
        }
        Ok(Self {
            plant,
            servo_off: Cursor {
                values: servo_off,
                next: 0,
            },
            servo_on: servo_on.map(|values| Cursor { values, next: 0 }),
            samples: 0,
            wraps: 0,
            truth: ModelTruth::UNKNOWN,
        })
    }

    /// Samples until the shorter trace ends ([`AtEnd::Stop`]).
    pub fn samples_until_end(&self) -> u64 {
        let off = self.servo_off.values.len();
        let on = self.servo_on.as_ref().map_or(off, |c| c.values.len());
        off.min(on) as u64
    }

    /// Samples replayed so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Times a trace started again at its first sample.
    pub fn wraps(&self) -> u64 {
        self.wraps
    }

    /// The plant model.
    pub fn plant(&self) -> &PlantSimulator {
        &self.plant
    }
}

impl IoBackend for ReplayBackend {
    #[inline]
    fn sample(&mut self, command_a: f64, servo_on: bool) -> Reading {
        let (off, off_wrapped) = self.servo_off.take();
        let (d_um, wrapped) = match &mut self.servo_on {
            Some(on) => {
                let (v, on_wrapped) = on.take();
                (if servo_on { v } else { off }, off_wrapped || on_wrapped)
            }
            None => (off, off_wrapped),
        };
        self.samples += 1;
        self.wraps += u64::from(wrapped);
        let r = self.plant.step_with(
            command_a,
            DisturbanceSample {
                d_um,
                ..DisturbanceSample::default()
            },
        );
        self.truth = ModelTruth {
            z_um: r.z_um,
            disturbance_um: d_um,
        };
        Reading::from(&r)
    }

    /// The model's position and the disturbance played back.
    #[inline]
    fn model_truth(&self) -> ModelTruth {
        self.truth
    }

    /// Nothing to do: the model applies the current only at the next sample.
    fn drive_zero(&mut self) {}

    /// [`SensorFlags::SIMULATED`]: the plant's response is the model's.
    #[inline]
    fn extra_flags(&self) -> SensorFlags {
        SensorFlags::SIMULATED
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use control::Settings;

    fn settings() -> Settings {
        Settings::from_toml_str(include_str!("../../config/paper.toml")).unwrap()
    }

    /// Replaying plant-sim's disturbance at the sensor gives plant-sim's readings.
    #[test]
    fn replay_of_the_simulators_disturbance_is_the_simulator() {
        let s = settings();
        let mut sim = PlantSimulator::new(&s).unwrap();
        sim.set_servo(true);
        let mut recorded = Vec::new();
        let mut readings = Vec::new();
        let mut u = 0.0;
        for k in 0..20_000u64 {
            let r = sim.step(u);
            recorded.push(r.disturbance.d_um + r.disturbance.noise_um);
            readings.push(r.measured_um);
            // Any deterministic command sequence that keeps the plant in range.
            u = -0.5 * r.measured_um + 1e-3 * ((k % 13) as f64 - 6.0);
        }
        let mut replay =
            ReplayBackend::new(PlantSimulator::new(&s).unwrap(), recorded, None).unwrap();
        let mut u = 0.0;
        let mut differ = 0;
        for (k, want) in readings.iter().enumerate() {
            let r = replay.sample(u, true);
            // Rounding of (P u + d) + n against P u + (d + n) can move a reading
            // sitting on a quantisation boundary by one step.
            let step = s.sensor.resolution_um;
            assert!(
                (r.measured_um - want).abs() <= step * 1.000_001,
                "sample {k}"
            );
            differ += usize::from(r.measured_um != *want);
            u = -0.5 * want + 1e-3 * ((k as u64 % 13) as f64 - 6.0);
        }
        assert!(differ < 20, "{differ} readings differ by one step");
        assert_eq!(replay.wraps(), 1);
    }

    #[test]
    fn servo_selects_the_trace_and_both_advance() {
        let s = settings();
        let off = vec![0.1, 0.2, 0.3];
        let on = vec![-0.1, -0.2, -0.3, -0.4];
        let mut b = ReplayBackend::new(PlantSimulator::new(&s).unwrap(), off, Some(on)).unwrap();
        assert_eq!(b.samples_until_end(), 3);
        let got: Vec<f64> = [false, true, false, true, true]
            .iter()
            .map(|&servo| {
                b.sample(0.0, servo);
                b.model_truth().disturbance_um
            })
            .collect();
        assert_eq!(got, [0.1, -0.2, 0.3, -0.4, -0.1]);
        assert_eq!(b.wraps(), 2);
    }

    #[test]
    fn out_of_range_and_refusals() {
        let s = settings();
        let mut b = ReplayBackend::new(PlantSimulator::new(&s).unwrap(), vec![2.0], None).unwrap();
        let r = b.sample(0.0, false);
        assert!(r.out_of_range);
        assert!(r.measured_um <= s.sensor.range_um / 2.0);
        assert!(ReplayBackend::new(PlantSimulator::new(&s).unwrap(), vec![], None).is_err());
        let e =
            ReplayBackend::new(PlantSimulator::new(&s).unwrap(), vec![f64::NAN], None).unwrap_err();
        assert!(e.0.contains("NaN"));
    }
}
