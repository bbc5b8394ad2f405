//! Automatic peak filters (issue 22): find the disturbance's lines in the live error under
//! C_m, design the peak filters by the paper's rule (Sec. IV-B to IV-D), gate the candidate
//! on its sampled loop, predict its rms, and switch it in. `supervisor peaks auto` and
//! `supervisor experiment auto-peaks`.
//!
//! The lines are found in d̂ = e / S (S of C_m's sampled loop on the model plant) by
//! `spectra::lines` from [`LOCK_SAMPLES`] of the tracking error (one Hann segment: its 2 Hz
//! bins are refined below the bin width), between [`BAND_HZ`]. `control::auto_peaks`
//! designs and gates the filters and predicts the error from d̂ without its lines plus each
//! line at its own frequency. rt-loop proves the design again (`Settings::build`) before it
//! swaps C_mp, bumplessly; a design either refuses is not switched in and the loop keeps
//! what it has.

use crate::capture::Record;
use crate::experiment::{ExperimentError, Runner, TripReport, expect_mode};
use crate::{Request, Supervisor};
use bus::{Mode, PeakDesign, PeakFilterSpec, PeakZerosKind};
use control::analysis::DiscreteLoop;
use control::auto_peaks::{AutoPeakDesign, AutoPeakRules, DisturbanceSpectrum, LineSpec};
use control::config::PeakSettings;
use control::{PeakZeros, Settings};
use serde::Serialize;
use spectra::lines::{
    DetectedLine, LineDetectConfig, detect_disturbance_lines, disturbance_psd, without_lines,
};
use spectra::{WelchConfig, Window, welch};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Samples of tracking error the lines are found in before the switch (0.5 s at 20 kHz:
/// the issue's `lock_s` ≤ 0.5 s).
pub const LOCK_SAMPLES: u64 = 10_000;

/// The band searched for lines (Hz): the issue's 40 to 300 Hz (up to four lines there are
/// the target). 0.4·f_c (114 Hz for the paper's C_m) would leave out the paper's own
/// 150 Hz line.
pub const BAND_HZ: [f64; 2] = [40.0, 300.0];

/// What was found and designed.
#[derive(Debug, Clone)]
pub struct AutoDesigned {
    /// The lines of d̂, strongest first.
    pub lines: Vec<DetectedLine>,
    /// The design, its gate and its prediction.
    pub design: AutoPeakDesign,
    /// Seconds of data the lines were found in.
    pub lock_s: f64,
    /// Seconds of data d̂'s floor (the prediction's broadband part) was estimated from.
    pub floor_s: f64,
}

/// The disturbance as measured under C_m: its lines (strongest first) and, for the
/// designs, each line as a [`LineSpec`] and d̂ without its lines.
#[derive(Debug, Clone)]
pub struct MeasuredDisturbance {
    /// The lines of d̂.
    pub lines: Vec<DetectedLine>,
    /// The lines as the designs take them (width, and 2σ of the frequency as drift).
    pub specs: Vec<LineSpec>,
    /// d̂ = e/S without its lines.
    pub spectrum: DisturbanceSpectrum,
    /// Seconds of data the lines were found in.
    pub lock_s: f64,
    /// Seconds of data d̂'s floor was estimated from.
    pub floor_s: f64,
}

/// A longer record of the same disturbance than the lock, for d̂'s floor: the tracking
/// error under `controller` (no excitation), robot servo on as in the lock.
///
/// Why: the prediction is dominated by the broadband floor that the sensitivity hump
/// amplifies (200 Hz to 1 kHz), and 0.5 s of it has a bandwidth-time product of about
/// 400: its estimate alone moves the predicted rms by ±4 % (1σ) and by up to -10 % in
/// one lock of thirty (CI saw 13.6 nm predicted against 15.2 measured). The lines must be
/// found in the lock's 0.5 s; the floor need not, and an experiment that has just
/// recorded 10 s of the same disturbance averages them (Welch, the lock's 2 Hz bins).
#[derive(Debug, Clone, Copy)]
pub struct FloorRecord<'a> {
    /// The error record.
    pub record: &'a Record,
    /// The controller it ran under (S = 1/(1 + L) of its sampled loop turns e into d̂).
    pub controller: &'a control::DiscreteController,
}

