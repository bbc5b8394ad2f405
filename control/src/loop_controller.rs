//! The plain controller of the real-time loop: modes, bumpless switching,
//! current limit with anti-windup, excitation, and the safe state. The
//! rt-loop process wraps it in a thin task (ports, timing, handoff); the
//! in-process simulation runs the very same code, which is what makes the
//! cross-process determinism test meaningful.

use crate::biquad::{Cascade, CascadeFilter};
use crate::build::BuiltSettings;
use crate::config::{ControllerSet, Settings};
use crate::controller::BlockError;
use crate::excitation::Excitation;
use crate::tracking::TrackingBank;

pub use modes::{Mode, TripReason};

/// Index of the controller a mode runs (C_60, C_30, C_m, C_mp); `None` for `off`.
/// The index of track-peaks' controller C_mp in [`LoopController`]'s filters.
const TRACK_PEAKS_INDEX: usize = 3;

fn controller_index(mode: Mode) -> Option<usize> {
    match mode {
        Mode::Off => None,
        Mode::Identify => Some(0),
        Mode::Analyze => Some(1),
        Mode::Track => Some(2),
        Mode::TrackPeaks => Some(TRACK_PEAKS_INDEX),
    }
}

/// One sensor reading as the controller takes it. A fault is its own case, not a NaN
/// smuggled in as a value, so that the trip names it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reading {
    /// A reading (µm); the controller still checks it against the range and for a finite
    /// value.
    Valid(f64),
    /// The sensor reported out of range; its clamped value (µm).
    OutOfRange(f64),
    /// The I/O process flagged a sensor fault: no value.
    Fault,
}

impl Reading {
    /// From the sensor's two outputs: the reading and its out-of-range flag.
    pub fn of(measured_um: f64, out_of_range: bool) -> Self {
        if out_of_range {
            Self::OutOfRange(measured_um)
        } else {
            Self::Valid(measured_um)
        }
    }
}

/// A mode change with its excitation (built off the real-time thread).
#[derive(Debug)]
pub struct ModeChange {
    /// The new mode.
    pub mode: Mode,
    /// Added to the reference r while the mode runs (µm); `Off` for none.
    pub excitation: Excitation,
}

/// What one step produced.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopOutput {
    /// The actuator current to apply from the next sample (A).
    pub command_a: f64,
    /// e = r − y (µm).
    pub error_um: f64,
    /// r, the excitation (µm).
    pub excitation_um: f64,
    /// The current limit was hit on this step.
    pub saturated: bool,
    /// The mode after this step.
    pub mode: Mode,
    /// Set on the step that tripped to the safe state.
    pub tripped: Option<TripReason>,
}

/// The loop controller: four discrete controllers, one running.
#[derive(Debug)]
pub struct LoopController {
    /// C_60, C_30, C_m, C_mp, each with its own state.
    filters: [CascadeFilter; 4],
    mode: Mode,
    excitation: Excitation,
    current_limit_a: f64,
    half_range_um: f64,
    last_command_a: f64,
    last_error_um: f64,
    /// The command low-passed (time constant [`TRANSFER_LOW_PASS_S`]): the
    /// part of it a newly switched-in controller takes over.
    command_low_a: f64,
    command_low_alpha: f64,
    /// What the new controller did not take over at a switch; added to its
    /// output and decaying with [`TRANSFER_DECAY_S`], so the command has no
    /// step and no fast content is held.
    transfer_offset_a: f64,
    transfer_decay: f64,
    saturations: u64,
    last_trip: Option<TripReason>,
    /// Peak filters of track-peaks that follow their lines
    /// ([`crate::tracking`]), after `filters[TrackPeaks]` (then the PID, the
    /// notches and any fixed peak filters); empty: C_mp is the cascade alone.
    tracking: TrackingBank,
    /// A change away from an excited mode, waiting for the quiet
    /// ([`EXCITATION_QUIET_S`]): the excitation has stopped, the old controller still
    /// runs. Also kept through a trip (its excitation is handed back by the next
    /// `change_mode`, not dropped on the real-time thread).
    pending: Option<ModeChange>,
    /// Samples of the quiet still to run before `pending` is switched in.
    quiet_left: u32,
    quiet_samples: u32,
}

