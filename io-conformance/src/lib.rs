//! # io-conformance: does an I/O process keep nanotrack's I/O contract?
//!
//! The binary (`io-conformance --driver 'COMMAND'`) starts the I/O process,
//! plays the controller on the bus and runs the phases below; this library
//! holds what it observes ([`Seen`]) and the checks, pure functions of the
//! observations, so that each check is tested against good and bad data.
//!
//! The phases follow each other without a pause (the checks are computed
//! when they are over), so that the switch to 0 A is watched from the first
//! unanswered sample on.
//!
//! | phase | the suite | checks |
//! |---|---|---|
//! | `answer` (≥ 1 s and 10 000 samples) | answers every sample with a weak PD plus a dither, so every command differs | [`check_sample_clock`], [`check_host_clock`], [`check_heartbeat`], [`check_sequence`], [`check_command_echo`] |
//! | `silent` (≥ 0.1 s and 2000 samples) | stops answering | [`SilentPhase::check`] |
//! | `drive` (≤ 10 s) | answers with a constant current | [`check_out_of_range`] |
//! | `shutdown` | SIGTERM while the constant current is applied | [`check_shutdown`] |
//! | `version` | a peer of another contract version, then the driver again | [`check_version`] |
//!
//! The contract is in `docs/io-driver.md`.

use std::fmt;

use bus::SensorFlags;

/// What one sample told the suite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Seen {
    /// `seq`.
    pub seq: u64,
    /// `sample_time_ns`.
    pub sample_time_ns: u64,
    /// `distance_um`.
    pub distance_um: f64,
    /// `applied_current_a`.
    pub applied_current_a: f64,
    /// `applied_command_seq`.
    pub applied_command_seq: u64,
    /// `flags`.
    pub flags: SensorFlags,
    /// When the suite received it: this host's `CLOCK_MONOTONIC` (ns).
    pub received_ns: u64,
}

/// The result of one check: the line the suite prints.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outcome {
    /// Short name of the check.
    pub name: &'static str,
    /// Whether the contract is kept.
    pub pass: bool,
    /// The measured values (and, on failure, what is wrong).
    pub detail: String,
}

impl Outcome {
    /// A passed check.
    pub fn pass(name: &'static str, detail: String) -> Self {
        Self {
            name,
            pass: true,
            detail,
        }
    }

    /// A failed check.
    pub fn fail(name: &'static str, detail: String) -> Self {
        Self {
            name,
            pass: false,
            detail,
        }
    }
}

impl fmt::Display for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} {:<18} {}",
            if self.pass { "PASS" } else { "FAIL" },
            self.name,
            self.detail
        )
    }
}

/// The `q` quantile (0..=1) of sorted values (nearest rank).
pub fn quantile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

/// The sample clock: intervals between the `sample_time_ns` of consecutive
/// samples (`seq` + 1). PASS when the median period is within ±1 % of
/// `period_ns` and the driver is not in lockstep (no sample clock); p99,
/// p99.9, max and the jitter p99 − p50 are reported.
pub fn check_sample_clock(seen: &[Seen], period_ns: u64) -> Outcome {
    const NAME: &str = "sample clock";
    if let Some(s) = seen
        .iter()
        .find(|s| s.flags.intersects(SensorFlags::LOCKSTEP))
    {
        return Outcome::fail(
            NAME,
            format!(
                "sample {} carries LOCKSTEP: a lockstep driver has no sample clock; run it in real time",
                s.seq
            ),
        );
    }
    let mut periods: Vec<u64> = seen
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1)
        .map(|w| w[1].sample_time_ns.saturating_sub(w[0].sample_time_ns))
        .collect();
    if periods.len() < 100 {
        return Outcome::fail(
            NAME,
            format!(
                "only {} intervals between consecutive samples seen",
                periods.len()
            ),
        );
    }
    periods.sort_unstable();
    let (p50, p99, p999, max) = (
        quantile(&periods, 0.5),
        quantile(&periods, 0.99),
        quantile(&periods, 0.999),
        *periods.last().unwrap_or(&0),
    );
    let off = (p50 as f64 - period_ns as f64).abs() / period_ns as f64;
    let detail = format!(
        "period p50 {:.3} µs, p99 {:.3} µs, p99.9 {:.3} µs, max {:.3} µs, jitter p99-p50 {:.3} µs over {} intervals (nominal {:.3} µs, p50 within ±1 %)",
        us(p50),
        us(p99),
        us(p999),
        us(max),
        us(p99.saturating_sub(p50)),
        periods.len(),
        us(period_ns)
    );
    if off <= 0.01 {
        Outcome::pass(NAME, detail)
    } else {
        Outcome::fail(NAME, detail)
    }
}