/// |S|² of `controller`'s sampled loop at `f_hz`. At DC the integrator makes |L| infinite:
/// |S|² is 0 there and d̂ = e/S is not defined; the bin is far below the band searched,
/// so a frequency just above it stands in.
fn sensitivity_sq(
    settings: &Settings,
    controller: &control::DiscreteController,
    f_hz: &[f64],
) -> Vec<f64> {
    let sampled = DiscreteLoop::new(controller, &settings.plant());
    f_hz.iter()
        .map(|&f| (1.0 / (1.0 + sampled.response(f.max(1e-3)))).norm_sqr())
        .collect()
}

/// Welch over the clean runs of `floor` (no stall's transient in a segment), segments of
/// `nperseg`, averaged by their count; `None` when no run holds one segment.
fn floor_psd(
    settings: &Settings,
    floor: FloorRecord<'_>,
    nperseg: usize,
) -> Result<Option<(spectra::Psd, f64)>, ExperimentError> {
    let analysis = |e: String| ExperimentError::Analysis(format!("the disturbance floor: {e}"));
    let fs = settings.sampling.fs_hz;
    let config = WelchConfig::new(fs, nperseg, Window::Hann);
    let settle = crate::experiment::settle_samples(floor.controller, settings);
    let error = floor.record.error();
    let mut combined: Option<spectra::Psd> = None;
    let mut samples = 0usize;
    for run in crate::experiment::clean_runs(floor.record, settle) {
        if run.len() < nperseg {
            continue;
        }
        samples += run.len();
        let psd = welch(&error[run], &config).map_err(|e| analysis(e.to_string()))?;
        combined = Some(match combined {
            None => psd,
            Some(mut acc) => {
                let total = (acc.segments + psd.segments) as f64;
                for (a, p) in acc.psd.iter_mut().zip(&psd.psd) {
                    *a = (*a * acc.segments as f64 + p * psd.segments as f64) / total;
                }
                acc.segments += psd.segments;
                acc
            }
        });
    }
    Ok(combined.map(|psd| (psd, samples as f64 / fs)))
}

/// Finds the lines of d̂ = e/S in `lock` (tracking error under C_m, no excitation), and
/// d̂'s floor (without the lines) in `floor` where one is given and holds a clean
/// segment, else in the lock.
pub fn measure_disturbance(
    settings: &Settings,
    lock: &Record,
    floor: Option<FloorRecord<'_>>,
) -> Result<MeasuredDisturbance, ExperimentError> {
    let analysis = |e: String| ExperimentError::Analysis(format!("the disturbance: {e}"));
    let fs = settings.sampling.fs_hz;
    let error = lock.error();
    let config = WelchConfig::new(fs, error.len(), Window::Hann);
    let psd = welch(&error, &config).map_err(|e| analysis(e.to_string()))?;
    let controllers = settings
        .discrete_controllers()
        .map_err(|e| analysis(e.to_string()))?;
    let s_mag_sq = sensitivity_sq(settings, &controllers.c_m, &psd.f_hz);
    let mut detect = LineDetectConfig::new(BAND_HZ[1]);
    detect.band_lo_hz = BAND_HZ[0];
    let lines =
        detect_disturbance_lines(&psd, &s_mag_sq, &detect).map_err(|e| analysis(e.to_string()))?;
    let lock_s = error.len() as f64 / fs;
    let (d_hat, floor_s) = match floor {
        Some(floor) => match floor_psd(settings, floor, error.len())? {
            Some((floor_psd, floor_s)) => {
                let s_floor = sensitivity_sq(settings, floor.controller, &floor_psd.f_hz);
                (disturbance_psd(&floor_psd, &s_floor), floor_s)
            }
            None => (disturbance_psd(&psd, &s_mag_sq), lock_s),
        },
        None => (disturbance_psd(&psd, &s_mag_sq), lock_s),
    };
    let d_hat = d_hat.map_err(|e| analysis(e.to_string()))?;
    let floor = without_lines(&d_hat, &lines);
    let spectrum =
        DisturbanceSpectrum::new(floor.f_hz, floor.psd).map_err(|e| analysis(e.to_string()))?;
    // The frequency is known to its 1σ; twice that is what the filter's band must cover.
    let specs: Vec<LineSpec> = lines
        .iter()
        .map(|l| LineSpec {
            width_hz: l.width_hz,
            drift_hz: 2.0 * l.f_sigma_hz,
            ..LineSpec::steady(l.f_hz, l.rms)
        })
        .collect();
    Ok(MeasuredDisturbance {
        lines,
        specs,
        spectrum,
        lock_s,
        floor_s,
    })
}