/// Time constant of the command low-pass whose value a switched-in
/// controller holds (s). The tracking command carries ~0.4 A rms above
/// 100 Hz (it rejects the broadband vibration); a slow controller that
/// integrated that instantaneous value would drive the mover out of range
/// before it could react.
pub const TRANSFER_LOW_PASS_S: f64 = 5e-3;
/// Decay time constant of the transfer offset (s).
pub const TRANSFER_DECAY_S: f64 = 1e-3;
/// How long the old controller runs on, with the excitation stopped, before a change away
/// from an excited mode switches the new controller in (s). The identification's
/// excitation leaves the mover moving; C_30 taking over that motion from C_60 at once
/// drove it out of the ±1.25 µm range after 1 in 10 such switches (in process: 20 of 200
/// switches at the end of the last pass); with C_60 left 20 ms to bring the mover to rest
/// first, none of 200 did (largest |y| 0.42 µm). C_60 settles in a few milliseconds
/// (crossover 60 Hz).
pub const EXCITATION_QUIET_S: f64 = 20e-3;

impl LoopController {
    /// Builds every controller of the settings (allocates: start-up only).
    /// Starts in `off`. It does not prove the loops: a process that drives
    /// the actuator builds from [`Settings::build`] ([`LoopController::from_built`]).
    pub fn new(settings: &Settings) -> Result<Self, BlockError> {
        let ControllerSet {
            c_30,
            c_60,
            c_m,
            c_mp,
        } = settings.discrete_controllers()?;
        Ok(Self::with_cascades(
            settings,
            [c_60.cascade, c_30.cascade, c_m.cascade, c_mp.cascade],
        ))
    }

    /// The controller of settings built and proven by [`Settings::build`]
    /// (the same discretisation the start-up checks proved). Starts in `off`.
    pub fn from_built(settings: &Settings, built: &BuiltSettings) -> Self {
        let cascade = |mode| {
            built
                .for_mode(mode)
                .map(|l| l.controller.cascade.clone())
                .expect("every mode but off runs a built loop")
        };
        Self::with_cascades(
            settings,
            [
                cascade(Mode::Identify),
                cascade(Mode::Analyze),
                cascade(Mode::Track),
                cascade(Mode::TrackPeaks),
            ],
        )
    }

    fn with_cascades(settings: &Settings, cascades: [Cascade; 4]) -> Self {
        let filters = cascades.map(CascadeFilter::new);
        Self {
            filters,
            mode: Mode::Off,
            excitation: Excitation::Off,
            current_limit_a: settings.actuator.current_limit_a,
            half_range_um: settings.sensor.range_um / 2.0,
            last_command_a: 0.0,
            last_error_um: 0.0,
            command_low_a: 0.0,
            command_low_alpha: 1.0 - (-settings.sample_period_s() / TRANSFER_LOW_PASS_S).exp(),
            transfer_offset_a: 0.0,
            transfer_decay: (-settings.sample_period_s() / TRANSFER_DECAY_S).exp(),
            saturations: 0,
            last_trip: None,
            tracking: TrackingBank::EMPTY,
            pending: None,
            quiet_left: 0,
            quiet_samples: (EXCITATION_QUIET_S / settings.sample_period_s()).round() as u32,
        }
    }

    /// The running mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The last command (A).
    pub fn last_command_a(&self) -> f64 {
        self.last_command_a
    }

    /// Steps on which the current limit was hit.
    pub fn saturations(&self) -> u64 {
        self.saturations
    }

    /// The reason of the last trip to the safe state, if any.
    pub fn last_trip(&self) -> Option<TripReason> {
        self.last_trip
    }

    /// The current limit (A).
    pub fn current_limit_a(&self) -> f64 {
        self.current_limit_a
    }

