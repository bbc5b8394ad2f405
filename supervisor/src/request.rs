//! What the supervisor sends ([`Request`]) and what comes back ([`Ack`] or [`Refusal`]).

use core::fmt;

use bus::{
    ExcitationKind, ExcitationSettings, Mode, ModeRequest, NotchDesign, PeakDesign, PidSpec,
    ReasonCode,
};

/// A change for the rt-loop: any combination of a mode, the peak filters, the robot servo
/// (simulation) and excitation settings. Build it with [`Request::mode`] and the `with_*`
/// methods, or convert a [`bus::Mode`] or a [`bus::ModeRequest`] (whose `request_id` is
/// ignored: the supervisor numbers its requests itself).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Request {
    /// Target mode.
    pub mode: Option<Mode>,
    /// Peak filters on (→ `track-peaks`) or off (→ `track`); tracking modes only.
    pub peak_filters: Option<bool>,
    /// Robot servo on/off (a flag rt-loop passes to plant-sim).
    pub robot_servo: Option<bool>,
    /// Excitation from now on (`kind` none = no excitation).
    pub excitation: Option<ExcitationSettings>,
    /// New peak filters for track-peaks (C_mp), proven by rt-loop before it switches them in
    /// (any mode: the design is a controller's coefficients, not a transition of the table).
    pub peak_design: Option<PeakDesign>,
    /// The PID gains the peak design was tuned with (an autotuned controller; track-peaks).
    pub tracking_pid: Option<PidSpec>,
    /// The notches the design was tuned with (autotuning on a fitted plant; track-peaks).
    pub tracking_notches: Option<NotchDesign>,
    /// Set when converted from a [`ModeRequest`] with an undecodable field.
    invalid: Option<InvalidField>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct InvalidField {
    field: &'static str,
    value: u32,
}

impl Request {
    /// A mode change.
    pub fn mode(mode: Mode) -> Self {
        Self::default().with_mode(mode)
    }

    /// Peak filters on or off.
    pub fn peak_filters(on: bool) -> Self {
        Self::default().with_peak_filters(on)
    }

    /// Robot servo on or off.
    pub fn robot_servo(on: bool) -> Self {
        Self::default().with_robot_servo(on)
    }

    /// New excitation settings in the current mode.
    pub fn excitation(excitation: ExcitationSettings) -> Self {
        Self::default().with_excitation(excitation)
    }

    /// Adds a mode change.
    pub fn with_mode(mut self, mode: Mode) -> Self {
        self.mode = Some(mode);
        self
    }

    /// Adds the peak-filter switch.
    pub fn with_peak_filters(mut self, on: bool) -> Self {
        self.peak_filters = Some(on);
        self
    }

    /// Adds the robot servo switch.
    pub fn with_robot_servo(mut self, on: bool) -> Self {
        self.robot_servo = Some(on);
        self
    }

    /// Adds excitation settings.
    pub fn with_excitation(mut self, excitation: ExcitationSettings) -> Self {
        self.excitation = Some(excitation);
        self
    }

    /// Adds new peak filters for track-peaks.
    pub fn with_peak_design(mut self, design: PeakDesign) -> Self {
        self.peak_design = Some(design);
        self
    }

    /// Adds the PID gains of an autotuned track-peaks controller (with its peak design).
    pub fn with_tracking_pid(mut self, pid: PidSpec) -> Self {
        self.tracking_pid = Some(pid);
        self
    }

    /// Adds the notches of an autotuned track-peaks controller (with its peak design).
    pub fn with_tracking_notches(mut self, notches: NotchDesign) -> Self {
        self.tracking_notches = Some(notches);
        self
    }

    /// Whether the request carries anything besides the robot servo switch.
    pub fn changes_loop(&self) -> bool {
        self.mode.is_some()
            || self.peak_filters.is_some()
            || self.excitation.is_some()
            || self.peak_design.is_some()
    }

    /// The excitation kind, if the request carries excitation settings.
    pub fn excitation_kind(&self) -> Option<Result<ExcitationKind, Refusal>> {
        self.excitation.map(|e| {
            e.kind().map_err(|v| {
                Refusal::new(
                    RefusalCode::InvalidValue,
                    format!("unknown excitation kind value {}", v.value),
                )
            })
        })
    }

    /// Refuses a request converted from a [`ModeRequest`] with an unknown enumeration value,
    /// and one whose counts or sizes are above the contract's bounds
    /// ([`bus::request_limits`]: the message names the field, its value and the bound).
    pub fn validate_fields(&self) -> Result<(), Refusal> {
        if let Some(f) = self.invalid {
            return Err(Refusal::new(
                RefusalCode::InvalidValue,
                format!("unknown {} value {}", f.field, f.value),
            ));
        }
        if let Some(Err(r)) = self.excitation_kind() {
            return Err(r);
        }
        // Every count and size within the contract's bounds (`bus::request_limits`), so that
        // nothing unbounded is sent; rt-loop checks them again before it allocates.
        if let Some(e) = &self.excitation
            && let Err(err) = e.check_sizes()
        {
            return Err(Refusal::new(RefusalCode::InvalidValue, err.to_string()));
        }
        if let Some(d) = &self.peak_design
            && let Err(err) = d.check_sizes()
        {
            return Err(Refusal::new(RefusalCode::InvalidValue, err.to_string()));
        }
        if let Some(n) = &self.tracking_notches
            && let Err(err) = n.check_sizes()
        {
            return Err(Refusal::new(RefusalCode::InvalidValue, err.to_string()));
        }
        Ok(())
    }

