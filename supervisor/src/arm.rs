//! `supervisor arm`: brings a tripped loop back to a mode, once the trip's cause is gone.
//!
//! A trip leaves the loop latched in `off` (0 A). On the simulated plant, and on the real
//! platform, the mover then settles on its flexure suspension (docs/simulation.md). Arming:
//!
//! 1. refuses while the cause persists: the I/O process must publish fresh heartbeats and
//!    samples, and the last [`ARM_WINDOW_SAMPLES`] readings must all be finite, in range, and
//!    within [`ARM_MAX_UM`] of the working point (the mover has settled); it waits up to a
//!    timeout for that, then refuses with what it saw;
//! 2. starts C_30 (`analyze`) from 0 A: the controller's state is initialised for the output
//!    0 A it takes over (bumpless, as every switch of the loop controller);
//! 3. waits until the loop has run `analyze` for the guard's settling time, then switches to
//!    the target mode (the tracking modes only from a settled C_30, as the transition table
//!    asks), again bumplessly.
//!
//! Every request goes through the guarded state machine like any other.

use std::time::{Duration, Instant};

use bus::{Mode, TripReason};

use crate::capture::Capture;
use crate::guard::SETTLE_SAMPLES;
use crate::request::{Refusal, RefusalCode, Request};
use crate::session::Supervisor;

/// Readings judged before arming: 0.5 s at 20 kHz.
pub const ARM_WINDOW_SAMPLES: u64 = 10_000;

/// The largest |y| (µm) of a settled mover: 40 % of the sensor's half range. At 0 A the
/// reading is the vibration itself (≈ 0.1 µm rms with the robot servo on); a mover still
/// swinging on its suspension after a trip exceeds it.
pub const ARM_MAX_UM: f64 = 0.5;

/// What arming did.
#[derive(Debug, Clone, PartialEq)]
pub struct Armed {
    /// The trip that was latched (cause, sample), if one was.
    pub trip: Option<(Option<TripReason>, u64)>,
    /// The mode the loop runs now.
    pub mode: Mode,
    /// The sample from which it runs it.
    pub effective_seq: u64,
    /// The sample from which C_30 ran (the first step).
    pub analyze_seq: u64,
}

fn not_armable(message: impl Into<String>) -> Refusal {
    Refusal::new(RefusalCode::NotArmable, message)
}

/// The mode to arm: the one given, else the one that tripped.
fn target_mode(given: Option<Mode>, tripped: Option<Mode>) -> Result<Mode, Refusal> {
    let target = given
        .or(tripped)
        .ok_or_else(|| not_armable("no trip is latched and no --mode was given: nothing to arm"))?;
    match target {
        Mode::Off => Err(not_armable("arming to off: the loop is off already")),
        Mode::Identify => Err(Refusal::new(
            RefusalCode::ExcitationRequired,
            "identify needs an excitation: arm to analyze, then request identify with one",
        )),
        m => Ok(m),
    }
}