    /// Switches mode at the next step. Bumpless: the new controller's state
    /// is initialised so that its output continues from the low-passed
    /// command (with the last error at its input), and the rest of the last
    /// command is added as an offset that decays within a few milliseconds:
    /// the command has no step, and the new controller does not hold the
    /// old one's fast content. Returns the previous change (its excitation)
    /// so the caller can drop it off the real-time thread. No allocation.
    ///
    /// Two exceptions, both about an excitation's fast current (up to the identification's
    /// 4 A peaks at 0.2-5 kHz): the rest of the command is *not* carried as the decaying
    /// offset when the old mode ran an excitation, since a 1 ms pulse of that instant's
    /// value (up to 4 A, one sign) kicks the mover by micrometres, out of the sensor's
    /// range (seen in lockstep, 6-17 ms after one in five such switches); the excitation's
    /// content simply stops. And a change that keeps the mode (the next identification
    /// pass: a new excitation, the same C_60) leaves the controller's state as it is.
    /// A change to another running mode from an excited one stops the excitation at once
    /// and switches the new controller in [`EXCITATION_QUIET_S`] later
    /// ([`LoopController::switch_delay`]); a change to `off` is never delayed.
    pub fn change_mode(&mut self, change: ModeChange) -> ModeChange {
        // A change that arrives during a quiet replaces the waiting one; the quiet runs on.
        let superseded = self.pending.take();
        let excited = !matches!(self.excitation, Excitation::Off);
        let quiet_first = (excited || superseded.is_some())
            && change.mode != self.mode
            && controller_index(change.mode).is_some()
            && controller_index(self.mode).is_some()
            && self.quiet_samples > 0;
        if quiet_first {
            if superseded.is_none() {
                self.quiet_left = self.quiet_samples;
            }
            let stopped = std::mem::replace(&mut self.excitation, Excitation::Off);
            self.pending = Some(change);
            return ModeChange {
                mode: self.mode,
                excitation: superseded.map_or(stopped, |waiting| waiting.excitation),
            };
        }
        let ModeChange { mode, excitation } = change;
        if mode == self.mode && controller_index(mode).is_some() {
            // The same controller runs on; only the excitation changes.
        } else if let Some(index) = controller_index(mode) {
            self.initialise(index, self.last_error_um, self.command_low_a);
            self.transfer_offset_a = if excited {
                0.0
            } else {
                self.last_command_a - self.command_low_a
            };
        } else {
            self.last_command_a = 0.0;
            self.command_low_a = 0.0;
            self.transfer_offset_a = 0.0;
        }
        if mode != Mode::Off {
            self.last_trip = None;
        }
        let old_mode = std::mem::replace(&mut self.mode, mode);
        let old_excitation = std::mem::replace(&mut self.excitation, excitation);
        ModeChange {
            mode: old_mode,
            // While a change waited, the running excitation was already off.
            excitation: superseded.map_or(old_excitation, |waiting| waiting.excitation),
        }
    }

    /// Samples until the last change takes effect: 0, or the rest of the quiet
    /// ([`EXCITATION_QUIET_S`]) when it left an excited mode. The new mode's first sample
    /// is the one `switch_delay()` samples after the next step.
    pub fn switch_delay(&self) -> u32 {
        if self.pending.is_some() {
            self.quiet_left
        } else {
            0
        }
    }

    /// Replaces the track-peaks controller C_mp with `filter` (a new set of peak filters,
    /// eq. (15), built and proven off the real-time thread). If track-peaks is running the
    /// switch is bumpless as in [`LoopController::change_mode`]: the new controller's state
    /// is initialised so that its output continues from the low-passed command, and the
    /// rest of the last command decays as an offset. The two are swapped in place: `filter`
    /// holds the old controller afterwards, so the caller can drop it (and the box it came
    /// in) off the real-time thread. No allocation, no deallocation.
    pub fn replace_track_peaks(&mut self, filter: &mut CascadeFilter) {
        let mut none = TrackingBank::EMPTY;
        self.replace_track_peaks_tracking(filter, &mut none);
    }