    /// The wire form with `request_id`.
    pub fn to_mode_request(&self, request_id: u64) -> ModeRequest {
        let mut r = ModeRequest::new(request_id);
        if let Some(m) = self.mode {
            r = r.with_mode(m);
        }
        if let Some(p) = self.peak_filters {
            r = r.with_peak_filters(p);
        }
        if let Some(s) = self.robot_servo {
            r = r.with_robot_servo(s);
        }
        if let Some(e) = self.excitation {
            r = r.with_excitation(e);
        }
        if let Some(d) = self.peak_design {
            r = r.with_peak_design(d);
        }
        if let Some(p) = self.tracking_pid {
            r = r.with_tracking_pid(p);
        }
        if let Some(n) = self.tracking_notches {
            r = r.with_tracking_notches(n);
        }
        r
    }

    /// The request without the robot servo switch.
    pub fn without_servo(mut self) -> Self {
        self.robot_servo = None;
        self
    }
}

impl From<Mode> for Request {
    fn from(mode: Mode) -> Self {
        Request::mode(mode)
    }
}

impl From<ModeRequest> for Request {
    fn from(r: ModeRequest) -> Self {
        let (mode, invalid) = match r.requested_mode() {
            Ok(m) => (m, None),
            Err(v) => (
                None,
                Some(InvalidField {
                    field: "mode",
                    value: v.value,
                }),
            ),
        };
        Request {
            mode,
            peak_filters: r.requested_peak_filters(),
            robot_servo: r.requested_robot_servo(),
            excitation: r.requested_excitation().copied(),
            peak_design: r.requested_peak_design().copied(),
            tracking_pid: r.requested_tracking_pid().copied(),
            tracking_notches: r.requested_tracking_notches().copied(),
            invalid,
        }
    }
}

impl fmt::Display for Request {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        if let Some(m) = self.mode {
            parts.push(format!("mode {}", m.as_str()));
        }
        if let Some(p) = self.peak_filters {
            parts.push(format!("peak filters {}", on_off(p)));
        }
        if let Some(e) = self.excitation {
            parts.push(excitation_text(&e));
        }
        if let Some(d) = &self.peak_design {
            let freqs: Vec<String> = d
                .valid()
                .iter()
                .map(|p| format!("{:.2}", p.freq_hz))
                .collect();
            parts.push(format!("peak filters at [{}] Hz", freqs.join(", ")));
        }
        if let Some(p) = &self.tracking_pid {
            parts.push(format!(
                "tracking PID K_p {} K_i {} K_d {} K_t {}",
                p.kp, p.ki, p.kd, p.kt
            ));
        }
        if let Some(n) = &self.tracking_notches {
            let freqs: Vec<String> = n
                .valid()
                .iter()
                .map(|n| format!("{:.1}", n.freq_hz))
                .collect();
            parts.push(format!("tracking notches at [{}] Hz", freqs.join(", ")));
        }
        if let Some(s) = self.robot_servo {
            parts.push(format!("robot servo {}", on_off(s)));
        }
        if parts.is_empty() {
            f.write_str("no change")
        } else {
            f.write_str(&parts.join(", "))
        }
    }
}

/// `on` / `off`.
pub fn on_off(on: bool) -> &'static str {
    if on { "on" } else { "off" }
}

/// The CLI name of an excitation kind (kinds without a CLI name: their `Debug` name).
///
/// Written without an exhaustive `match` so that a kind added to the contract does not
/// break this crate.
pub fn excitation_kind_name(kind: ExcitationKind) -> String {
    [
        (ExcitationKind::None, "none"),
        (ExcitationKind::Multisine, "multisine"),
        (ExcitationKind::Chirp, "chirp"),
        (ExcitationKind::Noise, "noise"),
        (ExcitationKind::Lines, "lines"),
    ]
    .into_iter()
    .find(|(k, _)| *k == kind)
    .map_or_else(|| format!("{kind:?}"), |(_, name)| name.to_owned())
}

fn excitation_text(e: &ExcitationSettings) -> String {
    match e.kind() {
        Ok(ExcitationKind::None) => "no excitation".to_owned(),
        Ok(ExcitationKind::Lines) => {
            let lines = e.line_table.valid();
            format!(
                "excitation of {} planned lines, bins {}..{} of a {}-sample period",
                lines.len(),
                lines.first().map_or(0, |l| l.bin),
                lines.last().map_or(0, |l| l.bin),
                e.line_table.period
            )
        }
        Ok(kind) => {
            let what = if kind == ExcitationKind::Multisine {
                " µm per line"
            } else if kind == ExcitationKind::Chirp {
                " µm peak"
            } else if kind == ExcitationKind::Noise {
                " µm rms"
            } else {
                ""
            };
            format!(
                "excitation {} {}{what}, {}..{} Hz, seed {}",
                excitation_kind_name(kind),
                e.amplitude_um,
                e.band_lo_hz,
                e.band_hi_hz,
                e.seed
            )
        }
        Err(v) => format!("excitation of unknown kind {}", v.value),
    }
}

