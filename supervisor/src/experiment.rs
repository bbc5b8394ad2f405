//! `supervisor experiment paper`: the paper's sequence on the running set.
//!
//! 1. Vibration analysis with C_30, robot servo off and on (Sec. III-C,
//!    Fig. 5): the tracking error's rms, PSD and CPSD.
//! 2. Tracking with C_m and with C_mp, servo on (Sec. V-B, Fig. 10b-d).
//! 3. Sensitivity of C_m against C_mp (Fig. 10a): a two-line multisine at
//!    exactly 100 and 150 Hz for the table, and a log-spaced multisine for
//!    the figure. The robot servo is off while S is measured: the robot's
//!    lines sit at the very frequencies measured, and a deterministic line
//!    at the excitation's frequency biases the estimate; S is a property of
//!    the loop, not of the disturbance.
//! 4. Closed-loop identification (Sec. III-B, Fig. 4): C_60 with a
//!    multisine sized per line for equal relative accuracy, T_rz = y/r and
//!    the exact plant estimate P̂ = T/(C(1 − T)) against the model.
//!
//! Everything is counted in samples, not in wall-clock time, so the same
//! sequence runs in real time and in lockstep. The telemetry is read from
//! the bus as it streams; a lost sample is counted and a record with losses
//! is taken again (once) where the estimate needs contiguous data.
//!
//! # The machine and the software, told apart
//!
//! On a shared or virtual machine the host takes the RT core now and then
//! (BENCHMARKS.md). Each window of the tracking rows is therefore split into
//! blocks of [`BLOCK_SAMPLES`] (100 ms). A block is *clean* when no stall of
//! [`STALL_MIN_PERIODS`] periods or more (`bus::stall`: samples at which the
//! plant was not driven by a fresh answer, found in the telemetry by the same
//! tracker rt-loop runs) touched it or the loop's settling time before it.
//! The settling time comes from the closed loop's slowest mode as a stall
//! excites it: the time after which the sampled loop's response to a
//! 4-period held command stays below [`SETTLE_FRACTION`] of its peak
//! (`DiscreteLoop::stall_settling_s`: about 13 ms for C_m, whose slowest mode
//! is the 4.5 kHz resonance, and 0.14 s for C_mp, whose peak filters' closed
//! loop poles at 100 and 150 Hz ring longest). A tracking row is judged on
//! the rms over its clean blocks if at least [`MIN_CLEAN_FRACTION`] of them
//! are clean; the whole-window rms is printed beside it. An outside witness,
//! the RT core's `steal` and the RT thread's run delay ([`crate::witness`]),
//! says how much of it the host took.
//!
//! A trip no longer ends the run: the experiment re-arms the loop
//! ([`crate::arm`]) and repeats the interrupted phase, at most
//! [`MAX_PHASE_RETRIES`] times, and lists every trip.

use crate::arm;
use crate::capture::{Capture, CaptureError, Record, rms_nm};
use crate::witness::{self, RtThread};
use crate::{Refusal, Request, Supervisor};
use bus::stall::Stall;
use bus::{ExcitationKind, ExcitationSettings, Mode, TripReason};
use control::analysis::DiscreteLoop;
use control::{Complex64, Settings};
use ident::IdentConfig;
use ident::fit::{Deviation, FitData};
use ident::model::ModelParams;
use plot::{self as plot, Figure, Panel, Scale, Series};
use serde::Serialize;
use spectra::frf;
use spectra::{WelchConfig, Window, welch};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Sample rate the experiment assumes (checked against the config).
const FS_HZ: f64 = 20_000.0;

/// The sample period (ns) at [`FS_HZ`].
const PERIOD_NS: u64 = 50_000;

/// How long an experiment waits for rt-loop and the I/O process to be there at its start.
pub const PROCESSES_WAIT: Duration = Duration::from_secs(10);

/// Samples per block of a tracking window (100 ms).
pub const BLOCK_SAMPLES: u64 = 2_000;

/// A stall this long (sample periods) or longer spoils the blocks it touches: the I/O side
/// holds a command for up to `io.command_timeout_periods` (4) before it drives 0 A, and a
/// shorter hold costs the tracking error nothing measurable (catch-up keeps the controller's
/// state exact).
pub const STALL_MIN_PERIODS: u64 = 4;

/// Below this fraction of clean blocks the machine did not give the loop enough clean time
/// to judge a tracking row.
pub const MIN_CLEAN_FRACTION: f64 = 0.5;

/// A stall's transient has settled when the loop's response stays below this fraction of its
/// peak.
pub const SETTLE_FRACTION: f64 = 0.02;

/// How many records the runner takes for a clean one (`Runner::record_clean`) before it gives up.
pub const CLEAN_RECORD_ATTEMPTS: usize = 20;

/// A phase a trip interrupted is repeated at most this many times.
pub const MAX_PHASE_RETRIES: usize = 2;

/// How long re-arming may wait for the trip's cause to go (the mover settles on its
/// suspension within about a second).
pub const ARM_WAIT: Duration = Duration::from_secs(10);

/// How long each phase runs, in samples.
#[derive(Clone, Copy, Debug)]
pub struct Durations {
    /// Settling after a switch.
    pub settle: u64,
    /// One rms record (the paper's 10 s).
    pub record: u64,
    /// The sensitivity records.
    pub sensitivity: u64,
    /// The identification record.
    pub identification: u64,
}

impl Default for Durations {
    fn default() -> Self {
        Self {
            settle: 40_000,          // 2 s
            record: 200_000,         // 10 s
            sensitivity: 100_000,    // 5 s: 5 periods of the 1 s multisine
            identification: 600_000, // 30 s: 150 periods of 0.2 s
        }
    }
}

/// Why the experiment stopped.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// A request was refused or not answered.
    #[error("{0}: {message}", message = .1.message)]
    Refused(&'static str, Refusal),
    /// The telemetry stopped or could not be read.
    #[error("telemetry: {0}")]
    Telemetry(String),
    /// An estimate could not be computed.
    #[error("analysis: {0}")]
    Analysis(String),
    /// Writing the report failed.
    #[error("report: {0}")]
    Report(String),
    /// A stop signal (SIGINT, SIGTERM, SIGHUP, SIGQUIT) ended the experiment.
    #[error("interrupted: {0}")]
    Interrupted(String),
    /// The loop tripped to the safe state during a step (at this sample).
    #[error("{step}: the loop tripped to the safe state at sample {seq} (see rt-loop's log)")]
    Tripped {
        /// The step.
        step: String,
        /// The first sample in `off`.
        seq: u64,
    },
}

impl From<CaptureError> for ExperimentError {
    fn from(e: CaptureError) -> Self {
        if e.0.starts_with("stopped by a signal") {
            Self::Interrupted(e.0)
        } else {
            Self::Telemetry(e.0)
        }
    }
}