/// Finds the lines in `lock` (tracking error under C_m, no excitation) and designs the
/// peak filters for them, the floor from `floor` where given ([`measure_disturbance`]).
pub fn design_from_record(
    settings: &Settings,
    lock: &Record,
    floor: Option<FloorRecord<'_>>,
) -> Result<AutoDesigned, ExperimentError> {
    let measured = measure_disturbance(settings, lock, floor)?;
    let rules = AutoPeakRules::from_settings(settings);
    let design = control::auto_peaks::design_auto_peaks(
        settings,
        &measured.specs,
        &measured.spectrum,
        &rules,
    )
    .map_err(|e| ExperimentError::Analysis(format!("automatic peak filters: {e}")))?;
    Ok(AutoDesigned {
        lines: measured.lines,
        design,
        lock_s: measured.lock_s,
        floor_s: measured.floor_s,
    })
}

/// The design as the mode request carries it.
pub fn peak_design(design: &AutoPeakDesign) -> Result<PeakDesign, ExperimentError> {
    peak_design_of(&design.filters)
}

/// Peak filters as the mode request carries them.
pub fn peak_design_of(filters: &[PeakSettings]) -> Result<PeakDesign, ExperimentError> {
    let specs: Vec<PeakFilterSpec> = filters
        .iter()
        .map(|f| {
            let zeros = match f.zeros {
                PeakZeros::Lhp => PeakZerosKind::Lhp,
                PeakZeros::Rhp => PeakZerosKind::Rhp,
            };
            PeakFilterSpec::fixed(f.freq_hz, f.d_p, f.zeta_p, zeros)
        })
        .collect();
    PeakDesign::new(&specs).map_err(|e| ExperimentError::Analysis(e.to_string()))
}

/// One filter as the JSON reports it.
#[derive(Debug, Clone, Serialize)]
pub struct FilterEntry {
    /// ω_p/2π (Hz).
    pub freq_hz: f64,
    /// `lhp` or `rhp`.
    pub zeros: &'static str,
    /// d_p.
    pub d_p: f64,
    /// ζ_p.
    pub zeta_p: f64,
}

/// The gate's figures as the JSON reports them.
#[derive(Debug, Clone, Serialize)]
pub struct GateEntry {
    /// The sampled loop is stable.
    pub stable: bool,
    /// min |1 + L|.
    pub modulus_margin: f64,
    /// The largest closed-loop pole modulus |z|.
    pub worst_pole: f64,
    /// Every check the candidate failed (empty: passed).
    pub failed: Vec<String>,
}

/// A line the design refused.
#[derive(Debug, Clone, Serialize)]
pub struct RefusedEntry {
    /// The line (Hz).
    pub freq_hz: f64,
    /// Why.
    pub reason: String,
}