/// An accepted request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ack {
    /// The sensor sample (`seq`) of the first control cycle that ran with the change.
    pub effective_seq: u64,
    /// The rt-loop's mode after the request.
    pub mode: Mode,
}

/// Why a request was not carried out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalCode {
    /// The transition table forbids it from the current mode (supervisor).
    NotAllowed,
    /// Tracking needs a loop settled in analyze or identify for at least 1 s (supervisor).
    NotSettled,
    /// The I/O status shows OUT_OF_RANGE or SAFE_STATE, or is not fresh (supervisor).
    SensorNotInRange,
    /// No fresh heartbeat from the I/O process (supervisor).
    IoNotRunning,
    /// `identify` without an excitation (supervisor).
    ExcitationRequired,
    /// An undecodable value in the request (supervisor).
    InvalidValue,
    /// `arm`: nothing to arm, or the trip's cause persists (supervisor).
    NotArmable,
    /// The rt-loop refused it; its code (the message is passed on verbatim).
    RtLoop(ReasonCode),
    /// The rt-loop is not running (no live node, no heartbeat or no mode server): nothing sent.
    RtLoopNotRunning,
    /// Sent, but no answer within the timeout: the outcome is unknown.
    NoAnswer,
    /// The bus failed (port error).
    Bus,
}

impl RefusalCode {
    /// Whether the supervisor's own checks refused it (nothing was sent).
    pub fn by_supervisor(self) -> bool {
        matches!(
            self,
            RefusalCode::NotAllowed
                | RefusalCode::NotSettled
                | RefusalCode::SensorNotInRange
                | RefusalCode::IoNotRunning
                | RefusalCode::ExcitationRequired
                | RefusalCode::InvalidValue
                | RefusalCode::NotArmable
        )
    }

    /// The closest [`ReasonCode`] of the contract.
    pub fn reason_code(self) -> ReasonCode {
        match self {
            RefusalCode::NotAllowed
            | RefusalCode::NotSettled
            | RefusalCode::SensorNotInRange
            | RefusalCode::IoNotRunning
            | RefusalCode::NotArmable => ReasonCode::NotAllowedInCurrentMode,
            RefusalCode::ExcitationRequired => ReasonCode::InvalidExcitation,
            RefusalCode::InvalidValue => ReasonCode::InvalidValue,
            RefusalCode::RtLoop(code) => code,
            RefusalCode::RtLoopNotRunning | RefusalCode::NoAnswer => ReasonCode::Busy,
            RefusalCode::Bus => ReasonCode::Internal,
        }
    }

    /// Exit status of the CLI: 1 refused, 2 bad input, 4 bus failure, 5 rt-loop not
    /// running / no answer.
    pub fn exit(self) -> app::Exit {
        match self {
            RefusalCode::InvalidValue => app::Exit::BadInput,
            RefusalCode::RtLoopNotRunning | RefusalCode::NoAnswer => app::Exit::NotRunning,
            RefusalCode::Bus => app::Exit::Bus,
            _ => app::Exit::Failed,
        }
    }

    /// A short name (`not-settled`, `rt-loop:InvalidExcitation`, ...).
    pub fn name(self) -> String {
        match self {
            RefusalCode::NotAllowed => "not-allowed".into(),
            RefusalCode::NotSettled => "not-settled".into(),
            RefusalCode::SensorNotInRange => "sensor-not-in-range".into(),
            RefusalCode::IoNotRunning => "io-not-running".into(),
            RefusalCode::ExcitationRequired => "excitation-required".into(),
            RefusalCode::InvalidValue => "invalid-value".into(),
            RefusalCode::NotArmable => "not-armable".into(),
            RefusalCode::RtLoop(code) => format!("rt-loop:{code:?}"),
            RefusalCode::RtLoopNotRunning => "rt-loop-not-running".into(),
            RefusalCode::NoAnswer => "no-answer".into(),
            RefusalCode::Bus => "bus".into(),
        }
    }
}

/// A refused (or unanswered) request: a code and a message for the operator. A refusal by
/// the rt-loop carries its message verbatim.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// Why.
    pub code: RefusalCode,
    /// For the operator.
    pub message: String,
}

impl Refusal {
    /// A refusal.
    pub fn new(code: RefusalCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.code {
            RefusalCode::RtLoop(code) => {
                write!(f, "refused by rt-loop ({code:?}): {}", self.message)
            }
            RefusalCode::RtLoopNotRunning | RefusalCode::NoAnswer | RefusalCode::Bus => {
                f.write_str(&self.message)
            }
            code => write!(
                f,
                "refused by the supervisor ({}): {}",
                code.name(),
                self.message
            ),
        }
    }
}

impl std::error::Error for Refusal {}