/// Fails when a record did not run entirely in `mode`; a record that went to `off` reports
/// the trip.
pub(crate) fn expect_mode(record: &Record, mode: Mode, step: &str) -> Result<(), ExperimentError> {
    let off = u32::from(Mode::Off);
    if record.mode == off && mode != Mode::Off {
        return Err(ExperimentError::Tripped {
            step: step.to_owned(),
            seq: record.first_seq,
        });
    }
    if record.mode != u32::from(mode) {
        return Err(ExperimentError::Analysis(format!(
            "{step}: the loop ran in {} instead of {}",
            Mode::name_of(record.mode),
            Mode::name_of(u32::from(mode))
        )));
    }
    if let Some((seq, other)) = record.left_mode {
        if other == off {
            return Err(ExperimentError::Tripped {
                step: step.to_owned(),
                seq,
            });
        }
        return Err(ExperimentError::Analysis(format!(
            "{step}: the loop left {} for {} at sample {seq} (see rt-loop's log)",
            Mode::name_of(record.mode),
            Mode::name_of(other)
        )));
    }
    Ok(())
}

/// Stall figures of a window (JSON `X_stalls`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StallFigures {
    /// Stalls that touched the window.
    pub count: u64,
    /// Their total length (ms).
    pub total_ms: f64,
    /// The longest (ms).
    pub max_ms: f64,
    /// Those during which the I/O side drove 0 A.
    pub io_zero: u64,
    /// Those of [`STALL_MIN_PERIODS`] or more, which spoil blocks.
    pub spoiling: u64,
}

impl StallFigures {
    fn of(stalls: &[Stall]) -> Self {
        let mut f = Self::default();
        for s in stalls {
            f.count += 1;
            let ms = s.duration_ns as f64 * 1e-6;
            f.total_ms += ms;
            f.max_ms = f.max_ms.max(ms);
            f.io_zero += u64::from(s.io_zero_current());
            f.spoiling += u64::from(s.periods >= STALL_MIN_PERIODS);
        }
        f
    }
}

/// One measurement window told apart into clean and spoiled blocks.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WindowFigures {
    /// rms over the whole window (nm).
    pub whole_nm: f64,
    /// rms over the clean blocks (nm); `None` without a clean block.
    pub clean_nm: Option<f64>,
    /// Clean blocks / blocks.
    pub clean_fraction: f64,
    /// Blocks of the window.
    pub blocks: usize,
    /// The settling time after a stall that spoils a block too (ms).
    pub settle_ms: f64,
    /// The stalls.
    pub stalls: StallFigures,
    /// Steal time of the RT core over the window (ms), where /proc tells.
    pub host_steal_ms: Option<f64>,
    /// Run delay of the RT thread over the window (ms), where /proc tells.
    pub rt_run_delay_ms: Option<f64>,
}

/// Splits `record` into blocks of [`BLOCK_SAMPLES`] and finds the clean ones: no stall of
/// [`STALL_MIN_PERIODS`] or more touches the block or the `settle_samples` before it.
pub fn window_figures(record: &Record, settle_samples: u64) -> WindowFigures {
    let block = BLOCK_SAMPLES as usize;
    let clean_flags = clean_blocks_of(record, settle_samples);
    let blocks = clean_flags.len();
    let mut clean = Vec::new();
    let mut clean_blocks = 0;
    for (b, _) in clean_flags.iter().enumerate().filter(|(_, clean)| **clean) {
        clean_blocks += 1;
        clean.extend_from_slice(&record.measurement[b * block..(b + 1) * block]);
    }
    WindowFigures {
        whole_nm: record.rms_nm(),
        clean_nm: (clean_blocks > 0).then(|| rms_nm(&clean)),
        clean_fraction: if blocks == 0 {
            0.0
        } else {
            clean_blocks as f64 / blocks as f64
        },
        blocks,
        settle_ms: settle_samples as f64 * PERIOD_NS as f64 * 1e-6,
        stalls: StallFigures::of(&record.stalls),
        host_steal_ms: None,
        rt_run_delay_ms: None,
    }
}

/// For each whole block of [`BLOCK_SAMPLES`] in `record`: whether it is clean (no stall of
/// [`STALL_MIN_PERIODS`] or more touches it or the `settle_samples` before it).
fn clean_blocks_of(record: &Record, settle_samples: u64) -> Vec<bool> {
    let spoiling: Vec<&Stall> = record
        .stalls
        .iter()
        .filter(|s| s.periods >= STALL_MIN_PERIODS)
        .collect();
    let block = BLOCK_SAMPLES as usize;
    (0..record.measurement.len() / block)
        .map(|b| {
            let from = record.seq[b * block];
            let to = record.seq[(b + 1) * block - 1] + 1;
            spoiling
                .iter()
                .all(|s| !s.touches(from, to, settle_samples))
        })
        .collect()
}

/// The index ranges of `record` made of consecutive clean blocks (see [`window_figures`]),
/// longest first: where a spectrum may be estimated without a stall's transient in it.
pub fn clean_runs(record: &Record, settle_samples: u64) -> Vec<std::ops::Range<usize>> {
    let block = BLOCK_SAMPLES as usize;
    let mut runs: Vec<std::ops::Range<usize>> = Vec::new();
    for (b, clean) in clean_blocks_of(record, settle_samples)
        .into_iter()
        .enumerate()
    {
        match runs.last_mut() {
            Some(run) if clean && run.end == b * block => run.end = (b + 1) * block,
            _ if clean => runs.push(b * block..(b + 1) * block),
            _ => {}
        }
    }
    runs.sort_by_key(|run| std::cmp::Reverse(run.len()));
    runs
}

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// What.
    pub quantity: String,
    /// The paper's figure (text).
    pub paper: String,
    /// Measured here (the whole window for the rms rows).
    pub measured: f64,
    /// Tracking rows: the rms over the clean blocks.
    pub clean: Option<f64>,
    /// Tracking rows: the fraction of clean blocks.
    pub clean_fraction: Option<f64>,
    /// Which figure is judged: `measured`, `clean`, or `none` (too little clean time).
    pub judged: &'static str,
    /// The acceptance rule (text).
    pub tolerance: String,
    /// Within it.
    pub ok: bool,
}

impl Row {
    pub(crate) fn plain(
        quantity: &str,
        paper: &str,
        measured: f64,
        tolerance: &str,
        ok: bool,
    ) -> Self {
        Self {
            quantity: quantity.into(),
            paper: paper.into(),
            measured,
            clean: None,
            clean_fraction: None,
            judged: "measured",
            tolerance: tolerance.into(),
            ok,
        }
    }

    /// A tracking row: judged on the clean blocks when enough of them are clean.
    fn tracking(quantity: &str, paper: f64, w: &WindowFigures) -> Self {
        let judged_value = w
            .clean_nm
            .filter(|_| w.clean_fraction >= MIN_CLEAN_FRACTION);
        Self {
            quantity: quantity.into(),
            paper: format!("{paper}"),
            measured: w.whole_nm,
            clean: w.clean_nm,
            clean_fraction: Some(w.clean_fraction),
            judged: if judged_value.is_some() {
                "clean"
            } else {
                "none"
            },
            tolerance: "±10 %".into(),
            ok: judged_value.is_some_and(|v| within(v, paper, 0.1)),
        }
    }
}

/// A trip the experiment recovered from (or not).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TripReport {
    /// The phase it interrupted.
    pub phase: String,
    /// The sample at which the loop tripped.
    pub seq: u64,
    /// Why (rt-loop's trip cause).
    pub cause: String,
    /// The mode that tripped.
    pub mode: String,
}

/// Who a run's verdict blames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    /// Every row within tolerance (exit 0).
    Pass,
    /// A judged row out of tolerance: the controller or the software failed (exit 1).
    OutOfTolerance,
    /// Too little clean time to judge a tracking row: the machine failed (exit 3).
    Machine,
}

