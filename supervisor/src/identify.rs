//! The identification that resolves the plant's modes (issue 15) on the running set:
//! `supervisor experiment identify`, and step 4 of `supervisor experiment paper`.
//!
//! The passes are planned by [`ident::Identification`] (a log-spaced first pass, then passes
//! with lines concentrated around every peak and dip the preliminary fit found, until each
//! mode's half-power width holds several lines or the 60 s sample-time budget is spent).
//! Each plan travels to rt-loop as an explicit line table in the mode request
//! ([`bus::LineTable`], `ExcitationKind::Lines`: bins, amplitudes, phases), so the loop plays
//! exactly the multisine that was planned (`Multisine::from_lines`), bounded again by rt-loop
//! against the current limit. The loop runs C_60 in identify mode; each pass's record (from
//! the end of its settling, whole periods, no sample lost) gives T̂ and P̂ with their
//! uncertainty at every line; the model of eq. (1)-(2) is fitted to every line by weighted
//! least squares from a start found in the data, and notches are proposed from the fitted
//! modes by the rule of Sec. IV-A / Table II. Nothing is switched in: the loop is left in
//! analyze.

use crate::capture::Record;
use crate::experiment::{ExperimentError, Row, Runner, TripReport, expect_mode};
use crate::{Request, Supervisor};
use bus::{ExcitationLine, ExcitationSettings, LineTable, Mode};
use control::Settings;
use ident::plan::LinePlan;
use ident::{IdentConfig, IdentReport, IdentSummary, Identification};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// The line table of a plan, as the mode request carries it.
pub fn line_table(plan: &LinePlan) -> Result<LineTable, ExperimentError> {
    let too_large = |what: &str| {
        ExperimentError::Analysis(format!(
            "identification pass {}: the {what} does not fit the line table",
            plan.pass
        ))
    };
    let lines = plan
        .bins
        .iter()
        .zip(&plan.amplitudes_um)
        .zip(&plan.phases_rad)
        .map(|((&bin, &amplitude_um), &phase_rad)| {
            Ok(ExcitationLine {
                bin: u32::try_from(bin).map_err(|_| too_large("bin"))?,
                _reserved: 0,
                amplitude_um,
                phase_rad,
            })
        })
        .collect::<Result<Vec<_>, ExperimentError>>()?;
    let period = u32::try_from(plan.period).map_err(|_| too_large("period"))?;
    LineTable::new(period, &lines).map_err(|e| {
        ExperimentError::Analysis(format!(
            "identification pass {}: {} lines on a {}-sample period: {e}",
            plan.pass,
            lines.len(),
            plan.period
        ))
    })
}

/// One pass as planned and as measured.
#[derive(Debug)]
pub struct MeasuredPass {
    /// The plan rt-loop played.
    pub plan: LinePlan,
    /// Its record from the end of the settling on (identify mode, no sample lost).
    pub record: Record,
}

/// What the identification measured and concluded.
#[derive(Debug)]
pub struct Identified {
    /// Every pass, every line, the fit.
    pub report: IdentReport,
    /// The fitted table beside the configured one, the notch proposal, the JSON keys.
    pub summary: IdentSummary,
    /// The passes with their records (for the report's files).
    pub passes: Vec<MeasuredPass>,
}

/// Brings the loop to identify with `excitation`: from tracking through a quiet track and
/// analyze (C_30 settles before the excitation starts: the settled check reads a 10 Hz
/// heartbeat, which in lockstep is thousands of samples old, and the multisine on top of the
/// transfer transient can leave the sensor range); from identify directly (the plan's
/// settling periods cover the switch). Returns the first sample with the excitation.
fn enter_identify(
    run: &mut Runner<'_>,
    excitation: ExcitationSettings,
) -> Result<u64, ExperimentError> {
    let settle = run.durations.settle;
    let mode = run.sup.status().mode();
    if mode != Some(Mode::Identify) {
        if matches!(mode, Some(Mode::Track | Mode::TrackPeaks)) {
            let quiet = run.ask("track", Request::mode(Mode::Track))?;
            run.record(quiet + settle / 4, 1)?;
        }
        let analyzing = run.ask("analyze", Request::mode(Mode::Analyze))?;
        run.record(analyzing + settle, 1)?;
    }
    run.ask_when_settled(
        "identify",
        Request::mode(Mode::Identify).with_excitation(excitation),
    )
}

