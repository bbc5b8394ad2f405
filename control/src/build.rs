//! One build step from settings to what runs (issue 14, item 3).
//!
//! [`Settings::build`] designs the four controllers (eq. (4)-(7), (10),
//! (15)), discretises each once by the configured method (pole-zero
//! matching, Sec. III), closes each sampled loop on the design plant
//! (eq. (1)) and proves it before anything may drive the actuator: the
//! sampled closed loop must be stable, and its modulus margin min |1 + L|
//! must reach `peak_design.min_modulus_margin` for every loop that may run,
//! not only for the peak-filter design. The result is indexed by mode, so
//! the controller, the request validator and the start-up checks of rt-loop
//! all read the same built loops instead of discretising the settings again
//! each. A refusal names the controller and the reason; nothing is built.

use crate::analysis::{self, DiscreteLoop, PlantTable};
use crate::config::{ControllerSet, Settings};
use crate::controller::{BlockError, ControllerDesign, DiscreteController};
use crate::loop_controller::Mode;
use crate::plant::Plant;
use std::sync::Arc;

/// One controller as it runs: its design, its discretisation, its sampled
/// loop on the design plant and that loop's proven figures.
#[derive(Clone, Debug)]
pub struct BuiltLoop {
    /// `C_30`, `C_60`, `C_m` or `C_mp`.
    pub name: &'static str,
    /// The continuous design.
    pub design: ControllerDesign,
    /// The discretised controller (the biquad cascade that runs).
    pub controller: DiscreteController,
    /// The sampled loop: controller, one-sample delay, ZOH plant.
    pub sampled: DiscreteLoop,
    /// min |1 + L| of the sampled loop (the vector margin).
    pub modulus_margin: f64,
    /// Where that minimum is (Hz).
    pub modulus_margin_hz: f64,
}

/// The settings built: every loop proven, indexed by mode.
#[derive(Clone, Debug)]
pub struct BuiltSettings {
    loops: ControllerSet<BuiltLoop>,
    plant: Plant,
}

/// Why [`Settings::build`] refused the settings.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BuildRefusal {
    /// A block of a controller cannot be discretised.
    #[error("design refused: {0}")]
    Discretisation(BlockError),
    /// The sampled closed loop is unstable.
    #[error(
        "design refused: the sampled loop with {controller} is unstable \
                 (closed-loop pole |z| = {worst_pole:.6})"
    )]
    Unstable {
        /// The controller.
        controller: &'static str,
        /// The largest closed-loop pole magnitude |z|.
        worst_pole: f64,
    },
    /// The sampled loop's modulus margin is below the configured floor.
    #[error(
        "design refused: the sampled loop with {controller} has a modulus margin of \
                 {margin:.3} (at {at_hz:.0} Hz), below peak_design.min_modulus_margin = {floor}"
    )]
    ModulusMargin {
        /// The controller.
        controller: &'static str,
        /// min |1 + L|.
        margin: f64,
        /// Where (Hz).
        at_hz: f64,
        /// `peak_design.min_modulus_margin`.
        floor: f64,
    },
}

impl From<BlockError> for BuildRefusal {
    fn from(e: BlockError) -> Self {
        Self::Discretisation(e)
    }
}

impl Settings {
    /// Designs, discretises and proves every controller once (module doc).
    /// Allocates: start-up only.
    ///
    /// ```
    /// use control::Settings;
    /// use control::loop_controller::Mode;
    /// let built = Settings::paper().build().expect("the paper's design is proven");
    /// assert_eq!(built.for_mode(Mode::TrackPeaks).unwrap().name, "C_mp");
    /// assert!(built.for_mode(Mode::Off).is_none());
    /// ```
    pub fn build(&self) -> Result<BuiltSettings, BuildRefusal> {
        let designs = self.controller_designs();
        let discrete = self.discrete_controllers()?;
        let plant = self.plant();
        let floor = self.peak_design.min_modulus_margin;
        // One plant table for the four loops: they share the analysis grid's points.
        let table = Arc::new(PlantTable::for_designs(
            &[&designs.c_30, &designs.c_60, &designs.c_m, &designs.c_mp],
            &plant,
            self.sample_period_s(),
            &[],
        ));
        let prove = |name, design, controller| {
            prove_loop(name, design, controller, &plant, floor, Some(&table))
        };
        // Report order (C_30, C_60, C_m, C_mp): the first refused is named.
        let c_30 = prove("C_30", designs.c_30, discrete.c_30)?;
        let c_60 = prove("C_60", designs.c_60, discrete.c_60)?;
        let c_m = prove("C_m", designs.c_m, discrete.c_m)?;
        let c_mp = prove("C_mp", designs.c_mp, discrete.c_mp)?;
        Ok(BuiltSettings {
            loops: ControllerSet {
                c_30,
                c_60,
                c_m,
                c_mp,
            },
            plant,
        })
    }
}

impl Settings {
    /// Designs, discretises and proves track-peaks' C_mp alone, as [`Settings::build`]
    /// proves it: for a change of its peak filters only (rt-loop proves a tracking filter's
    /// range with it, point by point), where the other loops are unchanged.
    pub fn prove_c_mp(&self) -> Result<BuiltLoop, BuildRefusal> {
        let design = self.controller_designs().c_mp;
        let controller = self.discrete_controllers()?.c_mp;
        prove_loop(
            "C_mp",
            design,
            controller,
            &self.plant(),
            self.peak_design.min_modulus_margin,
            None,
        )
    }
}

