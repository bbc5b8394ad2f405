//! [`SystemStatus`]: the latest heartbeats of rt-loop and the I/O process, the liveness of
//! every process of the instance, and since when the loop has been in its mode.

use core::time::Duration;

use bus::{CommandFlags, IoStatus, Liveness, Mode, Role, RtLoopStatus, SensorFlags, TimingStats};
use serde_json::{Value, json};

use crate::guard::Conditions;

/// A heartbeat older than this marks a live process as stalled (heartbeats come at 10 Hz).
pub const HEARTBEAT_STALE: Duration = Duration::from_millis(500);

/// What the supervisor can say about one process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProcessState {
    /// Alive with a fresh heartbeat (or alive, for a process without one: the analyzer).
    Running,
    /// Alive, no heartbeat received yet.
    Starting,
    /// Alive, but the heartbeat is older than [`HEARTBEAT_STALE`].
    Stalled,
    /// The process is gone without cleaning up (its iceoryx2 node is dead).
    Dead,
    /// No node of this role.
    Absent,
    /// The node list could not be read.
    Unknown,
}

impl ProcessState {
    /// Lower-case name for output.
    pub fn name(self) -> &'static str {
        match self {
            ProcessState::Running => "running",
            ProcessState::Starting => "starting",
            ProcessState::Stalled => "stalled",
            ProcessState::Dead => "dead",
            ProcessState::Absent => "absent",
            ProcessState::Unknown => "unknown",
        }
    }
}

/// Liveness and heartbeat of one process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcessStatus {
    /// The role.
    pub role: Role,
    /// The iceoryx2 node's liveness (`None`: the node list could not be read).
    pub liveness: Option<Liveness>,
    /// The node was dead when this supervisor connected and its resources were cleaned up
    /// (the process is reported [`ProcessState::Dead`] with that pid until one comes back).
    pub cleaned_up: bool,
    /// Age of the newest heartbeat of this process (`None`: none, or no heartbeat service).
    pub heartbeat_age: Option<Duration>,
    /// Summary.
    pub state: ProcessState,
}

impl ProcessStatus {
    /// Whether the process's node is alive.
    pub fn alive(&self) -> bool {
        matches!(self.liveness, Some(Liveness::Alive { .. }))
    }

    /// Process id (of the live or the dead process).
    pub fn pid(&self) -> Option<i32> {
        match self.liveness {
            Some(Liveness::Alive { pid } | Liveness::Dead { pid }) => pid,
            _ => None,
        }
    }

    /// Whether the process is gone (dead, absent) or stalled.
    pub fn down(&self) -> bool {
        matches!(
            self.state,
            ProcessState::Dead | ProcessState::Absent | ProcessState::Stalled
        )
    }

    fn to_json(self) -> Value {
        json!({
            "alive": self.alive(),
            "pid": self.pid(),
            "state": self.state.name(),
            "heartbeat_age_ms": self.heartbeat_age.map(ms),
        })
    }
}

/// Since when the loop has been in a mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModeEpoch {
    /// The mode.
    pub mode: Mode,
    /// `CLOCK_MONOTONIC` ns from which the loop is known to be in `mode`: the publish time of
    /// the first heartbeat that showed it, or the time of this supervisor's acknowledgement.
    pub since_ns: u64,
    /// `status_seq` of the first rt-loop heartbeat that showed the mode (0: set by an ack).
    pub since_status_seq: u64,
    /// Sensor sample from which the mode is known to be in effect: the acknowledgement's
    /// `effective_seq`, or the `last_seq` of the first heartbeat that showed the mode.
    pub since_sample: Option<u64>,
    /// Set by this supervisor's acknowledgement (not yet confirmed by a heartbeat).
    pub from_ack: bool,
}

/// The whole picture at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemStatus {
    /// Instance name.
    pub instance: String,
    /// When taken, `CLOCK_MONOTONIC` ns.
    pub taken_ns: u64,
    /// Newest rt-loop heartbeat (of the live process, or the last one before it went).
    pub rt: Option<RtLoopStatus>,
    /// Newest I/O heartbeat.
    pub io: Option<IoStatus>,
    /// rt-loop.
    pub rt_loop: ProcessStatus,
    /// The I/O process.
    pub io_process: ProcessStatus,
    /// The analyzer (no heartbeat: liveness only).
    pub analyzer: ProcessStatus,
    /// Since when the loop has been in its current mode.
    pub mode_epoch: Option<ModeEpoch>,
    /// Why liveness is unknown, if it is.
    pub liveness_error: Option<String>,
}

