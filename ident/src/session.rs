//! The identification as a sequence of passes: plan, measure, estimate,
//! fit, and plan again, within the sample-time budget.

use crate::IdentError;
use crate::config::IdentConfig;
use crate::estimate::{LinePoint, estimate_lines};
use crate::fit::{Deviation, FitData, FitReport, fit};
use crate::plan::{LinePlan, ModeToResolve, first_pass, refine_pass};
use control::{DiscreteController, Settings};
use serde::Serialize;

/// An identification in progress. Drive it with
/// [`next_plan`](Self::next_plan) (run the plan's multisine in identify
/// mode), [`add_record`](Self::add_record) (the recorded excitation and
/// measurement), until `next_plan` returns `None`; then
/// [`finish`](Self::finish).
#[derive(Debug)]
pub struct Identification {
    settings: Settings,
    config: IdentConfig,
    c60: DiscreteController,
    plans: Vec<LinePlan>,
    points: Vec<LinePoint>,
    preliminary: Vec<FitReport>,
    /// The fit of every line so far, when no line came since.
    latest: Option<FitReport>,
    pending: bool,
    done: bool,
}

/// The outcome of the whole identification.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct IdentReport {
    /// The passes as planned and run.
    pub plans: Vec<LinePlan>,
    /// Sample time used, settling included (s).
    pub sample_time_s: f64,
    /// Samples the passes took, settling included.
    pub total_samples: usize,
    /// The band the fit is judged over (Hz).
    pub band_hz: [f64; 2],
    /// Every measured line (all passes).
    pub points: Vec<LinePoint>,
    /// The fit after each pass but the last (what the next pass was
    /// planned from).
    pub preliminary: Vec<FitReport>,
    /// The final fit on every line.
    pub fit: FitReport,
    /// The final model's deviation from the last pass's lines alone (the
    /// finest measurement: 1 Hz bins, the longest record).
    pub deviation_last_pass: Deviation,
    /// Every fitted mode holds `refine_pass.min_lines_in_half_power` lines
    /// within ±ζf.
    pub coverage_met: bool,
}

/// One pass as it was recorded: its plan (e.g. [`LinePlan::from_record`])
/// with the excitation `r` as added to the reference and the sensor
/// reading `y`, from the end of its settling on.
#[derive(Clone, Copy, Debug)]
pub struct RecordedPass<'a> {
    /// What the pass excited.
    pub plan: &'a LinePlan,
    /// The excitation (µm).
    pub r: &'a [f64],
    /// The sensor reading (µm).
    pub y: &'a [f64],
}

impl Identification {
    /// A new identification with the C_60 loop of `settings`.
    pub fn new(settings: &Settings, config: IdentConfig) -> Result<Self, IdentError> {
        let c60 = settings
            .discrete_controllers()
            .map_err(|e| IdentError::Settings(e.to_string()))?
            .c_60;
        Ok(Self {
            settings: settings.clone(),
            config,
            c60,
            plans: Vec::new(),
            points: Vec::new(),
            preliminary: Vec::new(),
            latest: None,
            pending: false,
            done: false,
        })
    }

    /// Sample time planned so far (s).
    pub fn planned_s(&self) -> f64 {
        self.plans.iter().map(LinePlan::duration_s).sum()
    }

    /// The lines measured so far.
    pub fn points(&self) -> &[LinePoint] {
        &self.points
    }

    /// The identification loop's controller (C_60), whose response turns
    /// T̂ into P̂.
    pub fn controller(&self) -> &DiscreteController {
        &self.c60
    }

    fn fit_now(&self, start: Option<&crate::model::ModelParams>) -> Result<FitReport, IdentError> {
        fit(
            &self.points,
            self.settings.sample_period_s(),
            &self.settings.plant.low_pass_hz,
            self.config.band_hz,
            &self.config.fit,
            start,
        )
    }

    fn coverage_met(&self, report: &FitReport) -> bool {
        report
            .modes
            .iter()
            .all(|m| m.lines_within_half_power >= self.config.refine_pass.min_lines_in_half_power)
    }