    /// [`LoopController::replace_track_peaks`] with peak filters that follow their lines:
    /// C_mp becomes `filter` (the PID, the notches, the fixed peak filters) followed by
    /// `tracking`. Bumpless in the same way (the tracking filters start at rest at the
    /// low-passed command, where their gain is 1). Both are swapped in place; no
    /// allocation.
    pub fn replace_track_peaks_tracking(
        &mut self,
        filter: &mut CascadeFilter,
        tracking: &mut TrackingBank,
    ) {
        let index = controller_index(Mode::TrackPeaks).expect("track-peaks runs a controller");
        std::mem::swap(&mut self.filters[index], filter);
        std::mem::swap(&mut self.tracking, tracking);
        if self.mode == Mode::TrackPeaks {
            self.initialise(index, self.last_error_um, self.command_low_a);
            self.transfer_offset_a = self.last_command_a - self.command_low_a;
        }
    }

    /// The tracking peak filters of track-peaks (empty when its peak filters are fixed).
    pub fn tracking(&self) -> &TrackingBank {
        &self.tracking
    }

    /// Controller `index`'s state set so that its output continues from `output` with
    /// `error` at its input (track-peaks: the tracking filters at rest at `output`).
    fn initialise(&mut self, index: usize, error: f64, output: f64) {
        self.filters[index].initialise_for_output(error, output);
        if index == TRACK_PEAKS_INDEX {
            self.tracking.settle(output);
        }
    }

    /// Continues the running mode from `command_a` (the current the actuator
    /// actually had, e.g. 0 A after a sensor gap): the controller's state is
    /// initialised so that its output continues from there. No allocation.
    pub fn resume_from(&mut self, command_a: f64) {
        if let Some(index) = controller_index(self.mode) {
            self.initialise(index, self.last_error_um, command_a);
        }
        self.last_command_a = command_a;
    }

    /// Goes to the safe state now: mode `off`, 0 A. The excitation (or a change waiting
    /// for its quiet) stays owned here until the next `change_mode` hands it back.
    pub fn trip(&mut self, reason: TripReason) {
        self.mode = Mode::Off;
        self.last_command_a = 0.0;
        self.command_low_a = 0.0;
        self.transfer_offset_a = 0.0;
        self.last_trip = Some(reason);
    }