fn ms(d: Duration) -> f64 {
    (d.as_secs_f64() * 1e6).round() / 1e3
}

fn age(now_ns: u64, published_ns: u64) -> Duration {
    Duration::from_nanos(now_ns.saturating_sub(published_ns))
}

/// Derives the state of a process from its liveness and heartbeat.
pub fn process_state(
    liveness: Option<Liveness>,
    cleaned_up: bool,
    has_heartbeat_service: bool,
    heartbeat_age: Option<Duration>,
) -> ProcessState {
    match liveness {
        None => ProcessState::Unknown,
        Some(Liveness::Dead { .. }) => ProcessState::Dead,
        Some(Liveness::Absent) if cleaned_up => ProcessState::Dead,
        Some(Liveness::Absent) => ProcessState::Absent,
        Some(Liveness::Alive { .. }) if !has_heartbeat_service => ProcessState::Running,
        Some(Liveness::Alive { .. }) => match heartbeat_age {
            None => ProcessState::Starting,
            Some(a) if a > HEARTBEAT_STALE => ProcessState::Stalled,
            Some(_) => ProcessState::Running,
        },
    }
}

impl ProcessStatus {
    /// Builds the status of `role`; `heartbeat` = (publish time, pid in the heartbeat).
    pub fn new(
        role: Role,
        liveness: Option<Liveness>,
        cleaned_up: bool,
        heartbeat: Option<(u64, u32)>,
        now_ns: u64,
    ) -> Self {
        let has_service = matches!(role, Role::RtLoop | Role::Io);
        // A heartbeat of an earlier process with this role (history of the status service) does
        // not count for the live one.
        let heartbeat_age = heartbeat.and_then(|(published, pid)| match liveness {
            Some(Liveness::Alive { pid: Some(live) }) if live as u32 != pid => None,
            _ => Some(age(now_ns, published)),
        });
        Self {
            role,
            liveness,
            cleaned_up,
            heartbeat_age,
            state: process_state(liveness, cleaned_up, has_service, heartbeat_age),
        }
    }
}

/// The latched trip of a heartbeat (`None`: none latched).
pub fn trip_json(s: &RtLoopStatus) -> Option<Value> {
    (s.trip_reason != 0).then(|| {
        json!({
            "cause": bus::TripReason::try_from(s.trip_reason)
                .map_or_else(|_| format!("unknown {}", s.trip_reason), |c| format!("{c:?}")),
            "seq": s.trip_seq,
            "mode": Mode::try_from(s.trip_mode).map(Mode::as_str).ok(),
        })
    })
}

fn timing_json(t: &TimingStats) -> Value {
    json!({"p50_ns": t.p50_ns, "p99_ns": t.p99_ns, "p999_ns": t.p999_ns, "max_ns": t.max_ns})
}

/// Names of the set [`SensorFlags`] bits (bits this build does not know are left out).
pub fn sensor_flag_names(flags: SensorFlags) -> Vec<&'static str> {
    flags.iter_names().map(|(name, _)| name).collect()
}

/// Names of the set [`CommandFlags`] bits (bits this build does not know are left out).
pub fn command_flag_names(flags: CommandFlags) -> Vec<&'static str> {
    flags.iter_names().map(|(name, _)| name).collect()
}

impl SystemStatus {
    /// The rt-loop's mode, if it is running (alive with a fresh heartbeat).
    ///
    /// Right after an acknowledgement of this supervisor, before a heartbeat published after
    /// it has arrived, the acknowledged mode.
    pub fn mode(&self) -> Option<Mode> {
        if self.rt_loop.state != ProcessState::Running {
            return None;
        }
        let rt = self.rt?;
        match self.mode_epoch {
            Some(e) if e.from_ack && rt.published_ns < e.since_ns => Some(e.mode),
            _ => Mode::try_from(rt.mode).ok(),
        }
    }