    /// The next pass to run, or `None` when the identification is complete
    /// (every mode covered, the budget spent, or the refining passes done).
    pub fn next_plan(&mut self) -> Result<Option<LinePlan>, IdentError> {
        if self.pending {
            return Err(IdentError::Sequence(
                "the last plan's record has not been added".into(),
            ));
        }
        if self.done {
            return Ok(None);
        }
        if self.plans.is_empty() {
            let plan = first_pass(&self.settings, &self.c60, &self.config)?;
            if plan.duration_s() > self.config.budget_s {
                return Err(IdentError::Plan(format!(
                    "the first pass takes {:.1} s, more than the {:.1} s budget",
                    plan.duration_s(),
                    self.config.budget_s
                )));
            }
            self.plans.push(plan.clone());
            self.pending = true;
            return Ok(Some(plan));
        }
        let refines = self.plans.len() - 1;
        let preliminary = self.fit_now(self.preliminary.last().map(|p| &p.model))?;
        let covered = refines > 0 && self.coverage_met(&preliminary);
        if covered || refines >= self.config.refine_pass.max_passes {
            self.latest = Some(preliminary);
            self.done = true;
            return Ok(None);
        }
        let modes: Vec<ModeToResolve> = preliminary
            .modes
            .iter()
            .map(|m| ModeToResolve {
                mode: crate::model::ModalPair {
                    kind: m.kind,
                    freq_hz: m.freq_hz.value,
                    zeta: m.zeta.value,
                },
                freq_sigma_hz: m.freq_hz.std,
            })
            .collect();
        let remaining = self.config.budget_s - self.planned_s();
        let plan = refine_pass(
            &self.settings,
            &self.c60,
            &self.config,
            self.plans.len(),
            &preliminary.model,
            &modes,
            remaining,
        )?;
        self.preliminary.push(preliminary);
        match plan {
            Some(plan) => {
                self.plans.push(plan.clone());
                self.pending = true;
                Ok(Some(plan))
            }
            None => {
                self.latest = self.preliminary.pop();
                self.done = true;
                Ok(None)
            }
        }
    }

    /// The record of the last plan: `r` the excitation as added to the
    /// reference and `y` the sensor reading, from the end of the plan's
    /// settling on (`plan.record_samples()` samples; more are cut to whole
    /// periods).
    pub fn add_record(&mut self, plan: &LinePlan, r: &[f64], y: &[f64]) -> Result<(), IdentError> {
        if !self.pending || self.plans.last() != Some(plan) {
            return Err(IdentError::Sequence(
                "a record must answer the last plan returned by next_plan".into(),
            ));
        }
        self.estimate(plan, r, y)
    }

    /// The lines of `plan` from its record, added to those measured.
    fn estimate(&mut self, plan: &LinePlan, r: &[f64], y: &[f64]) -> Result<(), IdentError> {
        let points = estimate_lines(plan, r, y, &self.c60, self.config.poor_coherence)?;
        self.points.extend(points);
        self.latest = None;
        self.pending = false;
        Ok(())
    }

    /// The identification of passes recorded elsewhere (`analyzer
    /// identify` on the supervisor's `identify-pass-K` files): each pass's
    /// lines estimated from its record as [`add_record`](Self::add_record)
    /// does, the fit of the passes before each one as
    /// [`next_plan`](Self::next_plan) makes it (the preliminary fits, each
    /// started from the one before, the first from the data alone), and the
    /// final fit of every line as [`finish`](Self::finish) makes it. The same
    /// records give the same report as the session that planned them; no
    /// pass is planned here, so the budget and the coverage do not decide
    /// how many passes there are. `passes[k].plan.pass` must be `k`.
    pub fn from_records(
        settings: &Settings,
        config: IdentConfig,
        passes: &[RecordedPass<'_>],
    ) -> Result<IdentReport, IdentError> {
        if passes.is_empty() {
            return Err(IdentError::Sequence("no pass recorded".into()));
        }
        let mut id = Self::new(settings, config)?;
        for (k, pass) in passes.iter().enumerate() {
            if pass.plan.pass != k {
                return Err(IdentError::Sequence(format!(
                    "record {k} is of pass {}; the passes must come in order",
                    pass.plan.pass
                )));
            }
            if k > 0 {
                let preliminary = id.fit_now(id.preliminary.last().map(|p| &p.model))?;
                id.preliminary.push(preliminary);
            }
            // Not through add_record's check that the record answers the
            // plan returned last: a plan read back has NaN fields and is not
            // equal to itself.
            id.plans.push(pass.plan.clone());
            id.estimate(pass.plan, pass.r, pass.y)?;
        }
        id.done = true;
        id.finish()
    }

    /// The final fit on every line and the report.
    pub fn finish(mut self) -> Result<IdentReport, IdentError> {
        if self.pending {
            return Err(IdentError::Sequence(
                "the last plan's record has not been added".into(),
            ));
        }
        let fit = match self.latest.take() {
            Some(f) => f,
            None => self.fit_now(self.preliminary.last().map(|p| &p.model))?,
        };
        let last_pass = self.plans.len().saturating_sub(1);
        let last: Vec<LinePoint> = self
            .points
            .iter()
            .filter(|p| p.pass == last_pass)
            .copied()
            .collect();
        let deviation_last_pass = Deviation::of(
            &fit.model,
            &FitData::from_points(&last),
            self.config.band_hz,
            self.settings.sample_period_s(),
        );
        let coverage_met = self.coverage_met(&fit);
        Ok(IdentReport {
            sample_time_s: self.planned_s(),
            total_samples: self.plans.iter().map(LinePlan::total_samples).sum(),
            band_hz: self.config.band_hz,
            plans: self.plans,
            points: self.points,
            preliminary: self.preliminary,
            fit,
            deviation_last_pass,
            coverage_met,
        })
    }
}
