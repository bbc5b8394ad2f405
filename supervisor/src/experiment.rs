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

use crate::{Refusal, Request, Supervisor};
use analyzer::frf;
use analyzer::plot::{self, Figure, Panel, Scale, Series};
use analyzer::spectra::{WelchConfig, Window, welch};
use bus::{BusSubscriber, ExcitationKind, ExcitationSettings, Mode, TelemetryBatch};
use control::analysis::DiscreteLoop;
use control::{Complex64, Settings};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Sample rate the experiment assumes (checked against the config).
const FS_HZ: f64 = 20_000.0;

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
#[derive(Debug)]
pub enum ExperimentError {
    /// A request was refused or not answered.
    Refused(&'static str, Refusal),
    /// The telemetry stopped or could not be read.
    Telemetry(String),
    /// An estimate could not be computed.
    Analysis(String),
    /// Writing the report failed.
    Report(String),
}

impl std::fmt::Display for ExperimentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Refused(step, r) => write!(f, "{step}: {}", r.message),
            Self::Telemetry(m) => write!(f, "telemetry: {m}"),
            Self::Analysis(m) => write!(f, "analysis: {m}"),
            Self::Report(m) => write!(f, "report: {m}"),
        }
    }
}

impl std::error::Error for ExperimentError {}

/// A stretch of telemetry.
#[derive(Clone, Debug, Default)]
pub struct Record {
    /// First sample number.
    pub first_seq: u64,
    /// Measured distance y (µm).
    pub measurement: Vec<f64>,
    /// Excitation r (µm).
    pub excitation: Vec<f64>,
    /// Command (A).
    pub command: Vec<f64>,
    /// Samples lost inside the stretch.
    pub lost: u64,
    /// The mode of the first sample, and the first sample (seq, mode) that
    /// ran in another one (a trip to the safe state, say).
    pub mode: u32,
    /// See [`Record::mode`].
    pub left_mode: Option<(u64, u32)>,
}

impl Record {
    /// rms of y in nm: the tracking error (the setpoint is 0).
    pub fn rms_nm(&self) -> f64 {
        let n = self.measurement.len().max(1) as f64;
        (self.measurement.iter().map(|y| y * y).sum::<f64>() / n).sqrt() * 1e3
    }

    /// e = r − y.
    pub fn error(&self) -> Vec<f64> {
        self.excitation
            .iter()
            .zip(&self.measurement)
            .map(|(r, y)| r - y)
            .collect()
    }
}

/// Reads telemetry as it streams.
#[derive(Debug)]
pub struct Capture {
    subscriber: BusSubscriber<TelemetryBatch>,
    /// Samples lost over the whole experiment.
    pub lost_total: u64,
}

impl Capture {
    /// Subscribes through the supervisor's node.
    pub fn new(sup: &Supervisor) -> Result<Self, ExperimentError> {
        let subscriber = sup
            .bus()
            .telemetry_subscriber()
            .map_err(|e| ExperimentError::Telemetry(e.to_string()))?;
        Ok(Self {
            subscriber,
            lost_total: 0,
        })
    }