    /// One sample: the sensor's reading (µm) in, the command for the next
    /// sample out. A reading out of range, not finite, or a fault trips to the
    /// safe state at once: the command of this very step is 0 A.
    #[inline]
    pub fn step(&mut self, reading: Reading) -> LoopOutput {
        let (measured_um, bad) = match reading {
            Reading::Fault => (f64::NAN, Some(TripReason::SensorFault)),
            Reading::Valid(y) | Reading::OutOfRange(y) if !y.is_finite() => {
                (y, Some(TripReason::InvalidSample))
            }
            Reading::OutOfRange(y) => (y, Some(TripReason::OutOfRange)),
            Reading::Valid(y) if y.abs() > self.half_range_um => (y, Some(TripReason::OutOfRange)),
            Reading::Valid(y) => (y, None),
        };
        if let Some(reason) = bad {
            let tripped = (self.mode != Mode::Off).then_some(reason);
            if tripped.is_some() {
                self.trip(reason);
            }
            return LoopOutput {
                command_a: 0.0,
                error_um: if measured_um.is_finite() {
                    -measured_um
                } else {
                    0.0
                },
                excitation_um: 0.0,
                saturated: false,
                mode: self.mode,
                tripped,
            };
        }
        let Some(index) = controller_index(self.mode) else {
            self.last_error_um = -measured_um;
            self.last_command_a = 0.0;
            self.command_low_a = 0.0;
            return LoopOutput {
                command_a: 0.0,
                error_um: -measured_um,
                excitation_um: 0.0,
                saturated: false,
                mode: Mode::Off,
                tripped: None,
            };
        };
        let index = if self.pending.is_some() {
            if self.quiet_left == 0 {
                let waiting = self.pending.take().expect("checked");
                // The running excitation is off: what comes back holds no heap.
                let _off = self.change_mode(waiting);
                controller_index(self.mode).expect("a waiting change runs a controller")
            } else {
                self.quiet_left -= 1;
                index
            }
        } else {
            index
        };
        let reference = self.excitation.next();
        let error = reference - measured_um;
        let offset = self.transfer_offset_a;
        self.transfer_offset_a *= self.transfer_decay;
        let mut output = self.filters[index].step(error);
        if index == TRACK_PEAKS_INDEX && !self.tracking.is_empty() {
            output = self.tracking.filter(output);
            // The estimators listen to the command (≈ −d/P below crossover: no notch
            // of the filters' own in it, crate::tracking).
            self.tracking.follow(output);
        }
        let mut command = output + offset;
        let saturated = command.abs() > self.current_limit_a;
        if saturated {
            // Anti-windup by back-calculation: the state is set so that the
            // controller's output is the limited command, so the integrator
            // does not run away while the actuator is saturated.
            command = command.clamp(-self.current_limit_a, self.current_limit_a);
            self.initialise(index, error, command - offset);
            self.saturations += 1;
        }
        self.last_error_um = error;
        self.last_command_a = command;
        self.command_low_a += self.command_low_alpha * (command - self.command_low_a);
        LoopOutput {
            command_a: command,
            error_um: error,
            excitation_um: reference,
            saturated,
            mode: self.mode,
            tripped: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn controller() -> LoopController {
        LoopController::new(&Settings::paper()).unwrap()
    }

    fn change(mode: Mode) -> ModeChange {
        ModeChange {
            mode,
            excitation: Excitation::Off,
        }
    }

    fn multisine() -> Excitation {
        use crate::excitation::{Multisine, MultisineSpec, Phases};
        let spec = MultisineSpec {
            sample_rate_hz: 20_000.0,
            record_len: 2_000,
            f_lo_hz: 100.0,
            f_hi_hz: 2_000.0,
            lines: 8,
            phases: Phases::Schroeder,
        };
        Excitation::from(Multisine::flat(&spec, 0.05).unwrap())
    }

    #[test]
    fn leaving_an_excited_mode_stops_the_excitation_then_switches_after_the_quiet() {
        let mut c = controller();
        c.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: multisine(),
        });
        assert_eq!(c.switch_delay(), 0, "off -> identify is at once");
        for _ in 0..2_000 {
            assert_eq!(c.step(Reading::Valid(0.0)).mode, Mode::Identify);
        }
        let back = c.change_mode(change(Mode::Analyze));
        // The stopped excitation comes back at once (dropped by the caller, off the RT thread).
        assert!(matches!(back.excitation, Excitation::Multisine(_)));
        assert_eq!(back.mode, Mode::Identify);
        let quiet = c.switch_delay();
        assert_eq!(quiet, 400, "20 ms at 20 kHz");
        for k in 0..quiet {
            let out = c.step(Reading::Valid(0.0));
            assert_eq!(out.mode, Mode::Identify, "sample {k} of the quiet");
            assert_eq!(
                out.excitation_um, 0.0,
                "the excitation stopped at the request"
            );
        }
        assert_eq!(c.step(Reading::Valid(0.0)).mode, Mode::Analyze);
        assert_eq!(c.switch_delay(), 0);
    }

