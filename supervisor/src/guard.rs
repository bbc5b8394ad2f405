//! The guarded state machine: which request is allowed from which mode, checked by the
//! supervisor **before** anything is sent, from the live status.
//!
//! The transition table [`TABLE`] is data: one row per current [`Mode`], one column per
//! [`Action`]; each cell is a [`Rule`], either a refusal with its reason or "allowed if these
//! [`Guard`]s hold". [`check`] walks a [`Request`] through it part by part (mode, then peak
//! filters from the resulting mode, then the excitation, then the robot servo), so a combined
//! request is allowed only if every part is.
//!
//! | from \ to   | off | identify    | analyze | track          | track-peaks    | peaks on   | peaks off  | excitation | servo |
//! |-------------|-----|-------------|---------|----------------|----------------|------------|------------|------------|-------|
//! | off         | ok  | io, exc     | io      | refused        | refused        | refused    | refused    | refused    | ok    |
//! | identify    | ok  | io, exc     | io      | io, settled, range | io, settled, range | refused | refused | io       | ok    |
//! | analyze     | ok  | io, exc     | io      | io, settled, range | io, settled, range | refused | refused | io       | ok    |
//! | track       | ok  | io, exc     | io      | io, range      | io, range      | io, range  | io         | io         | ok    |
//! | track-peaks | ok  | io, exc     | io      | io, range      | io, range      | io, range  | io, range  | io         | ok    |
//!
//! *io*: the I/O process publishes fresh heartbeats (a controller is only switched on with a
//! running sample clock); *exc*: the request carries an excitation; *settled*: the loop has
//! been in analyze or identify for at least [`SETTLE_TIME`] (and [`SETTLE_SAMPLES`] sensor
//! samples); *range*: the I/O status shows
//! neither `OUT_OF_RANGE` nor `SAFE_STATE`. `off` (the safe state) and the robot servo are
//! always allowed. The rt-loop validates again (excitation size against the current limit,
//! designs) and its refusal is passed on verbatim.

use core::time::Duration;

use bus::{ExcitationKind, Mode, SensorFlags};

use crate::request::{Refusal, RefusalCode, Request};

/// How long the loop must have run `analyze` or `identify` before tracking may start.
pub const SETTLE_TIME: Duration = Duration::from_secs(1);

/// [`SETTLE_TIME`] in sensor samples at the contract's 20 kHz: the loop must also have run
/// this many samples in the mode (so the rule holds in loop time too, e.g. with a lockstep
/// I/O process slower than real time, or with samples lost to missed deadlines).
pub const SETTLE_SAMPLES: u64 = 20_000;

/// An I/O heartbeat older than this does not count as fresh (heartbeats come at 10 Hz).
pub const IO_FRESH: Duration = Duration::from_millis(500);

/// One column of the table: what a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Action {
    /// Switch to this mode.
    Mode(Mode),
    /// Peak filters on (`true`, → track-peaks) or off (→ track).
    PeakFilters(bool),
    /// New excitation settings (kind ≠ none) in the mode the request leads to.
    Excitation,
    /// Robot servo on or off.
    RobotServo,
}

impl Action {
    /// Every column, in table order.
    pub const ALL: [Action; 9] = [
        Action::Mode(Mode::Off),
        Action::Mode(Mode::Identify),
        Action::Mode(Mode::Analyze),
        Action::Mode(Mode::Track),
        Action::Mode(Mode::TrackPeaks),
        Action::PeakFilters(true),
        Action::PeakFilters(false),
        Action::Excitation,
        Action::RobotServo,
    ];

    /// Column index in [`TABLE`].
    pub fn index(self) -> usize {
        match self {
            Action::Mode(m) => u32::from(m) as usize,
            Action::PeakFilters(true) => 5,
            Action::PeakFilters(false) => 6,
            Action::Excitation => 7,
            Action::RobotServo => 8,
        }
    }

    /// The mode after this action from `from` (`from` itself for excitation and servo).
    pub fn target(self, from: Mode) -> Mode {
        match self {
            Action::Mode(m) => m,
            Action::PeakFilters(true) => Mode::TrackPeaks,
            Action::PeakFilters(false) => Mode::Track,
            Action::Excitation | Action::RobotServo => from,
        }
    }