    /// The last commanded current (rt-loop's heartbeat), A.
    pub fn actuator_current_a(&self) -> Option<f64> {
        self.rt.map(|s| s.actuator_current_a)
    }

    /// How long the loop has been in its current mode, as seen by this supervisor.
    pub fn in_mode_for(&self) -> Option<Duration> {
        let mode = self.mode()?;
        let epoch = self.mode_epoch.filter(|e| e.mode == mode)?;
        Some(age(self.taken_ns, epoch.since_ns))
    }

    /// Sensor samples the loop has run in its current mode (from the newest rt-loop
    /// heartbeat's `last_seq`), as far as this supervisor knows.
    pub fn in_mode_samples(&self) -> Option<u64> {
        let mode = self.mode()?;
        let since = self.mode_epoch.filter(|e| e.mode == mode)?.since_sample?;
        Some(self.rt?.last_seq.saturating_sub(since))
    }

    /// Age of the newest I/O heartbeat of the live I/O process.
    pub fn io_heartbeat_age(&self) -> Option<Duration> {
        self.io_process.heartbeat_age
    }

    /// The guards' view of this status (`None` if the rt-loop is not running).
    pub fn conditions(&self) -> Option<Conditions> {
        let mode = self.mode()?;
        Some(Conditions {
            mode,
            in_mode_for: self.in_mode_for().unwrap_or_default(),
            in_mode_samples: Some(self.in_mode_samples().unwrap_or(0)),
            io_heartbeat_age: if self.io_process.alive() {
                self.io_heartbeat_age()
            } else {
                None
            },
            io_flags: self.io.map_or(SensorFlags::empty(), |s| s.flags),
        })
    }

    /// Whether tracking may start (settled in analyze/identify, sensor in range).
    pub fn settled(&self) -> bool {
        self.conditions().is_some_and(|c| {
            c.settled()
                && c.io_running()
                && !c
                    .io_flags
                    .intersects(SensorFlags::OUT_OF_RANGE | SensorFlags::SAFE_STATE)
        })
    }

    /// Whether the I/O process shows the safe state (0 A forced).
    pub fn io_safe_state(&self) -> bool {
        self.io
            .is_some_and(|s| s.flags.intersects(SensorFlags::SAFE_STATE))
    }

