//! `analyzer replay` (issue 16): the controller of the `control` library, built from the
//! settings a recording carries, run again over the recorded sensor stream and mode
//! events; the first sample whose recomputed command differs from the recorded one (bit
//! for bit), or "identical over N samples".
//!
//! What the replay reproduces, and from where:
//!
//! * the readings: `measurement_um` with the sensor's out-of-range and fault flags, as the
//!   RT thread turned them into a [`Reading`];
//! * the mode changes: each `mode_change` event, applied at the sample its request took
//!   effect on the RT thread (`first_seq − periods`: the quiet after an excited mode,
//!   `control::loop_controller::EXCITATION_QUIET_S`), with the recorded excitation played
//!   back ([`Playback`]) when the event says the new mode was excited;
//! * the trips rt-loop makes outside the controller (a sensor gap or loss), from their
//!   events; the controller's own trips (out of range, a fault) it makes itself.
//!
//! Where it starts: the controller's state must be known at the first replayed sample, so
//! a recording must begin with the I/O session (`seq` 1: rt-loop's controller then starts
//! from its settings in the recorded mode) or hold a sample with the loop off (after which
//! the state is a function of the reading alone). A gap in the recorded telemetry (a batch
//! the recorder lost), or a replacement of the peak filters (their coefficients are not
//! recorded), ends the comparison there, and the report says so.

use bus::{Mode, SensorFlags, TelemetryFlags, TripReason};
use control::Settings;
use control::excitation::{Excitation, Playback};
use control::loop_controller::{LoopController, ModeChange, Reading};
use recfile::mcap::{EventRecord, McapRecording};
use std::fmt;

/// The first sample where the replay differs from the recording.
#[derive(Clone, Debug, PartialEq)]
pub struct Divergence {
    /// The sample.
    pub seq: u64,
    /// The recorded command (A).
    pub recorded_a: f64,
    /// The recomputed one (A).
    pub replayed_a: f64,
    /// The recorded mode's name after the step.
    pub recorded_mode: String,
    /// The replayed mode's name.
    pub replayed_mode: String,
}

/// What a replay found.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayReport {
    /// The first replayed sample.
    pub first_seq: u64,
    /// Samples compared (up to and including a divergence).
    pub compared: u64,
    /// Mode changes applied.
    pub mode_changes: u64,
    /// The first difference, if any.
    pub divergence: Option<Divergence>,
    /// Why the comparison ended before the recording's end, if it did.
    pub ended_early: Option<String>,
    /// Samples in the recording.
    pub recorded: u64,
}

impl ReplayReport {
    /// No difference over the samples compared.
    pub fn identical(&self) -> bool {
        self.divergence.is_none()
    }
}

impl fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.divergence {
            None => write!(
                f,
                "identical over {} samples (seq {}..={}, {} mode changes)",
                self.compared,
                self.first_seq,
                self.first_seq + self.compared.saturating_sub(1),
                self.mode_changes
            )?,
            Some(d) => write!(
                f,
                "diverges at seq {} (sample {} of the replay): recorded {:e} A in {}, replayed {:e} A in {}",
                d.seq, self.compared, d.recorded_a, d.recorded_mode, d.replayed_a, d.replayed_mode
            )?,
        }
        if let Some(why) = &self.ended_early {
            write!(f, "; compared up to {why}")?;
        }
        Ok(())
    }
}

/// What is applied before the step of a sample.
#[derive(Debug)]
enum Action {
    Trip(TripReason),
    Mode { mode: Mode, excited: bool },
}

fn reading(measurement_um: f64, flags: u32) -> Reading {
    let sensor = TelemetryFlags::from_bits_retain(flags).sensor();
    if sensor.intersects(SensorFlags::SENSOR_FAULT) {
        Reading::Fault
    } else {
        Reading::of(measurement_um, sensor.intersects(SensorFlags::OUT_OF_RANGE))
    }
}

fn mode_of(value: u32) -> Result<Mode, String> {
    Mode::try_from(value).map_err(|e| format!("a recorded mode is not a mode: {e}"))
}

/// The actions of the events, by the sample they are applied before.
type Schedule = Vec<(u64, Action)>;