/// How far the median sample may lag its receipt by the suite
/// ([`check_host_clock`]): far above a loaded machine's delivery, far below
/// any other clock's offset (`CLOCK_REALTIME` is decades away,
/// `CLOCK_BOOTTIME` or a time namespace seconds to days).
pub const HOST_CLOCK_MAX_LAG_NS: u64 = 100_000_000;

/// How far a sample may be stamped after its receipt ([`check_host_clock`]):
/// on this host's clock it never is; the slack covers a hardware sample
/// clock converted to `CLOCK_MONOTONIC` with a small error.
pub const HOST_CLOCK_MAX_LEAD_NS: u64 = 1_000_000;

/// The sample times are this host's `CLOCK_MONOTONIC`: the lag of each sample
/// (its receipt by the suite, on this host's clock, minus its
/// `sample_time_ns`). PASS when the median lag is within
/// [0, [`HOST_CLOCK_MAX_LAG_NS`]] and no sample is stamped more than
/// [`HOST_CLOCK_MAX_LEAD_NS`] after its receipt (a time from the future).
/// rt-loop bounds its waits and times its stalls by these times: a driver on
/// another clock would be misjudged as stalled or sleep through samples.
pub fn check_host_clock(seen: &[Seen]) -> Outcome {
    const NAME: &str = "host clock";
    if seen.len() < 100 {
        return Outcome::fail(NAME, format!("only {} samples seen", seen.len()));
    }
    // signed: a sample from the future has a negative lag
    let mut lags: Vec<i128> = seen
        .iter()
        .map(|s| i128::from(s.received_ns) - i128::from(s.sample_time_ns))
        .collect();
    lags.sort_unstable();
    let (min, p50, max) = (lags[0], lags[lags.len() / 2], lags[lags.len() - 1]);
    let fmt = |ns: i128| {
        if ns.abs() >= 1_000_000_000 {
            format!("{:.3} s", ns as f64 / 1e9)
        } else {
            format!("{:.3} µs", ns as f64 / 1e3)
        }
    };
    let future = lags
        .iter()
        .filter(|&&l| l < -i128::from(HOST_CLOCK_MAX_LEAD_NS))
        .count();
    let detail = format!(
        "receipt minus sample_time_ns: p50 {}, min {}, max {} over {} samples (p50 within 0..{} ms, none more than {} ms in the future)",
        fmt(p50),
        fmt(min),
        fmt(max),
        lags.len(),
        HOST_CLOCK_MAX_LAG_NS / 1_000_000,
        HOST_CLOCK_MAX_LEAD_NS / 1_000_000,
    );
    if future > 0 {
        return Outcome::fail(
            NAME,
            format!(
                "{future} samples stamped after this host's CLOCK_MONOTONIC at their receipt: the driver's sample times are not this host's CLOCK_MONOTONIC; {detail}"
            ),
        );
    }
    if p50 > i128::from(HOST_CLOCK_MAX_LAG_NS) {
        return Outcome::fail(
            NAME,
            format!(
                "the samples lag their receipt by {}: the driver's sample times are not this host's CLOCK_MONOTONIC; {detail}",
                fmt(p50)
            ),
        );
    }
    Outcome::pass(NAME, detail)
}

/// What the suite kept of one `IoStatus` heartbeat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heartbeat {
    /// `published_ns`: when the driver published it (`CLOCK_MONOTONIC` ns).
    pub published_ns: u64,
    /// `status_seq`.
    pub status_seq: u64,
    /// `last_seq`.
    pub last_seq: u64,
    /// `samples_published`.
    pub samples_published: u64,
    /// `actuator_current_a`.
    pub actuator_current_a: f64,
    /// `flags`.
    pub flags: SensorFlags,
    /// `period.p50_ns`.
    pub period_p50_ns: u64,
    /// `period.p99_ns`.
    pub period_p99_ns: u64,
    /// `pid`.
    pub pid: u32,
}

/// The largest interval between two consecutive heartbeats (ns).
pub const MAX_HEARTBEAT_GAP_NS: u64 = 1_000_000_000;