    /// The `status --json` object.
    pub fn to_json(&self) -> Value {
        let rt = self.rt.map(|s| {
            json!({
                "pid": s.pid,
                "status_seq": s.status_seq,
                "uptime_s": s.uptime_ns as f64 * 1e-9,
                "mode": Mode::try_from(s.mode).map(Mode::as_str).ok(),
                "cycles": s.cycles,
                "last_seq": s.last_seq,
                "deadline_misses": s.deadline_misses,
                "sensor_gaps": s.sensor_gaps,
                "telemetry_drops": s.telemetry_drops,
                "mode_requests_accepted": s.mode_requests_accepted,
                "mode_requests_rejected": s.mode_requests_rejected,
                "actuator_current_a": s.actuator_current_a,
                "flags": s.flags.bits(),
                "flag_names": command_flag_names(s.flags),
                "peak_filters_on": s.flags.intersects(CommandFlags::PEAK_FILTERS_ON),
                "robot_servo_on": s.flags.intersects(CommandFlags::SERVO_ON),
                "stalls": {
                    "count": s.stalls,
                    "total_ms": s.stall_total_ns as f64 * 1e-6,
                    "max_ms": s.stall_max_ns as f64 * 1e-6,
                    "io_zero": s.stalls_io_zero,
                },
                "caught_up": s.caught_up,
                "sensor_losses": s.sensor_losses,
                "tracked_filters": s.tracking.filters().map(|(filter_hz, estimate_hz, amplitude_a, locked)| json!({
                    "filter_hz": filter_hz,
                    "estimate_hz": estimate_hz,
                    "amplitude_a": amplitude_a,
                    "locked": locked,
                })).collect::<Vec<_>>(),
                "trip": trip_json(&s),
                "events_published": s.events_published,
                "events_dropped": s.events_dropped,
                "rt_tid": s.rt_tid,
                "rt_core": (s.rt_core >= 0).then_some(s.rt_core),
                "timing": {
                    "period": timing_json(&s.period),
                    "latency": timing_json(&s.latency),
                    "compute": timing_json(&s.compute),
                    "round_trip": timing_json(&s.round_trip),
                },
            })
        });
        let io = self.io.map(|s| {
            json!({
                "pid": s.pid,
                "status_seq": s.status_seq,
                "uptime_s": s.uptime_ns as f64 * 1e-9,
                "samples_published": s.samples_published,
                "last_seq": s.last_seq,
                "commands_received": s.commands_received,
                "commands_missing": s.commands_missing,
                "commands_late": s.commands_late,
                "deadline_misses": s.deadline_misses,
                "actuator_current_a": s.actuator_current_a,
                "flags": s.flags.bits(),
                "flag_names": sensor_flag_names(s.flags),
                "out_of_range": s.flags.intersects(SensorFlags::OUT_OF_RANGE),
                "safe_state": s.flags.intersects(SensorFlags::SAFE_STATE),
                "robot_servo_on": s.flags.intersects(SensorFlags::SERVO_ON),
                "timing": {
                    "period": timing_json(&s.period),
                    "latency": timing_json(&s.latency),
                    "round_trip": timing_json(&s.round_trip),
                },
            })
        });
        json!({
            "instance": self.instance,
            "mode": self.mode().map(Mode::as_str),
            "in_mode_s": self.in_mode_for().map(|d| d.as_secs_f64()),
            "in_mode_samples": self.in_mode_samples(),
            "settled": self.settled(),
            "actuator_current_a": self.actuator_current_a(),
            "applied_current_a": self.io.map(|s| s.actuator_current_a),
            "deadline_misses": self.rt.map(|s| s.deadline_misses),
            "telemetry_drops": self.rt.map(|s| s.telemetry_drops),
            "sensor_gaps": self.rt.map(|s| s.sensor_gaps),
            "stalls": self.rt.map(|s| s.stalls),
            "trip": self.rt.and_then(|s| trip_json(&s)),
            "io_deadline_misses": self.io.map(|s| s.deadline_misses),
            "processes": {
                "rt_loop": self.rt_loop.to_json(),
                "io": self.io_process.to_json(),
                "analyzer": self.analyzer.to_json(),
            },
            "rt_loop": rt,
            "io": io,
            "liveness_error": self.liveness_error,
        })
    }

    /// One line for `watch`.
    pub fn line(&self) -> String {
        let proc = |p: &ProcessStatus| {
            let mut s = format!("{} {}", p.role, p.state.name());
            if let Some(pid) = p.pid() {
                s += &format!(" pid {pid}");
            }
            if let Some(a) = p.heartbeat_age {
                s += &format!(" hb {:.0} ms", ms(a));
            }
            s
        };
        let mode = match (self.mode(), self.in_mode_for()) {
            (Some(m), Some(d)) => format!("{} {:.1} s", m.as_str(), d.as_secs_f64()),
            (Some(m), None) => m.as_str().to_owned(),
            (None, _) => "-".to_owned(),
        };
        let current = self
            .actuator_current_a()
            .map_or("-".to_owned(), |a| format!("{a:+.4} A"));
        let counters = match (self.rt, self.io) {
            (Some(r), Some(i)) => format!(
                "misses rt {} io {}  drops {}  gaps {}  late {}  missing {}",
                r.deadline_misses,
                i.deadline_misses,
                r.telemetry_drops,
                r.sensor_gaps,
                i.commands_late,
                i.commands_missing
            ),
            (Some(r), None) => format!(
                "misses rt {}  drops {}  gaps {}",
                r.deadline_misses, r.telemetry_drops, r.sensor_gaps
            ),
            (None, Some(i)) => format!("misses io {}", i.deadline_misses),
            (None, None) => String::new(),
        };
        let flags = self
            .io
            .map(|s| sensor_flag_names(s.flags & !SensorFlags::SIMULATED).join(","))
            .unwrap_or_default();
        format!(
            "mode {mode} | {current} | {} | {} | {} | {counters}{}",
            proc(&self.rt_loop),
            proc(&self.io_process),
            proc(&self.analyzer),
            if flags.is_empty() {
                String::new()
            } else {
                format!(" | io {flags}")
            }
        )
    }