/// The actions of the events, by the sample they are applied before; the first peak-filter
/// replacement.
fn schedule(events: &[EventRecord]) -> Result<(Schedule, Option<u64>), String> {
    let mut actions = Vec::new();
    let mut peaks_replaced = None;
    for e in events {
        match e.kind.as_str() {
            "mode_change" => {
                let mode = Mode::parse(&e.mode)
                    .ok_or_else(|| format!("a mode change to an unknown mode `{}`", e.mode))?;
                actions.push((
                    e.first_seq.saturating_sub(e.periods),
                    Action::Mode {
                        mode,
                        excited: e.excited,
                    },
                ));
            }
            "trip" => {
                let reason = TripReason::try_from(e.detail)
                    .map_err(|_| format!("a trip of unknown reason {}", e.detail))?;
                // The controller trips itself on its readings; these two rt-loop decides.
                if matches!(reason, TripReason::SensorGap | TripReason::SensorLost) {
                    actions.push((e.first_seq, Action::Trip(reason)));
                }
            }
            "peaks_replaced" => {
                peaks_replaced =
                    Some(peaks_replaced.map_or(e.first_seq, |s: u64| s.min(e.first_seq)));
            }
            _ => {}
        }
    }
    actions.sort_by_key(|(seq, _)| *seq);
    Ok((actions, peaks_replaced))
}