/// `auto-peaks.json`.
#[derive(Debug, Clone, Serialize)]
pub struct AutoPeaksResults {
    /// C_m, robot servo on (nm rms).
    pub baseline_nm: f64,
    /// The configured C_mp (nm rms).
    pub fixed_nm: f64,
    /// The automatic design, switched in (nm rms).
    pub auto_nm: f64,
    /// The design's predicted rms (nm).
    pub predicted_nm: f64,
    /// The lines found (Hz), strongest first.
    pub found_hz: Vec<f64>,
    /// The filters switched in.
    pub filters: Vec<FilterEntry>,
    /// The gate of the final design.
    pub gate: GateEntry,
    /// The lines refused, with the reason.
    pub refused: Vec<RefusedEntry>,
    /// Seconds of data the lines were found in before the switch.
    pub lock_s: f64,
    /// Seconds of C_m's error d̂'s floor (the prediction's broadband part) came from.
    pub floor_s: f64,
    /// Every trip, in order (each interrupted phase repeated after re-arming).
    pub trips: Vec<TripReport>,
    /// The set ran in lockstep.
    pub lockstep: bool,
    /// Samples lost in the telemetry over the run.
    pub lost_samples: u64,
    /// With `--track`: the tracked filters, their ranges and how they followed
    /// (`auto_nm` is then the rms over the follow window).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracking: Option<crate::tracking::TrackingReport>,
}

impl AutoPeaksResults {
    pub(crate) fn new(designed: &AutoDesigned, [baseline_nm, fixed_nm, auto_nm]: [f64; 3]) -> Self {
        let design = &designed.design;
        Self {
            baseline_nm,
            fixed_nm,
            auto_nm,
            predicted_nm: design.predicted_nm,
            found_hz: designed.lines.iter().map(|l| l.f_hz).collect(),
            filters: design
                .filters
                .iter()
                .map(|f| FilterEntry {
                    freq_hz: f.freq_hz,
                    zeros: match f.zeros {
                        PeakZeros::Lhp => "lhp",
                        PeakZeros::Rhp => "rhp",
                    },
                    d_p: f.d_p,
                    zeta_p: f.zeta_p,
                })
                .collect(),
            gate: GateEntry {
                stable: design.gate.stable,
                modulus_margin: design.gate.modulus_margin,
                worst_pole: design.gate.worst_pole,
                failed: design.gate.failed.clone(),
            },
            refused: design
                .refused
                .iter()
                .map(|r| RefusedEntry {
                    freq_hz: r.freq_hz,
                    reason: r.reason.clone(),
                })
                .collect(),
            lock_s: designed.lock_s,
            floor_s: designed.floor_s,
            trips: Vec::new(),
            lockstep: false,
            lost_samples: 0,
            tracking: None,
        }
    }
}

/// A tracking window in `mode` after the settling.
pub(crate) fn window(
    run: &mut Runner<'_>,
    step: &'static str,
    mode: Mode,
    request: Request,
) -> Result<Record, ExperimentError> {
    let settle = run.durations.settle;
    let samples = run.durations.record;
    run.phase(step, Mode::Track, |run| {
        let effective = run.ask_when_settled(step, request)?;
        let record = run.record(effective + settle, samples)?;
        expect_mode(&record, mode, step)?;
        Ok(record)
    })
}

/// The loop in track (C_m), [`LOCK_SAMPLES`] of its error no stall touched after the
/// settling, and the filters designed for the lines found in them; a trip re-arms and
/// repeats. Returns the design and the record.
pub(crate) fn lock_and_design(
    run: &mut Runner<'_>,
    settings: &Settings,
    step: &'static str,
    floor: Option<FloorRecord<'_>>,
) -> Result<(AutoDesigned, Record), ExperimentError> {
    let settle = run.durations.settle;
    run.phase(step, Mode::Track, |run| {
        let effective = run.ask_when_settled("track", Request::mode(Mode::Track))?;
        let lock = run.record_clean(effective + settle, LOCK_SAMPLES)?;
        expect_mode(&lock, Mode::Track, step)?;
        let designed = design_from_record(settings, &lock, floor)?;
        Ok((designed, lock))
    })
}