/// The heartbeat: consecutive `IoStatus` (`status_seq` + 1) published at
/// most 1 s apart (10 × the nominal 0.1 s; by their `published_ns`, and
/// only between heartbeats this subscriber saw both of, so that a suite
/// starved by a loaded machine does not blame the driver), `status_seq`
/// increasing, and the driver's own period statistics (the median of the
/// heartbeats' p50 within ±1 % of the period).
pub fn check_heartbeat(beats: &[Heartbeat], window_ns: u64, period_ns: u64) -> Outcome {
    const NAME: &str = "heartbeat";
    if beats.len() < 2 {
        return Outcome::fail(
            NAME,
            format!(
                "{} IoStatus received in {:.2} s (need two at least)",
                beats.len(),
                window_ns as f64 / 1e9
            ),
        );
    }
    let max_gap = beats
        .windows(2)
        .filter(|w| w[1].status_seq == w[0].status_seq + 1)
        .map(|w| w[1].published_ns.saturating_sub(w[0].published_ns))
        .max()
        .unwrap_or(0);
    let increasing = beats.windows(2).all(|w| w[1].status_seq > w[0].status_seq);
    // The median over the heartbeats of their reported p50 and p99: one
    // heartbeat covers 0.1 s, which a single stall of the machine can fill.
    let median = |f: fn(&Heartbeat) -> u64| {
        let mut v: Vec<u64> = beats.iter().map(f).filter(|v| *v > 0).collect();
        v.sort_unstable();
        (!v.is_empty()).then(|| quantile(&v, 0.5))
    };
    let p50 = median(|b| b.period_p50_ns);
    let p99 = median(|b| b.period_p99_ns);
    let rate = beats.len() as f64 / (window_ns as f64 / 1e9);
    let detail = format!(
        "{} IoStatus in {:.2} s ({rate:.1} Hz, largest gap {:.0} ms), status_seq {}; reported period p50 {} / p99 {} (median over the heartbeats)",
        beats.len(),
        window_ns as f64 / 1e9,
        max_gap as f64 / 1e6,
        if increasing {
            "increasing"
        } else {
            "NOT increasing"
        },
        p50.map_or("none".into(), |v| format!("{:.3} µs", us(v))),
        p99.map_or("none".into(), |v| format!("{:.3} µs", us(v))),
    );
    let period_ok =
        p50.is_some_and(|v| (v as f64 - period_ns as f64).abs() <= 0.01 * period_ns as f64);
    if max_gap <= MAX_HEARTBEAT_GAP_NS && increasing && period_ok {
        Outcome::pass(NAME, detail)
    } else {
        Outcome::fail(NAME, detail)
    }
}

/// Sequence numbers: every sample seen has a larger `seq` than the one
/// before (no repeat, never backwards), and the driver's heartbeat says it
/// numbered the samples it published 1, 2, 3, ... (`last_seq` =
/// `samples_published`). Samples
/// this subscriber did not see (its queue holds 2) are counted, not failed:
/// the driver's own count tells numbering gaps from lost reads.
pub fn check_sequence(seen: &[Seen], last_beat: Option<&Heartbeat>) -> Outcome {
    const NAME: &str = "sequence numbers";
    let Some(first) = seen.first() else {
        return Outcome::fail(NAME, "no sample seen".into());
    };
    if let Some(w) = seen.windows(2).find(|w| w[1].seq <= w[0].seq) {
        return Outcome::fail(
            NAME,
            format!(
                "seq {} followed by {}: repeated or backwards",
                w[0].seq, w[1].seq
            ),
        );
    }
    let last = seen.last().map_or(0, |s| s.seq);
    let missed = last - first.seq + 1 - seen.len() as u64;
    let driver = match last_beat {
        Some(b) => format!(
            "driver: last_seq {} {} samples_published {}",
            b.last_seq,
            if b.last_seq == b.samples_published {
                "="
            } else {
                "!="
            },
            b.samples_published
        ),
        None => "no heartbeat".into(),
    };
    let detail = format!(
        "seq {}..{} strictly increasing, {} seen, {missed} not seen by this subscriber; {driver}",
        first.seq,
        last,
        seen.len()
    );
    // `last_seq = samples_published` means the numbers ran 1, 2, 3, ... with
    // none skipped, also when this subscriber missed the first samples.
    match last_beat {
        Some(b) if b.last_seq == b.samples_published => Outcome::pass(NAME, detail),
        _ if first.seq != 1 => Outcome::fail(
            NAME,
            format!("first sample is seq {}, not 1; {detail}", first.seq),
        ),
        _ => Outcome::fail(NAME, detail),
    }
}

/// Echoed samples the command echo needs (each one is a full comparison).
pub const MIN_ECHOES: u64 = 200;