/// Replays `recording` with the controller of `settings`.
pub fn replay(recording: &McapRecording, settings: &Settings) -> Result<ReplayReport, String> {
    let samples = &recording.samples;
    let first = samples
        .first()
        .ok_or_else(|| "the recording holds no samples".to_owned())?;
    let (actions, peaks_replaced) = schedule(&recording.events)?;
    let mut controller = LoopController::new(settings).map_err(|e| e.to_string())?;
    let start = if first.seq == 1 {
        let initial = mode_of(first.mode)?;
        let changed_at_1 = actions
            .iter()
            .any(|(seq, a)| *seq <= 1 && matches!(a, Action::Mode { .. }));
        if initial != Mode::Off && !changed_at_1 {
            // rt-loop's start-up mode (`--mode`), set before its first sample.
            controller.change_mode(ModeChange {
                mode: initial,
                excitation: Excitation::Off,
            });
        }
        0
    } else {
        samples
            .iter()
            .position(|s| s.mode == Mode::Off.as_u32())
            .ok_or_else(|| {
                format!(
                    "the recording starts at seq {} in mode {} and the loop is never off in it: \
                     the controller's state at its first sample is not known (record from \
                     before the loop starts, or across a time the loop is off)",
                    first.seq,
                    Mode::name_of(first.mode)
                )
            })?
    };
    let mut report = ReplayReport {
        first_seq: samples[start].seq,
        compared: 0,
        mode_changes: 0,
        divergence: None,
        ended_early: None,
        recorded: samples.len() as u64,
    };
    let mut next_action = actions.partition_point(|(seq, _)| *seq < samples[start].seq);
    for (i, s) in samples.iter().enumerate().skip(start) {
        if i > start && s.seq != samples[i - 1].seq + 1 {
            report.ended_early = Some(format!(
                "the gap in the recording after seq {} (samples {}..{} not recorded)",
                samples[i - 1].seq,
                samples[i - 1].seq + 1,
                s.seq
            ));
            break;
        }
        if peaks_replaced.is_some_and(|p| s.seq >= p) {
            report.ended_early = Some(format!(
                "seq {}, where the peak filters were replaced (their design is not in the recording)",
                s.seq
            ));
            break;
        }
        while let Some((seq, action)) = actions.get(next_action) {
            if *seq > s.seq {
                break;
            }
            match action {
                Action::Trip(reason) => {
                    if controller.mode() != Mode::Off {
                        controller.trip(*reason);
                    }
                }
                Action::Mode { mode, excited } => {
                    let excitation = if *excited {
                        let values = samples[i..].iter().map(|r| r.excitation_um).collect();
                        Excitation::Playback(Playback::new(values).map_err(|e| e.to_string())?)
                    } else {
                        Excitation::Off
                    };
                    controller.change_mode(ModeChange {
                        mode: *mode,
                        excitation,
                    });
                    report.mode_changes += 1;
                }
            }
            next_action += 1;
        }
        let out = controller.step(reading(s.measurement_um, s.flags));
        report.compared += 1;
        if out.command_a.to_bits() != s.command_a.to_bits() || out.mode.as_u32() != s.mode {
            report.divergence = Some(Divergence {
                seq: s.seq,
                recorded_a: s.command_a,
                replayed_a: out.command_a,
                recorded_mode: Mode::name_of(s.mode),
                replayed_mode: out.mode.as_str().to_owned(),
            });
            break;
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use control::loop_controller::Reading;
    use recfile::mcap::SampleRecord;

    /// A recording made in process: the controller over a noisy reading, with a mode change
    /// to identify (an excitation), one to analyze (the quiet) and a trip.
    fn recorded(settings: &Settings) -> McapRecording {
        let mut controller = LoopController::new(settings).unwrap();
        let mut samples = Vec::new();
        let mut events = Vec::new();
        let mut excitation_left = 0u64;
        for seq in 1..=6_000u64 {
            let change = match seq {
                100 => Some((Mode::Analyze, false)),
                1_000 => Some((Mode::Identify, true)),
                3_000 => Some((Mode::Analyze, false)),
                _ => None,
            };
            if let Some((mode, excited)) = change {
                let excitation = if excited {
                    excitation_left = 2_000;
                    Excitation::Playback(
                        Playback::new((0..2_000).map(|k| 0.01 * (k as f64 * 0.05).sin()).collect())
                            .unwrap(),
                    )
                } else {
                    Excitation::Off
                };
                controller.change_mode(ModeChange { mode, excitation });
                events.push(EventRecord {
                    kind: "mode_change".into(),
                    mode: mode.as_str().into(),
                    first_seq: seq + u64::from(controller.switch_delay()),
                    periods: u64::from(controller.switch_delay()),
                    excited,
                    ..EventRecord::default()
                });
            }
            let y = 0.02 * ((seq as f64) * 0.013).sin() + if seq == 5_000 { 5.0 } else { 0.0 };
            let out = controller.step(Reading::Valid(y));
            excitation_left = excitation_left.saturating_sub(1);
            samples.push(SampleRecord {
                seq,
                time_ns: seq * 50_000,
                measurement_um: y,
                command_a: out.command_a,
                excitation_um: out.excitation_um,
                mode: out.mode.as_u32(),
                flags: 0,
                recording_flags: 0,
            });
        }
        McapRecording {
            samples,
            events,
            ..McapRecording::default()
        }
    }

    #[test]
    fn the_same_settings_replay_identically_and_a_changed_gain_diverges() {
        let settings = Settings::paper();
        let rec = recorded(&settings);
        assert_eq!(
            rec.samples[4_999].mode,
            Mode::Off.as_u32(),
            "the trip at 5000"
        );
        let report = replay(&rec, &settings).unwrap();
        assert!(report.identical(), "{report}");
        assert_eq!(report.compared, 6_000);
        assert_eq!(report.mode_changes, 3);
        let mut changed = Settings::paper();
        changed.vibration_analysis.crossover_hz *= 1.000_001;
        let report = replay(&rec, &changed).unwrap();
        let d = report.divergence.clone().expect("a changed gain diverges");
        assert_eq!(d.seq, 100, "{report}");
    }

    #[test]
    fn a_recording_without_a_known_state_is_refused_and_a_gap_ends_the_comparison() {
        let settings = Settings::paper();
        let mut rec = recorded(&settings);
        // From the middle of the identification pass: the loop is off again only after the trip.
        rec.samples.drain(..1_500);
        let report = replay(&rec, &settings).unwrap();
        assert_eq!(report.first_seq, 5_000, "{report}");
        assert!(report.identical(), "{report}");
        let mut rec = recorded(&settings);
        rec.samples.remove(200);
        let report = replay(&rec, &settings).unwrap();
        assert!(report.identical());
        assert!(report.ended_early.unwrap().contains("after seq 200"));
        let mut rec = recorded(&settings);
        rec.samples.drain(..150);
        rec.samples.truncate(4_000);
        let e = replay(&rec, &settings).unwrap_err();
        assert!(e.contains("never off"), "{e}");
    }
}