    /// For messages.
    pub fn describe(self) -> String {
        match self {
            Action::Mode(m) => m.as_str().to_owned(),
            Action::PeakFilters(on) => format!("peaks {}", if on { "on" } else { "off" }),
            Action::Excitation => "excitation".to_owned(),
            Action::RobotServo => "servo".to_owned(),
        }
    }
}

/// A condition on the live status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Guard {
    /// The I/O process publishes fresh heartbeats.
    IoRunning,
    /// The loop has been in analyze or identify for at least [`SETTLE_TIME`].
    Settled,
    /// The I/O status shows neither `OUT_OF_RANGE` nor `SAFE_STATE`.
    SensorInRange,
    /// The request carries an excitation (kind multisine, chirp or noise).
    ExcitationRequired,
}

/// One cell of the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rule {
    /// Allowed if every guard holds.
    Allow(&'static [Guard]),
    /// Never allowed from this mode, with the reason.
    Refuse(&'static str),
}

use Guard::{
    ExcitationRequired as EXC, IoRunning as IO, SensorInRange as RANGE, Settled as SETTLED,
};

const OK: Rule = Rule::Allow(&[]);
const RUN: Rule = Rule::Allow(&[IO]);
const IDENTIFY: Rule = Rule::Allow(&[IO, EXC]);
const TRACK_FROM_SETTLED: Rule = Rule::Allow(&[IO, SETTLED, RANGE]);
const TRACKING: Rule = Rule::Allow(&[IO, RANGE]);
const TRACK_FROM_OFF: Rule = Rule::Refuse(
    "tracking starts only from a settled loop: run analyze or identify for at least 1 s first",
);
const PEAKS_NOT_TRACKING: Rule =
    Rule::Refuse("the peak filters belong to tracking (track, track-peaks)");
const EXCITATION_OFF: Rule = Rule::Refuse(
    "an excitation needs a running controller (request identify, analyze or a tracking mode with it)",
);

/// The transition table: `TABLE[from as usize][action.index()]`.
pub const TABLE: [[Rule; 9]; 5] = [
    // from off
    [
        OK,
        IDENTIFY,
        RUN,
        TRACK_FROM_OFF,
        TRACK_FROM_OFF,
        PEAKS_NOT_TRACKING,
        PEAKS_NOT_TRACKING,
        EXCITATION_OFF,
        OK,
    ],
    // from identify
    [
        OK,
        IDENTIFY,
        RUN,
        TRACK_FROM_SETTLED,
        TRACK_FROM_SETTLED,
        PEAKS_NOT_TRACKING,
        PEAKS_NOT_TRACKING,
        RUN,
        OK,
    ],
    // from analyze
    [
        OK,
        IDENTIFY,
        RUN,
        TRACK_FROM_SETTLED,
        TRACK_FROM_SETTLED,
        PEAKS_NOT_TRACKING,
        PEAKS_NOT_TRACKING,
        RUN,
        OK,
    ],
    // from track
    [
        OK, IDENTIFY, RUN, TRACKING, TRACKING, TRACKING, RUN, RUN, OK,
    ],
    // from track-peaks
    [
        OK, IDENTIFY, RUN, TRACKING, TRACKING, TRACKING, TRACKING, RUN, OK,
    ],
];

/// The rule for `action` from `from`.
pub fn rule(from: Mode, action: Action) -> Rule {
    TABLE[u32::from(from) as usize][action.index()]
}

/// What the guards are checked against (taken from the live status).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditions {
    /// The rt-loop's current mode.
    pub mode: Mode,
    /// How long the loop has been seen in `mode` without interruption (by this supervisor).
    pub in_mode_for: Duration,
    /// Sensor samples the loop has run in `mode` since then (`None`: unknown).
    pub in_mode_samples: Option<u64>,
    /// Age of the newest I/O heartbeat (`None`: none received).
    pub io_heartbeat_age: Option<Duration>,
    /// The flags of the newest I/O heartbeat.
    pub io_flags: SensorFlags,
}

impl Conditions {
    /// Whether the I/O heartbeat is fresh.
    pub fn io_running(&self) -> bool {
        self.io_heartbeat_age.is_some_and(|a| a <= IO_FRESH)
    }

    /// Whether the loop counts as settled.
    pub fn settled(&self) -> bool {
        matches!(self.mode, Mode::Analyze | Mode::Identify)
            && self.in_mode_for >= SETTLE_TIME
            && self.in_mode_samples.is_none_or(|n| n >= SETTLE_SAMPLES)
    }
}

