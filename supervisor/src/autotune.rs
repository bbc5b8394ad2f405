//! `supervisor experiment autotune` (issue 20): with the robot servo on, the configured
//! C_mp's error (the baseline), then 0.5 s of C_m's error gives d̂ = e/S and its lines
//! ([`crate::auto_peaks::measure_disturbance`]); `control::autotune` searches the
//! crossover and γ of eq. (4)-(7), with the configured notches and peak filters on the
//! lines, for the smallest predicted rms under the margin floors; the chosen controller
//! passes the full gate, is sent to rt-loop (which proves it again and swaps track-peaks'
//! controller bumplessly), and its error is measured. Worse than predicted by more than
//! `autotune.revert_above_predicted` (10 %), or worse than the baseline, and the configured controller comes back.

use crate::auto_peaks::{FloorRecord, LOCK_SAMPLES, measure_disturbance, peak_design_of, window};
use crate::capture::Record;
use crate::experiment::{
    ExperimentError, MIN_CLEAN_FRACTION, TripReport, WindowFigures, expect_mode, settle_samples,
    window_figures,
};
use crate::{Request, Supervisor};
use bus::{Mode, PidSpec};
use control::Settings;
use control::auto_peaks::DisturbanceSpectrum;
use control::autotune::{AutotuneRules, Autotuned, autotune};
use control::config::{NotchSettings, PeakSettings, PidGainSettings};
use serde::Serialize;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// The chosen design as the JSON reports it.
#[derive(Debug, Clone, Serialize)]
pub struct DesignEntry {
    /// The crossover of eq. (4)-(7) (Hz).
    pub crossover_hz: f64,
    /// γ of eq. (4)-(7).
    pub gamma: f64,
    /// K_p (A/µm).
    pub kp: f64,
    /// K_i (A/(µm s)).
    pub ki: f64,
    /// K_d (A s/µm).
    pub kd: f64,
    /// K_t (s).
    pub kt: f64,
    /// The notches (kept from the settings).
    pub notches: Vec<NotchSettings>,
    /// The peak filters on the measured lines.
    pub peak_filters: Vec<PeakSettings>,
}

/// The gate of the chosen design.
#[derive(Debug, Clone, Serialize)]
pub struct GateEntry {
    /// The sampled loop is stable.
    pub stable: bool,
    /// min |1 + L|.
    pub modulus_margin: f64,
    /// The smallest gain margin (dB).
    pub gain_margin_db: Option<f64>,
    /// The phase margin (degrees).
    pub phase_margin_deg: Option<f64>,
}

/// `autotune.json`.
#[derive(Debug, Clone, Serialize)]
pub struct AutotuneResults {
    /// The configured C_mp, robot servo on (nm rms).
    pub baseline_nm: f64,
    /// The tuned controller, switched in (nm rms).
    pub tuned_nm: f64,
    /// Its predicted rms (nm).
    pub predicted_nm: f64,
    /// The configured C_mp under the same prediction (nm).
    pub baseline_predicted_nm: f64,
    /// The chosen design.
    pub design: DesignEntry,
    /// Its gate.
    pub gate: GateEntry,
    /// The configured C_mp's window told apart into the blocks no stall touched (real
    /// time on a shared machine: `clean_nm` is what the controller did, `whole_nm` what the
    /// machine let it do).
    pub baseline_window: WindowFigures,
    /// The tuned controller's window, likewise.
    pub tuned_window: WindowFigures,
    /// The configured controller came back (the tuned one was worse than predicted by
    /// more than `autotune.revert_above_predicted` (10 %), or worse than the baseline; judged on the clean blocks when both
    /// windows have at least half of theirs clean).
    pub reverted: bool,
    /// The lines the peak filters were placed on (Hz).
    pub found_hz: Vec<f64>,
    /// Candidates the search evaluated.
    pub evaluated: usize,
    /// Seconds the search took.
    pub search_s: f64,
    /// Every trip, in order.
    pub trips: Vec<TripReport>,
    /// The set ran in lockstep.
    pub lockstep: bool,
    /// The plant d̂ and the predictions were made on: `configured`, or the fitted
    /// `[plant]`'s file (`--plant`).
    pub plant: String,
    /// The notches the model's modes call for (eq. (10)'s rule), beside the running ones.
    pub notches_from_model: Option<NotchesFromModel>,
}