    /// Collects `samples` samples starting at `from_seq` (earlier ones are
    /// skipped). Gives up when no telemetry arrives for 5 s.
    pub fn record(&mut self, from_seq: u64, samples: u64) -> Result<Record, ExperimentError> {
        let mut record = Record {
            first_seq: from_seq,
            ..Record::default()
        };
        let wanted = samples as usize;
        record.measurement.reserve(wanted);
        record.excitation.reserve(wanted);
        record.command.reserve(wanted);
        let mut expected = from_seq;
        let mut last_data = Instant::now();
        while record.measurement.len() < wanted {
            let mut got = false;
            self.subscriber
                .drain(|batch| {
                    got = true;
                    for s in batch.valid() {
                        if s.seq < expected || record.measurement.len() >= wanted {
                            continue;
                        }
                        if s.seq > expected {
                            let gap = s.seq - expected;
                            // Before the first sample a gap only means we
                            // started late; inside the record it is a loss.
                            if !record.measurement.is_empty() {
                                record.lost += gap;
                            }
                        }
                        if record.measurement.is_empty() {
                            record.first_seq = s.seq;
                            record.mode = s.mode;
                        } else if s.mode != record.mode && record.left_mode.is_none() {
                            record.left_mode = Some((s.seq, s.mode));
                        }
                        record.measurement.push(s.measurement_um);
                        record.excitation.push(s.excitation_um);
                        record.command.push(s.command_a);
                        expected = s.seq + 1;
                    }
                })
                .map_err(|e| ExperimentError::Telemetry(format!("{e:?}")))?;
            if got {
                last_data = Instant::now();
            } else if last_data.elapsed() > Duration::from_secs(5) {
                return Err(ExperimentError::Telemetry(format!(
                    "no telemetry for 5 s (have {} of {wanted} samples from {from_seq}); is rt-loop running?",
                    record.measurement.len()
                )));
            } else {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        self.lost_total += record.lost;
        Ok(record)
    }

    /// Like [`Capture::record`], taken again once if samples were lost.
    pub fn record_contiguous(
        &mut self,
        from_seq: u64,
        samples: u64,
    ) -> Result<Record, ExperimentError> {
        let first = self.record(from_seq, samples)?;
        if first.lost == 0 {
            return Ok(first);
        }
        let next = first.first_seq + first.measurement.len() as u64 + first.lost;
        self.record(next, samples)
    }
}

/// Fails when a record did not run entirely in `mode`.
fn expect_mode(record: &Record, mode: Mode, step: &str) -> Result<(), ExperimentError> {
    let name = |m: u32| {
        Mode::try_from(m).map_or_else(
            |_| format!("mode {m}"),
            |m| crate::request::mode_name(m).to_owned(),
        )
    };
    if record.mode != u32::from(mode) {
        return Err(ExperimentError::Analysis(format!(
            "{step}: the loop ran in {} instead of {}",
            name(record.mode),
            name(u32::from(mode))
        )));
    }
    if let Some((seq, other)) = record.left_mode {
        return Err(ExperimentError::Analysis(format!(
            "{step}: the loop left {} for {} at sample {seq} (see rt-loop's log)",
            name(record.mode),
            name(other)
        )));
    }
    Ok(())
}

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// What.
    pub quantity: String,
    /// The paper's figure (text).
    pub paper: String,
    /// Measured here.
    pub measured: f64,
    /// The acceptance rule (text).
    pub tolerance: String,
    /// Within it.
    pub ok: bool,
}

/// The experiment's results (the JSON of `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct PaperResults {
    /// C_30, robot servo off (nm rms); paper 58.
    pub c30_off_nm: f64,
    /// C_30, robot servo on (nm rms); paper 83.
    pub c30_on_nm: f64,
    /// C_m, servo on (nm rms); paper 28.
    pub cm_nm: f64,
    /// C_mp, servo on (nm rms); paper 15.
    pub cmp_nm: f64,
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
    /// Every figure within tolerance.
    pub all_ok: bool,
    /// The table.
    pub rows: Vec<Row>,
}

fn within(measured: f64, paper: f64, fraction: f64) -> bool {
    (measured - paper).abs() <= fraction * paper
}

/// Requests, naming the step on refusal.
fn ask(sup: &mut Supervisor, step: &'static str, request: Request) -> Result<u64, ExperimentError> {
    sup.request(request)
        .map(|ack| ack.effective_seq)
        .map_err(|r| ExperimentError::Refused(step, r))
}