/// Command echo: every sample that names the command it applied
/// (`applied_command_seq` ≠ 0) carries the current that command asked for
/// (`applied_current_a` within `tolerance_a`; a command with SAFE_STATE asks
/// for 0 A), and names a sample that was answered. `sent(seq)` is the current
/// the suite sent in answer to `seq`, if it did.
pub fn check_command_echo(
    seen: &[Seen],
    sent: impl Fn(u64) -> Option<f64>,
    tolerance_a: f64,
) -> Outcome {
    const NAME: &str = "command echo";
    let mut echoed = 0u64;
    let mut next_sample = 0u64;
    let mut worst = 0.0f64;
    for s in seen.iter().filter(|s| s.applied_command_seq != 0) {
        if s.applied_command_seq >= s.seq {
            return Outcome::fail(
                NAME,
                format!(
                    "sample {} says it applied the answer to sample {}, which was not yet published",
                    s.seq, s.applied_command_seq
                ),
            );
        }
        let Some(want) = sent(s.applied_command_seq) else {
            return Outcome::fail(
                NAME,
                format!(
                    "sample {} says it applied the answer to sample {}, which was never answered",
                    s.seq, s.applied_command_seq
                ),
            );
        };
        let err = (s.applied_current_a - want).abs();
        if err > tolerance_a {
            return Outcome::fail(
                NAME,
                format!(
                    "sample {} applied {} A for the answer to {}, which asked for {want} A (tolerance {tolerance_a} A)",
                    s.seq, s.applied_current_a, s.applied_command_seq
                ),
            );
        }
        worst = worst.max(err);
        echoed += 1;
        next_sample += u64::from(s.applied_command_seq + 1 == s.seq);
    }
    let detail = format!(
        "{echoed} of {} samples echo the command they applied: max |applied - sent| {worst:.3e} A (tolerance {tolerance_a:.1e} A); the answer to k applied at k+1 in {:.2} %",
        seen.len(),
        100.0 * next_sample as f64 / echoed.max(1) as f64
    );
    if echoed >= MIN_ECHOES {
        Outcome::pass(NAME, detail)
    } else {
        Outcome::fail(NAME, format!("too few echoed samples; {detail}"))
    }
}

/// The `silent` phase as the suite saw it: the samples after the last command
/// (which answered `last_answered`), the driver's `timeout_periods` and the
/// tolerance of 0 A. [`SilentPhase::check`] is the timeout check; the suite
/// repeats the phase until [`SilentPhase::observed`] or
/// [`SilentPhase::violated`] says the samples decide it.
#[derive(Debug, Clone, Copy)]
pub struct SilentPhase<'a> {
    /// The samples seen while the suite did not answer.
    pub silent: &'a [Seen],
    /// The sample the last command answered.
    pub last_answered: u64,
    /// The driver's command timeout (`io.command_timeout_periods`).
    pub timeout_periods: u32,
    /// How far from 0 A a current still counts as 0 A.
    pub tolerance_a: f64,
}

impl SilentPhase<'_> {
    /// The latest sample due at 0 A: `last_answered + 1 + timeout_periods`
    /// (that many samples without a command after the last one could be
    /// applied).
    pub fn due(&self) -> u64 {
        self.last_answered + 1 + u64::from(self.timeout_periods)
    }

    /// Whether `s` carries SAFE_STATE and 0 A (within the tolerance): the
    /// switch to 0 A seen.
    fn safe_at_zero(&self, s: &Seen) -> bool {
        s.flags.intersects(SensorFlags::SAFE_STATE) && s.applied_current_a.abs() <= self.tolerance_a
    }

    /// Whether `s`, a sample due at 0 A, keeps the contract: SAFE_STATE, 0 A and
    /// `applied_command_seq` 0 (no command applied).
    fn held_safe(&self, s: &Seen) -> bool {
        self.safe_at_zero(s) && s.applied_command_seq == 0
    }

    /// Timeout → 0 A: from the latest sample [`SilentPhase::due`] on, every
    /// sample carries SAFE_STATE, 0 A and `applied_command_seq` 0, as long as
    /// no command comes, and a sample with SAFE_STATE and 0 A is seen at or
    /// before it.
    pub fn check(&self) -> Outcome {
        const NAME: &str = "timeout -> 0 A";
        let Self {
            silent,
            last_answered,
            timeout_periods,
            ..
        } = *self;
        let due = self.due();
        let first_safe = silent.iter().find(|s| self.safe_at_zero(s));
        let after: Vec<&Seen> = silent.iter().filter(|s| s.seq >= due).collect();
        if after.len() < 100 {
            return Outcome::fail(
                NAME,
                format!("only {} samples seen after sample {due}", after.len()),
            );
        }
        if let Some(bad) = after.iter().find(|s| !self.held_safe(s)) {
            return Outcome::fail(
                NAME,
                format!(
                    "last command answered sample {last_answered}; sample {} (due safe from {due}) has {} A, applied_command_seq {}, SAFE_STATE {}",
                    bad.seq,
                    bad.applied_current_a,
                    bad.applied_command_seq,
                    if bad.flags.intersects(SensorFlags::SAFE_STATE) {
                        "set"
                    } else {
                        "not set"
                    }
                ),
            );
        }
        // Evidence that 0 A came in time: a safe sample seen at or before `due`
        // (it stays safe until a command comes, and every sample seen after `due`
        // is safe). A subscriber that missed those samples cannot tell a timeout
        // of 4 periods from one of 40: that is a failure to check, not a pass.
        let when = match first_safe {
            Some(f) if f.seq <= due => {
                let exact = silent.iter().any(|s| s.seq + 1 == f.seq) || f.seq == last_answered + 1;
                format!(
                    "from sample {}{}, {} periods without a command",
                    f.seq,
                    if exact { "" } else { " (or earlier: not seen)" },
                    f.seq.saturating_sub(last_answered + 1)
                )
            }
            _ => {
                return Outcome::fail(
                    NAME,
                    format!(
                        "no sample between {} and {due} seen (this subscriber missed them: a loaded machine), so a timeout of {timeout_periods} periods cannot be told from a longer one; first safe sample seen: {}",
                        last_answered + 1,
                        first_safe.map_or("none".into(), |f| f.seq.to_string())
                    ),
                );
            }
        };
        Outcome::pass(
            NAME,
            format!(
                "last command answered sample {last_answered}; SAFE_STATE and 0 A {when} (limit {timeout_periods}), held for {} samples seen",
                after.len()
            ),
        )
    }

    /// Whether the silent samples show the switch to 0 A in time: a sample
    /// with SAFE_STATE and 0 A seen at or before [`SilentPhase::due`] (what
    /// [`SilentPhase::check`] needs to pass).
    pub fn observed(&self) -> bool {
        let due = self.due();
        self.silent
            .iter()
            .any(|s| s.seq <= due && self.safe_at_zero(s))
    }

    /// Whether a silent sample due at 0 A (seq ≥ [`SilentPhase::due`]) is seen
    /// without SAFE_STATE, 0 A and `applied_command_seq` 0: a failure whatever
    /// else was missed.
    pub fn violated(&self) -> bool {
        let due = self.due();
        self.silent
            .iter()
            .filter(|s| s.seq >= due)
            .any(|s| !self.held_safe(s))
    }
}