/// Finds the lines under C_m (the loop must be tracking), designs, and switches the
/// design in (track-peaks). Returns what was designed and the sample it took effect at.
pub(crate) fn lock_and_switch(
    run: &mut Runner<'_>,
    settings: &Settings,
    floor: Option<FloorRecord<'_>>,
) -> Result<(AutoDesigned, u64), ExperimentError> {
    let (designed, _) = lock_and_design(run, settings, "automatic peak filters", floor)?;
    (run.log)(&format!(
        "  found {} line(s) in {:.2} s: {}; designed {} filter(s), predicted {:.1} nm from d̂ over {:.1} s (C_m {:.1}, configured C_mp {:.1}); gate: stable {}, modulus margin {:.3}{}",
        designed.lines.len(),
        designed.lock_s,
        designed
            .lines
            .iter()
            .map(|l| format!("{:.2} Hz", l.f_hz))
            .collect::<Vec<_>>()
            .join(", "),
        designed.design.filters.len(),
        designed.design.predicted_nm,
        designed.floor_s,
        designed.design.baseline_nm,
        designed.design.configured_nm,
        designed.design.gate.stable,
        designed.design.gate.modulus_margin,
        designed
            .design
            .refused
            .iter()
            .map(|r| format!("; refused {:.1} Hz: {}", r.freq_hz, r.reason))
            .collect::<String>()
    ));
    let request = Request::peak_filters(true).with_peak_design(peak_design(&designed.design)?);
    let effective = run.ask("automatic peak filters on", request)?;
    Ok((designed, effective))
}

/// `supervisor experiment auto-peaks`, robot servo on throughout: C_m, the configured C_mp,
/// then the lines found in 0.5 s of C_m's error, the design switched in, and its window.
pub fn run(
    sup: &mut Supervisor,
    settings: &Settings,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
) -> Result<AutoPeaksOutcome, ExperimentError> {
    crate::experiment::run_with_default_durations(sup, settings, stop, log, |run| {
        run.servo_on_and_analyze()?;
        (run.log)("C_m, robot servo on");
        let cm = window(run, "C_m", Mode::Track, Request::mode(Mode::Track))?;
        (run.log)(&format!("  {:.2} nm rms", cm.rms_nm()));
        (run.log)("the configured C_mp (peak filters on), robot servo on");
        let fixed = window(
            run,
            "configured C_mp",
            Mode::TrackPeaks,
            Request::peak_filters(true),
        )?;
        (run.log)(&format!("  {:.2} nm rms", fixed.rms_nm()));
        (run.log)("automatic peak filters: lines found under C_m, designed, gated, switched in");
        // d̂'s floor from the 10 s of C_m just recorded (FloorRecord: why).
        let controllers = settings
            .discrete_controllers()
            .map_err(|e| ExperimentError::Analysis(e.to_string()))?;
        let floor = FloorRecord {
            record: &cm,
            controller: &controllers.c_m,
        };
        let (designed, effective) = lock_and_switch(run, settings, Some(floor))?;
        let settle = run.durations.settle;
        let samples = run.durations.record;
        let auto = run.record(effective + settle, samples)?;
        expect_mode(&auto, Mode::TrackPeaks, "automatic C_mp")?;
        (run.log)(&format!("  {:.2} nm rms", auto.rms_nm()));
        run.ask("analyze", Request::mode(Mode::Analyze))?;
        let results =
            AutoPeaksResults::new(&designed, [cm.rms_nm(), fixed.rms_nm(), auto.rms_nm()]);
        Ok(AutoPeaksOutcome::of_run(
            run,
            results,
            designed,
            [cm, fixed, auto],
        ))
    })
}

impl AutoPeaksOutcome {
    /// The outcome of a run: `results` completed with the run's trips, pace and losses.
    pub(crate) fn of_run(
        run: &mut Runner<'_>,
        mut results: AutoPeaksResults,
        designed: AutoDesigned,
        records: [Record; 3],
    ) -> Self {
        results.trips = std::mem::take(&mut run.trips);
        results.lockstep = records[0].lockstep;
        results.lost_samples = run.capture.lost_total;
        Self {
            results,
            designed,
            records,
        }
    }
}