    #[test]
    fn off_is_never_delayed_and_a_trip_keeps_a_waiting_change_for_the_caller() {
        let mut c = controller();
        c.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: multisine(),
        });
        c.step(Reading::Valid(0.0));
        c.change_mode(change(Mode::Off));
        assert_eq!(c.switch_delay(), 0);
        assert_eq!(c.step(Reading::Valid(0.0)).command_a, 0.0);
        assert_eq!(c.mode(), Mode::Off);

        // A change waiting for its quiet, then a trip: nothing is dropped on the RT
        // thread; the next change hands the waiting one's excitation back.
        c.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: multisine(),
        });
        c.step(Reading::Valid(0.0));
        c.change_mode(ModeChange {
            mode: Mode::Analyze,
            excitation: multisine(),
        });
        assert_eq!(
            c.step(Reading::Valid(2.0)).tripped,
            Some(TripReason::OutOfRange)
        );
        for _ in 0..1_000 {
            assert_eq!(
                c.step(Reading::Valid(0.0)).mode,
                Mode::Off,
                "no switch after a trip"
            );
        }
        let back = c.change_mode(change(Mode::Analyze));
        assert!(matches!(back.excitation, Excitation::Multisine(_)));
        assert_eq!(c.switch_delay(), 0);
        assert_eq!(c.step(Reading::Valid(0.0)).mode, Mode::Analyze);
    }

    #[test]
    fn a_change_during_the_quiet_replaces_the_waiting_one_and_the_quiet_runs_on() {
        let mut c = controller();
        c.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: multisine(),
        });
        c.step(Reading::Valid(0.0));
        c.change_mode(change(Mode::Analyze));
        for _ in 0..100 {
            c.step(Reading::Valid(0.0));
        }
        let back = c.change_mode(ModeChange {
            mode: Mode::Track,
            excitation: Excitation::Off,
        });
        assert_eq!(back.mode, Mode::Identify);
        assert_eq!(c.switch_delay(), 300, "the quiet is not restarted");
        for _ in 0..300 {
            assert_eq!(c.step(Reading::Valid(0.0)).mode, Mode::Identify);
        }
        assert_eq!(c.step(Reading::Valid(0.0)).mode, Mode::Track);
    }

    #[test]
    fn off_commands_zero() {
        let mut c = controller();
        assert_eq!(c.step(Reading::Valid(0.1)).command_a, 0.0);
    }

    #[test]
    fn switching_is_bumpless() {
        let mut c = controller();
        c.change_mode(change(Mode::Analyze));
        let mut last = 0.0;
        for k in 0..4000 {
            last = c
                .step(Reading::Valid(0.05 * (k as f64 * 0.01).sin()))
                .command_a;
        }
        c.change_mode(change(Mode::TrackPeaks));
        let after = c
            .step(Reading::Valid(0.05 * (4000.0f64 * 0.01).sin()))
            .command_a;
        // The tracking controller's b0 is ~49 A/µm: without initialisation
        // the command would jump by the full PID output. With it, the step
        // is only b0 times the change of the error over one sample.
        assert!((after - last).abs() < 0.1, "{last} -> {after}");
    }

    #[test]
    fn out_of_range_trips_to_zero_within_the_step() {
        let mut c = controller();
        c.change_mode(change(Mode::Track));
        c.step(Reading::Valid(0.01));
        let out = c.step(Reading::Valid(1.3));
        assert_eq!(out.command_a, 0.0);
        assert_eq!(out.tripped, Some(TripReason::OutOfRange));
        assert_eq!(c.mode(), Mode::Off);
        let out = c.step(Reading::Valid(f64::NAN));
        assert_eq!(out.command_a, 0.0);
        let mut c = controller();
        c.change_mode(change(Mode::Track));
        assert_eq!(
            c.step(Reading::OutOfRange(0.0)).tripped,
            Some(TripReason::OutOfRange)
        );
    }

    #[test]
    fn current_limit_with_anti_windup() {
        let mut c = controller();
        c.change_mode(change(Mode::Track));
        // A small constant error (10 nm: 0.5 A of proportional action)
        // winds the integrator up to the limit within ~0.1 s; after 1 s
        // without anti-windup the integral would hold ~14 A. When the error
        // goes away the command must leave the limit at once.
        for _ in 0..20_000 {
            let out = c.step(Reading::Valid(-0.01));
            assert!(out.command_a.abs() <= c.current_limit_a() + 1e-12);
        }
        assert!(c.saturations() > 0);
        let out = c.step(Reading::Valid(0.0));
        assert!(
            out.command_a.abs() < c.current_limit_a(),
            "{}",
            out.command_a
        );
    }

    #[test]
    fn a_sensor_fault_trips_with_its_own_cause() {
        let mut c = controller();
        c.change_mode(change(Mode::Track));
        c.step(Reading::Valid(0.01));
        let out = c.step(Reading::Fault);
        assert_eq!(out.command_a, 0.0);
        assert_eq!(out.tripped, Some(TripReason::SensorFault));
        assert_eq!(c.last_trip(), Some(TripReason::SensorFault));
        assert_eq!(
            Reading::of(0.3, true),
            Reading::OutOfRange(0.3),
            "the flag decides"
        );
    }
}