/// The experiment's results (the JSON of `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct PaperResults {
    /// C_30, robot servo off (nm rms); paper 58.
    pub c30_off_nm: f64,
    /// C_30, robot servo on (nm rms); paper 83.
    pub c30_on_nm: f64,
    /// C_m, servo on (nm rms, whole window); paper 28.
    pub cm_nm: f64,
    /// C_mp, servo on (nm rms, whole window); paper 15.
    pub cmp_nm: f64,
    /// C_m over its clean blocks (nm rms); `null` without one.
    pub cm_clean_nm: Option<f64>,
    /// C_m: clean blocks / blocks.
    pub cm_clean_fraction: f64,
    /// C_m: the stalls in its window.
    pub cm_stalls: StallFigures,
    /// C_m: the RT core's steal over its window (ms; `null` where /proc does not tell).
    pub cm_host_steal_ms: Option<f64>,
    /// C_m: the RT thread's run delay over its window (ms).
    pub cm_rt_run_delay_ms: Option<f64>,
    /// C_mp over its clean blocks (nm rms).
    pub cmp_clean_nm: Option<f64>,
    /// C_mp: clean blocks / blocks.
    pub cmp_clean_fraction: f64,
    /// C_mp: the stalls in its window.
    pub cmp_stalls: StallFigures,
    /// C_mp: the RT core's steal over its window (ms).
    pub cmp_host_steal_ms: Option<f64>,
    /// C_mp: the RT thread's run delay over its window (ms).
    pub cmp_rt_run_delay_ms: Option<f64>,
    /// |S_m| − |S_mp| at 100 Hz (dB); paper ≈ 20.
    pub s_drop_100_db: f64,
    /// |S_m| − |S_mp| at 150 Hz (dB); paper ≈ 20.
    pub s_drop_150_db: f64,
    /// Largest |P̂/P| deviation from 200 Hz to 5 kHz (dB).
    pub plant_fit_max_db: f64,
    /// Largest phase deviation of P̂ from the model there (deg).
    pub plant_fit_max_deg: f64,
    /// Measured |S| = 0 dB crossing of C_m (Hz); paper 180.
    pub s_unity_cm_hz: Option<f64>,
    /// |S| at 100 and 150 Hz, measured, C_m and C_mp (dB).
    pub sensitivity_db: [[f64; 2]; 2],
    /// Samples lost in the telemetry over the whole experiment.
    pub lost_samples: u64,
    /// The set ran in lockstep (no sample clock: no stalls by construction).
    pub lockstep: bool,
    /// Every trip, in order; each interrupted phase was repeated after re-arming.
    pub trips: Vec<TripReport>,
    /// Every figure within tolerance.
    pub all_ok: bool,
    /// Who failed, if anyone.
    pub verdict: Verdict,
    /// For [`Verdict::Machine`]: what the machine took, in one line.
    pub machine: Option<String>,
    /// The table.
    pub rows: Vec<Row>,
    /// The identification's fitted mode pairs ({`freq_hz`, `zeta`, `p`}, p = +1 pole pair,
    /// −1 zero pair, as in the settings).
    pub fitted_modes: Vec<ident::summary::ModeEntry>,
    /// The fitted total delay τ (s).
    pub fitted_delay_s: f64,
    /// The fitted model against the measured P̂ (last pass, 200 Hz–5 kHz), max |dB|.
    pub fit_max_db: f64,
    /// Likewise, max |deg|.
    pub fit_max_deg: f64,
    /// Lines measured over every pass.
    pub lines: usize,
    /// The notches proposed from the fitted modes (never switched in).
    pub proposed_notches: Vec<control::config::NotchSettings>,
}

fn within(measured: f64, paper: f64, fraction: f64) -> bool {
    (measured - paper).abs() <= fraction * paper
}

fn multisine(
    kind: ExcitationKind,
    amplitude: f64,
    band: (f64, f64),
    lines: u32,
    seed: u64,
) -> ExcitationSettings {
    let mut e = ExcitationSettings::new(kind, amplitude, band, seed);
    e.lines = lines;
    e
}

/// H1 of the records over whole periods of `period` samples (boxcar, no
/// overlap: leakage-free for a multisine of that period).
fn periodic_h1(input: &[f64], output: &[f64], period: usize) -> Result<frf::Frf, ExperimentError> {
    let config = WelchConfig {
        fs_hz: FS_HZ,
        nperseg: period,
        noverlap: 0,
        window: Window::Boxcar,
    };
    frf::h1(input, output, &config).map_err(|e| ExperimentError::Analysis(e.to_string()))
}

/// The results and the records behind the figures.
#[derive(Debug)]
pub struct Outcome {
    /// The table.
    pub results: PaperResults,
    records: Vec<(String, Record)>,
    s_broadband: Vec<(String, Vec<f64>, Vec<Complex64>)>,
    identification: Option<crate::identify::Identified>,
}

/// The experiment's connection to the set: requests, telemetry, the trips seen.
pub(crate) struct Runner<'a> {
    pub(crate) sup: &'a mut Supervisor,
    pub(crate) capture: Capture,
    pub(crate) durations: Durations,
    pub(crate) log: &'a mut dyn FnMut(&str),
    pub(crate) trips: Vec<TripReport>,
    stop: Option<Arc<AtomicBool>>,
}

