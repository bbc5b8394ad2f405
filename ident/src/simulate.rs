//! The identification in process: the plant simulator (exact ZOH plant,
//! the notes' disturbance model and sensor) and the loop controller in
//! identify mode (C_60), stepped in the order the two processes run in
//! lockstep (`control::simulation`), so what a plan measures here is what
//! the process set measures. For tests, examples and design studies; the
//! experiment runs the same plans through the bus.

use crate::plan::LinePlan;
use crate::{IdentError, IdentReport, Identification};
use control::Plant;
use control::Settings;
use control::disturbance::{DisturbanceModel, Sensor};
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;

/// What one pass recorded.
#[derive(Clone, Debug, PartialEq)]
pub struct PassRecord {
    /// The excitation as added to the reference (µm), after the settling.
    pub r: Vec<f64>,
    /// The sensor reading (µm), after the settling.
    pub y: Vec<f64>,
    /// Largest |command| over the pass, settling included (A).
    pub max_command_a: f64,
    /// Largest |reading| over the pass (µm).
    pub max_abs_y_um: f64,
    /// Samples on which the current limit was hit.
    pub saturations: u64,
    /// Trips to the safe state.
    pub trips: u64,
}

/// The closed loop in process, in identify mode.
#[derive(Debug)]
pub struct ClosedLoop {
    plant: PlantSimulator,
    controller: LoopController,
    command_a: f64,
    samples: u64,
}

impl ClosedLoop {
    /// The loop on `plant` (e.g. `settings.simulated_plant()`, or one with
    /// its modes moved), with the disturbance and sensor of `settings`, the
    /// robot servo off.
    pub fn new(settings: &Settings, plant: &Plant) -> Result<Self, IdentError> {
        let sim = |e: String| IdentError::Simulation(e);
        let zoh = plant.zoh(settings.sample_period_s());
        let disturbance = DisturbanceModel::new(settings).map_err(|e| sim(e.to_string()))?;
        let plant = PlantSimulator::from_parts(&zoh, disturbance, Sensor::new(&settings.sensor))
            .map_err(|e| sim(e.to_string()))?;
        let controller = LoopController::new(settings).map_err(|e| sim(e.to_string()))?;
        Ok(Self {
            plant,
            controller,
            command_a: 0.0,
            samples: 0,
        })
    }

    /// Samples stepped so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Runs one pass: identify mode with the plan's multisine, settling,
    /// then the record.
    pub fn run(&mut self, plan: &LinePlan) -> Result<PassRecord, IdentError> {
        self.controller.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: Excitation::from(plan.multisine()?),
        });
        let saturations = self.controller.saturations();
        let (settle, record) = (plan.settle_samples(), plan.record_samples());
        let mut out = PassRecord {
            r: Vec::with_capacity(record),
            y: Vec::with_capacity(record),
            max_command_a: 0.0,
            max_abs_y_um: 0.0,
            saturations: 0,
            trips: 0,
        };
        for k in 0..settle + record {
            let reading = self.plant.step(self.command_a);
            let step = self.controller.step(reading.reading());
            self.command_a = step.command_a;
            out.max_command_a = out.max_command_a.max(step.command_a.abs());
            out.max_abs_y_um = out.max_abs_y_um.max(reading.measured_um.abs());
            out.trips += u64::from(step.tripped.is_some());
            if k >= settle {
                out.r.push(step.excitation_um);
                out.y.push(reading.measured_um);
            }
        }
        self.samples += (settle + record) as u64;
        out.saturations = self.controller.saturations() - saturations;
        Ok(out)
    }
}
/// The whole identification in process on `plant`: every pass the
/// [`Identification`] plans, run through [`ClosedLoop`], then the final
/// fit (`IdentSummary::new` adds the notch proposal). Also returns each
/// pass's record statistics.
pub fn identify_in_process(
    settings: &Settings,
    plant: &Plant,
    config: crate::IdentConfig,
) -> Result<(IdentReport, Vec<PassRecord>), IdentError> {
    let mut loop_ = ClosedLoop::new(settings, plant)?;
    let mut id = Identification::new(settings, config)?;
    let mut stats = Vec::new();
    while let Some(plan) = id.next_plan()? {
        let mut record = loop_.run(&plan)?;
        if record.trips > 0 {
            return Err(IdentError::Simulation(format!(
                "pass {}: the loop tripped",
                plan.pass
            )));
        }
        id.add_record(&plan, &record.r, &record.y)?;
        record.r = Vec::new();
        record.y = Vec::new();
        stats.push(record);
    }
    Ok((id.finish()?, stats))
}