/// The out-of-range flag: driven with a constant current, a sample carries
/// OUT_OF_RANGE and its reading is clamped to the range (`|distance| ≤
/// half_range_um`).
pub fn check_out_of_range(
    drive: &[Seen],
    current_a: f64,
    half_range_um: f64,
    period_ns: u64,
) -> Outcome {
    const NAME: &str = "out-of-range flag";
    let Some(first) = drive.first() else {
        return Outcome::fail(
            NAME,
            "no sample seen that applied the constant current (the suite's answers came too late: a starved suite or driver)".into(),
        );
    };
    match drive
        .iter()
        .find(|s| s.flags.intersects(SensorFlags::OUT_OF_RANGE))
    {
        Some(s) if s.distance_um.abs() <= half_range_um * (1.0 + 1e-9) => Outcome::pass(
            NAME,
            format!(
                "constant {current_a} A: OUT_OF_RANGE at sample {} ({:.1} ms after the first driven sample), reading {} µm clamped to ±{half_range_um} µm",
                s.seq,
                (s.seq - first.seq) as f64 * period_ns as f64 / 1e6,
                s.distance_um
            ),
        ),
        Some(s) => Outcome::fail(
            NAME,
            format!(
                "sample {} carries OUT_OF_RANGE but reads {} µm, outside ±{half_range_um} µm (not clamped)",
                s.seq, s.distance_um
            ),
        ),
        None => Outcome::fail(
            NAME,
            format!(
                "constant {current_a} A for {} samples: no OUT_OF_RANGE (last reading {} µm); raise --oor-current-a",
                drive.len(),
                drive.last().map_or(f64::NAN, |s| s.distance_um)
            ),
        ),
    }
}

/// What the suite saw of the shutdown.
#[derive(Debug, Clone, PartialEq)]
pub struct ShutdownSeen {
    /// The exit status (`None`: did not exit in time, or killed by a signal).
    pub exit_code: Option<i32>,
    /// SIGTERM → exit, ns (`None`: did not exit in time).
    pub exit_after_ns: Option<u64>,
    /// The last heartbeat, if one was published after SIGTERM.
    pub final_beat: Option<Heartbeat>,
    /// Nodes of the instance left behind (alive or dead).
    pub nodes_left: Vec<String>,
    /// Services of the instance left once every port was closed.
    pub services_left: Vec<String>,
    /// `/dev/shm` entries created by the driver's process and left behind.
    pub shm_left: Vec<String>,
}