impl Runner<'_> {
    /// The robot's servo on, the loop in analyze (C_30), and the settling recorded past:
    /// where the experiments on the robot's disturbance start. Returns the sample the
    /// servo came on at.
    pub(crate) fn servo_on_and_analyze(&mut self) -> Result<u64, ExperimentError> {
        let servo_on = self.ask("servo on", Request::robot_servo(true))?;
        let analyzing = self.ask("analyze", Request::mode(Mode::Analyze))?;
        self.record(analyzing + self.durations.settle, 1)?;
        Ok(servo_on)
    }

    fn check_stop(&self, step: &str) -> Result<(), ExperimentError> {
        if self
            .stop
            .as_ref()
            .is_some_and(|s| s.load(Ordering::Relaxed))
        {
            return Err(ExperimentError::Interrupted(format!(
                "stopped by a signal before {step}"
            )));
        }
        Ok(())
    }

    /// A request, naming the step on refusal; refused because the loop has tripped, it
    /// reports the trip.
    pub(crate) fn ask(
        &mut self,
        step: &'static str,
        request: Request,
    ) -> Result<u64, ExperimentError> {
        self.check_stop(step)?;
        let answer = self.sup.request(request);
        self.answer(step, answer)
    }

    /// [`Runner::ask`], waiting (up to 10 s) for the loop to be seen settled with the sensor
    /// in range ([`crate::Supervisor::request_when_clear`]: CI saw the tracking step refused
    /// for a heartbeat taken during a 3 ms stall on a loaded machine, and the whole
    /// experiment stopped).
    pub(crate) fn ask_when_settled(
        &mut self,
        step: &'static str,
        request: Request,
    ) -> Result<u64, ExperimentError> {
        self.check_stop(step)?;
        let answer = self
            .sup
            .request_when_clear(request, Duration::from_secs(10));
        self.answer(step, answer)
    }

    fn answer(
        &mut self,
        step: &'static str,
        answer: Result<crate::Ack, Refusal>,
    ) -> Result<u64, ExperimentError> {
        match answer {
            Ok(ack) => Ok(ack.effective_seq),
            Err(refusal) => {
                let st = self.sup.status();
                match st.rt.filter(|rt| rt.trip_reason != 0 && rt.mode == 0) {
                    Some(rt) => Err(ExperimentError::Tripped {
                        step: step.to_owned(),
                        seq: rt.trip_seq,
                    }),
                    None => Err(ExperimentError::Refused(step, refusal)),
                }
            }
        }
    }

    pub(crate) fn record(
        &mut self,
        from_seq: u64,
        samples: u64,
    ) -> Result<Record, ExperimentError> {
        Ok(self.capture.record(from_seq, samples)?)
    }

    pub(crate) fn record_contiguous(
        &mut self,
        from_seq: u64,
        samples: u64,
    ) -> Result<Record, ExperimentError> {
        Ok(self.capture.record_contiguous(from_seq, samples)?)
    }

    /// A record of `samples` from `from_seq` with no sample lost and no stall of
    /// [`STALL_MIN_PERIODS`] or more in it: the disturbance's lines and d̂ are found in
    /// such a record, and a stall's transient (the I/O side holding a command, then 0 A)
    /// is not the disturbance. A spoiled one is taken again 100 ms (C_m's settling is
    /// 13 ms) after its end, at most [`CLEAN_RECORD_ATTEMPTS`] times.
    pub(crate) fn record_clean(
        &mut self,
        from_seq: u64,
        samples: u64,
    ) -> Result<Record, ExperimentError> {
        let mut from = from_seq;
        for _ in 0..CLEAN_RECORD_ATTEMPTS {
            let record = self.record(from, samples)?;
            let stalls = record
                .stalls
                .iter()
                .filter(|s| s.periods >= STALL_MIN_PERIODS)
                .count();
            if record.lost == 0 && stalls == 0 {
                return Ok(record);
            }
            (self.log)(&format!(
                "  the record from sample {} was spoiled ({stalls} stall(s) of the loop, {} sample(s) lost): taking another",
                record.first_seq, record.lost
            ));
            from = record.end_seq() + BLOCK_SAMPLES;
        }
        Err(ExperimentError::Analysis(format!(
            "the machine gave the loop no {:.1} s free of stalls in {CLEAN_RECORD_ATTEMPTS} tries (the host takes the RT core: see BENCHMARKS.md)",
            samples as f64 / FS_HZ
        )))
    }

    /// The RT thread, for the outside witness.
    fn rt_thread(&mut self) -> Option<RtThread> {
        let rt = self.sup.status().rt?;
        Some(RtThread {
            pid: rt.pid,
            tid: rt.rt_tid,
            core: usize::try_from(rt.rt_core).ok(),
        })
    }

    /// A tracking window: waits for its first sample, reads the witness, records it, reads
    /// the witness again, and tells its clean blocks apart.
    fn tracking_window(
        &mut self,
        from_seq: u64,
        mode: Mode,
        step: &str,
        settle_samples: u64,
    ) -> Result<(Record, WindowFigures), ExperimentError> {
        self.record(from_seq.saturating_sub(1), 1)?;
        let thread = self.rt_thread();
        let before = thread.map(|t| t.read());
        let record = self.record(from_seq, self.durations.record)?;
        let after = thread.map(|t| t.read());
        expect_mode(&record, mode, step)?;
        let mut figures = window_figures(&record, settle_samples);
        if let (Some(b), Some(a)) = (before, after) {
            let taken = witness::taken(&b, &a);
            figures.host_steal_ms = taken.host_steal_ms;
            figures.rt_run_delay_ms = taken.run_delay_ms;
        }
        Ok((record, figures))
    }

    /// Runs a phase; when the loop trips during it, reports the trip, re-arms the loop to
    /// `arm_to` and runs the phase again (at most [`MAX_PHASE_RETRIES`] times).
    pub(crate) fn phase<T>(
        &mut self,
        name: &str,
        arm_to: Mode,
        mut body: impl FnMut(&mut Self) -> Result<T, ExperimentError>,
    ) -> Result<T, ExperimentError> {
        let mut retries = 0;
        loop {
            match body(self) {
                Err(ExperimentError::Tripped { step, seq }) if retries < MAX_PHASE_RETRIES => {
                    retries += 1;
                    let report = self.trip_report(name, seq);
                    (self.log)(&format!(
                        "  {step}: tripped at sample {} ({}, in {}); re-arming to {} and repeating ({retries} of {MAX_PHASE_RETRIES})",
                        report.seq,
                        report.cause,
                        report.mode,
                        arm_to.as_str()
                    ));
                    self.trips.push(report);
                    arm::arm(self.sup, Some(arm_to), ARM_WAIT)
                        .map_err(|r| ExperimentError::Refused("re-arming after a trip", r))?;
                }
                Err(ExperimentError::Tripped { step, seq }) => {
                    let report = self.trip_report(name, seq);
                    self.trips.push(report);
                    return Err(ExperimentError::Tripped { step, seq });
                }
                other => return other,
            }
        }
    }

    /// The latched trip as rt-loop reports it (waits up to 1 s for its heartbeat).
    fn trip_report(&mut self, phase: &str, seq: u64) -> TripReport {
        let st = self
            .sup
            .wait_for(
                |s| s.rt.is_some_and(|rt| rt.trip_reason != 0),
                Duration::from_secs(1),
            )
            .unwrap_or_else(|s| *s);
        let rt = st.rt.filter(|rt| rt.trip_reason != 0);
        TripReport {
            phase: phase.to_owned(),
            seq: rt.map_or(seq, |rt| rt.trip_seq),
            cause: rt
                .and_then(|rt| TripReason::try_from(rt.trip_reason).ok())
                .map_or_else(|| "unknown".to_owned(), |c| format!("{c:?}")),
            mode: rt.map_or_else(|| "unknown".to_owned(), |rt| Mode::name_of(rt.trip_mode)),
        }
    }
}

/// The samples of a stall's settling time in the sampled loop of `controller`.
pub(crate) fn settle_samples(controller: &control::DiscreteController, settings: &Settings) -> u64 {
    let settle_s =
        DiscreteLoop::new(controller, &settings.plant()).stall_settling_s(SETTLE_FRACTION, 2.0);
    (settle_s * FS_HZ).ceil() as u64
}

/// The sensitivity at `lines_hz`, measured with a multisine at the reference.
fn measure_sensitivity(
    run: &mut Runner<'_>,
    mode: Mode,
    excitation: ExcitationSettings,
    lines_hz: &[f64],
) -> Result<Vec<Complex64>, ExperimentError> {
    let request = Request::mode(mode).with_excitation(excitation);
    let effective = run.ask("sensitivity", request)?;
    let record =
        run.record_contiguous(effective + run.durations.settle, run.durations.sensitivity)?;
    expect_mode(&record, mode, "sensitivity")?;
    let h = periodic_h1(&record.excitation, &record.error(), 20_000)?;
    Ok(h.at_frequencies(lines_hz).iter().map(|p| p.h).collect())
}