/// Runs every pass the identification plans and fits the model; leaves the loop in analyze.
/// A trip during a pass is reported, the loop re-armed to analyze and the pass repeated
/// ([`Runner::phase`]).
pub(crate) fn measure(
    run: &mut Runner<'_>,
    settings: &Settings,
    config: &IdentConfig,
) -> Result<Identified, ExperimentError> {
    let ident_err = |e: ident::IdentError| ExperimentError::Analysis(e.to_string());
    let mut identification = Identification::new(settings, config.clone()).map_err(ident_err)?;
    let mut passes = Vec::new();
    while let Some(plan) = identification.next_plan().map_err(ident_err)? {
        let excitation = ExcitationSettings::from_table(line_table(&plan)?);
        (run.log)(&format!(
            "identification pass {}: {} lines, {:.0}..{:.0} Hz, {} Hz bins, {:.1} s ({} periods settling, {} recorded)",
            plan.pass,
            plan.bins.len(),
            plan.frequencies_hz().first().copied().unwrap_or(0.0),
            plan.frequencies_hz().last().copied().unwrap_or(0.0),
            plan.bin_hz(),
            plan.duration_s(),
            plan.settle_periods,
            plan.record_periods
        ));
        let (settle, samples) = (plan.settle_samples() as u64, plan.record_samples() as u64);
        let step = format!("identification pass {}", plan.pass);
        let record = run.phase(&step, Mode::Analyze, |run| {
            let effective = enter_identify(run, excitation)?;
            let record = run.record_contiguous(effective + settle, samples)?;
            expect_mode(&record, Mode::Identify, &step)?;
            if record.lost > 0 {
                return Err(ExperimentError::Telemetry(format!(
                    "{step}: {} telemetry samples lost twice in a row; the estimate needs whole periods",
                    record.lost
                )));
            }
            Ok(record)
        })?;
        identification
            .add_record(&plan, &record.excitation, &record.measurement)
            .map_err(ident_err)?;
        passes.push(MeasuredPass { plan, record });
    }
    run.ask("analyze", Request::mode(Mode::Analyze))?;
    let report = identification.finish().map_err(ident_err)?;
    let summary = IdentSummary::new(settings, &report, &config.notch_rule).map_err(ident_err)?;
    (run.log)(&format!(
        "  {} lines ({} of poor coherence), {:.1} s of sample time; fitted model within {:.2} dB and {:.2}° of P̂ (last pass, {:.0} Hz .. {:.0} Hz)",
        summary.lines,
        summary.poor_coherence_lines,
        summary.sample_time_s,
        summary.fit_max_db,
        summary.fit_max_deg,
        summary.band_hz[0],
        summary.band_hz[1]
    ));
    Ok(Identified {
        report,
        summary,
        passes,
    })
}

/// The issue's targets for a fitted mode (against the configured one): frequency within
/// 1 %, damping within 25 %; the delay within 10 %; the fitted model within 1 dB / 5° of
/// the measured P̂ over the band.
pub const FREQ_TOLERANCE: f64 = 0.01;
/// See [`FREQ_TOLERANCE`].
pub const ZETA_TOLERANCE: f64 = 0.25;
/// See [`FREQ_TOLERANCE`].
pub const DELAY_TOLERANCE: f64 = 0.10;
/// See [`FREQ_TOLERANCE`].
pub const FIT_MAX_DB: f64 = 1.0;
/// See [`FREQ_TOLERANCE`].
pub const FIT_MAX_DEG: f64 = 5.0;