fn ask_when_settled(
    sup: &mut Supervisor,
    step: &'static str,
    request: Request,
) -> Result<u64, ExperimentError> {
    sup.request_when_settled(request, Duration::from_secs(10))
        .map(|ack| ack.effective_seq)
        .map_err(|r| ExperimentError::Refused(step, r))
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

/// Sensitivity records: (lines, measured S at them).
struct SensitivityRun {
    s: Vec<Complex64>,
}

fn measure_sensitivity(
    sup: &mut Supervisor,
    capture: &mut Capture,
    durations: &Durations,
    mode: Mode,
    excitation: ExcitationSettings,
    lines_hz: &[f64],
) -> Result<SensitivityRun, ExperimentError> {
    let request = Request::mode(mode).with_excitation(excitation);
    let effective = ask(sup, "sensitivity", request)?;
    let record = capture.record_contiguous(effective + durations.settle, durations.sensitivity)?;
    expect_mode(&record, mode, "sensitivity")?;
    let h = periodic_h1(&record.excitation, &record.error(), 20_000)?;
    let points = h.at_frequencies(lines_hz);
    Ok(SensitivityRun {
        s: points.iter().map(|p| p.h).collect(),
    })
}

/// The identification's lines: frequencies, T_rz, P̂ and the model P.
type Identification = (Vec<f64>, Vec<Complex64>, Vec<Complex64>, Vec<Complex64>);

/// The results and the records behind the figures.
#[derive(Debug)]
pub struct Outcome {
    /// The table.
    pub results: PaperResults,
    records: Vec<(String, Record)>,
    s_broadband: Vec<(String, Vec<f64>, Vec<Complex64>)>,
    identification: Option<Identification>,
}

/// Runs the paper's sequence. `log` receives progress lines.
pub fn run(
    sup: &mut Supervisor,
    settings: &Settings,
    durations: &Durations,
    log: &mut dyn FnMut(&str),
) -> Result<Outcome, ExperimentError> {
    if (settings.sampling.fs_hz - FS_HZ).abs() > 1e-9 {
        return Err(ExperimentError::Analysis(format!(
            "the experiment is laid out for {FS_HZ} Hz, the config says {} Hz",
            settings.sampling.fs_hz
        )));
    }
    let mut capture = Capture::new(sup)?;
    let mut records = Vec::new();
    let status = sup.wait_for_heartbeats(Duration::from_secs(5));
    if !status.rt_loop.alive() || !status.plant_sim.alive() {
        return Err(ExperimentError::Telemetry(
            "rt-loop and the I/O process must both be running".into(),
        ));
    }

    // 1. Vibration analysis with C_30 (Sec. III-C).
    log("vibration analysis: C_30, robot servo off");
    let _ = ask(sup, "servo off", Request::robot_servo(false))?;
    let mut effective = ask(sup, "analyze", Request::mode(Mode::Analyze))?;
    let c30_off = capture.record(effective + durations.settle, durations.record)?;
    expect_mode(&c30_off, Mode::Analyze, "C_30, servo off")?;
    log(&format!("  {:.1} nm rms", c30_off.rms_nm()));
    log("vibration analysis: C_30, robot servo on");
    effective = ask(sup, "servo on", Request::robot_servo(true))?;
    let c30_on = capture.record(effective + durations.settle, durations.record)?;
    expect_mode(&c30_on, Mode::Analyze, "C_30, servo on")?;
    log(&format!("  {:.1} nm rms", c30_on.rms_nm()));

    // 2. Tracking with C_m and C_mp, servo on (Sec. V-B).
    log("tracking: C_m, robot servo on");
    effective = ask_when_settled(sup, "track", Request::mode(Mode::Track))?;
    let cm = capture.record(effective + durations.settle, durations.record)?;
    expect_mode(&cm, Mode::Track, "C_m")?;
    log(&format!("  {:.1} nm rms", cm.rms_nm()));
    log("tracking: C_mp (peak filters on), robot servo on");
    effective = ask(sup, "peaks on", Request::peak_filters(true))?;
    let cmp = capture.record(effective + durations.settle, durations.record)?;
    expect_mode(&cmp, Mode::TrackPeaks, "C_mp")?;
    log(&format!("  {:.1} nm rms", cmp.rms_nm()));

    // 3. Sensitivity (Fig. 10a), robot servo off.
    log("sensitivity: C_m against C_mp at 100 and 150 Hz (robot servo off)");
    let _ = ask(sup, "servo off", Request::robot_servo(false))?;
    let two_lines = multisine(ExcitationKind::Multisine, 0.05, (100.0, 150.0), 2, 11);
    let lines = [100.0, 150.0];
    let s_m = measure_sensitivity(sup, &mut capture, durations, Mode::Track, two_lines, &lines)?;
    let s_mp = measure_sensitivity(
        sup,
        &mut capture,
        durations,
        Mode::TrackPeaks,
        two_lines,
        &lines,
    )?;
    let db = |s: Complex64| 20.0 * s.norm().log10();
    let sensitivity_db = [[db(s_m.s[0]), db(s_m.s[1])], [db(s_mp.s[0]), db(s_mp.s[1])]];
    log(&format!(
        "  |S| C_m {:.1} / {:.1} dB, C_mp {:.1} / {:.1} dB",
        sensitivity_db[0][0], sensitivity_db[0][1], sensitivity_db[1][0], sensitivity_db[1][1]
    ));
    log("sensitivity: broadband multisine for Fig. 10a");
    let broadband = multisine(ExcitationKind::Multisine, 0.004, (10.0, 3000.0), 30, 12);
    let mut s_broadband: Vec<(String, Vec<f64>, Vec<Complex64>)> = Vec::new();
    for (name, mode) in [("C_m", Mode::Track), ("C_mp", Mode::TrackPeaks)] {
        let request = Request::mode(mode).with_excitation(broadband);
        let effective = ask(sup, "broadband sensitivity", request)?;
        let record =
            capture.record_contiguous(effective + durations.settle, durations.sensitivity)?;
        expect_mode(&record, mode, "broadband sensitivity")?;
        let h = periodic_h1(&record.excitation, &record.error(), 20_000)?;
        let bins = h.excited_bins(1e-6);
        let points = h.at_bins(&bins);
        s_broadband.push((
            name.to_owned(),
            points.iter().map(|p| p.f_hz).collect(),
            points.iter().map(|p| p.h).collect(),
        ));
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

    // 4. Closed-loop identification with C_60 (Sec. III-B, Fig. 4).
    log("identification: C_60 with a multisine, 200 Hz .. 5 kHz");
    // Leave the excitation in tracking first, then hand over to C_30.
    let quiet = ask(sup, "track", Request::mode(Mode::Track))?;
    let _ = capture.record(quiet + durations.settle / 4, 1)?;
    let analyzing = ask(sup, "analyze", Request::mode(Mode::Analyze))?;
    // C_30 settles for `settle` samples before the excitation starts: the
    // guard's settled check reads a 10 Hz heartbeat, which in lockstep is
    // thousands of samples old, and the multisine on top of the transfer
    // transient can leave the sensor range.
    let _ = capture.record(analyzing + durations.settle, 1)?;
    let record_s = durations.identification as f64 / FS_HZ;
    let scale = 60.0 / record_s.sqrt();
    let id_excitation = multisine(
        ExcitationKind::IdentificationMultisine,
        scale,
        (200.0, 5000.0),
        24,
        7,
    );
    effective = ask_when_settled(
        sup,
        "identify",
        Request::mode(Mode::Identify).with_excitation(id_excitation),
    )?;
    let id = capture.record_contiguous(effective + durations.settle, durations.identification)?;
    expect_mode(&id, Mode::Identify, "identification")?;
    let h = periodic_h1(&id.excitation, &id.measurement, 4_000)?;
    let points = h.at_bins(&h.excited_bins(1e-6));
    let controllers = settings
        .discrete_controllers()
        .map_err(|e| ExperimentError::Analysis(e.to_string()))?;
    let plant = settings.plant();
    let sampled = DiscreteLoop::new(&controllers.c_60, &plant);
    let mut fit_db = 0.0f64;
    let mut fit_deg = 0.0f64;
    let (mut f_id, mut t_id, mut p_hat, mut p_model) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for p in &points {
        let estimate = frf::remove_delay(
            frf::plant_from_t(p.h, controllers.c_60.response(p.f_hz)),
            p.f_hz,
            FS_HZ,
            1.0,
        );
        let model = sampled.plant_response(p.f_hz);
        if (200.0..=5000.0).contains(&p.f_hz) {
            let (d_db, d_deg) = frf::deviation(estimate, model);
            fit_db = fit_db.max(d_db.abs());
            fit_deg = fit_deg.max(d_deg.abs());
        }
        f_id.push(p.f_hz);
        t_id.push(p.h);
        p_hat.push(estimate);
        p_model.push(model);
    }
    log(&format!(
        "  P̂ within {fit_db:.2} dB and {fit_deg:.2}° of the model (200 Hz .. 5 kHz, {} lines)",
        points.len()
    ));
    let _ = ask(sup, "analyze", Request::mode(Mode::Analyze))?;

    let s_drop_100_db = sensitivity_db[0][0] - sensitivity_db[1][0];
    let s_drop_150_db = sensitivity_db[0][1] - sensitivity_db[1][1];
    let mut rows = vec![
        Row {
            quantity: "C_30, robot servo off (nm rms)".into(),
            paper: "58".into(),
            measured: c30_off.rms_nm(),
            tolerance: "±10 %".into(),
            ok: within(c30_off.rms_nm(), 58.0, 0.1),
        },
        Row {
            quantity: "C_30, robot servo on (nm rms)".into(),
            paper: "83".into(),
            measured: c30_on.rms_nm(),
            tolerance: "±10 %".into(),
            ok: within(c30_on.rms_nm(), 83.0, 0.1),
        },
        Row {
            quantity: "C_m, robot servo on (nm rms)".into(),
            paper: "28".into(),
            measured: cm.rms_nm(),
            tolerance: "±10 %".into(),
            ok: within(cm.rms_nm(), 28.0, 0.1),
        },
        Row {
            quantity: "C_mp, robot servo on (nm rms)".into(),
            paper: "15".into(),
            measured: cmp.rms_nm(),
            tolerance: "±10 %".into(),
            ok: within(cmp.rms_nm(), 15.0, 0.1),
        },
        Row {
            quantity: "|S| C_m − C_mp at 100 Hz (dB)".into(),
            paper: "≈ 20".into(),
            measured: s_drop_100_db,
            tolerance: "≥ 18 dB".into(),
            ok: s_drop_100_db >= 18.0,
        },
        Row {
            quantity: "|S| C_m − C_mp at 150 Hz (dB)".into(),
            paper: "≈ 20".into(),
            measured: s_drop_150_db,
            tolerance: "≥ 18 dB".into(),
            ok: s_drop_150_db >= 18.0,
        },
        Row {
            quantity: "P̂ vs model, 200 Hz–5 kHz, max |dB|".into(),
            paper: "fit (Fig. 4)".into(),
            measured: fit_db,
            tolerance: "≤ 1 dB".into(),
            ok: fit_db <= 1.0,
        },
        Row {
            quantity: "P̂ vs model, 200 Hz–5 kHz, max |deg|".into(),
            paper: "fit (Fig. 4)".into(),
            measured: fit_deg,
            tolerance: "≤ 5°".into(),
            ok: fit_deg <= 5.0,
        },
    ];
    if let Some(f) = s_unity_cm_hz {
        rows.push(Row {
            quantity: "|S| = 0 dB crossing, C_m (Hz)".into(),
            paper: "180".into(),
            measured: f,
            tolerance: "report".into(),
            ok: true,
        });
    }
    let design =
        control::analysis::analyse(&settings.controller_designs().c_m, &controllers.c_m, &plant);
    if let Some(fc) = design.discrete.crossover_hz {
        rows.push(Row {
            quantity: "crossover of C_m (model, Hz)".into(),
            paper: "270 (design)".into(),
            measured: fc,
            tolerance: "report".into(),
            ok: true,
        });
    }
    let all_ok = rows.iter().all(|r| r.ok);
    records.push(("C_30, servo off".to_owned(), c30_off));
    records.push(("C_30, servo on".to_owned(), c30_on));
    records.push(("C_m".to_owned(), cm));
    records.push(("C_mp".to_owned(), cmp));
    let results = PaperResults {
        c30_off_nm: records[0].1.rms_nm(),
        c30_on_nm: records[1].1.rms_nm(),
        cm_nm: records[2].1.rms_nm(),
        cmp_nm: records[3].1.rms_nm(),
        s_drop_100_db,
        s_drop_150_db,
        plant_fit_max_db: fit_db,
        plant_fit_max_deg: fit_deg,
        s_unity_cm_hz,
        sensitivity_db,
        lost_samples: capture.lost_total,
        all_ok,
        rows,
    };
    Ok(Outcome {
        results,
        records,
        s_broadband,
        identification: Some((f_id, t_id, p_hat, p_model)),
    })
}

/// The table as text.
pub fn render_table(results: &PaperResults) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:<40} {:>14} {:>10} {:>10} {:>4}",
        "quantity", "paper", "measured", "tolerance", "ok"
    );
    for r in &results.rows {
        let _ = writeln!(
            out,
            "{:<40} {:>14} {:>10.2} {:>10} {:>4}",
            r.quantity,
            r.paper,
            r.measured,
            r.tolerance,
            if r.ok { "yes" } else { "NO" }
        );
    }
    let _ = writeln!(out, "telemetry samples lost: {}", results.lost_samples);
    out
}