/// What `supervisor experiment auto-peaks` measured.
#[derive(Debug)]
pub struct AutoPeaksOutcome {
    /// The JSON.
    pub results: AutoPeaksResults,
    /// The lines and the design.
    pub designed: AutoDesigned,
    /// The windows: C_m, the configured C_mp, the automatic C_mp.
    pub records: [Record; 3],
}

/// `supervisor peaks auto`: finds the lines under C_m, designs and switches the design in;
/// the loop must be tracking. Returns what was designed (lines, filters, gate, prediction).
pub fn peaks_auto(
    sup: &mut Supervisor,
    settings: &Settings,
    log: &mut dyn FnMut(&str),
) -> Result<AutoPeaksResults, ExperimentError> {
    let durations = crate::experiment::Durations::default();
    crate::experiment::with_runner(sup, settings, &durations, None, log, |run| {
        let (designed, effective) = lock_and_switch(run, settings, None)?;
        (run.log)(&format!("switched in from sample {effective}"));
        let mut results = AutoPeaksResults::new(&designed, [f64::NAN; 3]);
        results.trips = std::mem::take(&mut run.trips);
        Ok(results)
    })
}

/// Writes `auto-peaks.md` and its figure into `dir`: the error PSD of C_m, the configured
/// C_mp and the automatic one, the lines found, and |S| of C_m and of the chosen design.
pub fn write_report(
    outcome: &AutoPeaksOutcome,
    settings: &Settings,
    dir: &std::path::Path,
) -> Result<(), ExperimentError> {
    use plot::{Figure, Panel, Scale, Series};
    let report = |e: String| ExperimentError::Report(e);
    std::fs::create_dir_all(dir).map_err(|e| report(format!("{}: {e}", dir.display())))?;
    let fs = settings.sampling.fs_hz;
    let mut psd_panel = Panel::new("tracking error PSD", "Frequency (Hz)", "PSD (nm²/Hz)");
    psd_panel.x_scale = Scale::Log;
    psd_panel.y_scale = Scale::Log;
    psd_panel.x_range = Some((10.0, 1000.0));
    let names = if outcome.results.tracking.is_some() {
        [
            "C_m, lines at rest",
            "configured C_mp, lines at rest",
            "tracked C_mp, followed",
        ]
    } else {
        ["C_m", "configured C_mp", "automatic C_mp"]
    };
    for (name, record) in names.iter().zip(&outcome.records) {
        psd_panel.series.push(error_psd_series(
            format!("{name}: {:.1} nm rms", record.rms_nm()),
            record,
            fs,
        )?);
    }
    let mut s_panel = Panel::new("sensitivity (model)", "Frequency (Hz)", "|S| (dB)");
    s_panel.x_scale = Scale::Log;
    let grid: Vec<f64> = (0..2000)
        .map(|i| 10.0 * 100f64.powf(f64::from(i) / 1999.0))
        .collect();
    let controllers = settings
        .discrete_controllers()
        .map_err(|e| report(e.to_string()))?;
    let chosen = outcome
        .designed
        .design
        .apply_to(settings)
        .discrete_controllers()
        .map_err(|e| report(e.to_string()))?
        .c_mp;
    for (name, c) in [("C_m", &controllers.c_m), ("automatic C_mp", &chosen)] {
        let l = DiscreteLoop::new(c, &settings.plant());
        s_panel.series.push(Series::new(
            name,
            grid.iter()
                .map(|&f| (f, -20.0 * (1.0 + l.response(f)).norm().log10()))
                .collect(),
        ));
    }
    let figure = Figure::new(
        "Automatic peak filters: error PSD before and after, |S| of the chosen design",
        vec![psd_panel, s_panel],
        1,
    );
    plot::write_figure(&figure, dir, "auto_peaks").map_err(|e| report(e.to_string()))?;
    let md = format!(
        "# nanotrack — automatic peak filters\n\n```\n{}```\n\n![auto peaks](auto_peaks.png)\n",
        render(&outcome.results)
    );
    let path = dir.join("auto-peaks.md");
    recfile::files::write_atomically(&path, md)
        .map_err(|e| report(format!("{}: {e}", path.display())))
}