/// The table rows of an identification: each fitted mode's frequency and damping against
/// the configured plant (Table I on the paper's settings), the delay, and the fitted model
/// against the measured P̂; a configured mode that no fitted mode matches is a failed row.
pub fn rows(summary: &IdentSummary) -> Vec<Row> {
    let table = &summary.table;
    let mut rows = Vec::new();
    for mode in &table.modes {
        let Some(configured) = mode.configured else {
            rows.push(Row::plain(
                &format!("extra fitted mode ({:?}) (Hz)", mode.kind),
                "none",
                mode.freq_hz.value,
                "none configured",
                false,
            ));
            continue;
        };
        let name = format!("{:?} {:.0} Hz", mode.kind, configured.freq_hz.abs());
        let f_err = mode.freq_error_rel.unwrap_or(f64::INFINITY);
        let z_err = mode.zeta_error_rel.unwrap_or(f64::INFINITY);
        rows.push(Row::plain(
            &format!("{name}: fitted frequency (Hz)"),
            &format!("{:.0}", configured.freq_hz.abs()),
            mode.freq_hz.value,
            "±1 %",
            f_err.abs() <= FREQ_TOLERANCE,
        ));
        rows.push(Row::plain(
            &format!("{name}: fitted damping ζ"),
            &format!("{}", configured.zeta),
            mode.zeta.value,
            "±25 %",
            z_err.abs() <= ZETA_TOLERANCE,
        ));
    }
    for missing in &table.unmatched_configured {
        rows.push(Row::plain(
            &format!(
                "mode at {:.0} Hz: not found by the fit",
                missing.freq_hz.abs()
            ),
            &format!("{:.0}", missing.freq_hz.abs()),
            f64::NAN,
            "found",
            false,
        ));
    }
    let delay = &table.delay_s;
    rows.push(Row::plain(
        "fitted delay τ (µs)",
        &format!("{:.1}", delay.configured * 1e6),
        delay.fitted.value * 1e6,
        "±10 %",
        delay.error_rel.abs() <= DELAY_TOLERANCE,
    ));
    rows.push(Row::plain(
        "fitted model vs P̂, 200 Hz–5 kHz, max |dB|",
        "fit",
        summary.fit_max_db,
        "≤ 1 dB",
        summary.fit_max_db <= FIT_MAX_DB,
    ));
    rows.push(Row::plain(
        "fitted model vs P̂, 200 Hz–5 kHz, max |deg|",
        "fit",
        summary.fit_max_deg,
        "≤ 5°",
        summary.fit_max_deg <= FIT_MAX_DEG,
    ));
    rows
}

/// `identify.json`: the summary's keys (`fitted_modes`, `fitted_delay_s`, `fit_max_db`,
/// `fit_max_deg`, `lines`, `proposed_notches`, the fitted table, the notch proposal, the
/// `[plant]` fragment) at the top level, and the run's own figures beside them.
#[derive(Debug, Serialize)]
pub struct IdentifyResults {
    /// The identification's summary.
    #[serde(flatten)]
    pub summary: IdentSummary,
    /// The passes as planned (bins, amplitudes, phases, periods).
    pub passes: Vec<LinePlan>,
    /// The table rows.
    pub rows: Vec<Row>,
    /// Every row within its target.
    pub all_ok: bool,
    /// Samples lost in the telemetry over the run.
    pub lost_samples: u64,
    /// The set ran in lockstep.
    pub lockstep: bool,
    /// Every trip, in order; each interrupted pass was repeated after re-arming.
    pub trips: Vec<TripReport>,
}

/// The outcome of `supervisor experiment identify`.
#[derive(Debug)]
pub struct IdentifyOutcome {
    /// The JSON.
    pub results: IdentifyResults,
    /// What was measured.
    pub identified: Identified,
}

