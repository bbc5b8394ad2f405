//! Peak filters that follow lines that move (issue 22, item 4): `supervisor peaks track`
//! and `supervisor experiment auto-peaks --track`.
//!
//! The lines are found and the filters designed as for a fixed design
//! ([`crate::auto_peaks::design_from_record`], from 0.5 s of C_m's error); each filter then
//! goes to rt-loop as a tracked one (`control::tracking`: eq. (11) with its frequency a
//! parameter, driven by a frequency-locked loop on the command) with the range it may move
//! in. rt-loop proves the loop over every range before it switches anything in; a range it
//! refuses is narrowed ([`RANGE_FRACTIONS`]) and asked again. A filter's range never
//! reaches past the midpoint to its neighbour's frequency, so two filters never chase the
//! same line, nor outside the band lines are searched in ([`crate::auto_peaks::BAND_HZ`]).
//! Each filter holds its frequency while its line is below [`MIN_AMPLITUDE_FRACTION`] of
//! the amplitude it had in the command at the lock: a filter never chases its own notch
//! once the line has gone.
//!
//! While it follows, the experiment cross-checks every filter against the spectrum: at each
//! heartbeat, the frequency of the largest peak near the filter (Hann-windowed DTFT) in the
//! 0.5 s of the command centred on the heartbeat, against the filter's estimate there; the
//! largest disagreement is reported.

use crate::auto_peaks::{AutoDesigned, AutoPeaksOutcome, AutoPeaksResults, BAND_HZ};
use crate::capture::Record;
use crate::experiment::{ExperimentError, Runner, expect_mode};
use crate::{Refusal, RefusalCode, Request, Supervisor};
use bus::{Mode, PeakDesign, ReasonCode, TrackingStatus};
use control::Settings;
use serde::Serialize;
use std::f64::consts::TAU;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// The half-widths of the tracking ranges tried, as fractions of each filter's frequency,
/// widest first: a range rt-loop cannot prove is narrowed and asked again.
pub const RANGE_FRACTIONS: [f64; 4] = [0.25, 0.12, 0.06, 0.03];

/// A filter holds its frequency while its line's amplitude in the command is below this
/// fraction of what it was at the lock.
pub const MIN_AMPLITUDE_FRACTION: f64 = 0.2;

/// The stretch the follow window is read in, and the spectrum cross-checked over (0.5 s).
pub const CHUNK_SAMPLES: u64 = 10_000;

/// How far from a filter the cross-check looks for its line (Hz).
pub const CROSS_CHECK_SPAN_HZ: f64 = 3.0;

/// The periodic Hann window of `n` samples and its sum.
fn hann(n: usize) -> (Vec<f64>, f64) {
    let weights: Vec<f64> = (0..n)
        .map(|k| 0.5 - 0.5 * (TAU * k as f64 / n.max(1) as f64).cos())
        .collect();
    let sum = weights.iter().sum();
    (weights, sum)
}

/// |Σ w_k x_k e^{−jωk}| scaled to a sinusoid's amplitude, by a rotating phasor (one complex
/// multiply a sample, no trigonometry: the phasor's rounding drifts ~1e-12 over a record).
fn windowed_amplitude(signal: &[f64], weights: &[f64], weight_sum: f64, omega: f64) -> f64 {
    let (step_re, step_im) = (omega.cos(), -omega.sin());
    let (mut z_re, mut z_im) = (1.0, 0.0);
    let (mut re, mut im) = (0.0, 0.0);
    for (x, w) in signal.iter().zip(weights) {
        let wx = w * x;
        re += wx * z_re;
        im += wx * z_im;
        let next_re = z_re * step_re - z_im * step_im;
        z_im = z_re * step_im + z_im * step_re;
        z_re = next_re;
    }
    2.0 * (re * re + im * im).sqrt() / weight_sum
}

/// The amplitude (A) of the sinusoid at `freq_hz` in `signal`: the Hann-windowed DTFT at
/// that frequency, scaled so that a sinusoid of amplitude A gives A (the window's other
/// lines leak in at under -31 dB and fall as 1/Δf³).
pub fn line_amplitude(signal: &[f64], fs_hz: f64, freq_hz: f64) -> f64 {
    if signal.len() < 2 {
        return 0.0;
    }
    let (weights, sum) = hann(signal.len());
    windowed_amplitude(signal, &weights, sum, TAU * freq_hz / fs_hz)
}