fn psd_of(record: &Record) -> Result<analyzer::spectra::Psd, ExperimentError> {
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
    if let Some((f, t, p_hat, _)) = &outcome.identification {
        // The model on a dense grid (its phase unwraps cleanly); the
        // measured lines are drawn as markers-like segments, their phase
        // unwrapped onto the model's branch at each line.
        let sampled = DiscreteLoop::new(&controllers.c_60, &plant);
        let dense: Vec<f64> = (0..2000)
            .map(|i| 200.0 * 25f64.powf(f64::from(i) / 1999.0))
            .collect();
        let t_model: Vec<Complex64> = dense
            .iter()
            .map(|&x| {
                let l = sampled.response(x);
                l / (1.0 + l)
            })
            .collect();
        let p_dense: Vec<Complex64> = dense.iter().map(|&x| sampled.plant_response(x)).collect();
        let mut fig = plot::bode_figure(
            "Fig. 4 — closed-loop identification with C_60 (lines measured, curves model)",
            &dense,
            &[
                ("T_rz model".to_owned(), t_model),
                ("P model (ZOH)".to_owned(), p_dense),
            ],
        );
        let model_phase = |points: &Series, x: f64| {
            points
                .points
                .iter()
                .min_by(|a, b| (a.0 - x).abs().total_cmp(&(b.0 - x).abs()))
                .map_or(0.0, |p| p.1)
        };
        for (name, values, model_index) in [
            ("T_rz measured", t, 0usize),
            ("P̂ = T/(C(1−T)) measured", p_hat, 1),
        ] {
            let magnitude: Vec<(f64, f64)> = f
                .iter()
                .zip(values)
                .map(|(x, h)| (*x, 20.0 * h.norm().log10()))
                .collect();
            let branch = fig.panels[1].series[model_index].clone();
            let phase: Vec<(f64, f64)> = f
                .iter()
                .zip(values)
                .map(|(x, h)| {
                    let reference = model_phase(&branch, *x);
                    let mut deg = h.arg().to_degrees();
                    while deg - reference > 180.0 {
                        deg -= 360.0;
                    }
                    while deg - reference < -180.0 {
                        deg += 360.0;
                    }
                    (*x, deg)
                })
                .collect();
            fig.panels[0]
                .series
                .push(Series::new(name, magnitude).with_dashes());
            fig.panels[1]
                .series
                .push(Series::new("", phase).with_dashes());
        }
        plot::write_figure(&fig, dir, "fig4_identification").map_err(err)?;
        figures.push((
            "fig4_identification",
            "Fig. 4: T_rz measured at the multisine's lines, the plant estimate P̂ and the model.",
        ));
    }
    // Fig. 9 and the model figures.
    analyzer::figures::write_design_figures(settings, dir).map_err(err)?;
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
    std::fs::write(&path, md)
        .map_err(|e| ExperimentError::Report(format!("{}: {e}", path.display())))?;
    Ok(path)
}