    /// The human-readable `status` report.
    pub fn report(&self) -> String {
        let mut out = String::new();
        let mut line = |s: String| {
            out.push_str(&s);
            out.push('\n');
        };
        line(format!("instance     {}", self.instance));
        let mode = match (self.mode(), self.in_mode_for()) {
            (Some(m), Some(d)) => format!(
                "{} (for {:.1} s{})",
                m.as_str(),
                d.as_secs_f64(),
                if self.settled() { ", settled" } else { "" }
            ),
            (Some(m), None) => m.as_str().to_owned(),
            (None, _) => "unknown (rt-loop not running)".to_owned(),
        };
        line(format!("mode         {mode}"));
        for p in [&self.rt_loop, &self.io_process, &self.analyzer] {
            let pid = p.pid().map_or(String::new(), |pid| format!(" pid {pid}"));
            let hb = p.heartbeat_age.map_or(String::new(), |a| {
                format!(", heartbeat {:.0} ms ago", ms(a))
            });
            let cleaned = if p.cleaned_up && p.state == ProcessState::Dead {
                " (cleaned up on connect)"
            } else {
                ""
            };
            line(format!(
                "{:<12} {}{pid}{hb}{cleaned}",
                p.role.as_str(),
                p.state.name()
            ));
        }
        if let Some(r) = self.rt {
            line(format!(
                "rt-loop      current {:+.4} A, cycles {}, last sample {}, deadline misses {}, sensor gaps {}, telemetry drops {}, requests {} accepted / {} refused, flags [{}]",
                r.actuator_current_a,
                r.cycles,
                r.last_seq,
                r.deadline_misses,
                r.sensor_gaps,
                r.telemetry_drops,
                r.mode_requests_accepted,
                r.mode_requests_rejected,
                command_flag_names(r.flags).join(", ")
            ));
            line(format!(
                "rt stalls    {} ({:.1} ms in all, the longest {:.1} ms, 0 A in {}), caught up {} samples, sensor losses {}{}",
                r.stalls,
                r.stall_total_ns as f64 * 1e-6,
                r.stall_max_ns as f64 * 1e-6,
                r.stalls_io_zero,
                r.caught_up,
                r.sensor_losses,
                trip_json(&r).map_or_else(String::new, |t| format!(
                    "; TRIPPED: {} at sample {} in {} (supervisor arm restarts it)",
                    t["cause"].as_str().unwrap_or("?"),
                    r.trip_seq,
                    t["mode"].as_str().unwrap_or("?")
                ))
            ));
            for (i, (filter_hz, estimate_hz, amplitude_a, locked)) in
                r.tracking.filters().enumerate()
            {
                line(format!(
                    "tracked {i}    filter {filter_hz:.2} Hz, line {estimate_hz:.2} Hz, {:.1} mA in the command, {}",
                    amplitude_a * 1e3,
                    if locked { "locked" } else { "holding" }
                ));
            }
            line(format!(
                "rt timing    p99: period {}, latency {}, compute {}, round trip {} (max {})",
                us(r.period.p99_ns),
                us(r.latency.p99_ns),
                us(r.compute.p99_ns),
                us(r.round_trip.p99_ns),
                us(r.round_trip.max_ns)
            ));
        }
        if let Some(i) = self.io {
            line(format!(
                "io           applied {:+.4} A, samples {}, commands {} (missing {}, late {}), deadline misses {}, flags [{}]",
                i.actuator_current_a,
                i.samples_published,
                i.commands_received,
                i.commands_missing,
                i.commands_late,
                i.deadline_misses,
                sensor_flag_names(i.flags).join(", ")
            ));
            line(format!(
                "io timing    p99: period {}, latency {}, round trip {} (max {})",
                us(i.period.p99_ns),
                us(i.latency.p99_ns),
                us(i.round_trip.p99_ns),
                us(i.round_trip.max_ns)
            ));
        }
        if let Some(e) = &self.liveness_error {
            line(format!("liveness     unknown: {e}"));
        }
        out
    }
}

fn us(ns: u64) -> String {
    format!("{:.1} µs", ns as f64 / 1e3)
}