/// Arms the loop (module doc). `wait` bounds how long the trip's cause may take to go.
pub fn arm(sup: &mut Supervisor, given: Option<Mode>, wait: Duration) -> Result<Armed, Refusal> {
    let st = sup.wait_for_heartbeats(crate::ANSWER_TIMEOUT);
    let Some(rt) = st.rt.filter(|_| st.rt_loop.alive()) else {
        return Err(Refusal::new(
            RefusalCode::RtLoopNotRunning,
            format!("rt-loop is not running on instance {}", st.instance),
        ));
    };
    let mode = st.mode().ok_or_else(|| {
        Refusal::new(
            RefusalCode::RtLoopNotRunning,
            "rt-loop publishes no fresh heartbeat",
        )
    })?;
    if mode != Mode::Off {
        return Err(not_armable(format!(
            "the loop runs {}: nothing to arm",
            mode.as_str()
        )));
    }
    let trip =
        (rt.trip_reason != 0).then(|| (TripReason::try_from(rt.trip_reason).ok(), rt.trip_seq));
    let tripped_mode = if trip.is_some() {
        Mode::try_from(rt.trip_mode)
            .ok()
            .filter(|m| *m != Mode::Off)
    } else {
        None
    };
    let target = target_mode(given, tripped_mode)?;
    let period_ns = (1e9 / 20_000.0) as u64;
    let mut capture =
        Capture::new(sup, period_ns).map_err(|e| Refusal::new(RefusalCode::Bus, e.0))?;
    capture.silence_timeout = Duration::from_secs(2);

    // 1. The cause must be gone: fresh samples, all in range, the mover settled.
    let give_up = Instant::now() + wait;
    loop {
        let st = sup.status();
        if !st.io_process.alive()
            || st
                .io_heartbeat_age()
                .is_none_or(|a| a > crate::guard::IO_FRESH)
        {
            if Instant::now() >= give_up {
                return Err(not_armable(
                    "the I/O process publishes no fresh heartbeat: the sensor is not back",
                ));
            }
            std::thread::sleep(Duration::from_millis(50));
            continue;
        }
        let from = st.rt.map_or(0, |r| r.last_seq + 1);
        let window = capture
            .record_until(
                from,
                ARM_WINDOW_SAMPLES,
                Some(give_up + Duration::from_secs(2)),
            )
            .map_err(|e| not_armable(format!("no sensor samples to judge by: {e}")))?;
        let max = window.max_abs_um();
        if window.out_of_range == 0 && window.lost == 0 && max <= ARM_MAX_UM {
            break;
        }
        if Instant::now() >= give_up {
            return Err(not_armable(if window.out_of_range > 0 {
                format!(
                    "the sensor still reads out of range or invalid ({} of the last {} readings)",
                    window.out_of_range,
                    window.measurement.len()
                )
            } else {
                format!(
                    "the mover has not settled: |y| up to {max:.3} µm over the last {:.1} s (limit {ARM_MAX_UM} µm)",
                    ARM_WINDOW_SAMPLES as f64 / 20_000.0
                )
            }));
        }
    }

    // 2. C_30 from 0 A.
    let analyze = sup.request(Request::mode(Mode::Analyze))?;
    if target == Mode::Analyze {
        return Ok(Armed {
            trip,
            mode: Mode::Analyze,
            effective_seq: analyze.effective_seq,
            analyze_seq: analyze.effective_seq,
        });
    }
    // 3. Settled in analyze (counted in samples, so that it holds in lockstep too), then
    // the target mode.
    capture
        .record(analyze.effective_seq + SETTLE_SAMPLES, 1)
        .map_err(|e| not_armable(format!("C_30 did not run: {e}")))?;
    // The guard reads the sensor's flags from the I/O heartbeat (10 Hz): a heartbeat taken
    // in the 0 A before C_30 started, or during a short stall, shows SAFE_STATE for a moment.
    let ack = sup.request_when_clear(Request::mode(target), Duration::from_secs(10))?;
    Ok(Armed {
        trip,
        mode: ack.mode,
        effective_seq: ack.effective_seq,
        analyze_seq: analyze.effective_seq,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_is_the_given_mode_else_the_tripped_one() {
        assert_eq!(
            target_mode(None, Some(Mode::TrackPeaks)),
            Ok(Mode::TrackPeaks)
        );
        assert_eq!(
            target_mode(Some(Mode::Track), Some(Mode::TrackPeaks)),
            Ok(Mode::Track)
        );
        assert_eq!(
            target_mode(None, None).unwrap_err().code,
            RefusalCode::NotArmable
        );
        assert_eq!(
            target_mode(Some(Mode::Identify), None).unwrap_err().code,
            RefusalCode::ExcitationRequired
        );
        assert_eq!(
            target_mode(Some(Mode::Off), None).unwrap_err().code,
            RefusalCode::NotArmable
        );
    }
}