/// Clean shutdown: exit 0 within `limit_ns` of SIGTERM, a last heartbeat
/// with 0 A and SAFE_STATE, and nothing of the instance left in shared
/// memory.
pub fn check_shutdown(s: &ShutdownSeen, limit_ns: u64, tolerance_a: f64) -> Outcome {
    const NAME: &str = "clean shutdown";
    let exit = match (s.exit_code, s.exit_after_ns) {
        (Some(c), Some(t)) => format!("SIGTERM -> exit {c} after {:.1} ms", t as f64 / 1e6),
        (None, Some(t)) => format!(
            "SIGTERM -> killed by a signal after {:.1} ms",
            t as f64 / 1e6
        ),
        _ => format!("no exit within {:.1} s of SIGTERM", limit_ns as f64 / 1e9),
    };
    let beat = match &s.final_beat {
        Some(b) => format!(
            "last heartbeat {} A, SAFE_STATE {}",
            b.actuator_current_a,
            if b.flags.intersects(SensorFlags::SAFE_STATE) {
                "set"
            } else {
                "not set"
            }
        ),
        None => "no heartbeat after SIGTERM".into(),
    };
    let left = if s.nodes_left.is_empty() && s.services_left.is_empty() && s.shm_left.is_empty() {
        "no node, service or /dev/shm segment of the instance left".to_string()
    } else {
        format!(
            "left behind: nodes {:?}, services {:?}, /dev/shm {:?}",
            s.nodes_left, s.services_left, s.shm_left
        )
    };
    let ok = s.exit_code == Some(0)
        && s.exit_after_ns.is_some_and(|t| t <= limit_ns)
        && s.final_beat.as_ref().is_some_and(|b| {
            b.actuator_current_a.abs() <= tolerance_a && b.flags.intersects(SensorFlags::SAFE_STATE)
        })
        && s.nodes_left.is_empty()
        && s.services_left.is_empty()
        && s.shm_left.is_empty();
    let detail = format!("{exit}; {beat}; {left}");
    if ok {
        Outcome::pass(NAME, detail)
    } else {
        Outcome::fail(NAME, detail)
    }
}

/// The contract version: started against a peer of version `theirs`, the
/// driver exits non-zero with a message naming `v<ours>` and `v<theirs>`.
pub fn check_version(exit_code: Option<i32>, stderr: &str, ours: u32, theirs: u32) -> Outcome {
    const NAME: &str = "contract version";
    let line = stderr
        .lines()
        .find(|l| l.contains(&format!("v{theirs}")))
        .unwrap_or("")
        .trim();
    let names_both = stderr.contains(&format!("v{ours}")) && stderr.contains(&format!("v{theirs}"));
    match exit_code {
        Some(c) if c != 0 && names_both => Outcome::pass(
            NAME,
            format!("a v{theirs} peer is refused with exit {c}: {line:?}"),
        ),
        Some(c) => Outcome::fail(
            NAME,
            format!(
                "against a v{theirs} peer: exit {c}, message naming v{ours} and v{theirs}: {}",
                if names_both { "yes" } else { "no" }
            ),
        ),
        None => Outcome::fail(
            NAME,
            format!("against a v{theirs} peer the driver kept running (or was killed by a signal)"),
        ),
    }
}