fn check_guard(
    guard: Guard,
    c: &Conditions,
    request: &Request,
    transition: &str,
) -> Result<(), Refusal> {
    let refuse = |code, why: String| Err(Refusal::new(code, format!("{transition}: {why}")));
    match guard {
        Guard::IoRunning => match c.io_heartbeat_age {
            Some(a) if a <= IO_FRESH => Ok(()),
            Some(a) => refuse(
                RefusalCode::IoNotRunning,
                format!(
                    "the I/O process (plant-sim) sent no heartbeat for {:.1} s; a controller is only switched on with a running sample clock",
                    a.as_secs_f64()
                ),
            ),
            None => refuse(
                RefusalCode::IoNotRunning,
                "no heartbeat from the I/O process (plant-sim); a controller is only switched on with a running sample clock".to_owned(),
            ),
        },
        Guard::Settled => {
            if c.settled() {
                Ok(())
            } else {
                refuse(
                    RefusalCode::NotSettled,
                    format!(
                        "the loop is not settled: it has been in {} for {:.2} s{} (as seen by this supervisor), tracking needs {:.1} s ({SETTLE_SAMPLES} samples) in analyze or identify",
                        c.mode.as_str(),
                        c.in_mode_for.as_secs_f64(),
                        c.in_mode_samples
                            .map_or(String::new(), |n| format!(" / {n} samples")),
                        SETTLE_TIME.as_secs_f64()
                    ),
                )
            }
        }
        Guard::SensorInRange => {
            if !c.io_running() {
                return refuse(
                    RefusalCode::SensorNotInRange,
                    "no fresh I/O status to show the sensor in range".to_owned(),
                );
            }
            let mut bad = Vec::new();
            if c.io_flags.intersects(SensorFlags::OUT_OF_RANGE) {
                bad.push("OUT_OF_RANGE");
            }
            if c.io_flags.intersects(SensorFlags::SAFE_STATE) {
                bad.push("SAFE_STATE");
            }
            if c.io_flags.intersects(SensorFlags::SENSOR_FAULT) {
                bad.push("SENSOR_FAULT");
            }
            if bad.is_empty() {
                Ok(())
            } else {
                refuse(
                    RefusalCode::SensorNotInRange,
                    format!("the I/O status shows {}", bad.join(" and ")),
                )
            }
        }
        Guard::ExcitationRequired => match request.excitation_kind() {
            Some(Ok(kind)) if kind != ExcitationKind::None => Ok(()),
            _ => refuse(
                RefusalCode::ExcitationRequired,
                "identify needs an excitation (multisine, chirp or noise)".to_owned(),
            ),
        },
    }
}

fn apply(from: Mode, action: Action, c: &Conditions, request: &Request) -> Result<Mode, Refusal> {
    let to = action.target(from);
    let transition = match action {
        Action::Mode(_) | Action::PeakFilters(_) => {
            format!("{} → {}", from.as_str(), action.describe())
        }
        Action::Excitation | Action::RobotServo => {
            format!("{} in {}", action.describe(), from.as_str())
        }
    };
    match rule(from, action) {
        Rule::Refuse(why) => Err(Refusal::new(
            RefusalCode::NotAllowed,
            format!("{transition}: {why}"),
        )),
        Rule::Allow(guards) => {
            for &g in guards {
                check_guard(g, c, request, &transition)?;
            }
            Ok(to)
        }
    }
}

/// Checks `request` against the table and the live `conditions`; returns the mode the loop
/// will be in if the rt-loop accepts it.
pub fn check(request: &Request, conditions: &Conditions) -> Result<Mode, Refusal> {
    request.validate_fields()?;
    let mut mode = conditions.mode;
    if let Some(m) = request.mode {
        mode = apply(mode, Action::Mode(m), conditions, request)?;
    }
    if let Some(on) = request.peak_filters {
        mode = apply(mode, Action::PeakFilters(on), conditions, request)?;
    }
    if let Some(Ok(kind)) = request.excitation_kind()
        && kind != ExcitationKind::None
    {
        mode = apply(mode, Action::Excitation, conditions, request)?;
    }
    if request.robot_servo.is_some() {
        mode = apply(mode, Action::RobotServo, conditions, request)?;
    }
    Ok(mode)
}