/// Follows the rt-loop's mode over its heartbeats: since which heartbeat (and time) the loop
/// has been in its mode without interruption.
///
/// The heartbeat carries no "mode since" field, so a freshly connected supervisor knows the
/// mode only from the first heartbeat it sees. The epoch restarts when the mode changes, the
/// rt-loop restarts (pid or `status_seq` going back), or `mode_requests_accepted` rises by
/// more than this supervisor's own mode-neutral requests explain (another client changed
/// something between two heartbeats).
#[derive(Debug, Clone, Default)]
pub struct ModeTracker {
    epoch: Option<ModeEpoch>,
    last: Option<RtLoopStatus>,
    own_pending: u64,
    /// Heartbeats published before this time predate our own acknowledged change.
    ignore_before_ns: u64,
}

impl ModeTracker {
    /// The current epoch.
    pub fn epoch(&self) -> Option<ModeEpoch> {
        self.epoch
    }

    /// Feeds one heartbeat (oldest first).
    pub fn observe(&mut self, s: &RtLoopStatus) {
        let Ok(mode) = Mode::try_from(s.mode) else {
            self.epoch = None;
            self.last = Some(*s);
            return;
        };
        let restarted = self
            .last
            .is_some_and(|l| l.pid != s.pid || s.status_seq <= l.status_seq);
        let unexplained = match self.last {
            Some(l) if !restarted => {
                let d = s
                    .mode_requests_accepted
                    .saturating_sub(l.mode_requests_accepted);
                let explained = d.min(self.own_pending);
                self.own_pending -= explained;
                d - explained
            }
            _ => 0,
        };
        if restarted {
            self.own_pending = 0;
            self.ignore_before_ns = 0;
        }
        self.last = Some(*s);
        if s.published_ns < self.ignore_before_ns {
            return;
        }
        let keep = !restarted && unexplained == 0 && self.epoch.is_some_and(|e| e.mode == mode);
        if !keep {
            self.epoch = Some(ModeEpoch {
                mode,
                since_ns: s.published_ns,
                since_status_seq: s.status_seq,
                since_sample: Some(s.last_seq),
                from_ack: false,
            });
        }
    }

    /// Records this supervisor's accepted request; `changed_loop` if it changed the mode, the
    /// peak filters or the excitation (a new epoch from `now_ns`).
    pub fn acknowledged(
        &mut self,
        mode: Mode,
        effective_seq: u64,
        changed_loop: bool,
        now_ns: u64,
    ) {
        self.own_pending += 1;
        if changed_loop || self.epoch.is_none_or(|e| e.mode != mode) {
            self.epoch = Some(ModeEpoch {
                mode,
                since_ns: now_ns,
                since_status_seq: 0,
                since_sample: Some(effective_seq),
                from_ack: true,
            });
            self.ignore_before_ns = now_ns;
        }
    }
}