/// The frequency (Hz) of the largest [`line_amplitude`] of `signal` within `span_hz` of
/// `near_hz`: a grid of a twentieth of the Hann main lobe, refined by a parabola through
/// the best point and its neighbours.
pub fn spectrum_peak_near(signal: &[f64], fs_hz: f64, near_hz: f64, span_hz: f64) -> f64 {
    if signal.len() < 2 {
        return near_hz;
    }
    let duration_s = signal.len() as f64 / fs_hz;
    let step = (2.0 / duration_s) / 20.0;
    let points = ((2.0 * span_hz / step).ceil() as usize).max(2);
    let lo = near_hz - span_hz;
    let (weights, sum) = hann(signal.len());
    let amplitude: Vec<f64> = (0..=points)
        .map(|i| windowed_amplitude(signal, &weights, sum, TAU * (lo + i as f64 * step) / fs_hz))
        .collect();
    let best = amplitude
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    let mut f = lo + best as f64 * step;
    if best > 0 && best < points {
        let (a, b, c) = (amplitude[best - 1], amplitude[best], amplitude[best + 1]);
        let curvature = a - 2.0 * b + c;
        if curvature < 0.0 {
            f += 0.5 * (a - c) / curvature * step;
        }
    }
    f
}

/// The range each filter may move in: ±`fraction` of its frequency, within `band_hz`, and
/// never past the midpoint to a neighbouring filter. `freqs_hz` in any order; the ranges in
/// the same order.
pub fn tracking_ranges(freqs_hz: &[f64], fraction: f64, band_hz: [f64; 2]) -> Vec<[f64; 2]> {
    freqs_hz
        .iter()
        .map(|&f| {
            let mut lo = (f * (1.0 - fraction)).max(band_hz[0]);
            let mut hi = (f * (1.0 + fraction)).min(band_hz[1]);
            for &other in freqs_hz {
                let mid = 0.5 * (f + other);
                if other < f {
                    lo = lo.max(mid);
                } else if other > f {
                    hi = hi.min(mid);
                }
            }
            [lo, hi]
        })
        .collect()
}

/// A design made tracked: what rt-loop was asked and took.
#[derive(Debug, Clone, Serialize)]
pub struct TrackedDesign {
    /// The half-width of the ranges rt-loop proved, as a fraction of each frequency.
    pub range_fraction: f64,
    /// Each filter's range (Hz), in the design's order.
    pub ranges_hz: Vec<[f64; 2]>,
    /// Each filter holds below this amplitude of its line in the command (A).
    pub min_amplitude_a: Vec<f64>,
    /// Each line's amplitude in the command at the lock (A).
    pub line_amplitude_a: Vec<f64>,
    /// The wider ranges rt-loop refused, with its reason.
    pub refused_ranges: Vec<String>,
}

/// One look at the tracked filters while they follow.
#[derive(Debug, Clone, Serialize)]
pub struct TrajectoryPoint {
    /// The last sample rt-loop had run when it wrote the status.
    pub seq: u64,
    /// Seconds since the tracked design took effect.
    pub t_s: f64,
    /// Each filter's frequency (Hz).
    pub filter_hz: Vec<f64>,
    /// Each line's estimated frequency (Hz).
    pub estimate_hz: Vec<f64>,
    /// Each line's amplitude in the command (A).
    pub amplitude_a: Vec<f64>,
    /// Each estimator hears its line.
    pub locked: Vec<bool>,
    /// The largest peak near each filter of the 0.5 s of the command centred on the
    /// heartbeat (Hz); empty where the follow window does not hold all of it (a heartbeat
    /// in the window's last 0.25 s, or after it).
    pub spectrum_hz: Vec<f64>,
}

/// The `tracking` object of `auto-peaks.json` with `--track`.
#[derive(Debug, Clone, Serialize)]
pub struct TrackingReport {
    /// What rt-loop took.
    pub design: TrackedDesign,
    /// rms over the whole follow window (nm).
    pub run_nm: f64,
    /// Its length (s).
    pub run_s: f64,
    /// rms over a configured sweep and the second after it (nm; simulation scenarios).
    pub sweep_nm: Option<f64>,
    /// The sample the tracked design took effect at.
    pub effective_seq: u64,
    /// A configured sweep (simulation scenario) had begun before the follow window: the
    /// set took longer to switch in than the scenario's `sweep_start_s` allows.
    pub sweep_began_before: bool,
    /// Each filter's frequency at the end (Hz).
    pub final_filter_hz: Vec<f64>,
    /// Each line's estimate at the end (Hz).
    pub final_estimate_hz: Vec<f64>,
    /// The largest |spectrum − estimate| of a locked filter over the window (Hz).
    pub max_spectrum_disagreement_hz: f64,
    /// The filters as they moved.
    pub trajectory: Vec<TrajectoryPoint>,
}