/// The pid encoded in an iceoryx2 `/dev/shm` entry name
/// (`iox2_<hash>_<id>.<suffix>`, `<id>` a `UniqueSystemId`: seconds,
/// nanoseconds, pid, counter as four little-endian u32 in one u128).
pub fn shm_entry_pid(name: &str) -> Option<u32> {
    let stem = name.strip_prefix("iox2_")?;
    let stem = stem.split('.').next()?;
    let id: u128 = stem.rsplit('_').next()?.parse().ok()?;
    Some((id >> 64) as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn clock(n: u64, period: u64) -> Vec<Seen> {
        (1..=n)
            .map(|seq| Seen {
                seq,
                sample_time_ns: seq * period + (seq % 3) * 100,
                distance_um: 0.0,
                applied_current_a: seq as f64 * 1e-3,
                applied_command_seq: seq - 1,
                flags: SensorFlags::empty(),
                received_ns: seq * period + 20_000,
            })
            .collect()
    }

    /// A copy of `seen` with `change` applied to every sample.
    fn changed(seen: &[Seen], change: impl Fn(&mut Seen)) -> Vec<Seen> {
        let mut copy = seen.to_vec();
        copy.iter_mut().for_each(change);
        copy
    }

    #[test]
    fn host_clock_passes_on_this_hosts_clock_and_fails_off_it() {
        let good = clock(2000, 50_000);
        assert!(check_host_clock(&good).pass, "{}", check_host_clock(&good));
        // an hour ahead (a time namespace, CLOCK_REALTIME, a free-running
        // hardware counter): every sample from the future
        let ahead = changed(&good, |s| s.sample_time_ns += 3_600_000_000_000);
        let o = check_host_clock(&ahead);
        assert!(
            !o.pass && o.detail.contains("2000 samples stamped after"),
            "{o}"
        );
        // an hour behind: every sample an hour old at its receipt
        let behind = changed(&good, |s| s.received_ns += 3_600_000_000_000);
        let o = check_host_clock(&behind);
        assert!(
            !o.pass && o.detail.contains("lag their receipt by 3600.000 s"),
            "{o}"
        );
        // a single sample from the future fails; late ones within the
        // median's tolerance (a starved suite) do not
        let mut one = good.clone();
        one[1000].sample_time_ns = one[1000].received_ns + 2_000_000;
        assert!(!check_host_clock(&one).pass);
        let mut late = good.clone();
        for s in &mut late[..900] {
            s.received_ns += 5_000_000_000;
        }
        assert!(check_host_clock(&late).pass);
        assert!(!check_host_clock(&good[..50]).pass);
        // the extremes of the wire do not overflow
        let mut extreme = good.clone();
        extreme[0].sample_time_ns = u64::MAX;
        extreme[1].received_ns = u64::MAX;
        let _ = check_host_clock(&extreme);
    }

    #[test]
    fn sample_clock_passes_on_the_period_and_fails_off_it() {
        assert!(check_sample_clock(&clock(2000, 50_000), 50_000).pass);
        let slow = check_sample_clock(&clock(2000, 52_000), 50_000);
        assert!(!slow.pass, "{slow}");
        let mut locked = clock(2000, 50_000);
        locked[5].flags |= SensorFlags::LOCKSTEP;
        assert!(!check_sample_clock(&locked, 50_000).pass);
        assert!(!check_sample_clock(&clock(10, 50_000), 50_000).pass);
    }

    fn beat(t: u64, seq: u64, last: u64, published: u64) -> Heartbeat {
        Heartbeat {
            published_ns: t,
            status_seq: seq,
            last_seq: last,
            samples_published: published,
            actuator_current_a: 0.0,
            flags: SensorFlags::SAFE_STATE,
            period_p50_ns: 50_000,
            period_p99_ns: 51_000,
            pid: 1,
        }
    }

    #[test]
    fn sequence_needs_seq_one_increasing_and_the_drivers_count() {
        let seen = clock(3000, 50_000);
        let good = beat(0, 1, 3000, 3000);
        assert!(check_sequence(&seen, Some(&good)).pass);
        let skipped = beat(0, 1, 3000, 2990);
        assert!(!check_sequence(&seen, Some(&skipped)).pass);
        assert!(
            !check_sequence(&seen[1..], Some(&skipped)).pass,
            "starts at 2"
        );
        assert!(!check_sequence(&seen[1..], None).pass, "starts at 2");
        // The first samples not seen, the driver's count says they were 1, 2, ...
        assert!(check_sequence(&seen[1..], Some(&good)).pass);
        let mut rep = seen.clone();
        rep[10].seq = rep[9].seq;
        assert!(!check_sequence(&rep, Some(&good)).pass);
        let mut lost = seen.clone();
        lost.remove(100);
        let o = check_sequence(&lost, Some(&good));
        assert!(o.pass && o.detail.contains("1 not seen"), "{o}");
    }

    #[test]
    fn heartbeat_needs_regular_beats_and_the_period() {
        let beats: Vec<Heartbeat> = (0..10)
            .map(|i| beat(i * 100_000_000, i, i * 2000, i * 2000))
            .collect();
        assert!(check_heartbeat(&beats, 1_000_000_000, 50_000).pass);
        // Two consecutive heartbeats 1.1 s apart: the driver's gap.
        let mut late = beats.clone();
        for b in &mut late[5..] {
            b.published_ns += 1_100_000_000;
        }
        assert!(!check_heartbeat(&late, 1_000_000_000, 50_000).pass);
        // Heartbeats this subscriber did not see are not the driver's gap.
        let mut lost = beats.clone();
        lost.drain(3..8);
        assert!(check_heartbeat(&lost, 1_000_000_000, 50_000).pass);
        let mut off = beats.clone();
        for b in &mut off[4..] {
            b.period_p50_ns = 52_000;
        }
        assert!(!check_heartbeat(&off, 1_000_000_000, 50_000).pass);
        let mut one_stall = beats.clone();
        one_stall[9].period_p50_ns = 98_000;
        assert!(check_heartbeat(&one_stall, 1_000_000_000, 50_000).pass);
        assert!(!check_heartbeat(&beats[..1], 1_000_000_000, 50_000).pass);
    }

    #[test]
    fn echo_compares_with_what_was_sent() {
        let seen = clock(3000, 50_000);
        let sent = |k: u64| Some((k + 1) as f64 * 1e-3);
        let o = check_command_echo(&seen, sent, 1e-6);
        assert!(o.pass, "{o}");
        let wrong = |k: u64| Some(k as f64 * 1e-3);
        assert!(!check_command_echo(&seen, wrong, 1e-6).pass);
        let never = |_k: u64| None;
        assert!(!check_command_echo(&seen, never, 1e-6).pass);
    }

    #[test]
    fn timeout_must_force_zero_in_time() {
        let mk = |seq: u64, safe: bool| Seen {
            seq,
            sample_time_ns: 0,
            distance_um: 0.0,
            applied_current_a: if safe { 0.0 } else { 0.3 },
            applied_command_seq: if safe { 0 } else { 100 },
            flags: if safe {
                SensorFlags::SAFE_STATE
            } else {
                SensorFlags::empty()
            },
            received_ns: 0,
        };
        /// The last command answered sample 100, the timeout is 4 periods.
        fn phase(silent: &[Seen]) -> SilentPhase<'_> {
            SilentPhase {
                silent,
                last_answered: 100,
                timeout_periods: 4,
                tolerance_a: 1e-6,
            }
        }
        let good: Vec<Seen> = (101..400).map(|s| mk(s, s >= 105)).collect();
        let o = phase(&good).check();
        assert!(o.pass, "{o}");
        assert!(o.detail.contains("from sample 105, 4 periods"), "{o}");
        let late: Vec<Seen> = (101..400).map(|s| mk(s, s >= 107)).collect();
        assert!(!phase(&late).check().pass);
        let never: Vec<Seen> = (101..400).map(|s| mk(s, false)).collect();
        assert!(!phase(&never).check().pass);
        // A 40-period timeout whose switch this subscriber did not see:
        // not a pass, whatever it saw afterwards.
        let unseen: Vec<Seen> = (150..400).map(|s| mk(s, true)).collect();
        let o = phase(&unseen).check();
        assert!(!o.pass && o.detail.contains("cannot be told"), "{o}");
        assert!(!phase(&unseen).observed());
        assert!(phase(&good).observed());
        assert!(!phase(&good).violated());
        assert!(phase(&late).violated());
        assert!(!phase(&unseen).violated());
    }

    #[test]
    fn out_of_range_needs_the_flag_and_a_clamped_reading() {
        let mut drive = clock(100, 50_000);
        assert!(!check_out_of_range(&drive, 0.5, 1.25, 50_000).pass);
        drive[50].flags |= SensorFlags::OUT_OF_RANGE;
        drive[50].distance_um = 1.25;
        assert!(check_out_of_range(&drive, 0.5, 1.25, 50_000).pass);
        drive[50].distance_um = 3.0;
        assert!(!check_out_of_range(&drive, 0.5, 1.25, 50_000).pass);
    }

    #[test]
    fn shutdown_and_version() {
        let good = ShutdownSeen {
            exit_code: Some(0),
            exit_after_ns: Some(5_000_000),
            final_beat: Some(beat(0, 9, 10, 10)),
            nodes_left: vec![],
            services_left: vec![],
            shm_left: vec![],
        };
        assert!(check_shutdown(&good, 2_000_000_000, 1e-6).pass);
        let mut b = good.clone();
        b.final_beat.as_mut().unwrap().actuator_current_a = 0.5;
        assert!(!check_shutdown(&b, 2_000_000_000, 1e-6).pass);
        let mut b = good.clone();
        b.exit_code = Some(1);
        assert!(!check_shutdown(&b, 2_000_000_000, 1e-6).pass);
        let mut b = good.clone();
        b.shm_left.push("iox2_x_1.data".into());
        assert!(!check_shutdown(&b, 2_000_000_000, 1e-6).pass);
        let msg = "plant-sim: contract version mismatch on service s: this binary speaks v1, the running set speaks v2\n";
        assert!(check_version(Some(2), msg, 1, 2).pass);
        assert!(!check_version(Some(2), "plant-sim: error\n", 1, 2).pass);
        assert!(!check_version(Some(0), msg, 1, 2).pass);
        assert!(!check_version(None, msg, 1, 2).pass);
    }

    #[test]
    fn shm_names_carry_the_creating_pid() {
        // seconds 937, nanoseconds 391864868, pid 19984, counter 1
        let id: u128 = 937 | (391_864_868u128 << 32) | (19_984u128 << 64) | (1u128 << 96);
        let name = format!("iox2_112437a14a36c452eeea7e2aefc2af954fc5a3f2_{id}.dynamic");
        assert_eq!(shm_entry_pid(&name), Some(19_984));
        assert_eq!(shm_entry_pid("other_file"), None);
    }
}