/// The notches as the mode request carries them.
fn notch_design_of(
    notches: &[control::config::NotchSettings],
) -> Result<bus::NotchDesign, ExperimentError> {
    let specs: Vec<bus::NotchSpec> = notches
        .iter()
        .map(|n| bus::NotchSpec {
            freq_hz: n.freq_hz,
            zeta: n.zeta,
            eta: n.eta,
        })
        .collect();
    bus::NotchDesign::new(&specs).map_err(|e| ExperimentError::Analysis(e.to_string()))
}

fn pid_spec(pid: &PidGainSettings) -> PidSpec {
    PidSpec {
        kp: pid.kp,
        ki: pid.ki,
        kd: pid.kd,
        kt: pid.kt,
    }
}

/// What `supervisor experiment autotune` measured, for the report.
#[derive(Debug)]
pub struct AutotuneOutcome {
    /// The JSON.
    pub results: AutotuneResults,
    /// The windows: the configured C_mp, the tuned controller.
    pub records: [Record; 2],
    /// The settings with the tuned PID and peak filters.
    pub tuned_settings: Settings,
    /// d̂ = e/S measured under C_m, without its lines.
    pub disturbance: DisturbanceSpectrum,
}

/// Runs the experiment; every exit leaves the loop safe (`experiment::leave_safe`).
/// Whether the configured controller comes back: the tuned one measured worse than
/// predicted by more than `tolerance` (a fraction: the prediction was wrong, so the
/// search's choice is not to be trusted), or worse than the configured one.
fn reverts(tuned_nm: f64, predicted_nm: f64, baseline_nm: f64, tolerance: f64) -> bool {
    tuned_nm > (1.0 + tolerance) * predicted_nm || tuned_nm > baseline_nm
}