/// Runs the paper's sequence. `log` receives progress lines.
///
/// Every wait has a deadline (each record [`crate::capture::record_deadline`], each
/// request [`crate::session::ANSWER_TIMEOUT`], each re-arming [`ARM_WAIT`]), and every
/// exit leaves the loop in a safe mode with the excitation off: the sequence ends in
/// analyze; on any error, a deadline or `stop` (set by a signal) [`leave_safe`] asks for
/// analyze (C_30, no excitation), or, where that is refused (the I/O process gone), for
/// off (0 A), and logs what it left.
pub fn run(
    sup: &mut Supervisor,
    settings: &Settings,
    durations: &Durations,
    ident_config: &IdentConfig,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
) -> Result<Outcome, ExperimentError> {
    run_safely(sup, settings, durations, stop, log, |run| {
        paper_sequence(run, settings, ident_config)
    })
}

/// What the loop is left in after the experiment stopped: analyze (C_30, excitation off)
/// if rt-loop takes it, else off (0 A). A latched trip is already off and is left so.
/// Returns the line to log.
pub fn leave_safe(sup: &mut Supervisor) -> String {
    let st = sup.status();
    if st
        .rt
        .is_some_and(|rt| rt.trip_reason != 0 && rt.mode == u32::from(Mode::Off))
    {
        return "the loop is tripped: left off (0 A, latched)".to_owned();
    }
    let analyze = match sup.request(Request::mode(Mode::Analyze)) {
        Ok(ack) => {
            return format!(
                "left the loop in analyze (C_30, excitation off) from sample {}",
                ack.effective_seq
            );
        }
        Err(r) => r,
    };
    match sup.request(Request::mode(Mode::Off)) {
        Ok(ack) => format!(
            "analyze refused ({}): left the loop off (0 A) from sample {}",
            analyze.message, ack.effective_seq
        ),
        Err(r) => format!(
            "could not leave the loop in a safe mode: analyze: {}; off: {}",
            analyze.message, r.message
        ),
    }
}

