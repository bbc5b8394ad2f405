//! The operator console: the commands behind the `supervisor` binary, argument checks, and
//! the exit statuses (`app::Exit`, the table every nanotrack binary shares).

use core::time::Duration;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use app::Exit;
use bus::{ExcitationKind, ExcitationSettings, Mode};

use crate::health::{HealthMonitor, SafeAction};
use crate::request::{Refusal, RefusalCode, Request};
use crate::session::Supervisor;
use crate::status::{ProcessState, SystemStatus};

/// The exit status table for `--help`.
pub const EXIT_STATUS_HELP: &str = "\
EXIT STATUS
  0  ok: request accepted (the acknowledgement names the sample it took effect at);
     status printed and rt-loop running; watch ended by Ctrl-C
  1  refused: by the supervisor's state machine (nothing sent) or by the rt-loop
     (its reason passed on verbatim; nothing changed)
  1  also: the signal handler or the status output failed
  2  bad input: instance name, mode, number or option combination, contract version
     mismatch (nothing sent)
  4  bus failure (iceoryx2 node, service or port)
  5  rt-loop not running (nothing sent) or no answer within 2 s (outcome unknown);
     for status: printed, but rt-loop is not running
  experiment: 0 every figure within tolerance; 1 a judged figure out of tolerance or a
     step failed (the controller or the software); 3 the machine gave the loop too
     little clean time to judge a tracking row; 5 the set is not running; 6 stopped by
     a signal
  The statuses mean the same in every nanotrack binary (README, `app::Exit`).
  arm: 1 also when the trip's cause persists (the message says which) or nothing is tripped

STATE MACHINE (checked before sending, from the live status)
  off, and the robot servo, are always allowed. identify needs an excitation;
  identify, analyze and excitations need a running I/O process (fresh heartbeat);
  track and track-peaks only from a loop settled in analyze or identify for 1 s (and
  20 000 samples) with the sensor in range (I/O status without OUT_OF_RANGE / SAFE_STATE), or between the
  tracking modes with the sensor in range; peaks on|off only while tracking. A fresh
  supervisor process has not seen how long the loop has been in analyze: `mode track`
  watches it for up to --settle-timeout-ms before deciding.";

/// Parses an excitation amplitude in µm: a finite number > 0.
pub fn parse_amplitude(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a number (µm)"))?;
    if !(v.is_finite() && v > 0.0) {
        return Err(format!(
            "the amplitude must be a finite number > 0 µm (got {s})"
        ));
    }
    Ok(v)
}

/// Parses a band `LO,HI` in Hz: finite, 0 < LO < HI.
pub fn parse_band(s: &str) -> Result<(f64, f64), String> {
    let Some((lo, hi)) = s.split_once(',') else {
        return Err(format!("`{s}` is not a band LO,HI in Hz (e.g. 10,2000)"));
    };
    let num = |t: &str, which: &str| -> Result<f64, String> {
        let v: f64 = t
            .trim()
            .parse()
            .map_err(|_| format!("{which} band edge `{}` is not a number (Hz)", t.trim()))?;
        if !v.is_finite() {
            return Err(format!(
                "{which} band edge must be finite (got {})",
                t.trim()
            ));
        }
        Ok(v)
    };
    let (lo, hi) = (num(lo, "the lower")?, num(hi, "the upper")?);
    if !(lo > 0.0 && lo < hi) {
        return Err(format!(
            "the band must satisfy 0 < LO < HI (got {lo},{hi} Hz)"
        ));
    }
    Ok((lo, hi))
}

/// Builds excitation settings from the CLI's pieces.
pub fn excitation(
    kind: ExcitationKind,
    amplitude_um: f64,
    band_hz: (f64, f64),
    seed: u64,
) -> ExcitationSettings {
    ExcitationSettings::new(kind, amplitude_um, band_hz, seed)
}

fn connect(instance: &str) -> Result<Supervisor, Exit> {
    Supervisor::connect(instance).map_err(|e| {
        eprintln!("supervisor: {e}");
        e.exit()
    })
}

/// `supervisor status [--json]`: prints the status; 0 if the rt-loop runs, else 3.
pub fn status(instance: &str, json: bool) -> Exit {
    let mut sup = match connect(instance) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let st = sup.wait_for_heartbeats(crate::ANSWER_TIMEOUT);
    let mut out = std::io::stdout().lock();
    let written = if json {
        writeln!(out, "{}", st.to_json())
    } else {
        write!(out, "{}", st.report())
    };
    if let Err(e) = written.and_then(|()| out.flush()) {
        eprintln!("supervisor: cannot write the status: {e}");
        return Exit::Failed;
    }
    if st.rt_loop.state == ProcessState::Running {
        Exit::Ok
    } else {
        Exit::NotRunning
    }
}

/// Prints the outcome of a request; returns the exit status.
fn report_outcome(request: &Request, outcome: Result<crate::request::Ack, Refusal>) -> Exit {
    match outcome {
        Ok(ack) => {
            println!(
                "accepted: {request}; mode {} from sample {}",
                ack.mode.as_str(),
                ack.effective_seq
            );
            Exit::Ok
        }
        Err(r) => {
            eprintln!("supervisor: {r}");
            r.code.exit()
        }
    }
}