/// Checks the conditions the guard needs, for [`crate::Supervisor::request`].
pub(crate) fn conditions_or_refusal(
    st: &SystemStatus,
) -> Result<Conditions, crate::request::Refusal> {
    use crate::request::{Refusal, RefusalCode};
    match st.conditions() {
        Some(c) => Ok(c),
        None => Err(Refusal::new(
            RefusalCode::RtLoopNotRunning,
            format!(
                "rt-loop of instance {} is not running ({}): nothing sent",
                st.instance,
                match st.rt_loop.state {
                    ProcessState::Starting => "alive, but no heartbeat yet".to_owned(),
                    ProcessState::Stalled => format!(
                        "no heartbeat for {:.1} s",
                        st.rt_loop.heartbeat_age.unwrap_or_default().as_secs_f64()
                    ),
                    s => s.name().to_owned(),
                }
            ),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    fn beat(seq: u64, at_s: f64, mode: Mode, accepted: u64) -> RtLoopStatus {
        RtLoopStatus {
            status_seq: seq,
            published_ns: 100 * S + (at_s * 1e9) as u64,
            mode: mode.into(),
            mode_requests_accepted: accepted,
            pid: 42,
            ..RtLoopStatus::default()
        }
    }

    #[test]
    fn the_epoch_starts_at_the_first_heartbeat_of_a_mode() {
        let mut t = ModeTracker::default();
        t.observe(&beat(1, 0.0, Mode::Analyze, 3));
        t.observe(&beat(2, 0.1, Mode::Analyze, 3));
        let e = t.epoch().unwrap();
        assert_eq!(
            (e.mode, e.since_status_seq, e.from_ack),
            (Mode::Analyze, 1, false)
        );
        t.observe(&beat(3, 0.2, Mode::Off, 3)); // a trip
        t.observe(&beat(4, 0.3, Mode::Analyze, 4));
        assert_eq!(t.epoch().unwrap().since_status_seq, 4);
    }

    #[test]
    fn an_unexplained_accepted_request_restarts_the_epoch() {
        let mut t = ModeTracker::default();
        t.observe(&beat(1, 0.0, Mode::Analyze, 3));
        t.observe(&beat(2, 0.1, Mode::Analyze, 4)); // somebody re-applied analyze
        assert_eq!(t.epoch().unwrap().since_status_seq, 2);
        // our own servo switch (mode-neutral) does not restart it
        t.acknowledged(Mode::Analyze, 999, false, 100 * S + 150_000_000);
        t.observe(&beat(3, 0.2, Mode::Analyze, 5));
        assert_eq!(t.epoch().unwrap().since_status_seq, 2);
    }

    #[test]
    fn an_acknowledged_change_starts_an_epoch_that_older_heartbeats_do_not_undo() {
        let mut t = ModeTracker::default();
        t.observe(&beat(1, 0.0, Mode::Off, 0));
        t.acknowledged(Mode::Analyze, 5000, true, 100 * S + 50_000_000);
        // published before the ack, received after it: still shows off
        t.observe(&beat(2, 0.04, Mode::Off, 1));
        let e = t.epoch().unwrap();
        assert_eq!(
            (e.mode, e.since_sample, e.from_ack),
            (Mode::Analyze, Some(5000), true)
        );
        t.observe(&beat(3, 0.14, Mode::Analyze, 1));
        assert_eq!(t.epoch().unwrap().since_ns, 100 * S + 50_000_000);
    }

    #[test]
    fn a_restarted_rt_loop_restarts_the_epoch() {
        let mut t = ModeTracker::default();
        t.observe(&beat(7, 0.0, Mode::Analyze, 1));
        let mut b = beat(1, 0.5, Mode::Analyze, 1);
        b.pid = 43;
        t.observe(&b);
        assert_eq!(t.epoch().unwrap().since_status_seq, 1);
    }

    #[test]
    fn process_states() {
        let alive = Some(Liveness::Alive { pid: Some(7) });
        let ms = Duration::from_millis;
        assert_eq!(
            process_state(alive, false, true, None),
            ProcessState::Starting
        );
        assert_eq!(
            process_state(alive, false, true, Some(ms(80))),
            ProcessState::Running
        );
        assert_eq!(
            process_state(alive, false, true, Some(ms(501))),
            ProcessState::Stalled
        );
        assert_eq!(
            process_state(alive, false, false, None),
            ProcessState::Running
        );
        let dead = Some(Liveness::Dead { pid: Some(7) });
        assert_eq!(
            process_state(dead, false, true, Some(ms(1))),
            ProcessState::Dead
        );
        let absent = Some(Liveness::Absent);
        assert_eq!(
            process_state(absent, false, true, None),
            ProcessState::Absent
        );
        assert_eq!(process_state(absent, true, true, None), ProcessState::Dead);
        assert_eq!(
            process_state(None, false, true, None),
            ProcessState::Unknown
        );
        // a heartbeat of an earlier process with the role does not count
        let p = ProcessStatus::new(Role::Io, alive, false, Some((S, 6)), S + 1000);
        assert_eq!((p.heartbeat_age, p.state), (None, ProcessState::Starting));
        let p = ProcessStatus::new(Role::Io, alive, false, Some((S, 7)), S + 1000);
        assert_eq!(p.state, ProcessState::Running);
    }

    #[test]
    fn flag_names() {
        assert_eq!(
            sensor_flag_names(SensorFlags::OUT_OF_RANGE | SensorFlags::SIMULATED),
            ["OUT_OF_RANGE", "SIMULATED"]
        );
        assert_eq!(
            command_flag_names(CommandFlags::PEAK_FILTERS_ON | CommandFlags::SERVO_ON),
            ["SERVO_ON", "PEAK_FILTERS_ON"]
        );
    }
}