impl TrackingReport {
    /// What a follow window (`record`, `trajectory`) gave for `design`, switched in at
    /// `effective`; no sweep judged.
    fn of_follow(
        design: TrackedDesign,
        record: &Record,
        trajectory: Vec<TrajectoryPoint>,
        disagreement: f64,
        effective: u64,
        fs: f64,
    ) -> Self {
        let last = trajectory.last();
        Self {
            design,
            run_nm: record.rms_nm(),
            run_s: record.measurement.len() as f64 / fs,
            sweep_nm: None,
            effective_seq: effective,
            sweep_began_before: false,
            final_filter_hz: last.map_or_else(Vec::new, |p| p.filter_hz.clone()),
            final_estimate_hz: last.map_or_else(Vec::new, |p| p.estimate_hz.clone()),
            max_spectrum_disagreement_hz: disagreement,
            trajectory,
        }
    }
}

/// Switches `designed` in as tracked filters: the widest of [`RANGE_FRACTIONS`] rt-loop
/// proves. `lock` is the record the lines were found in (their amplitude in the command).
pub(crate) fn switch_tracked(
    run: &mut Runner<'_>,
    settings: &Settings,
    designed: &AutoDesigned,
    lock: &Record,
) -> Result<(TrackedDesign, u64), ExperimentError> {
    let filters = &designed.design.filters;
    if filters.is_empty() {
        return Err(ExperimentError::Analysis(
            "no line to track: the design has no peak filter".into(),
        ));
    }
    let fs = settings.sampling.fs_hz;
    let freqs: Vec<f64> = filters.iter().map(|f| f.freq_hz).collect();
    let line_amplitude_a: Vec<f64> = freqs
        .iter()
        .map(|&f| line_amplitude(&lock.command, fs, f))
        .collect();
    let min_amplitude_a: Vec<f64> = line_amplitude_a
        .iter()
        .map(|a| MIN_AMPLITUDE_FRACTION * a)
        .collect();
    let fixed = crate::auto_peaks::peak_design(&designed.design)?;
    let mut refused_ranges = Vec::new();
    for &fraction in &RANGE_FRACTIONS {
        let ranges_hz = tracking_ranges(&freqs, fraction, BAND_HZ);
        let design = tracked(&fixed, &ranges_hz, &min_amplitude_a);
        let request = Request::peak_filters(true).with_peak_design(design);
        match run.ask("tracked peak filters on", request) {
            Ok(effective) => {
                return Ok((
                    TrackedDesign {
                        range_fraction: fraction,
                        ranges_hz,
                        min_amplitude_a,
                        line_amplitude_a,
                        refused_ranges,
                    },
                    effective,
                ));
            }
            Err(ExperimentError::Refused(
                _,
                Refusal {
                    code: RefusalCode::RtLoop(ReasonCode::DesignRefused),
                    message,
                },
            )) => {
                (run.log)(&format!(
                    "  ranges of ±{:.0} % refused by rt-loop: {message}",
                    fraction * 100.0
                ));
                refused_ranges.push(format!("±{:.0} %: {message}", fraction * 100.0));
            }
            Err(e) => return Err(e),
        }
    }
    Err(ExperimentError::Analysis(format!(
        "rt-loop proved none of the tracking ranges: {}",
        refused_ranges.join("; ")
    )))
}

/// `fixed` with filter i tracking within `ranges_hz[i]`, held below `min_amplitude_a[i]`.
fn tracked(fixed: &PeakDesign, ranges_hz: &[[f64; 2]], min_amplitude_a: &[f64]) -> PeakDesign {
    let mut design = *fixed;
    for ((spec, range), &amplitude) in design
        .filters
        .iter_mut()
        .zip(ranges_hz)
        .zip(min_amplitude_a)
    {
        *spec = spec.tracking(*range, amplitude);
    }
    design
}