/// `supervisor mode|peaks|servo ...`: checks `request` against the state machine, sends it,
/// prints the acknowledgement (or the refusal). `settle_timeout`: how long to watch a loop
/// in analyze/identify that this process has not yet seen for [`crate::SETTLE_TIME`].
pub fn request(instance: &str, request: Request, settle_timeout: Duration) -> Exit {
    if let Err(r) = request.validate_fields() {
        eprintln!("supervisor: {r}");
        return r.code.exit();
    }
    let mut sup = match connect(instance) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let st = sup.wait_for_heartbeats(crate::ANSWER_TIMEOUT);
    if st.rt_loop.state != ProcessState::Running {
        let r = crate::status::conditions_or_refusal(&st)
            .err()
            .unwrap_or_else(|| Refusal::new(RefusalCode::RtLoopNotRunning, "rt-loop not running"));
        eprintln!("supervisor: {r}");
        return r.code.exit();
    }
    let outcome = sup.request_when_settled(request, settle_timeout);
    report_outcome(&request, outcome)
}

/// Default of `--settle-timeout-ms`: a little more than [`crate::SETTLE_TIME`].
pub const DEFAULT_SETTLE_TIMEOUT: Duration = Duration::from_millis(1500);

/// How often `watch` polls liveness and heartbeats (50 Hz: a death is reported within
/// ~20 ms plus the node listing).
pub const WATCH_POLL: Duration = Duration::from_millis(20);

/// Timestamped lines on stdout for `watch`.
struct Log {
    start: Instant,
    out: std::io::StdoutLock<'static>,
}

impl Log {
    fn say(&mut self, text: impl AsRef<str>) {
        let t = self.start.elapsed().as_secs_f64();
        let _ = writeln!(self.out, "[{t:9.3} s] {}", text.as_ref());
        let _ = self.out.flush();
    }
}

/// `supervisor watch`: a status line every `interval`, health events as they happen, until
/// `stop` is set (Ctrl-C). A dead I/O process makes it command `off`; a dead rt-loop is
/// reported together with the I/O process's own 0 A safe state, confirmed from its heartbeat.
pub fn watch(instance: &str, interval: Duration, stop: &AtomicBool) -> Exit {
    let mut sup = match connect(instance) {
        Ok(s) => s,
        Err(code) => return code,
    };
    let mut log = Log {
        start: Instant::now(),
        out: std::io::stdout().lock(),
    };
    log.say(format!(
        "watching instance {instance}: a line every {} ms, health polled every {} ms (Ctrl-C ends)",
        interval.as_millis(),
        WATCH_POLL.as_millis()
    ));
    // Let the heartbeats of the running processes arrive before the first events.
    let _ = sup.wait_for_heartbeats(Duration::from_millis(300));
    let mut health = HealthMonitor::default();
    let mut next_line = Instant::now();
    // Since when (monotonic ns) the I/O process's safe state is awaited after an rt-loop death.
    let mut awaiting_zero: Option<u64> = None;
    while !stop.load(Ordering::Relaxed) {
        let polled = Instant::now();
        let st = sup.status();
        for event in health.update(&st) {
            log.say(event.describe());
            match event.action() {
                SafeAction::None => {}
                SafeAction::CommandOff => command_off(&mut sup, &st, &mut log),
                SafeAction::IoForcesZero => {
                    log.say(
                        "  no command reaches the loop now: the I/O process forces 0 A by itself after io.command_timeout_periods (4 in config/paper.toml) periods without a command; waiting for its heartbeat to confirm",
                    );
                    awaiting_zero = Some(st.taken_ns);
                }
            }
        }
        if let Some(since_ns) = awaiting_zero {
            match st.io {
                Some(io)
                    if st.io_process.state == ProcessState::Running
                        && io.published_ns >= since_ns
                        && st.io_safe_state() =>
                {
                    log.say(format!(
                        "  confirmed: the I/O process reports SAFE_STATE, applied current {:+.4} A",
                        io.actuator_current_a
                    ));
                    awaiting_zero = None;
                }
                _ if st.taken_ns.saturating_sub(since_ns) > 2_000_000_000 => {
                    log.say("  WARNING: no I/O heartbeat with SAFE_STATE within 2 s of the rt-loop's death");
                    awaiting_zero = None;
                }
                _ => {}
            }
        }
        if polled >= next_line {
            log.say(st.line());
            next_line = polled + interval;
        }
        let elapsed = polled.elapsed();
        if elapsed < WATCH_POLL {
            std::thread::sleep(WATCH_POLL - elapsed);
        }
    }
    log.say("watch ended");
    Exit::Ok
}

fn command_off(sup: &mut Supervisor, st: &SystemStatus, log: &mut Log) {
    if st.rt_loop.state != ProcessState::Running {
        log.say("  the I/O process is gone and rt-loop is not running: no safe state to command");
        return;
    }
    log.say("  commanding off to rt-loop (safe state)");
    match sup.request(Mode::Off) {
        Ok(ack) => log.say(format!(
            "  rt-loop acknowledged off (effective from sample {})",
            ack.effective_seq
        )),
        Err(r) => log.say(format!("  WARNING: off not acknowledged: {r}")),
    }
}