impl Settings {
    /// Designs, discretises and proves the two tracking loops, C_m and C_mp, as
    /// [`Settings::build`] proves them: for a change of the tracking PID and peak filters
    /// only (autotuning), where C_30 and C_60 are unchanged. Half of `build`'s work.
    pub fn prove_tracking(&self) -> Result<(), BuildRefusal> {
        let designs = self.controller_designs();
        let table = Arc::new(PlantTable::for_designs(
            &[&designs.c_m, &designs.c_mp],
            &self.plant(),
            self.sample_period_s(),
            &[],
        ));
        self.prove_tracking_on(&table)
    }

    /// [`Settings::prove_tracking`] with the plant's response from `table` where it
    /// has the frequency (the same figures to the bit; [`PlantTable`]): the autotuning
    /// search proves a candidate on the table its gate used.
    pub fn prove_tracking_on(&self, table: &Arc<PlantTable>) -> Result<(), BuildRefusal> {
        let designs = self.controller_designs();
        let discrete = self.discrete_controllers()?;
        let plant = self.plant();
        let floor = self.peak_design.min_modulus_margin;
        prove_loop("C_m", designs.c_m, discrete.c_m, &plant, floor, Some(table))?;
        prove_loop(
            "C_mp",
            designs.c_mp,
            discrete.c_mp,
            &plant,
            floor,
            Some(table),
        )?;
        Ok(())
    }
}

/// One loop proven: the sampled loop stable, its modulus margin at least `floor`.
fn prove_loop(
    name: &'static str,
    design: ControllerDesign,
    controller: DiscreteController,
    plant: &Plant,
    floor: f64,
    table: Option<&Arc<PlantTable>>,
) -> Result<BuiltLoop, BuildRefusal> {
    let mut sampled = DiscreteLoop::new(&controller, plant);
    if let Some(table) = table {
        sampled = sampled.with_plant_table(Arc::clone(table));
    }
    let (stable, worst_pole) = sampled.stability();
    if !stable {
        return Err(BuildRefusal::Unstable {
            controller: name,
            worst_pole,
        });
    }
    let figures = analysis::discrete_figures(&sampled, &analysis::loop_features(&design, plant));
    if figures.modulus_margin < floor {
        return Err(BuildRefusal::ModulusMargin {
            controller: name,
            margin: figures.modulus_margin,
            at_hz: figures.modulus_margin_hz,
            floor,
        });
    }
    Ok(BuiltLoop {
        name,
        design,
        controller,
        sampled,
        modulus_margin: figures.modulus_margin,
        modulus_margin_hz: figures.modulus_margin_hz,
    })
}

impl BuiltSettings {
    /// The loop a mode runs (`None` for `off`): identification C_60,
    /// vibration analysis C_30, tracking C_m, tracking with peak filters C_mp.
    pub fn for_mode(&self, mode: Mode) -> Option<&BuiltLoop> {
        match mode {
            Mode::Off => None,
            Mode::Identify => Some(&self.loops.c_60),
            Mode::Analyze => Some(&self.loops.c_30),
            Mode::Track => Some(&self.loops.c_m),
            Mode::TrackPeaks => Some(&self.loops.c_mp),
        }
    }

    /// The four built loops.
    pub fn loops(&self) -> &ControllerSet<BuiltLoop> {
        &self.loops
    }

    /// The design plant the loops were proven on.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_builds_and_every_mode_finds_its_controller() {
        let s = Settings::paper();
        let built = s.build().unwrap();
        let discrete = s.discrete_controllers().unwrap();
        for (mode, name, expected) in [
            (Mode::Identify, "C_60", &discrete.c_60),
            (Mode::Analyze, "C_30", &discrete.c_30),
            (Mode::Track, "C_m", &discrete.c_m),
            (Mode::TrackPeaks, "C_mp", &discrete.c_mp),
        ] {
            let l = built.for_mode(mode).unwrap();
            assert_eq!(l.name, name);
            assert_eq!(&l.controller, expected, "{name}: one discretisation");
            assert!(l.modulus_margin >= s.peak_design.min_modulus_margin);
        }
    }

    #[test]
    fn a_margin_floor_above_the_design_is_refused_with_its_reason() {
        let mut s = Settings::paper();
        s.peak_design.min_modulus_margin = 0.99;
        match s.build() {
            Err(BuildRefusal::ModulusMargin {
                controller, floor, ..
            }) => {
                assert_eq!(controller, "C_30");
                assert_eq!(floor, 0.99);
            }
            other => panic!("expected a modulus-margin refusal, got {other:?}"),
        }
    }

    #[test]
    fn the_printed_integral_gain_is_refused_as_unstable() {
        // The paper prints K_i = 1.38e4 for C_m's PID (a typo, paper-notes):
        // its sampled loop is unstable and must never run.
        let mut s = Settings::paper();
        s.tracking.pid.ki = 1.38e4;
        let refusal = s.build().unwrap_err();
        assert!(
            matches!(
                refusal,
                BuildRefusal::Unstable {
                    controller: "C_m",
                    ..
                }
            ),
            "{refusal:?}"
        );
        assert!(refusal.to_string().contains("unstable"), "{refusal}");
    }
}