/// `supervisor experiment identify`: only the identification with C_60 and the fit. Every
/// exit leaves the loop in a safe mode, as the paper's experiment does
/// ([`crate::experiment::leave_safe`]).
pub fn run(
    sup: &mut Supervisor,
    settings: &Settings,
    config: &IdentConfig,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
) -> Result<IdentifyOutcome, ExperimentError> {
    crate::experiment::run_with_default_durations(sup, settings, stop, log, |run| {
        let identified = measure(run, settings, config)?;
        let rows = rows(&identified.summary);
        let all_ok = rows.iter().all(|r| r.ok);
        let lockstep = identified.passes.iter().any(|p| p.record.lockstep);
        Ok(IdentifyOutcome {
            results: IdentifyResults {
                summary: identified.summary.clone(),
                passes: identified.passes.iter().map(|p| p.plan.clone()).collect(),
                rows,
                all_ok,
                lost_samples: run.capture.lost_total,
                lockstep,
                trips: std::mem::take(&mut run.trips),
            },
            identified,
        })
    })
}

/// The table of an identification: the rows, then the fitted table beside the configured
/// one with the 95 % intervals and the notch proposal.
pub fn render(results: &IdentifyResults) -> String {
    let mut out = crate::experiment::render_rows(&results.rows);
    out.push('\n');
    out.push_str(&results.summary.table_text());
    out
}

/// Writes the report of an identification into `dir`: `identify.md`, `plant.toml` (the
/// fitted `[plant]` fragment), one recording per pass (`identify-pass-K.npy`, the samples
/// the estimate used: `analyzer identify --input` reads them back) and Fig. 4.
pub fn write_report(
    identified: &Identified,
    results_text: &str,
    settings: &Settings,
    dir: &Path,
) -> Result<Vec<PathBuf>, ExperimentError> {
    let report_err = |what: &Path, e: &dyn std::fmt::Display| {
        ExperimentError::Report(format!("{}: {e}", what.display()))
    };
    std::fs::create_dir_all(dir).map_err(|e| report_err(dir, &e))?;
    let mut written = Vec::new();
    let plant = dir.join("plant.toml");
    recfile::files::write_atomically(&plant, &identified.summary.plant_toml)
        .map_err(|e| report_err(&plant, &e))?;
    written.push(plant);
    for pass in &identified.passes {
        let path = dir.join(format!("identify-pass-{}.npy", pass.plan.pass));
        pass_recording(&pass.record, settings.sampling.fs_hz)
            .write(&path)
            .map_err(|e| report_err(&path, &e))?;
        written.push(path);
    }
    written.extend(crate::experiment::write_identification_figure(
        &identified.report,
        settings,
        dir,
    )?);
    let md = format!(
        "# nanotrack — identification with C_60\n\n```\n{results_text}```\n\n![Fig. 4](fig4_identification.png)\n\nThe fitted plant as a settings fragment: `plant.toml`; each pass's record: `identify-pass-K.npy` (`analyzer identify --input …` reads them).\n"
    );
    let path = dir.join("identify.md");
    recfile::files::write_atomically(&path, md).map_err(|e| report_err(&path, &e))?;
    written.push(path);
    Ok(written)
}

/// A pass's record in the recording layout of `analyzer record` (`recfile::RECORDING`).
/// Every sample ran in identify mode without a gap (the record was refused otherwise), so
/// the mode column is identify's and neither the trip nor the gap bit is set.
fn pass_recording(record: &Record, fs_hz: f64) -> recfile::Recording {
    let n = record.measurement.len();
    let seq: Vec<f64> = record.seq.iter().map(|&s| s as f64).collect();
    let time: Vec<f64> = record.seq.iter().map(|&s| s as f64 / fs_hz).collect();
    let flags = record
        .flags
        .iter()
        .map(|f| {
            let mut bits = 0;
            if f.command().intersects(bus::CommandFlags::SATURATED) {
                bits |= recfile::recording::FLAG_SATURATED;
            }
            if f.sensor().intersects(bus::SensorFlags::OUT_OF_RANGE) {
                bits |= recfile::recording::FLAG_OUT_OF_RANGE;
            }
            f64::from(bits)
        })
        .collect();
    recfile::Recording::from_columns([
        seq,
        time,
        record.measurement.clone(),
        record.command.clone(),
        record.excitation.clone(),
        vec![f64::from(record.mode); n],
        flags,
    ])
    .expect("the record's columns have one value per sample")
}