/// What the loop counted while the search ran: rt-loop's deadline misses and stalls
/// between the heartbeat before it and the first one after it (real time only; the
/// interval spans the search and up to two heartbeat periods around it).
fn loop_cost(before: Option<bus::RtLoopStatus>, sup: &mut Supervisor) -> Option<String> {
    let before = before?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(1);
    loop {
        let after = sup.status().rt?;
        if after.status_seq > before.status_seq + 1 || std::time::Instant::now() > deadline {
            if after.status_seq == before.status_seq {
                return None;
            }
            return Some(format!(
                "{} deadline misses and {} stalls in the {:.2} s between two heartbeats",
                after.deadline_misses - before.deadline_misses,
                after.stalls - before.stalls,
                after.published_ns.saturating_sub(before.published_ns) as f64 / 1e9,
            ));
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The nice value the search runs at (the loops' own): see [`run`].
const SEARCH_NICE: i32 = 0;

/// The plant the disturbance is estimated with and every prediction is made on.
#[derive(Clone, Debug)]
pub enum PlantModel {
    /// The settings' `[plant]`.
    Configured,
    /// A fitted `[plant]` (the `plant.toml` of `experiment identify --report DIR`), named by
    /// where it came from.
    Fitted {
        /// The settings with the fitted `[plant]` (validated).
        settings: Box<Settings>,
        /// The file it was read from.
        source: String,
    },
}

impl PlantModel {
    /// Reads a fitted `[plant]` TOML fragment into the settings (refused naming the field
    /// or the parse error; the settings stay as they are).
    pub fn fitted(settings: &Settings, fragment: &str, source: &str) -> Result<Self, String> {
        let fitted = settings
            .with_plant_toml(fragment)
            .map_err(|e| format!("{source}: {e}"))?;
        Ok(Self::Fitted {
            settings: Box::new(fitted),
            source: source.to_owned(),
        })
    }

    /// The settings the estimates and predictions are made with.
    fn settings<'a>(&'a self, configured: &'a Settings) -> &'a Settings {
        match self {
            Self::Configured => configured,
            Self::Fitted { settings, .. } => settings,
        }
    }

    /// For the JSON and the log: `configured` or the file.
    pub fn name(&self) -> String {
        match self {
            Self::Configured => "configured".to_owned(),
            Self::Fitted { source, .. } => source.clone(),
        }
    }
}

/// The notches the rule of eq. (10) proposes for the model's modes (issue 15's proposal,
/// `ident::notches`), beside the running ones. On a fitted plant an accepted proposal is
/// part of the tuned controller: searched with, predicted with and switched in with it.
#[derive(Clone, Debug, Serialize)]
pub struct NotchesFromModel {
    /// The proposal, increasing in frequency.
    pub proposed: Vec<control::config::NotchSettings>,
    /// The proposal's loop is stable and above the floor.
    pub accepted: bool,
    /// The largest |proposed − running| centre frequency (Hz), where both have as many.
    pub max_shift_hz: Option<f64>,
    /// Switched in with the tuned controller: the proposal is accepted and the model is
    /// a fitted plant (`--plant`); on the configured plant the running notches stay.
    pub switched_in: bool,
}

fn notches_from_model(configured: &Settings, model: &Settings) -> Option<NotchesFromModel> {
    let params = ident::model::ModelParams::from_plant(&model.plant());
    let rule = ident::IdentConfig::default().notch_rule;
    let proposal = ident::notches::propose_notches(configured, &params, &rule).ok()?;
    let proposed: Vec<_> = proposal.notches.iter().map(|n| n.notch.clone()).collect();
    let running = &configured.tracking.notches;
    let max_shift_hz = (proposed.len() == running.len()).then(|| {
        proposed
            .iter()
            .zip(running)
            .map(|(p, r)| (p.freq_hz - r.freq_hz).abs())
            .fold(0.0, f64::max)
    });
    Some(NotchesFromModel {
        proposed,
        accepted: proposal.accepted,
        max_shift_hz,
        switched_in: false,
    })
}

pub fn run(
    sup: &mut Supervisor,
    configured: &Settings,
    plant: &PlantModel,
    rules: &AutotuneRules,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
) -> Result<AutotuneOutcome, ExperimentError> {
    // d̂ = e/S and every prediction on the model (the fitted plant where one is given);
    // what runs and what comes back on a revert is the configured controller.
    let mut notches = notches_from_model(configured, plant.settings(configured));
    let mut model = plant.settings(configured).clone();
    if let (PlantModel::Fitted { .. }, Some(n)) = (plant, notches.as_mut())
        && n.accepted
    {
        model.tracking.notches = n.proposed.clone();
        n.switched_in = true;
    }
    let settings = &model;
    let switch_notches = notches.as_ref().is_some_and(|n| n.switched_in);
    crate::experiment::run_with_default_durations(sup, configured, stop, log, |run| {
        (run.log)(&format!(
            "the plant model: {}{}",
            plant.name(),
            notches
                .as_ref()
                .and_then(|n| n.max_shift_hz)
                .map(|hz| format!(
                    "; the notches its modes call for are within {hz:.1} Hz of the running ones"
                ))
                .unwrap_or_default()
        ));
        run.servo_on_and_analyze()?;
        run.ask_when_settled("track", Request::mode(Mode::Track))?;
        (run.log)("the configured C_mp, robot servo on");
        let baseline = window(
            run,
            "configured C_mp",
            Mode::TrackPeaks,
            Request::peak_filters(true),
        )?;
        (run.log)(&format!("  {:.2} nm rms", baseline.rms_nm()));
        (run.log)(
            "the lines under C_m (0.5 s), d̂ over the configured C_mp's window, then the search",
        );
        let settle = run.durations.settle;
        let measured = run.phase("disturbance", Mode::Track, |run| {
            let effective = run.ask("track", Request::mode(Mode::Track))?;
            let lock = run.record_clean(effective + settle, LOCK_SAMPLES)?;
            expect_mode(&lock, Mode::Track, "disturbance")?;
            // d̂'s floor from the 10 s under the configured C_mp just recorded, the lines
            // from the 0.5 s under C_m (auto_peaks::FloorRecord: why).
            let controllers = settings
                .discrete_controllers()
                .map_err(|e| ExperimentError::Analysis(e.to_string()))?;
            let floor = FloorRecord {
                record: &baseline,
                controller: &controllers.c_mp,
            };
            measure_disturbance(settings, &lock, Some(floor))
        })?;
        let started = std::time::Instant::now();
        // In real time the supervisor runs at nice 19 beside the spinning I/O process
        // and gets ~1.5 % of core 0: the search's ~0.2 s of CPU took 14-20 s. At the
        // loops' nice value it takes the same CPU from them in well under a second,
        // between the two measured windows (neither is being judged meanwhile).
        let search_nice = realtime::setup::NiceForScope::new(SEARCH_NICE);
        if !search_nice.applied() {
            (run.log)(&format!(
                "  (the search stays at nice {}: nice {SEARCH_NICE} refused)",
                search_nice.before()
            ));
        }
        let loop_before = run.sup.status().rt;
        let tuned = autotune(settings, &measured.specs, &measured.spectrum, rules);
        drop(search_nice);
        if let Some(cost) = loop_cost(loop_before, run.sup) {
            (run.log)(&format!("  the loop meanwhile: {cost}"));
        }
        let tuned: Autotuned = tuned.map_err(|e| ExperimentError::Analysis(e.to_string()))?;
        let search_s = started.elapsed().as_secs_f64();
        let chosen = &tuned.chosen;
        (run.log)(&format!(
            "  lines {:?} Hz; chosen f_c {:.1} Hz, γ {:.2} ({} candidates, {search_s:.1} s): predicted {:.2} nm at modulus margin {:.3} (the configured C_mp: {:.2} nm at {:.3})",
            measured
                .lines
                .iter()
                .map(|l| (l.f_hz * 100.0).round() / 100.0)
                .collect::<Vec<_>>(),
            chosen.crossover_hz,
            chosen.gamma,
            tuned.evaluated,
            chosen.predicted_nm,
            tuned.gate.modulus_margin,
            tuned.configured.predicted_nm,
            tuned.configured.modulus_margin
        ));
        let mut request = Request::peak_filters(true)
            .with_peak_design(peak_design_of(&chosen.peak_filters)?)
            .with_tracking_pid(pid_spec(&chosen.pid));
        if switch_notches {
            request = request.with_tracking_notches(notch_design_of(&settings.tracking.notches)?);
        }
        let effective = run.ask("tuned controller", request)?;
        let samples = run.durations.record;
        let tuned_record = run.record(effective + settle, samples)?;
        expect_mode(&tuned_record, Mode::TrackPeaks, "tuned controller")?;
        let tuned_nm = tuned_record.rms_nm();
        let controllers = |s: &Settings| {
            s.discrete_controllers()
                .map_err(|e| ExperimentError::Analysis(e.to_string()))
        };
        let baseline_window = window_figures(
            &baseline,
            settle_samples(&controllers(settings)?.c_mp, settings),
        );
        let tuned_window = window_figures(
            &tuned_record,
            settle_samples(&controllers(&tuned.settings)?.c_mp, settings),
        );
        let judged = |w: &WindowFigures| match w.clean_nm {
            Some(clean)
                if baseline_window.clean_fraction >= MIN_CLEAN_FRACTION
                    && tuned_window.clean_fraction >= MIN_CLEAN_FRACTION =>
            {
                clean
            }
            _ => w.whole_nm,
        };
        let (baseline_judged, tuned_judged) = (judged(&baseline_window), judged(&tuned_window));
        (run.log)(&format!(
            "  {tuned_nm:.2} nm rms ({tuned_judged:.2} judged; the configured C_mp {baseline_judged:.2})"
        ));
        let reverted = reverts(
            tuned_judged,
            chosen.predicted_nm,
            baseline_judged,
            configured.autotune.revert_above_predicted,
        );
        if reverted {
            (run.log)(
                "  worse than predicted or than the baseline: the configured C_mp comes back",
            );
            let mut back = Request::peak_filters(true)
                .with_peak_design(peak_design_of(&configured.tracking.peak_filters)?)
                .with_tracking_pid(pid_spec(&configured.tracking.pid));
            if switch_notches {
                back = back.with_tracking_notches(notch_design_of(&configured.tracking.notches)?);
            }
            run.ask("configured controller back", back)?;
        }
        run.ask("analyze", Request::mode(Mode::Analyze))?;
        let results = AutotuneResults {
            baseline_nm: baseline.rms_nm(),
            tuned_nm,
            predicted_nm: chosen.predicted_nm,
            baseline_predicted_nm: tuned.configured.predicted_nm,
            design: DesignEntry {
                crossover_hz: chosen.crossover_hz,
                gamma: chosen.gamma,
                kp: chosen.pid.kp,
                ki: chosen.pid.ki,
                kd: chosen.pid.kd,
                kt: chosen.pid.kt,
                notches: settings.tracking.notches.clone(),
                peak_filters: chosen.peak_filters.clone(),
            },
            gate: GateEntry {
                stable: tuned.gate.stable,
                modulus_margin: tuned.gate.modulus_margin,
                gain_margin_db: tuned.gate.gain_margin_db,
                phase_margin_deg: tuned.gate.phase_margin_deg,
            },
            baseline_window,
            tuned_window,
            reverted,
            found_hz: measured.lines.iter().map(|l| l.f_hz).collect(),
            evaluated: tuned.evaluated,
            search_s,
            trips: std::mem::take(&mut run.trips),
            lockstep: baseline.lockstep,
            plant: plant.name(),
            notches_from_model: notches.clone(),
        };
        Ok(AutotuneOutcome {
            results,
            records: [baseline, tuned_record],
            tuned_settings: tuned.settings,
            disturbance: measured.spectrum,
        })
    })
}

/// Writes `autotune.md` and its figure into `dir`: the error PSD under the configured C_mp
/// and under the tuned controller, measured, beside the tuned one's prediction
/// (|S|²·d̂ of its sampled loop on the model plant, the lines left out), and |S| of both.
pub fn write_report(
    outcome: &AutotuneOutcome,
    settings: &Settings,
    text: &str,
    dir: &std::path::Path,
) -> Result<(), ExperimentError> {
    use control::analysis::DiscreteLoop;
    use plot::{Figure, Panel, Scale, Series};
    let report = |e: String| ExperimentError::Report(e);
    std::fs::create_dir_all(dir).map_err(|e| report(format!("{}: {e}", dir.display())))?;
    let fs = settings.sampling.fs_hz;
    let configured = settings
        .discrete_controllers()
        .map_err(|e| report(e.to_string()))?
        .c_mp;
    let tuned = outcome
        .tuned_settings
        .discrete_controllers()
        .map_err(|e| report(e.to_string()))?
        .c_mp;
    let plant = settings.plant();
    let configured_loop = DiscreteLoop::new(&configured, &plant);
    let tuned_loop = DiscreteLoop::new(&tuned, &plant);
    let s_sq = |l: &DiscreteLoop, f: f64| (1.0 / (1.0 + l.response(f))).norm_sqr();

    let mut psd_panel = Panel::new("tracking error PSD", "Frequency (Hz)", "PSD (nm²/Hz)");
    psd_panel.x_scale = Scale::Log;
    psd_panel.y_scale = Scale::Log;
    psd_panel.x_range = Some((10.0, 2000.0));
    psd_panel.y_range = Some((1e-5, 10.0));
    for (name, record) in ["configured C_mp", "tuned"].iter().zip(&outcome.records) {
        psd_panel.series.push(crate::auto_peaks::error_psd_series(
            format!("{name}, measured: {:.2} nm rms", record.rms_nm()),
            record,
            fs,
        )?);
    }
    // d̂ comes from one 0.5 s segment (2 Hz bins, two degrees of freedom each): averaged
    // over sixth-octave bands for the eye.
    let d = &outcome.disturbance;
    let mut bands: Vec<(f64, f64)> = Vec::new();
    let mut lo = 10.0f64;
    while lo < 2000.0 {
        let hi = lo * 2f64.powf(1.0 / 6.0);
        let inside: Vec<f64> = d
            .f_hz
            .iter()
            .zip(&d.density)
            .filter(|(f, _)| (lo..hi).contains(*f))
            .map(|(&f, &density)| s_sq(&tuned_loop, f) * density * 1e6)
            .collect();
        if !inside.is_empty() {
            bands.push((
                (lo * hi).sqrt(),
                inside.iter().sum::<f64>() / inside.len() as f64,
            ));
        }
        lo = hi;
    }
    let mut predicted = Series::new(
        format!(
            "tuned, predicted |S|²·d̂, ⅙-octave means (lines left out; {:.2} nm rms with them)",
            outcome.results.predicted_nm
        ),
        bands,
    );
    predicted.dashed = true;
    psd_panel.series.push(predicted);

    let mut s_panel = Panel::new("sensitivity (model)", "Frequency (Hz)", "|S| (dB)");
    s_panel.x_scale = Scale::Log;
    let grid: Vec<f64> = (0..2000)
        .map(|i| 10.0 * 500f64.powf(f64::from(i) / 1999.0))
        .collect();
    for (name, l) in [
        ("configured C_mp", &configured_loop),
        ("tuned", &tuned_loop),
    ] {
        s_panel.series.push(Series::new(
            name,
            grid.iter()
                .map(|&f| (f, 10.0 * s_sq(l, f).log10()))
                .collect(),
        ));
    }
    let figure = Figure::new(
        "Autotuning: error PSD before and after, predicted against measured, |S| of both",
        vec![psd_panel, s_panel],
        1,
    );
    plot::write_figure(&figure, dir, "autotune").map_err(|e| report(e.to_string()))?;
    let md = format!("# nanotrack — autotuning\n\n```\n{text}```\n\n![autotune](autotune.png)\n");
    let path = dir.join("autotune.md");
    recfile::files::write_atomically(&path, md)
        .map_err(|e| report(format!("{}: {e}", path.display())))
}

/// The results as text: the chosen parameters beside the paper's, predicted and measured.
pub fn render(results: &AutotuneResults, settings: &Settings) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let p = &settings.tracking.pid;
    let d = &results.design;
    let _ = writeln!(out, "{:<34} {:>14} {:>14}", "", "paper (C_mp)", "autotuned");
    for (name, a, b) in [
        ("K_p (A/µm)", p.kp, d.kp),
        ("K_i (A/(µm s))", p.ki, d.ki),
        ("K_d (A s/µm)", p.kd, d.kd),
        ("K_t (s)", p.kt, d.kt),
        ("γ", settings.pid_design.gamma, d.gamma),
        (
            "predicted error (nm rms)",
            results.baseline_predicted_nm,
            results.predicted_nm,
        ),
        (
            "measured error (nm rms)",
            results.baseline_nm,
            results.tuned_nm,
        ),
    ] {
        let _ = writeln!(out, "{name:<34} {a:>14.4e} {b:>14.4e}");
    }
    let _ = writeln!(out, "plant model: {}", results.plant);
    if let Some(n) = &results.notches_from_model {
        let _ = writeln!(
            out,
            "notches its modes call for (eq. (10)'s rule, {}): {:?} Hz{}",
            if n.switched_in {
                "switched in with the tuned controller"
            } else {
                "not switched in"
            },
            n.proposed
                .iter()
                .map(|n| (n.freq_hz * 10.0).round() / 10.0)
                .collect::<Vec<_>>(),
            n.max_shift_hz
                .map(|hz| format!(", within {hz:.1} Hz of the running ones"))
                .unwrap_or_default()
        );
    }
    let clean = |w: &WindowFigures| {
        w.clean_nm.map_or_else(
            || "no clean block".to_owned(),
            |nm| {
                format!(
                    "{nm:.2} nm over {:.0} % clean blocks",
                    w.clean_fraction * 100.0
                )
            },
        )
    };
    let _ = writeln!(
        out,
        "judged on the blocks no stall touched: configured C_mp {}, tuned {}",
        clean(&results.baseline_window),
        clean(&results.tuned_window)
    );
    let _ = writeln!(
        out,
        "design crossover {:.1} Hz; gate: stable {}, modulus margin {:.3}, gain margin {} dB, phase margin {}°",
        d.crossover_hz,
        results.gate.stable,
        results.gate.modulus_margin,
        results
            .gate
            .gain_margin_db
            .map_or_else(|| "–".into(), |g| format!("{g:.1}")),
        results
            .gate
            .phase_margin_deg
            .map_or_else(|| "–".into(), |g| format!("{g:.1}"))
    );
    let _ = writeln!(
        out,
        "peak filters at {:?} Hz; reverted: {}; {} candidates in {:.1} s",
        d.peak_filters
            .iter()
            .map(|f| (f.freq_hz * 100.0).round() / 100.0)
            .collect::<Vec<_>>(),
        results.reverted,
        results.evaluated,
        results.search_s
    );
    out.push_str(&crate::experiment::render_trips(&results.trips));
    out
}

#[cfg(test)]
mod tests {
    use super::reverts;

    #[test]
    fn the_configured_controller_comes_back_when_the_tuned_one_disappoints() {
        // As predicted and better than the configured: kept.
        assert!(!reverts(13.5, 13.4, 15.1, 0.1));
        // Worse than predicted, but within the tolerance: kept.
        assert!(!reverts(14.7, 13.4, 15.1, 0.1));
        // Worse than predicted by more than the tolerance, though better than before.
        assert!(reverts(14.8, 13.4, 15.1, 0.1));
        assert!(reverts(13.5, 13.4, 15.1, 0.0));
        // Better than predicted, but worse than the configured controller.
        assert!(reverts(15.2, 16.0, 15.1, 0.1));
    }
}