/// Finds the lines under C_m (the loop tracking), designs the filters and switches them in
/// tracked. Returns the design, what rt-loop took, and the sample it took effect at.
pub(crate) fn lock_and_track(
    run: &mut Runner<'_>,
    settings: &Settings,
) -> Result<(AutoDesigned, TrackedDesign, u64), ExperimentError> {
    let (designed, lock) =
        crate::auto_peaks::lock_and_design(run, settings, "tracked peak filters", None)?;
    (run.log)(&format!(
        "  found {} line(s) in {:.2} s: {}; designed {} filter(s)",
        designed.lines.len(),
        designed.lock_s,
        designed
            .lines
            .iter()
            .map(|l| format!("{:.2} Hz", l.f_hz))
            .collect::<Vec<_>>()
            .join(", "),
        designed.design.filters.len(),
    ));
    let (tracked, effective) = switch_tracked(run, settings, &designed, &lock)?;
    (run.log)(&format!(
        "  tracked from sample {effective} within ±{:.0} %: {}",
        tracked.range_fraction * 100.0,
        tracked
            .ranges_hz
            .iter()
            .map(|r| format!("{:.1}-{:.1} Hz", r[0], r[1]))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    Ok((designed, tracked, effective))
}

/// The tracked filters as rt-loop's newest heartbeat gives them.
fn tracking_status(run: &mut Runner<'_>) -> Option<(u64, TrackingStatus)> {
    run.sup.status().rt.map(|rt| (rt.last_seq, rt.tracking))
}

/// Reads `samples` from `from_seq` in [`CHUNK_SAMPLES`] stretches, the loop in
/// track-peaks, looking at the tracked filters after each and cross-checking them against
/// the command's spectrum. `effective` is where the design took effect.
///
/// A heartbeat is cross-checked once the record holds the 0.5 s of the command centred on
/// it, so the spectrum and the estimate describe the same instant: a window that ends at
/// the heartbeat lags a line sweeping at 2 Hz/s by 0.5 Hz, and one taken before the record
/// has reached the heartbeat (the supervisor reading behind the loop on a loaded machine)
/// lags it by more.
pub(crate) fn follow(
    run: &mut Runner<'_>,
    settings: &Settings,
    from_seq: u64,
    samples: u64,
    effective: u64,
) -> Result<(Record, Vec<TrajectoryPoint>, f64), ExperimentError> {
    let fs = settings.sampling.fs_hz;
    let mut whole = Record::default();
    let mut trajectory = Vec::new();
    let mut disagreement = 0.0f64;
    // Heartbeats waiting for the command after them, oldest first.
    let mut waiting: std::collections::VecDeque<(u64, TrackingStatus)> = Default::default();
    let mut settle = |whole: &Record,
                      waiting: &mut std::collections::VecDeque<(u64, TrackingStatus)>,
                      trajectory: &mut Vec<TrajectoryPoint>,
                      all: bool| {
        while let Some(&(status_seq, status)) = waiting.front() {
            if !all && !spectrum_window_held(whole, status_seq) {
                break;
            }
            waiting.pop_front();
            if let Some((point, checked)) =
                trajectory_point(whole, status_seq, &status, fs, effective)
            {
                disagreement = disagreement.max(checked.unwrap_or(0.0));
                trajectory.push(point);
            }
        }
    };
    let mut seq = from_seq;
    let end = from_seq + samples;
    while seq < end {
        let n = CHUNK_SAMPLES.min(end - seq);
        let chunk = run.record(seq, n)?;
        expect_mode(&chunk, Mode::TrackPeaks, "tracked peak filters")?;
        seq = chunk.end_seq();
        whole.append(chunk);
        if let Some(heartbeat) = tracking_status(run) {
            waiting.push_back(heartbeat);
        }
        settle(&whole, &mut waiting, &mut trajectory, false);
    }
    // The heartbeat lags the telemetry (in lockstep by up to seconds of sample time at 50 x
    // real time): the filters at the window's end are those of the first heartbeat written
    // after it, which comes within 100 ms of wall clock as the loop runs on.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(2);
    while std::time::Instant::now() < deadline {
        if let Some(heartbeat) = tracking_status(run)
            && heartbeat.0 >= end
        {
            waiting.push_back(heartbeat);
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // What the window's end leaves uncovered goes in unchecked.
    settle(&whole, &mut waiting, &mut trajectory, true);
    Ok((whole, trajectory, disagreement))
}

/// The samples of the 0.5 s of the command centred on `status_seq`.
fn spectrum_window(status_seq: u64) -> std::ops::Range<u64> {
    let half = CHUNK_SAMPLES / 2;
    status_seq.saturating_sub(half)..status_seq.saturating_sub(half) + CHUNK_SAMPLES
}

/// `whole` has read past the 0.5 s centred on `status_seq` (held, or lost for good).
fn spectrum_window_held(whole: &Record, status_seq: u64) -> bool {
    whole.end_seq() >= spectrum_window(status_seq).end
}

/// The tracked filters of the heartbeat written at `status_seq`, with the spectrum of the
/// 0.5 s of the command centred on it, and the largest disagreement of a locked filter
/// (`None`, and no spectrum, where `whole` does not hold all of that 0.5 s). `None` for a
/// heartbeat older than `whole`.
fn trajectory_point(
    whole: &Record,
    status_seq: u64,
    status: &TrackingStatus,
    fs: f64,
    effective: u64,
) -> Option<(TrajectoryPoint, Option<f64>)> {
    if whole.seq.first().is_none_or(|&first| status_seq < first) {
        return None;
    }
    let window = spectrum_window(status_seq);
    let from = whole.seq.partition_point(|&s| s < window.start);
    let upto = whole.seq.partition_point(|&s| s < window.end);
    let held = upto - from == CHUNK_SAMPLES as usize;
    let filters: Vec<_> = status.filters().collect();
    let spectrum_hz: Vec<f64> = if held {
        let command = &whole.command[from..upto];
        filters
            .iter()
            .map(|&(filter_hz, ..)| spectrum_peak_near(command, fs, filter_hz, CROSS_CHECK_SPAN_HZ))
            .collect()
    } else {
        Vec::new()
    };
    let disagreement = held.then(|| {
        filters
            .iter()
            .zip(&spectrum_hz)
            .filter(|((.., locked), _)| *locked)
            .map(|(&(_, estimate, ..), &spectrum)| (spectrum - estimate).abs())
            .fold(0.0f64, f64::max)
    });
    Some((
        TrajectoryPoint {
            seq: status_seq,
            t_s: status_seq.saturating_sub(effective) as f64 / fs,
            filter_hz: filters.iter().map(|f| f.0).collect(),
            estimate_hz: filters.iter().map(|f| f.1).collect(),
            amplitude_a: filters.iter().map(|f| f.2).collect(),
            locked: filters.iter().map(|f| f.3).collect(),
            spectrum_hz,
        },
        disagreement,
    ))
}

/// Where the configured sweeps begin and end, in seconds of robot motion (the simulation's
/// scenarios: `disturbance.robot_lines[].sweep_*`); `None` without one.
pub fn sweep_span_s(settings: &Settings) -> Option<(f64, f64)> {
    settings
        .disturbance
        .robot_lines
        .iter()
        .filter_map(|l| {
            let start = l.sweep_start_s.unwrap_or(0.0);
            l.sweep_s.map(|s| (start, start + s))
        })
        .reduce(|a, b| (a.0.min(b.0), a.1.max(b.1)))
}

/// `supervisor experiment auto-peaks --track`, robot servo on throughout: the lines found
/// under C_m, the filters switched in tracked, the follow window (to 1 s past the end of a
/// configured sweep, at least one rms record), then C_m and the configured C_mp where the
/// lines have come to rest.
pub fn run(
    sup: &mut Supervisor,
    settings: &Settings,
    stop: Option<Arc<AtomicBool>>,
    log: &mut dyn FnMut(&str),
) -> Result<AutoPeaksOutcome, ExperimentError> {
    crate::experiment::run_with_default_durations(sup, settings, stop, log, |run| {
        let fs = settings.sampling.fs_hz;
        let servo_on = run.servo_on_and_analyze()?;
        (run.log)(
            "tracked peak filters: lines found under C_m, designed, proven over their ranges, switched in",
        );
        let (designed, tracked, effective) = lock_and_track(run, settings)?;
        let mut from = effective + run.durations.settle;
        let sweep = sweep_span_s(settings);
        let mut samples = run.durations.record;
        let mut sweep_began_before = false;
        let mut sweep_seqs = None;
        if let Some((start_s, end_s)) = sweep {
            let sweep_start = servo_on + (start_s * fs) as u64;
            let sweep_end = servo_on + ((end_s + 1.0) * fs) as u64;
            sweep_seqs = Some(sweep_start..sweep_end);
            sweep_began_before = from > sweep_start;
            // A sweep far ahead (a lockstep at 20 to 50 x real time reaches the lock after
            // anything from 60 to 160 s of robot motion, so a scenario's sweep starts later
            // than that): follow from 1 s before it, not through all the time up to it. The
            // wait is the telemetry's (no deadline but its silence timeout).
            let lead = sweep_start.saturating_sub(fs as u64);
            if !sweep_began_before && lead > from {
                run.capture.record_until(lead - 1, 1, None)?;
                from = lead;
            }
            samples = samples.max(sweep_end.saturating_sub(from));
            (run.log)(&format!(
                "  the configured sweep runs {start_s:.1}-{end_s:.1} s after the servo came on (sample {servo_on}); following from sample {from} for {:.1} s{}",
                samples as f64 / fs,
                if sweep_began_before {
                    " (the sweep had already begun)"
                } else {
                    ""
                }
            ));
        }
        let (record, trajectory, disagreement) = follow(run, settings, from, samples, effective)?;
        let sweep_nm = sweep_seqs.map(|range| {
            let during: Vec<f64> = record
                .seq
                .iter()
                .zip(&record.measurement)
                .filter(|(s, _)| range.contains(s))
                .map(|(_, y)| *y)
                .collect();
            crate::capture::rms_nm(&during)
        });
        if let Some(nm) = sweep_nm {
            (run.log)(&format!(
                "  {nm:.2} nm rms over the sweep and the second after it"
            ));
        }
        (run.log)(&format!(
            "  {:.2} nm rms over {:.1} s; filters now {} Hz; spectrum within {disagreement:.2} Hz of the estimates",
            record.rms_nm(),
            record.measurement.len() as f64 / fs,
            trajectory
                .last()
                .map_or_else(String::new, |p| join(&p.filter_hz))
        ));
        (run.log)("C_m, robot servo on (the lines at rest)");
        let cm = crate::auto_peaks::window(run, "C_m", Mode::Track, Request::mode(Mode::Track))?;
        (run.log)(&format!("  {:.2} nm rms", cm.rms_nm()));
        (run.log)("the configured C_mp (its peak filters sent again), robot servo on");
        // rt-loop's track-peaks runs the tracked design now: the configured one goes back
        // by name.
        let configured = crate::auto_peaks::peak_design_of(&settings.tracking.peak_filters)?;
        let fixed = crate::auto_peaks::window(
            run,
            "configured C_mp",
            Mode::TrackPeaks,
            Request::peak_filters(true).with_peak_design(configured),
        )?;
        (run.log)(&format!("  {:.2} nm rms", fixed.rms_nm()));
        run.ask("analyze", Request::mode(Mode::Analyze))?;
        let mut results =
            AutoPeaksResults::new(&designed, [cm.rms_nm(), fixed.rms_nm(), record.rms_nm()]);
        results.tracking = Some(TrackingReport {
            sweep_nm,
            sweep_began_before,
            ..TrackingReport::of_follow(tracked, &record, trajectory, disagreement, effective, fs)
        });
        Ok(AutoPeaksOutcome::of_run(
            run,
            results,
            designed,
            [cm, fixed, record],
        ))
    })
}

/// `supervisor peaks track`: finds the lines under C_m (the loop must be tracking),
/// switches the filters in tracked, and, for `watch_samples`, follows them.
pub fn peaks_track(
    sup: &mut Supervisor,
    settings: &Settings,
    watch_samples: u64,
    log: &mut dyn FnMut(&str),
) -> Result<TrackingReport, ExperimentError> {
    let durations = crate::experiment::Durations::default();
    crate::experiment::with_runner(sup, settings, &durations, None, log, |run| {
        let (_, tracked, effective) = lock_and_track(run, settings)?;
        let (record, trajectory, disagreement) = if watch_samples > 0 {
            follow(run, settings, effective, watch_samples, effective)?
        } else {
            (Record::default(), Vec::new(), 0.0)
        };
        for p in &trajectory {
            (run.log)(&format!(
                "  t {:6.2} s: filters {} Hz, estimates {} Hz, spectrum {} Hz",
                p.t_s,
                join(&p.filter_hz),
                join(&p.estimate_hz),
                join(&p.spectrum_hz)
            ));
        }
        Ok(TrackingReport::of_follow(
            tracked,
            &record,
            trajectory,
            disagreement,
            effective,
            settings.sampling.fs_hz,
        ))
    })
}

fn join(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| format!("{v:.2}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sine(amplitude: f64, freq_hz: f64, phase: f64, n: usize, fs: f64) -> Vec<f64> {
        (0..n)
            .map(|k| amplitude * (TAU * freq_hz * k as f64 / fs + phase).sin())
            .collect()
    }

    #[test]
    fn a_line_amplitude_and_frequency_are_read_from_a_short_record() {
        let fs = 20_000.0;
        let n = 10_000;
        let mut x = sine(0.12, 100.7, 0.3, n, fs);
        for (a, b) in x.iter_mut().zip(sine(0.05, 150.2, 1.1, n, fs)) {
            *a += b;
        }
        let a100 = line_amplitude(&x, fs, 100.7);
        let a150 = line_amplitude(&x, fs, 150.2);
        assert!((a100 / 0.12 - 1.0).abs() < 0.01, "{a100}");
        assert!((a150 / 0.05 - 1.0).abs() < 0.01, "{a150}");
        let f = spectrum_peak_near(&x, fs, 100.0, 3.0);
        assert!((f - 100.7).abs() < 0.02, "{f}");
        let f = spectrum_peak_near(&x, fs, 151.0, 3.0);
        assert!((f - 150.2).abs() < 0.02, "{f}");
    }

    /// A command sweeping 100 -> 120 Hz at 2 Hz/s, samples `first..first + n`, and a
    /// heartbeat whose estimate is the true frequency at `at`.
    fn sweep(first: u64, n: usize, at: u64, fs: f64) -> (Record, TrackingStatus) {
        let hz = |seq: u64| 100.0 + 2.0 * seq as f64 / fs;
        let seq: Vec<u64> = (first..first + n as u64).collect();
        let command = seq
            .iter()
            .map(|&k| 0.1 * (TAU * (100.0 * k as f64 / fs + (k as f64 / fs).powi(2))).sin())
            .collect();
        let record = Record {
            first_seq: first,
            measurement: vec![0.0; n],
            seq,
            command,
            ..Record::default()
        };
        let mut status = TrackingStatus {
            count: 1,
            locked: 1,
            ..TrackingStatus::default()
        };
        status.filter_hz[0] = hz(at);
        status.estimate_hz[0] = hz(at);
        status.amplitude_a[0] = 0.1;
        (record, status)
    }

    #[test]
    fn a_sweeping_line_is_cross_checked_on_the_half_second_centred_on_the_heartbeat() {
        let fs = 20_000.0;
        let at = 60_000;
        // The record reaches 0.25 s past the heartbeat: the spectrum sees the estimate's
        // instant (a window ending at the heartbeat would lag it by 0.5 Hz).
        let (record, status) = sweep(20_000, 45_000, at, fs);
        assert!(spectrum_window_held(&record, at));
        let (point, disagreement) = trajectory_point(&record, at, &status, fs, 0).unwrap();
        let disagreement = disagreement.unwrap();
        assert!(disagreement < 0.1, "{disagreement} Hz: {point:?}");
        assert_eq!(point.spectrum_hz.len(), 1);
        // A heartbeat newer than the record (the supervisor reading behind the loop) is not
        // judged against an older stretch of the command.
        let (record, status) = sweep(20_000, 42_000, at, fs);
        assert!(!spectrum_window_held(&record, at));
        let (point, disagreement) = trajectory_point(&record, at, &status, fs, 0).unwrap();
        assert_eq!(disagreement, None);
        assert!(point.spectrum_hz.is_empty());
        assert_eq!(point.estimate_hz, [106.0]);
        // One older than the record gives no point.
        let (record, status) = sweep(70_000, 20_000, at, fs);
        assert!(trajectory_point(&record, at, &status, fs, 0).is_none());
    }

    #[test]
    fn ranges_stop_at_the_band_and_halfway_to_a_neighbour() {
        let ranges = tracking_ranges(&[150.0, 100.0, 45.0], 0.25, [40.0, 300.0]);
        assert_eq!(ranges[0], [125.0, 187.5]);
        assert_eq!(ranges[1], [75.0, 125.0]);
        assert_eq!(ranges[2], [40.0, 56.25]);
        for (r, f) in ranges.iter().zip([150.0, 100.0, 45.0]) {
            assert!(r[0] < f && f < r[1], "{r:?} holds {f}");
        }
    }
}
