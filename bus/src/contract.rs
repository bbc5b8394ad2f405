//! The shared-memory contract: every payload that crosses a process boundary.
//!
//! # Rules
//!
//! * Payloads are flat `#[repr(C)]`, `Copy`, contain no pointers, `String`, `Vec`, `bool` or
//!   Rust enums (a peer with a different build could write any bit pattern, so enumerations
//!   travel as `u32` and are decoded with `TryFrom`, booleans travel as `u32` 0/1). Flag words
//!   are typed bit sets over a `u32` ([`crate::flags`]): every bit pattern is a value.
//! * Padding is explicit (`_reserved*` fields), so the layout is the same for every compiler
//!   and no uninitialised bytes are ever copied into shared memory.
//! * Every payload derives iceoryx2's `ZeroCopySend` with an explicit
//!   `#[type_name("nanotrack.<Type>.v<CONTRACT_VERSION>")]`.
//!
//! # How the contract version is carried
//!
//! The version is carried **per service, not per sample**, twice:
//!
//! 1. every service is created with the attribute [`CONTRACT_ATTRIBUTE_KEY`]` = CONTRACT_VERSION`
//!    and every binary opens it requiring that value. Before opening, [`crate::Bus`] reads the
//!    attribute of an existing service so that the refusal names both versions
//!    ([`crate::BusError::ContractMismatch`]);
//! 2. every type name ends in `.v<CONTRACT_VERSION>`, so iceoryx2 itself refuses to connect
//!    ports of different contract versions even if somebody bypasses [`crate::Bus`] (e.g. a tool
//!    built on plain iceoryx2 that forgets the attribute). A unit test keeps the suffixes and
//!    [`CONTRACT_VERSION`] in step.
//!
//! A `contract: u32` field in each sample was considered and rejected: two binaries of
//! different versions can never be connected, so the field would always hold the same value;
//! checking it would cost a compare per sample at 20 kHz and 8 bytes (with padding) per sample,
//! and a mismatch would be found only after the first sample instead of at start-up.

use iceoryx2::prelude::ZeroCopySend;

pub use crate::flags::{CommandFlags, SensorFlags, StallFlags, TelemetryFlags};

/// Version of this contract. Bump it on **any** change of a payload's layout or meaning
/// (fields, flag bits, enum values, units) and update the `.vN` suffix of every type name.
pub const CONTRACT_VERSION: u32 = 8;

/// Service attribute key that carries [`CONTRACT_VERSION`] (decimal).
pub const CONTRACT_ATTRIBUTE_KEY: &str = "nanotrack.contract";

/// Telemetry samples per [`TelemetryBatch`] (one batch per millisecond at 20 kHz).
pub const TELEMETRY_BATCH_LEN: usize = 20;

/// Capacity of [`ModeResponse::message`] in bytes.
pub const MESSAGE_LEN: usize = 120;

pub use modes::{Mode, TripReason, UnknownValue};