/// Connects the experiment's runner to the set (telemetry, heartbeats of rt-loop and the I/O
/// process) and runs `body` with it.
pub(crate) fn with_runner<T>(
    sup: &mut Supervisor,
    settings: &Settings,
    durations: &Durations,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
    body: impl FnOnce(&mut Runner<'_>) -> Result<T, ExperimentError>,
) -> Result<T, ExperimentError> {
    if (settings.sampling.fs_hz - FS_HZ).abs() > 1e-9 {
        return Err(ExperimentError::Analysis(format!(
            "the experiment is laid out for {FS_HZ} Hz, the config says {} Hz",
            settings.sampling.fs_hz
        )));
    }
    let mut capture = Capture::new(sup, PERIOD_NS)?;
    capture.stop = stop.clone();
    // A set started just now (run.sh starts the supervisor half a second after rt-loop,
    // whose start-up proves every loop first): wait for both nodes, then their heartbeats.
    let _ = sup.wait_for(
        |s| s.rt_loop.alive() && s.io_process.alive(),
        PROCESSES_WAIT,
    );
    let status = sup.wait_for_heartbeats(Duration::from_secs(5));
    if !status.rt_loop.alive() || !status.io_process.alive() {
        return Err(ExperimentError::Telemetry(
            "rt-loop and the I/O process must both be running".into(),
        ));
    }
    let mut run = Runner {
        sup,
        capture,
        durations: *durations,
        log,
        trips: Vec::new(),
        stop,
    };
    body(&mut run)
}

/// [`with_runner`], and on any error the loop left in a safe mode ([`leave_safe`]), as
/// every experiment must (the paper's, the identification, automatic peak filters,
/// autotuning).
pub(crate) fn run_safely<T>(
    sup: &mut Supervisor,
    settings: &Settings,
    durations: &Durations,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
    body: impl FnOnce(&mut Runner<'_>) -> Result<T, ExperimentError>,
) -> Result<T, ExperimentError> {
    let result = with_runner(sup, settings, durations, stop, &mut *log, body);
    if let Err(e) = &result {
        log(&format!("stopping ({e})"));
        log(&leave_safe(sup));
    }
    result
}

/// [`run_safely`] with the default [`Durations`] (the experiments other than the paper's,
/// whose phases are sized by what they measure).
pub(crate) fn run_with_default_durations<T>(
    sup: &mut Supervisor,
    settings: &Settings,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
    body: impl FnOnce(&mut Runner<'_>) -> Result<T, ExperimentError>,
) -> Result<T, ExperimentError> {
    run_safely(sup, settings, &Durations::default(), stop, log, body)
}

fn paper_sequence(
    run: &mut Runner<'_>,
    settings: &Settings,
    ident_config: &IdentConfig,
) -> Result<Outcome, ExperimentError> {
    let controllers = settings
        .discrete_controllers()
        .map_err(|e| ExperimentError::Analysis(e.to_string()))?;
    let settle_cm = settle_samples(&controllers.c_m, settings);
    let settle_cmp = settle_samples(&controllers.c_mp, settings);
    let d = run.durations;

    // 1. Vibration analysis with C_30 (Sec. III-C).
    (run.log)("vibration analysis: C_30, robot servo off");
    let c30_off = run.phase("C_30, servo off", Mode::Analyze, |run| {
        run.ask("servo off", Request::robot_servo(false))?;
        let effective = run.ask("analyze", Request::mode(Mode::Analyze))?;
        let record = run.record(effective + d.settle, d.record)?;
        expect_mode(&record, Mode::Analyze, "C_30, servo off")?;
        Ok(record)
    })?;
    (run.log)(&format!("  {:.1} nm rms", c30_off.rms_nm()));
    (run.log)("vibration analysis: C_30, robot servo on");
    let c30_on = run.phase("C_30, servo on", Mode::Analyze, |run| {
        let effective = run.ask("servo on", Request::robot_servo(true))?;
        let record = run.record(effective + d.settle, d.record)?;
        expect_mode(&record, Mode::Analyze, "C_30, servo on")?;
        Ok(record)
    })?;
    (run.log)(&format!("  {:.1} nm rms", c30_on.rms_nm()));

    // 2. Tracking with C_m and C_mp, servo on (Sec. V-B).
    (run.log)("tracking: C_m, robot servo on");
    let (cm, cm_figures) = run.phase("C_m", Mode::Track, |run| {
        let effective = run.ask_when_settled("track", Request::mode(Mode::Track))?;
        run.tracking_window(effective + d.settle, Mode::Track, "C_m", settle_cm)
    })?;
    (run.log)(&format!(
        "  {:.1} nm rms ({} over the clean blocks, {:.0} % clean; {} stall(s))",
        cm.rms_nm(),
        cm_figures
            .clean_nm
            .map_or_else(|| "–".to_owned(), |v| format!("{v:.1}")),
        cm_figures.clean_fraction * 100.0,
        cm_figures.stalls.count
    ));
    (run.log)("tracking: C_mp (peak filters on), robot servo on");
    let (cmp, cmp_figures) = run.phase("C_mp", Mode::TrackPeaks, |run| {
        let effective = run.ask("peaks on", Request::peak_filters(true))?;
        run.tracking_window(effective + d.settle, Mode::TrackPeaks, "C_mp", settle_cmp)
    })?;
    (run.log)(&format!(
        "  {:.1} nm rms ({} over the clean blocks, {:.0} % clean; {} stall(s))",
        cmp.rms_nm(),
        cmp_figures
            .clean_nm
            .map_or_else(|| "–".to_owned(), |v| format!("{v:.1}")),
        cmp_figures.clean_fraction * 100.0,
        cmp_figures.stalls.count
    ));

    // 3. Sensitivity (Fig. 10a), robot servo off.
    (run.log)("sensitivity: C_m against C_mp at 100 and 150 Hz (robot servo off)");
    run.ask("servo off", Request::robot_servo(false))?;
    let two_lines = multisine(ExcitationKind::Multisine, 0.05, (100.0, 150.0), 2, 11);
    let lines = [100.0, 150.0];
    let s_m = run.phase("sensitivity, C_m", Mode::Track, |run| {
        measure_sensitivity(run, Mode::Track, two_lines, &lines)
    })?;
    let s_mp = run.phase("sensitivity, C_mp", Mode::TrackPeaks, |run| {
        measure_sensitivity(run, Mode::TrackPeaks, two_lines, &lines)
    })?;
    let db = |s: Complex64| 20.0 * s.norm().log10();
    let sensitivity_db = [[db(s_m[0]), db(s_m[1])], [db(s_mp[0]), db(s_mp[1])]];
    (run.log)(&format!(
        "  |S| C_m {:.1} / {:.1} dB, C_mp {:.1} / {:.1} dB",
        sensitivity_db[0][0], sensitivity_db[0][1], sensitivity_db[1][0], sensitivity_db[1][1]
    ));
    (run.log)("sensitivity: broadband multisine for Fig. 10a");
    let broadband = multisine(ExcitationKind::Multisine, 0.004, (10.0, 3000.0), 30, 12);
    let mut s_broadband: Vec<(String, Vec<f64>, Vec<Complex64>)> = Vec::new();
    for (name, mode) in [("C_m", Mode::Track), ("C_mp", Mode::TrackPeaks)] {
        let (f, s) = run.phase("broadband sensitivity", mode, |run| {
            let request = Request::mode(mode).with_excitation(broadband);
            let effective = run.ask("broadband sensitivity", request)?;
            let record = run.record_contiguous(effective + d.settle, d.sensitivity)?;
            expect_mode(&record, mode, "broadband sensitivity")?;
            let h = periodic_h1(&record.excitation, &record.error(), 20_000)?;
            let points = h.at_bins(&h.excited_bins(1e-6));
            Ok((
                points.iter().map(|p| p.f_hz).collect::<Vec<_>>(),
                points.iter().map(|p| p.h).collect::<Vec<_>>(),
            ))
        })?;
        s_broadband.push((name.to_owned(), f, s));
    }
    let s_unity_cm_hz = s_broadband.first().and_then(|(_, f, s)| {
        f.windows(2)
            .zip(s.windows(2))
            .find(|(_, s)| s[0].norm() < 1.0 && s[1].norm() >= 1.0)
            .map(|(f, s)| {
                // Log-linear interpolation of |S| in dB between the lines.
                let (a, b) = (db(s[0]), db(s[1]));
                let t = -a / (b - a);
                (f[0].ln() + t * (f[1].ln() - f[0].ln())).exp()
            })
    });

    // 4. Closed-loop identification with C_60 (Sec. III-B, Fig. 4), resolving the modes
    //    (issue 15): P̂ against the configured model over the whole band, resonances
    //    included (the last pass's lines: 1 Hz bins, dense around every mode), and the
    //    fitted model.
    (run.log)("identification: C_60, a first pass and passes dense around the modes found");
    let identified = crate::identify::measure(run, settings, ident_config)?;
    let configured = ModelParams::from_plant(&settings.plant());
    let last_pass = identified.report.plans.len().saturating_sub(1);
    let last: Vec<_> = identified
        .report
        .points
        .iter()
        .filter(|p| p.pass == last_pass)
        .copied()
        .collect();
    let against_model = Deviation::of(
        &configured,
        &FitData::from_points(&last),
        identified.report.band_hz,
        settings.sample_period_s(),
    );
    let (fit_db, fit_deg) = (against_model.max_db, against_model.max_deg);
    (run.log)(&format!(
        "  P̂ within {fit_db:.2} dB and {fit_deg:.2}° of the model (200 Hz .. 5 kHz, {} lines of the last pass, resonances included)",
        against_model.lines
    ));

    let s_drop_100_db = sensitivity_db[0][0] - sensitivity_db[1][0];
    let s_drop_150_db = sensitivity_db[0][1] - sensitivity_db[1][1];
    let mut rows = vec![
        Row::plain(
            "C_30, robot servo off (nm rms)",
            "58",
            c30_off.rms_nm(),
            "±10 %",
            within(c30_off.rms_nm(), 58.0, 0.1),
        ),
        Row::plain(
            "C_30, robot servo on (nm rms)",
            "83",
            c30_on.rms_nm(),
            "±10 %",
            within(c30_on.rms_nm(), 83.0, 0.1),
        ),
        Row::tracking("C_m, robot servo on (nm rms)", 28.0, &cm_figures),
        Row::tracking("C_mp, robot servo on (nm rms)", 15.0, &cmp_figures),
        Row::plain(
            "|S| C_m − C_mp at 100 Hz (dB)",
            "≈ 20",
            s_drop_100_db,
            "≥ 18 dB",
            s_drop_100_db >= 18.0,
        ),
        Row::plain(
            "|S| C_m − C_mp at 150 Hz (dB)",
            "≈ 20",
            s_drop_150_db,
            "≥ 18 dB",
            s_drop_150_db >= 18.0,
        ),
        Row::plain(
            "P̂ vs model, 200 Hz–5 kHz incl. modes, max |dB|",
            "fit (Fig. 4)",
            fit_db,
            "≤ 1 dB",
            fit_db <= 1.0,
        ),
        Row::plain(
            "P̂ vs model, 200 Hz–5 kHz incl. modes, max |deg|",
            "fit (Fig. 4)",
            fit_deg,
            "≤ 5°",
            fit_deg <= 5.0,
        ),
    ];
    rows.extend(crate::identify::rows(&identified.summary));
    if let Some(f) = s_unity_cm_hz {
        rows.push(Row::plain(
            "|S| = 0 dB crossing, C_m (Hz)",
            "180",
            f,
            "report",
            true,
        ));
    }
    let design = control::analysis::analyse(
        &settings.controller_designs().c_m,
        &controllers.c_m,
        &settings.plant(),
    );
    if let Some(fc) = design.discrete.crossover_hz {
        rows.push(Row::plain(
            "crossover of C_m (model, Hz)",
            "270 (design)",
            fc,
            "report",
            true,
        ));
    }
    let (verdict, machine) = verdict(&rows, &[("C_m", &cm_figures), ("C_mp", &cmp_figures)]);
    let lockstep = cm.lockstep;
    let lost_samples = run.capture.lost_total;
    let trips = std::mem::take(&mut run.trips);
    let results = PaperResults {
        c30_off_nm: c30_off.rms_nm(),
        c30_on_nm: c30_on.rms_nm(),
        cm_nm: cm.rms_nm(),
        cmp_nm: cmp.rms_nm(),
        cm_clean_nm: cm_figures.clean_nm,
        cm_clean_fraction: cm_figures.clean_fraction,
        cm_stalls: cm_figures.stalls,
        cm_host_steal_ms: cm_figures.host_steal_ms,
        cm_rt_run_delay_ms: cm_figures.rt_run_delay_ms,
        cmp_clean_nm: cmp_figures.clean_nm,
        cmp_clean_fraction: cmp_figures.clean_fraction,
        cmp_stalls: cmp_figures.stalls,
        cmp_host_steal_ms: cmp_figures.host_steal_ms,
        cmp_rt_run_delay_ms: cmp_figures.rt_run_delay_ms,
        s_drop_100_db,
        s_drop_150_db,
        plant_fit_max_db: fit_db,
        plant_fit_max_deg: fit_deg,
        s_unity_cm_hz,
        sensitivity_db,
        lost_samples,
        lockstep,
        trips,
        all_ok: verdict == Verdict::Pass,
        verdict,
        machine,
        rows,
        fitted_modes: identified.summary.fitted_modes.clone(),
        fitted_delay_s: identified.summary.fitted_delay_s,
        fit_max_db: identified.summary.fit_max_db,
        fit_max_deg: identified.summary.fit_max_deg,
        lines: identified.summary.lines,
        proposed_notches: identified.summary.proposed_notches.clone(),
    };
    let records = vec![
        ("C_30, servo off".to_owned(), c30_off),
        ("C_30, servo on".to_owned(), c30_on),
        ("C_m".to_owned(), cm),
        ("C_mp".to_owned(), cmp),
    ];
    Ok(Outcome {
        results,
        records,
        s_broadband,
        identification: Some(identified),
    })
}

/// Who failed: a judged row out of tolerance blames the controller or the software; a
/// tracking row without enough clean time blames the machine (with one line saying what it
/// took).
pub fn verdict(rows: &[Row], windows: &[(&str, &WindowFigures)]) -> (Verdict, Option<String>) {
    if rows.iter().any(|r| !r.ok && r.judged != "none") {
        return (Verdict::OutOfTolerance, None);
    }
    let starved: Vec<String> = windows
        .iter()
        .filter(|(_, w)| w.clean_fraction < MIN_CLEAN_FRACTION || w.clean_nm.is_none())
        .map(|(name, w)| {
            format!(
                "{name} clean in {:.0} % of its blocks: {} stall(s), {:.1} ms in all, the longest {:.1} ms{}",
                w.clean_fraction * 100.0,
                w.stalls.count,
                w.stalls.total_ms,
                w.stalls.max_ms,
                w.host_steal_ms
                    .map_or_else(String::new, |s| format!(", host steal {s:.0} ms on the RT core"))
            )
        })
        .collect();
    if starved.is_empty() {
        return (Verdict::Pass, None);
    }
    (
        Verdict::Machine,
        Some(format!(
            "the machine did not give the loop enough clean time to judge (at least {:.0} % of the blocks): {}; \
             run tuned as root (./run.sh --tune) and see BENCHMARKS.md, \"The verdict that separates the machine from the controller\"",
            MIN_CLEAN_FRACTION * 100.0,
            starved.join("; ")
        )),
    )
}

/// The trips of a run as text lines (`trips: none` without one).
pub fn render_trips(trips: &[TripReport]) -> String {
    if trips.is_empty() {
        return "trips: none\n".to_owned();
    }
    trips
        .iter()
        .map(|t| {
            format!(
                "trip: {} at sample {} in {} ({}); re-armed and repeated\n",
                t.cause, t.seq, t.mode, t.phase
            )
        })
        .collect()
}

/// The rows as a text table (the judged figure marked `*`).
pub fn render_rows(rows: &[Row]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<48} {:>14} {:>10} {:>16} {:>10} {:>4}",
        "quantity", "paper", "measured", "clean blocks", "tolerance", "ok"
    );
    for r in rows {
        let mark = |judged: bool| if judged { "*" } else { " " };
        let clean = match (r.clean, r.clean_fraction) {
            (Some(v), Some(f)) => {
                format!("{v:.2}{} ({:.0} %)", mark(r.judged == "clean"), f * 100.0)
            }
            (None, Some(f)) => format!("– ({:.0} %)", f * 100.0),
            _ => String::new(),
        };
        // Damping ratios and the like need their digits; nm and dB do not.
        let measured = if r.measured.abs() < 1.0 {
            format!("{:.4}", r.measured)
        } else {
            format!("{:.2}", r.measured)
        };
        let _ = writeln!(
            out,
            "{:<48} {:>14} {:>9}{} {:>16} {:>10} {:>4}",
            r.quantity,
            r.paper,
            measured,
            mark(r.judged == "measured"),
            clean,
            r.tolerance,
            if r.ok { "yes" } else { "NO" }
        );
    }
    out
}

/// The table as text.
pub fn render_table(results: &PaperResults) -> String {
    let mut out = render_rows(&results.rows);
    let _ = writeln!(
        out,
        "* the figure judged. Tracking rows are judged on their clean blocks: 100 ms blocks that no stall of \
         ≥ {STALL_MIN_PERIODS} periods (nor the loop's settling after it) touched, if at least {:.0} % are clean.",
        MIN_CLEAN_FRACTION * 100.0
    );
    let real_time_windows: &[_] = if results.lockstep {
        // No sample clock: no stall can happen, and the host's steal or the
        // RT thread's run delay say nothing about a loop that waits for
        // its peer by design.
        let _ = writeln!(
            out,
            "lockstep: no sample clock, so no stalls and no real-time witness"
        );
        &[]
    } else {
        &["C_m", "C_mp"]
    };
    for (name, stalls, steal, delay) in [
        (
            "C_m",
            &results.cm_stalls,
            results.cm_host_steal_ms,
            results.cm_rt_run_delay_ms,
        ),
        (
            "C_mp",
            &results.cmp_stalls,
            results.cmp_host_steal_ms,
            results.cmp_rt_run_delay_ms,
        ),
    ]
    .into_iter()
    .filter(|(name, ..)| real_time_windows.contains(name))
    {
        let ms = |v: Option<f64>| v.map_or_else(|| "n/a".to_owned(), |v| format!("{v:.0} ms"));
        let _ = writeln!(
            out,
            "stalls in the {name} window: {} ({:.1} ms in all, the longest {:.1} ms, 0 A in {}); host steal of the RT core {}, RT thread run delay {}",
            stalls.count,
            stalls.total_ms,
            stalls.max_ms,
            stalls.io_zero,
            ms(steal),
            ms(delay)
        );
    }
    out.push_str(&render_trips(&results.trips));
    let _ = writeln!(out, "telemetry samples lost: {}", results.lost_samples);
    if let Some(line) = &results.machine {
        let _ = writeln!(out, "{line}");
    }
    out
}

fn psd_of(record: &Record) -> Result<spectra::Psd, ExperimentError> {
    let nm: Vec<f64> = record.measurement.iter().map(|y| y * 1e3).collect();
    let config = WelchConfig::new(FS_HZ, 20_000, Window::Hann).with_overlap_fraction(0.5);
    welch(&nm, &config).map_err(|e| ExperimentError::Analysis(e.to_string()))
}

fn figure_error(title: &str, pair: [&(String, Record); 2]) -> Result<Vec<Figure>, ExperimentError> {
    let mut time = Panel::new("time signal", "Time (s)", "Tracking error (nm)");
    let mut zoom = Panel::new("zoom (0.1 s)", "Time (s)", "Tracking error (nm)");
    let mut psd = Panel::new("PSD", "Frequency (Hz)", "PSD (nm²/Hz)");
    psd.x_scale = Scale::Log;
    psd.y_scale = Scale::Log;
    psd.x_range = Some((1.0, 10_000.0));
    let mut cpsd = Panel::new("cumulative PSD", "Frequency (Hz)", "CPSD (nm²)");
    cpsd.x_scale = Scale::Log;
    cpsd.x_range = Some((1.0, 10_000.0));
    for (name, record) in pair {
        let step = (record.measurement.len() / 20_000).max(1);
        time.series.push(Series::new(
            format!("{name}: {:.1} nm rms", record.rms_nm()),
            record
                .measurement
                .iter()
                .enumerate()
                .step_by(step)
                .map(|(k, y)| (k as f64 / FS_HZ, y * 1e3))
                .collect(),
        ));
        zoom.series.push(Series::new(
            name.clone(),
            record
                .measurement
                .iter()
                .take(2_000)
                .enumerate()
                .map(|(k, y)| (k as f64 / FS_HZ, y * 1e3))
                .collect(),
        ));
        let p = psd_of(record)?;
        let df = p.df_hz();
        psd.series.push(Series::new(
            name.clone(),
            p.f_hz
                .iter()
                .zip(&p.psd)
                .skip(1)
                .map(|(f, v)| (*f, *v))
                .collect(),
        ));
        cpsd.series.push(Series::new(
            name.clone(),
            p.f_hz
                .iter()
                .zip(p.cumulative())
                .skip(1)
                .map(|(f, v)| (*f, v))
                .collect(),
        ));
        let _ = df;
    }
    Ok(vec![Figure::new(title, vec![time, zoom, psd, cpsd], 2)])
}

/// Writes the report (Markdown and figures) into `dir`.
pub fn write_report(
    outcome: &Outcome,
    settings: &Settings,
    dir: &Path,
    extra: &str,
) -> Result<PathBuf, ExperimentError> {
    let err = |e: plot::PlotError| ExperimentError::Report(e.to_string());
    std::fs::create_dir_all(dir)
        .map_err(|e| ExperimentError::Report(format!("{}: {e}", dir.display())))?;
    let mut figures = Vec::new();
    let r = &outcome.records;
    if r.len() >= 4 {
        for fig in figure_error(
            "Fig. 5 — tracking error with C_30, robot servo off and on (measured)",
            [&r[0], &r[1]],
        )? {
            plot::write_figure(&fig, dir, "fig5_vibration").map_err(err)?;
        }
        figures.push(("fig5_vibration", "Fig. 5: tracking error with C_30, robot servo off and on: time signal, zoom, PSD, CPSD."));
        for fig in figure_error(
            "Fig. 10b-d — tracking error with C_m and C_mp (measured)",
            [&r[2], &r[3]],
        )? {
            plot::write_figure(&fig, dir, "fig10bcd_tracking").map_err(err)?;
        }
        figures.push((
            "fig10bcd_tracking",
            "Fig. 10b-d: tracking error with C_m and C_mp: time signal, zoom, PSD, CPSD.",
        ));
    }
    // Fig. 10a: measured S against the model.
    let plant = settings.plant();
    let controllers = settings
        .discrete_controllers()
        .map_err(|e| ExperimentError::Report(e.to_string()))?;
    let mut panel = Panel::new("", "Frequency (Hz)", "|S| (dB)");
    panel.x_scale = Scale::Log;
    let model_f: Vec<f64> = (0..3000)
        .map(|i| 10f64.powf(i as f64 / 2999.0 * 4.0))
        .filter(|f| *f < 9_999.0)
        .collect();
    for (name, c) in [("C_m", &controllers.c_m), ("C_mp", &controllers.c_mp)] {
        let l = DiscreteLoop::new(c, &plant);
        panel.series.push(
            Series::new(
                format!("{name} model"),
                model_f
                    .iter()
                    .map(|&f| (f, -20.0 * (1.0 + l.response(f)).norm().log10()))
                    .collect(),
            )
            .with_dashes(),
        );
    }
    for (name, f, s) in &outcome.s_broadband {
        panel.series.push(Series::new(
            format!("{name} measured"),
            f.iter()
                .zip(s)
                .map(|(f, s)| (*f, 20.0 * s.norm().log10()))
                .collect(),
        ));
    }
    let fig = Figure::new(
        "Fig. 10a — sensitivity S = e/r, measured and model",
        vec![panel],
        1,
    );
    plot::write_figure(&fig, dir, "fig10a_sensitivity_measured").map_err(err)?;
    figures.push(("fig10a_sensitivity_measured", "Fig. 10a: sensitivity measured with a multisine (C_m, C_mp) against the model of the sampled loop."));
    if let Some(identified) = &outcome.identification {
        write_identification_figure(&identified.report, settings, dir)?;
        figures.push((
            "fig4_identification",
            "Fig. 4: the identification with C_60: T̂_rz and P̂ measured at every line of every pass (points, with the ±2σ band of P̂), the configured model and the fitted one.",
        ));
    }
    // Fig. 9 and the model figures.
    plot::figures::write_design_figures(settings, dir).map_err(err)?;
    figures.push((
        "fig9_controllers",
        "Fig. 9: the controllers C_m and C_mp (model).",
    ));

    let mut md = String::new();
    let _ = writeln!(md, "# nanotrack — the paper's experiment, measured\n");
    let _ = writeln!(md, "{extra}\n");
    let _ = writeln!(
        md,
        "| quantity | paper | measured | tolerance | ok |\n|---|---|---|---|---|"
    );
    for row in &outcome.results.rows {
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {} | {} |",
            row.quantity,
            row.paper,
            row.measured,
            row.tolerance,
            if row.ok { "yes" } else { "**no**" }
        );
    }
    let _ = writeln!(
        md,
        "\nTelemetry samples lost: {}.\n",
        outcome.results.lost_samples
    );
    let _ = writeln!(
        md,
        "|S| at 100 / 150 Hz (measured, robot servo off): C_m {:.2} / {:.2} dB, C_mp {:.2} / {:.2} dB.\n",
        outcome.results.sensitivity_db[0][0],
        outcome.results.sensitivity_db[0][1],
        outcome.results.sensitivity_db[1][0],
        outcome.results.sensitivity_db[1][1]
    );
    for (stem, caption) in figures {
        let _ = writeln!(md, "![{caption}]({stem}.png)\n\n{caption}\n");
    }
    let path = dir.join("report.md");
    recfile::files::write_atomically(&path, md)
        .map_err(|e| ExperimentError::Report(format!("{}: {e}", path.display())))?;
    Ok(path)
}

/// Fig. 4 of an identification (`plot::identification::figure_4`): T̂_rz and P̂ at every
/// measured line of every pass as points, P̂'s ±2σ band, the configured model (the sampled
/// ZOH plant) and the fitted one. Written as `fig4_identification` (SVG and PNG) into
/// `dir`; returns the files.
pub fn write_identification_figure(
    report: &ident::IdentReport,
    settings: &Settings,
    dir: &Path,
) -> Result<Vec<PathBuf>, ExperimentError> {
    let err = |e: plot::PlotError| ExperimentError::Report(e.to_string());
    let figure = plot::identification::figure_4(settings, report).map_err(err)?;
    plot::write_figure(&figure, dir, "fig4_identification").map_err(err)
}