/// The tracking error's PSD (nm²/Hz) of `record` as a figure's series: Welch, 1 s Hann
/// segments overlapping by half, DC left out.
pub(crate) fn error_psd_series(
    label: String,
    record: &Record,
    fs: f64,
) -> Result<plot::Series, ExperimentError> {
    let nm: Vec<f64> = record.measurement.iter().map(|y| y * 1e3).collect();
    let config = WelchConfig::new(fs, 20_000, Window::Hann).with_overlap_fraction(0.5);
    let psd = welch(&nm, &config).map_err(|e| ExperimentError::Report(e.to_string()))?;
    Ok(plot::Series::new(
        label,
        psd.f_hz
            .iter()
            .zip(&psd.psd)
            .skip(1)
            .map(|(f, v)| (*f, *v))
            .collect(),
    ))
}

/// The results as a text table.
pub fn render(results: &AutoPeaksResults) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(out, "{:<44} {:>10}", "quantity", "nm rms");
    let rows = match &results.tracking {
        None => [
            ("C_m, robot servo on".to_owned(), results.baseline_nm),
            ("configured C_mp (Table III)".to_owned(), results.fixed_nm),
            ("automatic C_mp".to_owned(), results.auto_nm),
            ("automatic C_mp, predicted".to_owned(), results.predicted_nm),
        ],
        Some(t) => [
            (
                format!("tracked C_mp, the {:.1} s followed", t.run_s),
                t.run_nm,
            ),
            ("C_m, the lines at rest".to_owned(), results.baseline_nm),
            (
                "configured C_mp, the lines at rest".to_owned(),
                results.fixed_nm,
            ),
            (
                "automatic C_mp, predicted at the lock".to_owned(),
                results.predicted_nm,
            ),
        ],
    };
    for (name, v) in rows {
        let _ = writeln!(out, "{name:<44} {v:>10.2}");
    }
    let found: Vec<String> = results.found_hz.iter().map(|f| format!("{f:.2}")).collect();
    let _ = writeln!(
        out,
        "lines found in {:.2} s of C_m's error: {} Hz",
        results.lock_s,
        found.join(", ")
    );
    for f in &results.filters {
        let _ = writeln!(
            out,
            "filter {:.2} Hz, {} zeros, d_p {}, ζ_p {:.4}",
            f.freq_hz, f.zeros, f.d_p, f.zeta_p
        );
    }
    let _ = writeln!(
        out,
        "gate: stable {}, modulus margin {:.3}, worst pole |z| {:.6}",
        results.gate.stable, results.gate.modulus_margin, results.gate.worst_pole
    );
    for r in &results.refused {
        let _ = writeln!(out, "refused {:.2} Hz: {}", r.freq_hz, r.reason);
    }
    if let Some(t) = &results.tracking {
        let ranges: Vec<String> = t
            .design
            .ranges_hz
            .iter()
            .map(|r| format!("{:.1}-{:.1}", r[0], r[1]))
            .collect();
        let _ = writeln!(
            out,
            "tracked within ±{:.0} % (proven by rt-loop): {} Hz",
            t.design.range_fraction * 100.0,
            ranges.join(", ")
        );
        if let Some(nm) = t.sweep_nm {
            let _ = writeln!(
                out,
                "{:<44} {nm:>10.2}",
                "tracked C_mp, the sweep and 1 s after"
            );
        }
        for refused in &t.design.refused_ranges {
            let _ = writeln!(out, "ranges refused: {refused}");
        }
        let finals: Vec<String> = t
            .final_filter_hz
            .iter()
            .map(|f| format!("{f:.2}"))
            .collect();
        let _ = writeln!(
            out,
            "filters at the end: {} Hz; spectrum within {:.2} Hz of the estimates{}",
            finals.join(", "),
            t.max_spectrum_disagreement_hz,
            if t.sweep_began_before {
                "; the configured sweep began before the filters were in"
            } else {
                ""
            }
        );
    }
    out.push_str(&crate::experiment::render_trips(&results.trips));
    out
}