macro_rules! u32_enum {
    ($(#[$m:meta])* $name:ident { $($(#[$vm:meta])* $var:ident = $val:expr),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        #[repr(u32)]
        pub enum $name { $($(#[$vm])* $var = $val),+ }

        impl $name {
            /// Every variant, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$var),+];
        }

        impl From<$name> for u32 {
            fn from(v: $name) -> u32 { v as u32 }
        }

        impl TryFrom<u32> for $name {
            type Error = UnknownValue;
            fn try_from(value: u32) -> Result<Self, UnknownValue> {
                match value {
                    $($val => Ok($name::$var),)+
                    _ => Err(UnknownValue { field: stringify!($name), value }),
                }
            }
        }
    };
}

u32_enum! {
    /// Excitation signal shape for identification.
    ExcitationKind {
        /// No excitation.
        None = 0,
        /// Sum of sines over the band.
        Multisine = 1,
        /// Frequency sweep over the band.
        Chirp = 2,
        /// Band-limited noise.
        Noise = 3,
        /// A multisine designed by rt-loop for closed-loop identification:
        /// `lines` log-spaced lines in the band, each of amplitude
        /// `k · √G_y(f) / |T(f)|` with `k = amplitude_um` (in √Hz) and G_y the
        /// modelled output noise density, so every line gets the same
        /// relative accuracy `1/(k·√T_rec)` over a record of T_rec seconds.
        IdentificationMultisine = 4,
        /// A multisine of explicitly given lines
        /// ([`ExcitationSettings::line_table`]): the bins of a period of
        /// `line_table.period` samples, each line's peak amplitude (µm) and
        /// phase, as planned by the identification (lines concentrated
        /// around the modes found by a first pass; issue 15). `amplitude_um`,
        /// the band, `lines` and `seed` are not used.
        Lines = 5,
    }
}

u32_enum! {
    /// Why a mode request was (not) accepted.
    ReasonCode {
        /// Accepted.
        Ok = 0,
        /// The request carried an unknown mode / enum value.
        InvalidValue = 1,
        /// Excitation settings out of range (amplitude, band).
        InvalidExcitation = 2,
        /// Transition not allowed from the current mode.
        NotAllowedInCurrentMode = 3,
        /// A fault is latched; clear it first.
        SafeStateLatched = 4,
        /// Another change is still being applied.
        Busy = 5,
        /// Internal error in the real-time loop.
        Internal = 6,
        /// A peak-filter design ([`ModeRequest::peak_design`]) whose sampled loop rt-loop
        /// could not prove (unstable, or its modulus margin below the floor): the loop keeps
        /// the controller it has.
        DesignRefused = 7,
    }
}

u32_enum! {
    /// Where a peak filter's zeros are (Sec. IV-B to IV-D).
    PeakZerosKind {
        /// Left-half-plane zeros: for lines below or near the crossover.
        Lhp = 0,
        /// Right-half-plane zeros: for lines well above the crossover.
        Rhp = 1,
    }
}

u32_enum! {
    /// What a [`LoopEvent`] reports.
    EventKind {
        /// A stall of the loop (see `bus::stall`): samples the plant was not driven by a fresh
        /// answer of the controller.
        Stall = 1,
        /// The loop tripped to the safe state (`detail` = [`TripReason`]).
        Trip = 2,
        /// A mode change took effect (`mode` = the new mode; `periods` = the samples between
        /// the request's application and `first_seq`, the quiet after an excited mode;
        /// `detail` = [`MODE_CHANGE_EXCITED`] when the new mode carries an excitation).
        ModeChange = 3,
        /// The peak filters of track-peaks were replaced (a new design or tracked filters,
        /// `first_seq` = the first sample computed with them). Their coefficients are not in
        /// the event: a replay of a recording stops here.
        PeaksReplaced = 4,
    }
}

/// [`LoopEvent::detail`] bit of an [`EventKind::ModeChange`]: the new mode runs with an
/// excitation (the replay of a recording plays the recorded one back).
pub const MODE_CHANGE_EXCITED: u32 = 1;

/// An event of the loop, published by rt-loop on `nanotrack/<instance>/events` as it happens
/// (stalls when they end, trips, mode changes). Rare: at most a few per second on a noisy
/// machine; a reader detects its own losses from gaps in `event_seq`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.LoopEvent.v8")]
#[repr(C)]
pub struct LoopEvent {
    /// +1 per event, from 1.
    pub event_seq: u64,
    /// [`EventKind`] as `u32`.
    pub kind: u32,
    /// [`Mode`] as `u32`: the mode that ran during a stall, the mode that tripped, the new mode.
    pub mode: u32,
    /// The first sample concerned (stall: the first sample not driven by a fresh answer;
    /// trip: the sample that tripped; mode change: the first sample computed in the new mode).
    pub first_seq: u64,
    /// Stall: its length in sample periods (rounded `duration_ns / T`); mode change: the
    /// samples from the request's application to `first_seq` (0 unless it left an excited
    /// mode: `control::loop_controller::EXCITATION_QUIET_S`).
    pub periods: u64,
    /// Stall: its length in ns, from the first affected sample to the first sample driven
    /// again by a fresh answer (sample times, `CLOCK_MONOTONIC`).
    pub duration_ns: u64,
    /// Stall: samples the controller ran over late, without publishing their command.
    pub caught_up: u64,
    /// `sample_time_ns` of `first_seq`.
    pub time_ns: u64,
    /// Stall: [`StallFlags`] bits; trip: [`TripReason`] as `u32`; mode change:
    /// [`MODE_CHANGE_EXCITED`] or 0; peaks replaced: 0.
    pub detail: u32,
    /// Explicit padding, always 0.
    pub _reserved: u32,
}

impl LoopEvent {
    /// `detail` read as the flags of a [`EventKind::Stall`] event (meaningless for
    /// the other kinds).
    pub const fn stall_flags(&self) -> StallFlags {
        StallFlags::from_bits_retain(self.detail)
    }
}

/// One distance measurement, published by the I/O process (plant-sim or hardware) every 50 µs
/// on `nanotrack/<instance>/sensor`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.SensorSample.v8")]
#[repr(C)]
pub struct SensorSample {
    /// Sample number, +1 per sample, starting at 1. Gaps mean lost samples.
    pub seq: u64,
    /// When the distance was sampled, `CLOCK_MONOTONIC` ns.
    pub sample_time_ns: u64,
    /// When this sample was published, `CLOCK_MONOTONIC` ns.
    pub published_ns: u64,
    /// Measured distance in µm.
    pub distance_um: f64,
    /// Actuator current that was applied while sampling (read back), A.
    pub applied_current_a: f64,
    /// Sequence number of the command that was applied while sampling (0 = none yet).
    pub applied_command_seq: u64,
    /// What the I/O side says about this sample.
    pub flags: SensorFlags,
    /// Explicit padding, always 0.
    pub _reserved: u32,
}

/// The controller's answer to one [`SensorSample`], published by rt-loop on
/// `nanotrack/<instance>/command`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.ActuatorCommand.v8")]
#[repr(C)]
pub struct ActuatorCommand {
    /// `seq` of the [`SensorSample`] this command answers.
    pub answers_seq: u64,
    /// `sample_time_ns` of that sample, copied so the I/O side can compute the round trip.
    pub sample_time_ns: u64,
    /// When this command was published, `CLOCK_MONOTONIC` ns.
    pub published_ns: u64,
    /// Requested actuator current, A.
    pub current_a: f64,
    /// What the controller says about this command.
    pub flags: CommandFlags,
    /// Current [`Mode`] as `u32`.
    pub mode: u32,
}

/// One control cycle as recorded for the analyzer.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.TelemetrySample.v8")]
#[repr(C)]
pub struct TelemetrySample {
    /// Sensor sample number.
    pub seq: u64,
    /// Sensor sample time, `CLOCK_MONOTONIC` ns.
    pub time_ns: u64,
    /// Measured distance, µm.
    pub measurement_um: f64,
    /// Commanded current, A.
    pub command_a: f64,
    /// Excitation added to the reference / output, µm equivalent.
    pub excitation_um: f64,
    /// [`Mode`] as `u32`.
    pub mode: u32,
    /// The sample's and its command's flags.
    pub flags: TelemetryFlags,
}

/// [`TELEMETRY_BATCH_LEN`] consecutive cycles, published by rt-loop once per millisecond on
/// `nanotrack/<instance>/telemetry`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.TelemetryBatch.v8")]
#[repr(C)]
pub struct TelemetryBatch {
    /// `seq` of `samples[0]`.
    pub first_seq: u64,
    /// Number of valid entries in `samples` (≤ [`TELEMETRY_BATCH_LEN`]).
    pub count: u32,
    /// Batches the publisher could not hand out so far (loan failures); a reader detects its
    /// own losses from gaps in `first_seq`.
    pub dropped_batches: u32,
    /// The samples; only the first `count` are valid.
    pub samples: [TelemetrySample; TELEMETRY_BATCH_LEN],
}

impl TelemetryBatch {
    /// The valid samples.
    pub fn valid(&self) -> &[TelemetrySample] {
        valid_prefix(&self.samples, self.count)
    }

    /// Appends a sample; returns `false` if the batch is already full.
    pub fn push(&mut self, sample: TelemetrySample) -> bool {
        let n = self.count as usize;
        if n >= TELEMETRY_BATCH_LEN {
            return false;
        }
        if n == 0 {
            self.first_seq = sample.seq;
        }
        self.samples[n] = sample;
        self.count += 1;
        true
    }

    /// Whether the batch holds [`TELEMETRY_BATCH_LEN`] samples.
    pub fn is_full(&self) -> bool {
        self.count as usize >= TELEMETRY_BATCH_LEN
    }
}

/// p50 / p99 / p99.9 / max of one timing quantity over the status interval, ns (0 = no data).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("nanotrack.TimingStats.v8")]
#[repr(C)]
pub struct TimingStats {
    /// Median, ns.
    pub p50_ns: u64,
    /// 99th percentile, ns.
    pub p99_ns: u64,
    /// 99.9th percentile, ns.
    pub p999_ns: u64,
    /// Maximum, ns.
    pub max_ns: u64,
}

/// Heartbeat of the rt-loop process on `nanotrack/<instance>/status/rt-loop` (about 10 Hz).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.RtLoopStatus.v8")]
#[repr(C)]
pub struct RtLoopStatus {
    /// Heartbeat counter, +1 per status message.
    pub status_seq: u64,
    /// When published, `CLOCK_MONOTONIC` ns.
    pub published_ns: u64,
    /// Time since the process started, ns.
    pub uptime_ns: u64,
    /// Control cycles run.
    pub cycles: u64,
    /// Last sensor `seq` handled.
    pub last_seq: u64,
    /// Cycles whose command was published after the deadline.
    pub deadline_misses: u64,
    /// Sensor samples never seen (gaps in `seq`).
    pub sensor_gaps: u64,
    /// Telemetry batches that could not be published.
    pub telemetry_drops: u64,
    /// Mode requests accepted / rejected.
    pub mode_requests_accepted: u64,
    /// Mode requests rejected.
    pub mode_requests_rejected: u64,
    /// Last commanded current, A.
    pub actuator_current_a: f64,
    /// Process id.
    pub pid: u32,
    /// Current [`Mode`] as `u32`.
    pub mode: u32,
    /// The flags of the last command.
    pub flags: CommandFlags,
    /// Explicit padding, always 0.
    pub _reserved: u32,
    /// Cycle period (time between successive sensor samples as seen by the loop).
    pub period: TimingStats,
    /// Sensor publish → rt-loop receive.
    pub latency: TimingStats,
    /// Receive → command published (controller computation).
    pub compute: TimingStats,
    /// Sensor sample time → command published.
    pub round_trip: TimingStats,
    /// Stalls of the loop so far (see `bus::stall` and [`EventKind::Stall`]).
    pub stalls: u64,
    /// Their total length, ns.
    pub stall_total_ns: u64,
    /// The longest, ns.
    pub stall_max_ns: u64,
    /// Stalls during which the I/O side drove 0 A.
    pub stalls_io_zero: u64,
    /// Samples the controller ran over late after a stall (no command published for them).
    pub caught_up: u64,
    /// Times no sensor sample came for the sensor timeout (0 A commanded).
    pub sensor_losses: u64,
    /// The sample at which the latched trip happened (0: no trip latched).
    pub trip_seq: u64,
    /// [`TripReason`] of the latched trip as `u32` (0: none). Cleared by the next mode change.
    pub trip_reason: u32,
    /// [`Mode`] as `u32` that ran when the loop tripped.
    pub trip_mode: u32,
    /// Kernel thread id of the RT thread (`/proc/<pid>/task/<tid>`), 0 if unknown.
    pub rt_tid: u32,
    /// The core the RT thread is pinned to, −1 if it is not pinned.
    pub rt_core: i32,
    /// [`LoopEvent`]s published so far (the last one's `event_seq`).
    pub events_published: u64,
    /// Events the RT thread could not hand over (its ring was full): not published.
    pub events_dropped: u64,
    /// The peak filters of track-peaks that follow their lines, as the RT thread last
    /// stored them (every 10 ms).
    pub tracking: TrackingStatus,
}

/// The tracked peak filters of the running C_mp ([`PeakFilterSpec::tracks`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.TrackingStatus.v8")]
#[repr(C)]
pub struct TrackingStatus {
    /// Tracked filters (entries from `count` on are zero).
    pub count: u32,
    /// Bit i: filter i's estimator hears its line.
    pub locked: u32,
    /// Each filter's frequency now (Hz).
    pub filter_hz: [f64; request_limits::MAX_PEAK_FILTERS as usize],
    /// Each line's estimated frequency (Hz).
    pub estimate_hz: [f64; request_limits::MAX_PEAK_FILTERS as usize],
    /// Each line's amplitude in the command (A).
    pub amplitude_a: [f64; request_limits::MAX_PEAK_FILTERS as usize],
}

impl TrackingStatus {
    /// The valid filters' (filter_hz, estimate_hz, amplitude_a, locked).
    pub fn filters(&self) -> impl Iterator<Item = (f64, f64, f64, bool)> + '_ {
        (0..(self.count as usize).min(self.filter_hz.len())).map(|i| {
            (
                self.filter_hz[i],
                self.estimate_hz[i],
                self.amplitude_a[i],
                self.locked & (1 << i) != 0,
            )
        })
    }
}

/// Heartbeat of the I/O process (plant-sim or hardware) on `nanotrack/<instance>/status/io`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.IoStatus.v8")]
#[repr(C)]
pub struct IoStatus {
    /// Heartbeat counter, +1 per status message.
    pub status_seq: u64,
    /// When published, `CLOCK_MONOTONIC` ns.
    pub published_ns: u64,
    /// Time since the process started, ns.
    pub uptime_ns: u64,
    /// Sensor samples published.
    pub samples_published: u64,
    /// Last sensor `seq` published.
    pub last_seq: u64,
    /// Commands received.
    pub commands_received: u64,
    /// Sample periods that ended without a command for the previous sample.
    pub commands_missing: u64,
    /// Commands that arrived after their deadline.
    pub commands_late: u64,
    /// Sampling deadlines missed by the I/O loop itself.
    pub deadline_misses: u64,
    /// Current applied to the actuator, A.
    pub actuator_current_a: f64,
    /// Process id.
    pub pid: u32,
    /// The flags of the last sample.
    pub flags: SensorFlags,
    /// Sampling period.
    pub period: TimingStats,
    /// rt-loop command publish → I/O receive.
    pub latency: TimingStats,
    /// Sample time → command received (the full loop as seen from the I/O side).
    pub round_trip: TimingStats,
    /// The sample period the I/O process runs at, ns (its settings' `1 / sampling.fs_hz`,
    /// rounded): rt-loop refuses to run with an I/O process of another period.
    pub period_ns: u64,
    /// The current limit it applies commands within, A (`actuator.current_limit_a`):
    /// rt-loop refuses to run with an I/O process of another limit.
    pub current_limit_a: f64,
    /// Its command timeout, periods (`io.command_timeout_periods`).
    pub command_timeout_periods: u32,
    /// Padding (0).
    pub _reserved: u32,
}

/// Capacity of [`TimingHistogramInterval::name`] in bytes.
pub const HISTOGRAM_NAME_LEN: usize = 32;

/// Capacity of [`TimingHistogramInterval::encoded`] in bytes: 8 KiB, three times the largest
/// V2-deflate encoding among 9 964 intervals of rt-loop's histograms measured on this
/// project's machines (2 712 bytes, a `transport` interval; the median is 400-900 bytes).
/// A histogram whose encoding is longer is not carried ([`HISTOGRAM_TOO_LARGE`]), never cut:
/// a truncated deflate stream would decode to nothing or fail in the reader.
pub const HISTOGRAM_ENCODED_CAPACITY: usize = 8192;

/// [`TimingHistogramInterval::flags`]: the encoding did not fit
/// [`HISTOGRAM_ENCODED_CAPACITY`]; `encoded` is all zero and `encoded_len` is the length it
/// needed.
pub const HISTOGRAM_TOO_LARGE: u32 = 1;

/// One interval of one of rt-loop's HDR timing histograms, published by rt-loop's control
/// thread (never its RT thread) on `nanotrack/<instance>/timing/rt-loop` when the interval
/// has ended: one message per histogram name and interval (rt-loop's four names, 1 s
/// intervals: four messages a second). The percentiles in [`RtLoopStatus`] summarise these
/// histograms; this carries the histogram itself, so a recording can hold the whole
/// distribution (docs/recording.md).
///
/// `encoded` is the histogram in HdrHistogram's V2 deflate encoding, the bytes an `.hlog`
/// line carries in base64 (values in ns, 1 ns to 10 s, 3 significant digits), so any
/// HdrHistogram library decodes it without this project.
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.TimingHistogramInterval.v8")]
#[repr(C)]
pub struct TimingHistogramInterval {
    /// +1 per interval, from 1; the messages of one interval (one per name) share it.
    pub interval_seq: u64,
    /// Interval start, `CLOCK_MONOTONIC` ns.
    pub start_ns: u64,
    /// Interval end, `CLOCK_MONOTONIC` ns.
    pub end_ns: u64,
    /// Values recorded in the interval (the decoded histogram's total count).
    pub total_count: u64,
    /// The largest value recorded, ns (0: none).
    pub max_ns: u64,
    /// Values above 10 s, recorded as 10 s.
    pub saturated: u64,
    /// Intervals of this name so far, this one included, whose encoding did not fit
    /// [`HISTOGRAM_ENCODED_CAPACITY`] (a reader that lost the message with the flag still
    /// sees that some were not carried).
    pub too_large_total: u64,
    /// The histogram's name (`period`, `transport`, `compute`, `sample_to_command`), UTF-8,
    /// `name_len` bytes valid, the rest zero.
    pub name: [u8; HISTOGRAM_NAME_LEN],
    /// Valid bytes of `name`.
    pub name_len: u32,
    /// Valid bytes of `encoded`; with [`HISTOGRAM_TOO_LARGE`], the length the encoding needed.
    pub encoded_len: u32,
    /// [`HISTOGRAM_TOO_LARGE`] or 0.
    pub flags: u32,
    /// Explicit padding, always 0.
    pub _reserved: u32,
    /// The V2 deflate encoding, `encoded_len` bytes valid, the rest zero.
    pub encoded: [u8; HISTOGRAM_ENCODED_CAPACITY],
}

impl Default for TimingHistogramInterval {
    fn default() -> Self {
        Self {
            interval_seq: 0,
            start_ns: 0,
            end_ns: 0,
            total_count: 0,
            max_ns: 0,
            saturated: 0,
            too_large_total: 0,
            name: [0; HISTOGRAM_NAME_LEN],
            name_len: 0,
            encoded_len: 0,
            flags: 0,
            _reserved: 0,
            encoded: [0; HISTOGRAM_ENCODED_CAPACITY],
        }
    }
}

impl core::fmt::Debug for TimingHistogramInterval {
    /// Everything but the encoding's bytes (8 KiB of them).
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("TimingHistogramInterval")
            .field("interval_seq", &self.interval_seq)
            .field("name", &self.name())
            .field("start_ns", &self.start_ns)
            .field("end_ns", &self.end_ns)
            .field("total_count", &self.total_count)
            .field("max_ns", &self.max_ns)
            .field("saturated", &self.saturated)
            .field("encoded_len", &self.encoded_len)
            .field("flags", &self.flags)
            .field("too_large_total", &self.too_large_total)
            .finish_non_exhaustive()
    }
}

impl TimingHistogramInterval {
    /// Sets the name; a name beyond [`HISTOGRAM_NAME_LEN`] bytes is refused (and the old one
    /// kept), naming its length and the bound.
    pub fn set_name(&mut self, name: &str) -> Result<(), SizeLimitError> {
        SizeLimitError::check(
            "timing_histogram.name",
            count_of(name.len()),
            HISTOGRAM_NAME_LEN as u32,
        )?;
        self.name = [0; HISTOGRAM_NAME_LEN];
        self.name[..name.len()].copy_from_slice(name.as_bytes());
        self.name_len = name.len() as u32;
        Ok(())
    }

    /// The name (empty if a peer's bytes are not UTF-8).
    pub fn name(&self) -> &str {
        let len = (self.name_len as usize).min(HISTOGRAM_NAME_LEN);
        core::str::from_utf8(&self.name[..len]).unwrap_or("")
    }

    /// Stores the encoding when it fits [`HISTOGRAM_ENCODED_CAPACITY`] and returns `true`;
    /// otherwise stores none, sets [`HISTOGRAM_TOO_LARGE`] with the length it needed in
    /// `encoded_len`, counts it in `too_large_total`, and returns `false`.
    pub fn set_encoding(&mut self, encoded: &[u8]) -> bool {
        self.encoded = [0; HISTOGRAM_ENCODED_CAPACITY];
        self.encoded_len = u32::try_from(encoded.len()).unwrap_or(u32::MAX);
        if encoded.len() > HISTOGRAM_ENCODED_CAPACITY {
            self.flags |= HISTOGRAM_TOO_LARGE;
            self.too_large_total += 1;
            return false;
        }
        self.flags &= !HISTOGRAM_TOO_LARGE;
        self.encoded[..encoded.len()].copy_from_slice(encoded);
        true
    }

    /// The V2 deflate encoding, `None` when it did not fit ([`HISTOGRAM_TOO_LARGE`]) or a
    /// peer's length is beyond the array.
    pub fn encoding(&self) -> Option<&[u8]> {
        let len = self.encoded_len as usize;
        (self.flags & HISTOGRAM_TOO_LARGE == 0 && len <= HISTOGRAM_ENCODED_CAPACITY)
            .then(|| &self.encoded[..len])
    }
}

/// Excitation settings of a [`ModeRequest`].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.ExcitationSettings.v8")]
#[repr(C)]
pub struct ExcitationSettings {
    /// [`ExcitationKind`] as `u32`.
    pub kind: u32,
    /// Number of multisine lines (0: the default of the kind; at most
    /// [`request_limits::MAX_EXCITATION_LINES`]).
    pub lines: u32,
    /// Amplitude, µm.
    pub amplitude_um: f64,
    /// Lower band edge, Hz.
    pub band_lo_hz: f64,
    /// Upper band edge, Hz.
    pub band_hi_hz: f64,
    /// Seed for noise / random phases.
    pub seed: u64,
    /// The lines of an [`ExcitationKind::Lines`] multisine (ignored by the other kinds).
    pub line_table: LineTable,
}

/// One line of a [`LineTable`]: `amplitude_um · cos(2π bin k / period + phase_rad)`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.ExcitationLine.v8")]
#[repr(C)]
pub struct ExcitationLine {
    /// The bin of the period (1 ..= (period − 1)/2: above DC, below Nyquist).
    pub bin: u32,
    /// Padding, zero.
    pub _reserved: u32,
    /// Peak amplitude at the reference, µm (finite, ≥ 0).
    pub amplitude_um: f64,
    /// Phase, rad (finite).
    pub phase_rad: f64,
}

/// An explicit line table: a bounded, flat list of [`ExcitationLine`]s (the first `count`
/// are valid, the rest zero) on the bins of a `period`-sample period. Bounded so that the
/// request stays one flat payload (6 KiB) and rt-loop's tabulation (`period × count`
/// cosines on its control thread) stays bounded ([`request_limits`]).
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.LineTable.v8")]
#[repr(C)]
pub struct LineTable {
    /// The multisine's period (samples); its bins are `f_s / period` apart.
    pub period: u32,
    /// Number of valid entries of `lines`.
    pub count: u32,
    /// The lines, bins strictly increasing; entries from `count` on are zero.
    pub lines: [ExcitationLine; request_limits::MAX_TABLE_LINES as usize],
}

impl Default for LineTable {
    fn default() -> Self {
        Self {
            period: 0,
            count: 0,
            lines: [ExcitationLine::default(); request_limits::MAX_TABLE_LINES as usize],
        }
    }
}

impl core::fmt::Debug for LineTable {
    /// The valid lines only (the zero tail would fill a log with 256 entries).
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LineTable")
            .field("period", &self.period)
            .field("count", &self.count)
            .field("lines", &self.valid())
            .finish()
    }
}

impl LineTable {
    /// A table of `lines` on a `period`-sample period; refuses more than
    /// [`request_limits::MAX_TABLE_LINES`] lines or a period above
    /// [`request_limits::MAX_TABLE_PERIOD`] (the values themselves are checked by rt-loop,
    /// which builds the multisine).
    pub fn new(period: u32, lines: &[ExcitationLine]) -> Result<Self, SizeLimitError> {
        let mut table = Self {
            period,
            count: count_of(lines.len()),
            ..Self::default()
        };
        table.check_sizes()?;
        table.lines[..lines.len()].copy_from_slice(lines);
        Ok(table)
    }

    /// The valid lines (at most [`request_limits::MAX_TABLE_LINES`], whatever `count` says).
    pub fn valid(&self) -> &[ExcitationLine] {
        valid_prefix(&self.lines, self.count)
    }

    /// Checks `count` and `period` against [`request_limits`].
    pub fn check_sizes(&self) -> Result<(), SizeLimitError> {
        SizeLimitError::check(
            "excitation.line_table.count",
            self.count,
            request_limits::MAX_TABLE_LINES,
        )?;
        SizeLimitError::check(
            "excitation.line_table.period",
            self.period,
            request_limits::MAX_TABLE_PERIOD,
        )
    }
}

impl ExcitationSettings {
    /// Creates settings; the kind is stored as `u32`.
    pub fn new(kind: ExcitationKind, amplitude_um: f64, band_hz: (f64, f64), seed: u64) -> Self {
        Self {
            kind: kind.into(),
            lines: 0,
            amplitude_um,
            band_lo_hz: band_hz.0,
            band_hi_hz: band_hz.1,
            seed,
            line_table: LineTable::default(),
        }
    }

    /// An [`ExcitationKind::Lines`] excitation of the given table.
    pub fn from_table(line_table: LineTable) -> Self {
        Self {
            kind: ExcitationKind::Lines.into(),
            lines: line_table.count,
            line_table,
            ..Self::default()
        }
    }

    /// Decodes [`ExcitationSettings::kind`].
    pub fn kind(&self) -> Result<ExcitationKind, UnknownValue> {
        ExcitationKind::try_from(self.kind)
    }

    /// Checks every count and size against [`request_limits`] (before anything is built from
    /// it: `lines` sizes the multisine's tables).
    pub fn check_sizes(&self) -> Result<(), SizeLimitError> {
        SizeLimitError::check(
            "excitation.lines",
            self.lines,
            request_limits::MAX_EXCITATION_LINES,
        )?;
        self.line_table.check_sizes()
    }
}

/// The bounds on the counts and sizes a request may carry: checked by the supervisor before it
/// sends and again by the server (rt-loop) before it allocates anything, so that no request
/// can make a process of the set allocate without bound.
pub mod request_limits {
    /// Most lines of a multisine ([`super::ExcitationSettings::lines`]). 25 times the paper's
    /// 40; the 1 s multisine record is tabulated as `20 000 × lines` cosines on rt-loop's
    /// control thread (1000 lines: about 0.1 s), and a record of 20 000 samples has no more
    /// than 9 999 bins below Nyquist anyway.
    pub const MAX_EXCITATION_LINES: u32 = 1000;
    /// Most lines of a [`super::LineTable`]: the identification's refining pass plans about
    /// 90 lines, the first pass 60; 256 leaves room and keeps a request at 6 KiB.
    pub const MAX_TABLE_LINES: u32 = 256;
    /// Longest period of a [`super::LineTable`] (samples): 10 s at 20 kHz (0.1 Hz bins). The
    /// table of one period is `8 × period` bytes (1.6 MB) tabulated from `period × count`
    /// cosines (about 0.3 s at the bound) on rt-loop's control thread.
    pub const MAX_TABLE_PERIOD: u32 = 200_000;
    /// Most peak filters of a [`super::PeakDesign`]: the paper uses two, the automatic design
    /// up to four lines between 40 and 300 Hz; eight leaves room for harmonics.
    pub const MAX_PEAK_FILTERS: u32 = 8;
    /// Most notches of a [`super::NotchDesign`]: the paper's plant needs two (Table II), the
    /// rule of eq. (10) one per resonance group; four leaves room for a plant with more.
    pub const MAX_NOTCHES: u32 = 4;
}

/// A count or size of a request above its bound ([`request_limits`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{} = {} is above the bound {}", .field, .value, .bound)]
pub struct SizeLimitError {
    /// The field (`excitation.lines`).
    pub field: &'static str,
    /// Its value in the request.
    pub value: u64,
    /// The largest value allowed.
    pub bound: u64,
}

impl SizeLimitError {
    /// `Err` naming `field` if `value` is above `bound`.
    pub fn check(field: &'static str, value: u32, bound: u32) -> Result<(), Self> {
        if value > bound {
            return Err(Self {
                field,
                value: u64::from(value),
                bound: u64::from(bound),
            });
        }
        Ok(())
    }
}

/// The first `count` entries of a fixed array of a payload (all of it if `count` says more:
/// a corrupt count never reads past the array).
fn valid_prefix<T>(entries: &[T], count: u32) -> &[T] {
    &entries[..(count as usize).min(entries.len())]
}

/// A payload's count field for `len` entries (saturated: the size check then refuses it).
fn count_of(len: usize) -> u32 {
    u32::try_from(len).unwrap_or(u32::MAX)
}

/// Bits of [`ModeRequest::changes`]: which parts of the request are to be applied.
pub mod mode_changes {
    /// Apply [`super::ModeRequest::mode`].
    pub const MODE: u32 = 1 << 0;
    /// Apply [`super::ModeRequest::peak_filters_on`].
    pub const PEAK_FILTERS: u32 = 1 << 1;
    /// Apply [`super::ModeRequest::robot_servo_on`].
    pub const ROBOT_SERVO: u32 = 1 << 2;
    /// Apply [`super::ModeRequest::excitation`].
    pub const EXCITATION: u32 = 1 << 3;
    /// Replace the peak filters of track-peaks with [`super::ModeRequest::peak_design`].
    pub const PEAK_DESIGN: u32 = 1 << 4;
    /// Replace the PID of track-peaks' controller with [`super::ModeRequest::tracking_pid`].
    pub const TRACKING_PID: u32 = 1 << 5;
    /// Replace the notches of track-peaks' controller with
    /// [`super::ModeRequest::tracking_notches`] (contract v7).
    pub const TRACKING_NOTCHES: u32 = 1 << 6;
}

/// The tamed PID gains of eq. (3) for the controller of track-peaks (an autotuned design,
/// issue 20): C_mp = C_pid · Π notches · Π C_pf,i with these gains.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.PidSpec.v8")]
#[repr(C)]
pub struct PidSpec {
    /// K_p (A/µm).
    pub kp: f64,
    /// K_i (A/(µm s)).
    pub ki: f64,
    /// K_d (A s/µm).
    pub kd: f64,
    /// K_t (s).
    pub kt: f64,
}

/// One peak filter of eq. (11) in a [`PeakDesign`].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.PeakFilterSpec.v8")]
#[repr(C)]
pub struct PeakFilterSpec {
    /// ω_p/2π (Hz).
    pub freq_hz: f64,
    /// d_p, the height.
    pub d_p: f64,
    /// ζ_p, the width.
    pub zeta_p: f64,
    /// [`PeakZerosKind`] as `u32`.
    pub zeros: u32,
    /// Padding, zero.
    pub _reserved: u32,
    /// Lower end of the range the filter may follow its line in (Hz); with
    /// `track_hi_hz` above it the filter tracks (control::tracking), rt-loop proving the
    /// loop over the whole range before it switches anything in. Both 0: a fixed filter.
    pub track_lo_hz: f64,
    /// Upper end of the tracking range (Hz).
    pub track_hi_hz: f64,
    /// A tracked filter's estimator holds its frequency while the line's amplitude in the
    /// command is below this (A).
    pub min_amplitude_a: f64,
}

impl PeakFilterSpec {
    /// A fixed filter.
    pub fn fixed(freq_hz: f64, d_p: f64, zeta_p: f64, zeros: PeakZerosKind) -> Self {
        Self {
            freq_hz,
            d_p,
            zeta_p,
            zeros: zeros.into(),
            _reserved: 0,
            track_lo_hz: 0.0,
            track_hi_hz: 0.0,
            min_amplitude_a: 0.0,
        }
    }

    /// The same filter following its line within `range_hz`, held below `min_amplitude_a`.
    pub fn tracking(self, range_hz: [f64; 2], min_amplitude_a: f64) -> Self {
        Self {
            track_lo_hz: range_hz[0],
            track_hi_hz: range_hz[1],
            min_amplitude_a,
            ..self
        }
    }

    /// The filter tracks (its range is not empty).
    pub fn tracks(&self) -> bool {
        self.track_hi_hz > self.track_lo_hz
    }
}

/// The peak filters of a new C_mp = C_m · Π C_pf,i (eq. (15)): up to
/// [`request_limits::MAX_PEAK_FILTERS`] filters, the first `count` valid. rt-loop builds
/// and proves the loop before it replaces anything (`Settings::build`), and switches it in
/// bumplessly; an empty design (count 0) is C_m itself.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.PeakDesign.v8")]
#[repr(C)]
pub struct PeakDesign {
    /// Number of valid entries of `filters`.
    pub count: u32,
    /// Padding, zero.
    pub _reserved: u32,
    /// The filters; entries from `count` on are zero.
    pub filters: [PeakFilterSpec; request_limits::MAX_PEAK_FILTERS as usize],
}

impl PeakDesign {
    /// A design of `filters`; refuses more than [`request_limits::MAX_PEAK_FILTERS`].
    pub fn new(filters: &[PeakFilterSpec]) -> Result<Self, SizeLimitError> {
        let mut design = Self {
            count: count_of(filters.len()),
            ..Self::default()
        };
        design.check_sizes()?;
        design.filters[..filters.len()].copy_from_slice(filters);
        Ok(design)
    }

    /// The valid filters (at most the array, whatever `count` says).
    pub fn valid(&self) -> &[PeakFilterSpec] {
        valid_prefix(&self.filters, self.count)
    }

    /// Checks `count` against [`request_limits::MAX_PEAK_FILTERS`].
    pub fn check_sizes(&self) -> Result<(), SizeLimitError> {
        SizeLimitError::check(
            "peak_design.count",
            self.count,
            request_limits::MAX_PEAK_FILTERS,
        )
    }
}

/// One notch of eq. (10) in a [`NotchDesign`] (the fields of Table II).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.NotchSpec.v8")]
#[repr(C)]
pub struct NotchSpec {
    /// ω_n/2π (Hz).
    pub freq_hz: f64,
    /// ζ_n (width).
    pub zeta: f64,
    /// η_n (depth).
    pub eta: f64,
}

/// The notches of track-peaks' controller (autotuning on a fitted plant, issue 20: the
/// notches the rule of eq. (10) gives for the fitted modes). Sent with a peak design; rt-loop
/// builds and proves the whole C_mp before it replaces anything.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.NotchDesign.v8")]
#[repr(C)]
pub struct NotchDesign {
    /// Number of valid entries of `notches`.
    pub count: u32,
    /// Padding, zero.
    pub _reserved: u32,
    /// The notches; entries from `count` on are zero.
    pub notches: [NotchSpec; request_limits::MAX_NOTCHES as usize],
}

impl NotchDesign {
    /// A design of `notches`; refuses more than [`request_limits::MAX_NOTCHES`].
    pub fn new(notches: &[NotchSpec]) -> Result<Self, SizeLimitError> {
        let mut design = Self {
            count: count_of(notches.len()),
            ..Self::default()
        };
        design.check_sizes()?;
        design.notches[..notches.len()].copy_from_slice(notches);
        Ok(design)
    }

    /// The valid notches (at most the array, whatever `count` says).
    pub fn valid(&self) -> &[NotchSpec] {
        valid_prefix(&self.notches, self.count)
    }

    /// Checks `count` against [`request_limits::MAX_NOTCHES`].
    pub fn check_sizes(&self) -> Result<(), SizeLimitError> {
        SizeLimitError::check(
            "tracking_notches.count",
            self.count,
            request_limits::MAX_NOTCHES,
        )
    }
}

/// Request on `nanotrack/<instance>/mode` (request-response; rt-loop is the server).
///
/// Only the parts flagged in `changes` are applied; build it with the `with_*` methods.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.ModeRequest.v8")]
#[repr(C)]
pub struct ModeRequest {
    /// Chosen by the client, echoed in the response.
    pub request_id: u64,
    /// [`mode_changes`] bits.
    pub changes: u32,
    /// Target [`Mode`] as `u32`.
    pub mode: u32,
    /// 1 = peak filters on, 0 = off.
    pub peak_filters_on: u32,
    /// 1 = robot servo on, 0 = off.
    pub robot_servo_on: u32,
    /// Excitation to use from now on.
    pub excitation: ExcitationSettings,
    /// The peak filters of track-peaks from now on ([`mode_changes::PEAK_DESIGN`]).
    pub peak_design: PeakDesign,
    /// The PID of track-peaks' controller from now on ([`mode_changes::TRACKING_PID`]).
    pub tracking_pid: PidSpec,
    /// The notches of track-peaks' controller from now on
    /// ([`mode_changes::TRACKING_NOTCHES`]).
    pub tracking_notches: NotchDesign,
}

impl ModeRequest {
    /// An empty request (changes nothing).
    pub fn new(request_id: u64) -> Self {
        Self {
            request_id,
            ..Self::default()
        }
    }

    /// Requests a mode change.
    pub fn with_mode(mut self, mode: Mode) -> Self {
        self.changes |= mode_changes::MODE;
        self.mode = mode.into();
        self
    }

    /// Switches the peak filters.
    pub fn with_peak_filters(mut self, on: bool) -> Self {
        self.changes |= mode_changes::PEAK_FILTERS;
        self.peak_filters_on = on.into();
        self
    }

    /// Switches the robot servo.
    pub fn with_robot_servo(mut self, on: bool) -> Self {
        self.changes |= mode_changes::ROBOT_SERVO;
        self.robot_servo_on = on.into();
        self
    }

    /// Sets the excitation.
    pub fn with_excitation(mut self, excitation: ExcitationSettings) -> Self {
        self.changes |= mode_changes::EXCITATION;
        self.excitation = excitation;
        self
    }

    /// Replaces the peak filters of track-peaks (C_mp) with `design`.
    pub fn with_peak_design(mut self, design: PeakDesign) -> Self {
        self.changes |= mode_changes::PEAK_DESIGN;
        self.peak_design = design;
        self
    }

    /// Replaces the PID gains of track-peaks' controller with `pid`.
    pub fn with_tracking_pid(mut self, pid: PidSpec) -> Self {
        self.changes |= mode_changes::TRACKING_PID;
        self.tracking_pid = pid;
        self
    }

    /// Replaces the notches of track-peaks' controller with `notches`.
    pub fn with_tracking_notches(mut self, notches: NotchDesign) -> Self {
        self.changes |= mode_changes::TRACKING_NOTCHES;
        self.tracking_notches = notches;
        self
    }

    /// The requested notches of track-peaks, if requested.
    pub fn requested_tracking_notches(&self) -> Option<&NotchDesign> {
        (self.changes & mode_changes::TRACKING_NOTCHES != 0).then_some(&self.tracking_notches)
    }

    /// The requested PID gains of track-peaks, if requested.
    pub fn requested_tracking_pid(&self) -> Option<&PidSpec> {
        (self.changes & mode_changes::TRACKING_PID != 0).then_some(&self.tracking_pid)
    }

    /// The requested peak-filter design, if requested.
    pub fn requested_peak_design(&self) -> Option<&PeakDesign> {
        (self.changes & mode_changes::PEAK_DESIGN != 0).then_some(&self.peak_design)
    }

    /// The requested mode, if a mode change is requested.
    pub fn requested_mode(&self) -> Result<Option<Mode>, UnknownValue> {
        if self.changes & mode_changes::MODE == 0 {
            return Ok(None);
        }
        Mode::try_from(self.mode).map(Some)
    }

    /// Requested peak filter state, if requested.
    pub fn requested_peak_filters(&self) -> Option<bool> {
        (self.changes & mode_changes::PEAK_FILTERS != 0).then_some(self.peak_filters_on != 0)
    }

    /// Requested robot servo state, if requested.
    pub fn requested_robot_servo(&self) -> Option<bool> {
        (self.changes & mode_changes::ROBOT_SERVO != 0).then_some(self.robot_servo_on != 0)
    }

    /// Requested excitation, if requested.
    pub fn requested_excitation(&self) -> Option<&ExcitationSettings> {
        (self.changes & mode_changes::EXCITATION != 0).then_some(&self.excitation)
    }

    /// Checks the counts and sizes of the parts requested ([`request_limits`]).
    pub fn check_sizes(&self) -> Result<(), SizeLimitError> {
        if let Some(e) = self.requested_excitation() {
            e.check_sizes()?;
        }
        match self.requested_peak_design() {
            Some(d) => d.check_sizes(),
            None => Ok(()),
        }
    }
}

/// Response to a [`ModeRequest`].
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.ModeResponse.v8")]
#[repr(C)]
pub struct ModeResponse {
    /// [`ModeRequest::request_id`] echoed.
    pub request_id: u64,
    /// Sensor `seq` of the first cycle that ran with the change applied
    /// ([`ModeResponse::NOT_APPLIED`] if rejected).
    pub effective_seq: u64,
    /// 1 = accepted, 0 = rejected.
    pub accepted: u32,
    /// [`ReasonCode`] as `u32`.
    pub reason: u32,
    /// [`Mode`] after the request, as `u32`.
    pub mode: u32,
    /// Number of valid bytes in `message`.
    pub message_len: u32,
    /// UTF-8 text, `message_len` bytes valid, the rest zero.
    pub message: [u8; MESSAGE_LEN],
}

impl Default for ModeResponse {
    fn default() -> Self {
        Self {
            request_id: 0,
            effective_seq: Self::NOT_APPLIED,
            accepted: 0,
            reason: ReasonCode::Ok.into(),
            mode: Mode::Off.into(),
            message_len: 0,
            message: [0; MESSAGE_LEN],
        }
    }
}

impl ModeResponse {
    /// `effective_seq` of a request that was not applied.
    pub const NOT_APPLIED: u64 = u64::MAX;

    /// An accepted response.
    pub fn accepted(request_id: u64, effective_seq: u64, mode: Mode) -> Self {
        Self {
            request_id,
            effective_seq,
            accepted: 1,
            reason: ReasonCode::Ok.into(),
            mode: mode.into(),
            ..Self::default()
        }
    }

    /// A rejected response with a reason and message (truncated to [`MESSAGE_LEN`] bytes).
    pub fn rejected(request_id: u64, reason: ReasonCode, mode: Mode, message: &str) -> Self {
        let mut r = Self {
            request_id,
            accepted: 0,
            reason: reason.into(),
            mode: mode.into(),
            ..Self::default()
        };
        r.set_message(message);
        r
    }

    /// Whether the request was accepted.
    pub fn is_accepted(&self) -> bool {
        self.accepted != 0
    }

    /// Decodes the reason code.
    pub fn reason(&self) -> Result<ReasonCode, UnknownValue> {
        ReasonCode::try_from(self.reason)
    }

    /// Stores `text`, truncated at a character boundary to at most [`MESSAGE_LEN`] bytes.
    /// Returns `true` if it fitted entirely. Does not allocate.
    pub fn set_message(&mut self, text: &str) -> bool {
        let len = floor_char_boundary(text, MESSAGE_LEN);
        self.message = [0; MESSAGE_LEN];
        self.message[..len].copy_from_slice(&text.as_bytes()[..len]);
        self.message_len = len as u32;
        len == text.len()
    }

    /// The message. Invalid content from a peer (bad length or UTF-8) yields the longest valid
    /// prefix.
    pub fn message(&self) -> &str {
        let len = (self.message_len as usize).min(MESSAGE_LEN);
        let bytes = &self.message[..len];
        match core::str::from_utf8(bytes) {
            Ok(s) => s,
            // SAFETY-free fallback: the prefix up to the first invalid byte is valid UTF-8.
            Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or_default(),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Results service `nanotrack/<instance>/analysis` (request-response; the live analyzer serves)
// ---------------------------------------------------------------------------------------------

/// Largest segment length (`nperseg`) the results service accepts.
pub const ANALYSIS_MAX_NPERSEG: usize = 4096;

/// Capacity of the frequency arrays of an [`AnalysisResponse`]: the one-sided bins of
/// [`ANALYSIS_MAX_NPERSEG`], `4096 / 2 + 1 = 2049`.
pub const ANALYSIS_MAX_BINS: usize = ANALYSIS_MAX_NPERSEG / 2 + 1;

u32_enum! {
    /// What an [`AnalysisRequest`] asks for.
    AnalysisKind {
        /// rms of the signal over the window (time domain, mean removed); no arrays.
        Rms = 0,
        /// Welch PSD of the signal (arrays: `f_hz`, PSD, cumulative PSD).
        Psd = 1,
        /// Cumulative PSD `cumsum(psd)·Δf` (the same arrays as [`AnalysisKind::Psd`]).
        Cpsd = 2,
        /// H1 frequency response from the excitation to [`FrfOutput`] with coherence
        /// (arrays: `f_hz`, Re Ĥ, Im Ĥ, γ²).
        Frf = 3,
        /// Not an analysis: the flight recorder writes the window around now to its event
        /// directory (`message`: the file; `last_seq`: the sample it is centred on). No
        /// window, no arrays.
        Snapshot = 4,
    }
}

u32_enum! {
    /// How the window of an [`AnalysisRequest`] is given.
    AnalysisWindow {
        /// Sample numbers `[first_seq, last_seq]`, both included.
        SeqRange = 0,
        /// The last `last_seconds` seconds up to the newest sample held.
        LastSeconds = 1,
    }
}

u32_enum! {
    /// The telemetry signal of an rms / PSD request.
    AnalysisSignal {
        /// `measurement_um`: the sensor reading y (in analyze/track mode the tracking error).
        Measurement = 0,
        /// `e = excitation_um − measurement_um`.
        Error = 1,
        /// `excitation_um`.
        Excitation = 2,
        /// `command_a`.
        Command = 3,
    }
}

u32_enum! {
    /// The output of a frequency-response request (the input is always the excitation r).
    FrfOutput {
        /// `y / r`: the complementary sensitivity T.
        Measurement = 0,
        /// `e / r = (r − y) / r`: the sensitivity S.
        Error = 1,
    }
}

u32_enum! {
    /// Segment window of a spectral request (scipy's periodic windows).
    SpectralWindow {
        /// Hann.
        Hann = 0,
        /// Rectangular.
        Boxcar = 1,
        /// Hamming.
        Hamming = 2,
        /// Blackman.
        Blackman = 3,
        /// scipy's flat top.
        FlatTop = 4,
    }
}

u32_enum! {
    /// Outcome of an [`AnalysisRequest`].
    AnalysisStatus {
        /// Answered; `message` may still carry a note (e.g. lost samples in the window).
        Ok = 0,
        /// The analyzer does not hold (all of) the window; `message` says what it holds.
        WindowNotHeld = 1,
        /// A field is out of range or unknown (`message` names it).
        InvalidRequest = 2,
        /// The window is shorter than one segment.
        TooShort = 3,
        /// The analyzer has received no telemetry yet.
        NoData = 4,
        /// Anything else (`message` says what).
        Internal = 5,
        /// A frequency response was asked but the excitation is zero over the window.
        NoExcitation = 6,
    }
}

/// Request on `nanotrack/<instance>/analysis` (the live analyzer is the server).
///
/// Build it with [`AnalysisRequest::new`] and the `with_*` / window methods.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.AnalysisRequest.v8")]
#[repr(C)]
pub struct AnalysisRequest {
    /// Chosen by the client, echoed in the response.
    pub request_id: u64,
    /// [`AnalysisKind`] as `u32`.
    pub kind: u32,
    /// [`AnalysisWindow`] as `u32`.
    pub window: u32,
    /// First sample number of an [`AnalysisWindow::SeqRange`] window.
    pub first_seq: u64,
    /// Last sample number (included) of an [`AnalysisWindow::SeqRange`] window.
    pub last_seq: u64,
    /// Length of an [`AnalysisWindow::LastSeconds`] window, s.
    pub last_seconds: f64,
    /// Segment length, 2 ..= [`ANALYSIS_MAX_NPERSEG`]; 0 = the analyzer's default (the
    /// largest power of two ≤ 4096 that gives at least 8 segments).
    pub nperseg: u32,
    /// [`SpectralWindow`] as `u32`.
    pub spectral_window: u32,
    /// [`AnalysisSignal`] as `u32` (rms, PSD, cumulative PSD).
    pub signal: u32,
    /// [`FrfOutput`] as `u32` (frequency response).
    pub frf_output: u32,
}

impl AnalysisRequest {
    /// A request of `kind` over the last second of the measurement, default segment, Hann.
    pub fn new(request_id: u64, kind: AnalysisKind) -> Self {
        Self {
            request_id,
            kind: kind.into(),
            window: AnalysisWindow::LastSeconds.into(),
            first_seq: 0,
            last_seq: 0,
            last_seconds: 1.0,
            nperseg: 0,
            spectral_window: SpectralWindow::Hann.into(),
            signal: AnalysisSignal::Measurement.into(),
            frf_output: FrfOutput::Measurement.into(),
        }
    }

    /// Window: sample numbers `first_seq ..= last_seq`.
    pub fn with_seq_range(mut self, first_seq: u64, last_seq: u64) -> Self {
        self.window = AnalysisWindow::SeqRange.into();
        self.first_seq = first_seq;
        self.last_seq = last_seq;
        self
    }

    /// Window: the last `seconds` seconds.
    pub fn with_last_seconds(mut self, seconds: f64) -> Self {
        self.window = AnalysisWindow::LastSeconds.into();
        self.last_seconds = seconds;
        self
    }

    /// Segment length (0 = default).
    pub fn with_nperseg(mut self, nperseg: u32) -> Self {
        self.nperseg = nperseg;
        self
    }

    /// Segment window.
    pub fn with_spectral_window(mut self, window: SpectralWindow) -> Self {
        self.spectral_window = window.into();
        self
    }

    /// Signal of an rms / PSD request.
    pub fn with_signal(mut self, signal: AnalysisSignal) -> Self {
        self.signal = signal.into();
        self
    }

    /// Output of a frequency-response request.
    pub fn with_frf_output(mut self, output: FrfOutput) -> Self {
        self.frf_output = output.into();
        self
    }

    /// Decodes [`AnalysisRequest::kind`].
    pub fn kind(&self) -> Result<AnalysisKind, UnknownValue> {
        AnalysisKind::try_from(self.kind)
    }

    /// Decodes [`AnalysisRequest::window`].
    pub fn window(&self) -> Result<AnalysisWindow, UnknownValue> {
        AnalysisWindow::try_from(self.window)
    }

    /// Decodes [`AnalysisRequest::spectral_window`].
    pub fn spectral_window(&self) -> Result<SpectralWindow, UnknownValue> {
        SpectralWindow::try_from(self.spectral_window)
    }

    /// Decodes [`AnalysisRequest::signal`].
    pub fn signal(&self) -> Result<AnalysisSignal, UnknownValue> {
        AnalysisSignal::try_from(self.signal)
    }

    /// Decodes [`AnalysisRequest::frf_output`].
    pub fn frf_output(&self) -> Result<FrfOutput, UnknownValue> {
        FrfOutput::try_from(self.frf_output)
    }
}

impl Default for AnalysisRequest {
    fn default() -> Self {
        Self::new(0, AnalysisKind::Rms)
    }
}

/// Response to an [`AnalysisRequest`] (65 792 bytes).
///
/// The arrays hold `bins` valid values (at most [`ANALYSIS_MAX_BINS`]), the rest zero; their
/// meaning depends on the kind (use the accessors):
///
/// | kind | `f_hz` | `a` | `b` | `c` |
/// | --- | --- | --- | --- | --- |
/// | rms | – | – | – | – |
/// | psd, cpsd | bin frequency, Hz | PSD, unit²/Hz | cumulative PSD, unit² | – |
/// | frf | bin frequency, Hz | Re Ĥ | Im Ĥ | coherence γ² |
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("nanotrack.AnalysisResponse.v8")]
#[repr(C)]
pub struct AnalysisResponse {
    /// [`AnalysisRequest::request_id`] echoed.
    pub request_id: u64,
    /// [`AnalysisStatus`] as `u32`.
    pub status: u32,
    /// [`AnalysisKind`] as `u32`, echoed.
    pub kind: u32,
    /// First sample number of the window analysed.
    pub first_seq: u64,
    /// Last sample number (included) of the window analysed.
    pub last_seq: u64,
    /// Samples in the window (`last_seq − first_seq + 1`), received or not.
    pub samples: u64,
    /// Of those, samples the analyzer never received (held at the previous value for spectra).
    pub lost_samples: u64,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Bin spacing `fs / nperseg`, Hz (0 for rms).
    pub df_hz: f64,
    /// rms: of the signal in the time domain (mean removed) for rms; `√(Σ psd·Δf)` for psd and
    /// cpsd; of the output (time domain, mean removed) for frf. Unit of the signal (µm or A).
    pub rms: f64,
    /// Segment length used (0 for rms).
    pub nperseg: u32,
    /// Valid entries of each array.
    pub bins: u32,
    /// Segments averaged.
    pub segments: u32,
    /// [`SpectralWindow`] used, as `u32`.
    pub spectral_window: u32,
    /// [`AnalysisSignal`] analysed (rms, psd, cpsd), as `u32`.
    pub signal: u32,
    /// [`FrfOutput`] (frf), as `u32`.
    pub frf_output: u32,
    /// Number of valid bytes in `message`.
    pub message_len: u32,
    /// Explicit padding, always 0.
    pub _reserved: u32,
    /// UTF-8 text, `message_len` bytes valid, the rest zero.
    pub message: [u8; MESSAGE_LEN],
    /// Bin frequencies, Hz.
    pub f_hz: [f64; ANALYSIS_MAX_BINS],
    /// PSD (psd, cpsd) or Re Ĥ (frf).
    pub a: [f64; ANALYSIS_MAX_BINS],
    /// Cumulative PSD (psd, cpsd) or Im Ĥ (frf).
    pub b: [f64; ANALYSIS_MAX_BINS],
    /// Coherence γ² (frf).
    pub c: [f64; ANALYSIS_MAX_BINS],
}

impl Default for AnalysisResponse {
    fn default() -> Self {
        Self {
            request_id: 0,
            status: AnalysisStatus::Ok.into(),
            kind: AnalysisKind::Rms.into(),
            first_seq: 0,
            last_seq: 0,
            samples: 0,
            lost_samples: 0,
            fs_hz: 0.0,
            df_hz: 0.0,
            rms: 0.0,
            nperseg: 0,
            bins: 0,
            segments: 0,
            spectral_window: SpectralWindow::Hann.into(),
            signal: AnalysisSignal::Measurement.into(),
            frf_output: FrfOutput::Measurement.into(),
            message_len: 0,
            _reserved: 0,
            message: [0; MESSAGE_LEN],
            f_hz: [0.0; ANALYSIS_MAX_BINS],
            a: [0.0; ANALYSIS_MAX_BINS],
            b: [0.0; ANALYSIS_MAX_BINS],
            c: [0.0; ANALYSIS_MAX_BINS],
        }
    }
}

impl core::fmt::Debug for AnalysisResponse {
    /// The header fields and the number of bins (the arrays are left out).
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("AnalysisResponse")
            .field("request_id", &self.request_id)
            .field("status", &self.status())
            .field("kind", &self.kind())
            .field("first_seq", &self.first_seq)
            .field("last_seq", &self.last_seq)
            .field("samples", &self.samples)
            .field("lost_samples", &self.lost_samples)
            .field("fs_hz", &self.fs_hz)
            .field("df_hz", &self.df_hz)
            .field("rms", &self.rms)
            .field("nperseg", &self.nperseg)
            .field("bins", &self.bins)
            .field("segments", &self.segments)
            .field("message", &self.message())
            .finish_non_exhaustive()
    }
}

impl AnalysisResponse {
    /// A refusal of `request` with a status and a message (truncated to [`MESSAGE_LEN`]).
    pub fn refused(request: &AnalysisRequest, status: AnalysisStatus, message: &str) -> Self {
        let mut r = Self {
            request_id: request.request_id,
            status: status.into(),
            kind: request.kind,
            ..Self::default()
        };
        r.set_message(message);
        r
    }

    /// Decodes the status.
    pub fn status(&self) -> Result<AnalysisStatus, UnknownValue> {
        AnalysisStatus::try_from(self.status)
    }

    /// Whether the request was answered ([`AnalysisStatus::Ok`]).
    pub fn is_ok(&self) -> bool {
        self.status == u32::from(AnalysisStatus::Ok)
    }

    /// Decodes the kind.
    pub fn kind(&self) -> Result<AnalysisKind, UnknownValue> {
        AnalysisKind::try_from(self.kind)
    }

    fn valid_bins(&self) -> usize {
        (self.bins as usize).min(ANALYSIS_MAX_BINS)
    }

    /// The valid bin frequencies, Hz.
    pub fn frequencies(&self) -> &[f64] {
        &self.f_hz[..self.valid_bins()]
    }

    /// The PSD (psd, cpsd), unit²/Hz.
    pub fn psd(&self) -> &[f64] {
        &self.a[..self.valid_bins()]
    }

    /// The cumulative PSD (psd, cpsd), unit².
    pub fn cumulative_psd(&self) -> &[f64] {
        &self.b[..self.valid_bins()]
    }

    /// Re Ĥ (frf).
    pub fn frf_re(&self) -> &[f64] {
        &self.a[..self.valid_bins()]
    }

    /// Im Ĥ (frf).
    pub fn frf_im(&self) -> &[f64] {
        &self.b[..self.valid_bins()]
    }

    /// Coherence γ² (frf).
    pub fn coherence(&self) -> &[f64] {
        &self.c[..self.valid_bins()]
    }

    /// Stores `text`, truncated at a character boundary to at most [`MESSAGE_LEN`] bytes.
    /// Returns `true` if it fitted entirely.
    pub fn set_message(&mut self, text: &str) -> bool {
        let len = floor_char_boundary(text, MESSAGE_LEN);
        self.message = [0; MESSAGE_LEN];
        self.message[..len].copy_from_slice(&text.as_bytes()[..len]);
        self.message_len = len as u32;
        len == text.len()
    }

    /// The message (the longest valid UTF-8 prefix of what a peer wrote).
    pub fn message(&self) -> &str {
        let len = (self.message_len as usize).min(MESSAGE_LEN);
        let bytes = &self.message[..len];
        match core::str::from_utf8(bytes) {
            Ok(s) => s,
            Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or_default(),
        }
    }
}

fn floor_char_boundary(s: &str, max: usize) -> usize {
    if s.len() <= max {
        return s.len();
    }
    let mut i = max;
    while !s.is_char_boundary(i) {
        i -= 1;
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;

    fn type_name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: only reads the name.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn type_names_carry_the_contract_version() {
        let suffix = format!(".v{CONTRACT_VERSION}");
        for name in [
            type_name::<SensorSample>(),
            type_name::<ActuatorCommand>(),
            type_name::<TelemetrySample>(),
            type_name::<TelemetryBatch>(),
            type_name::<TimingStats>(),
            type_name::<RtLoopStatus>(),
            type_name::<IoStatus>(),
            type_name::<ExcitationSettings>(),
            type_name::<ExcitationLine>(),
            type_name::<LineTable>(),
            type_name::<PeakFilterSpec>(),
            type_name::<PeakDesign>(),
            type_name::<PidSpec>(),
            type_name::<ModeRequest>(),
            type_name::<ModeResponse>(),
            type_name::<LoopEvent>(),
            type_name::<TimingHistogramInterval>(),
        ] {
            assert!(name.starts_with("nanotrack."), "{name}");
            assert!(
                name.ends_with(&suffix),
                "type name {name} does not end in {suffix}: bump the type names together with CONTRACT_VERSION"
            );
        }
    }

    #[test]
    fn layouts_have_no_implicit_padding() {
        use core::mem::size_of;
        assert_eq!(size_of::<SensorSample>(), 7 * 8);
        assert_eq!(size_of::<ActuatorCommand>(), 5 * 8);
        assert_eq!(size_of::<TelemetrySample>(), 6 * 8);
        assert_eq!(size_of::<TelemetryBatch>(), 16 + 20 * 48);
        assert_eq!(size_of::<TimingStats>(), 32);
        assert_eq!(
            size_of::<RtLoopStatus>(),
            11 * 8 + 16 + 4 * 32 + 7 * 8 + 16 + 2 * 8 + size_of::<TrackingStatus>()
        );
        assert_eq!(size_of::<TrackingStatus>(), 8 + 3 * 8 * 8);
        assert_eq!(size_of::<LoopEvent>(), 8 + 8 + 5 * 8 + 8);
        assert_eq!(size_of::<IoStatus>(), 10 * 8 + 8 + 3 * 32 + 2 * 8 + 8);
        assert_eq!(size_of::<ExcitationLine>(), 24);
        assert_eq!(size_of::<LineTable>(), 8 + 256 * 24);
        assert_eq!(size_of::<ExcitationSettings>(), 40 + size_of::<LineTable>());
        assert_eq!(
            size_of::<ModeRequest>(),
            8 + 16
                + size_of::<ExcitationSettings>()
                + size_of::<PeakDesign>()
                + 32
                + size_of::<NotchDesign>()
        );
        assert_eq!(size_of::<NotchSpec>(), 24);
        assert_eq!(size_of::<NotchDesign>(), 8 + 4 * 24);
        assert_eq!(size_of::<PeakFilterSpec>(), 56);
        assert_eq!(size_of::<PeakDesign>(), 8 + 8 * 56);
        assert_eq!(size_of::<ModeResponse>(), 16 + 16 + MESSAGE_LEN);
        assert_eq!(
            size_of::<TimingHistogramInterval>(),
            7 * 8 + HISTOGRAM_NAME_LEN + 4 * 4 + HISTOGRAM_ENCODED_CAPACITY
        );
        assert_eq!(size_of::<TimingHistogramInterval>(), 8_296);
    }

    #[test]
    fn a_timing_histogram_carries_an_encoding_that_fits_and_flags_one_that_does_not() {
        let mut h = TimingHistogramInterval::default();
        h.set_name("sample_to_command").unwrap();
        assert_eq!(h.name(), "sample_to_command");
        let err = h.set_name(&"n".repeat(HISTOGRAM_NAME_LEN + 1)).unwrap_err();
        assert_eq!(err.field, "timing_histogram.name");
        assert_eq!((err.value, err.bound), (33, 32));
        assert_eq!(
            h.name(),
            "sample_to_command",
            "a refused name changes nothing"
        );

        let bytes: Vec<u8> = (0..700u32).map(|i| (i * 7 % 251) as u8).collect();
        assert!(h.set_encoding(&bytes));
        assert_eq!(h.encoding(), Some(&bytes[..]));
        assert_eq!((h.flags, h.too_large_total), (0, 0));

        // One byte beyond the capacity: not carried at all, said, counted.
        let big = vec![0x5a; HISTOGRAM_ENCODED_CAPACITY + 1];
        assert!(!h.set_encoding(&big));
        assert_eq!(h.encoding(), None);
        assert_eq!(h.flags, HISTOGRAM_TOO_LARGE);
        assert_eq!(h.encoded_len as usize, HISTOGRAM_ENCODED_CAPACITY + 1);
        assert!(h.encoded.iter().all(|&b| b == 0), "nothing of it is kept");
        assert_eq!(h.too_large_total, 1);
        // The next that fits clears the flag; the count stays.
        assert!(h.set_encoding(&bytes[..HISTOGRAM_ENCODED_CAPACITY.min(bytes.len())]));
        assert_eq!((h.flags, h.too_large_total), (0, 1));
        let exact = vec![1u8; HISTOGRAM_ENCODED_CAPACITY];
        assert!(h.set_encoding(&exact));
        assert_eq!(
            h.encoding().map(<[u8]>::len),
            Some(HISTOGRAM_ENCODED_CAPACITY)
        );
        // A peer's length beyond the array never reads past it.
        h.encoded_len = u32::MAX;
        assert_eq!(h.encoding(), None);
    }

    #[test]
    fn enums_round_trip_through_u32() {
        for m in Mode::ALL {
            assert_eq!(Mode::try_from(u32::from(m)), Ok(m));
        }
        for &k in ExcitationKind::ALL {
            assert_eq!(ExcitationKind::try_from(u32::from(k)), Ok(k));
        }
        for &z in PeakZerosKind::ALL {
            assert_eq!(PeakZerosKind::try_from(u32::from(z)), Ok(z));
        }
        for &r in ReasonCode::ALL {
            assert_eq!(ReasonCode::try_from(u32::from(r)), Ok(r));
        }
        for c in TripReason::ALL {
            assert_eq!(TripReason::try_from(u32::from(c)), Ok(c));
        }
        for &k in EventKind::ALL {
            assert_eq!(EventKind::try_from(u32::from(k)), Ok(k));
        }
        assert!(TripReason::try_from(0).is_err(), "0 means no trip");
        let e = Mode::try_from(99).unwrap_err();
        assert_eq!(e.to_string(), "unknown Mode value 99");
    }

    #[test]
    fn message_helpers_truncate_on_char_boundary() {
        let mut r = ModeResponse::default();
        assert!(r.set_message("servo is off"));
        assert_eq!(r.message(), "servo is off");
        let long = "é".repeat(100); // 200 bytes
        assert!(!r.set_message(&long));
        assert_eq!(r.message().len(), MESSAGE_LEN);
        assert!(r.message().chars().all(|c| c == 'é'));
        r.message_len = 500;
        assert_eq!(r.message().len(), MESSAGE_LEN);
        r.message[0] = 0xff;
        assert_eq!(r.message(), "");
    }

    #[test]
    fn a_line_table_keeps_its_lines_and_refuses_what_is_beyond_its_bounds() {
        let lines: Vec<ExcitationLine> = (1..=3)
            .map(|bin| ExcitationLine {
                bin,
                amplitude_um: 0.01 * f64::from(bin),
                phase_rad: 0.5,
                ..ExcitationLine::default()
            })
            .collect();
        let table = LineTable::new(20_000, &lines).unwrap();
        assert_eq!(table.valid(), &lines[..]);
        assert!(
            table.lines[3..]
                .iter()
                .all(|l| *l == ExcitationLine::default())
        );
        let e = ExcitationSettings::from_table(table);
        assert_eq!(e.kind(), Ok(ExcitationKind::Lines));
        assert_eq!(e.check_sizes(), Ok(()));
        let too_many = vec![ExcitationLine::default(); 257];
        let err = LineTable::new(20_000, &too_many).unwrap_err();
        assert_eq!(err.field, "excitation.line_table.count");
        assert_eq!((err.value, err.bound), (257, 256));
        let err = LineTable::new(request_limits::MAX_TABLE_PERIOD + 1, &lines).unwrap_err();
        assert_eq!(err.field, "excitation.line_table.period");
        // A count beyond the array (a peer's bad bytes) is refused, and `valid` stays in it.
        let mut bad = table;
        bad.count = u32::MAX;
        assert!(ExcitationSettings::from_table(bad).check_sizes().is_err());
        assert_eq!(bad.valid().len(), 256);
    }

    #[test]
    fn mode_request_builder() {
        let r = ModeRequest::new(7)
            .with_mode(Mode::Identify)
            .with_peak_filters(false)
            .with_excitation(ExcitationSettings::new(
                ExcitationKind::Chirp,
                0.5,
                (10.0, 2000.0),
                42,
            ));
        assert_eq!(r.requested_mode(), Ok(Some(Mode::Identify)));
        assert_eq!(r.requested_peak_filters(), Some(false));
        assert_eq!(r.requested_robot_servo(), None);
        assert_eq!(
            r.requested_excitation().unwrap().kind(),
            Ok(ExcitationKind::Chirp)
        );
    }

    #[test]
    fn telemetry_batch_push() {
        let mut b = TelemetryBatch::default();
        for i in 0..TELEMETRY_BATCH_LEN as u64 {
            assert!(b.push(TelemetrySample {
                seq: 100 + i,
                ..Default::default()
            }));
        }
        assert!(b.is_full());
        assert!(!b.push(TelemetrySample::default()));
        assert_eq!(b.first_seq, 100);
        assert_eq!(b.valid().len(), TELEMETRY_BATCH_LEN);
    }
}

#[cfg(test)]
mod analysis_tests {
    use super::*;

    fn type_name<T: ZeroCopySend>() -> &'static str {
        // SAFETY: only reads the name.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    #[test]
    fn analysis_type_names_carry_the_contract_version() {
        let suffix = format!(".v{CONTRACT_VERSION}");
        for name in [
            type_name::<AnalysisRequest>(),
            type_name::<AnalysisResponse>(),
        ] {
            assert!(
                name.starts_with("nanotrack.") && name.ends_with(&suffix),
                "{name}"
            );
        }
    }

    #[test]
    fn analysis_layouts_have_no_implicit_padding() {
        use core::mem::size_of;
        assert_eq!(ANALYSIS_MAX_BINS, 2049);
        assert_eq!(size_of::<AnalysisRequest>(), 8 + 8 + 16 + 8 + 16);
        assert_eq!(
            size_of::<AnalysisResponse>(),
            8 + 8 + 4 * 8 + 3 * 8 + 8 * 4 + MESSAGE_LEN + 4 * ANALYSIS_MAX_BINS * 8
        );
        assert_eq!(size_of::<AnalysisResponse>(), 65_792);
    }

    #[test]
    fn analysis_enums_round_trip_and_refusal_carries_the_message() {
        for &k in AnalysisKind::ALL {
            assert_eq!(AnalysisKind::try_from(u32::from(k)), Ok(k));
        }
        for &s in AnalysisStatus::ALL {
            assert_eq!(AnalysisStatus::try_from(u32::from(s)), Ok(s));
        }
        let req = AnalysisRequest::new(9, AnalysisKind::Psd).with_seq_range(10, 20);
        assert_eq!(req.window(), Ok(AnalysisWindow::SeqRange));
        let r = AnalysisResponse::refused(&req, AnalysisStatus::WindowNotHeld, "not held");
        assert_eq!(r.request_id, 9);
        assert_eq!(r.status(), Ok(AnalysisStatus::WindowNotHeld));
        assert_eq!(r.kind(), Ok(AnalysisKind::Psd));
        assert_eq!(r.message(), "not held");
        assert!(!r.is_ok());
        assert!(r.psd().is_empty());
    }
}
