//! # nanotrack `modes`: the loop's operating modes and trip causes
//!
//! One definition of what the loop can be doing ([`Mode`]) and why it went to the safe
//! state by itself ([`TripReason`]): their wire values (`u32` in the shared-memory
//! payloads), the names users type and read, and a one-line description. `control` runs
//! the modes, `bus` carries them, the supervisor and the analyzer name them; all take them
//! from here, so a name or a value exists once.
//!
//! ```
//! use modes::{Mode, TripReason};
//! assert_eq!(Mode::parse("track-peaks"), Some(Mode::TrackPeaks));
//! assert_eq!(Mode::try_from(3), Ok(Mode::Track));
//! assert_eq!(Mode::TrackPeaks.as_str(), "track-peaks");
//! assert_eq!(TripReason::try_from(4).map(TripReason::as_str), Ok("sensor-gap"));
//! assert!(Mode::try_from(9).is_err());
//! ```

#![forbid(unsafe_code)]

use serde::{Deserialize, Serialize};

/// A `u32` from shared memory that is no value of the enumeration it was decoded into.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("unknown {} value {}", .field, .value)]
pub struct UnknownValue {
    /// Which enumeration was decoded.
    pub field: &'static str,
    /// The value found.
    pub value: u32,
}

/// Operating modes of the loop (Sec. III-B, III-C, IV of the paper).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[repr(u32)]
pub enum Mode {
    /// 0 A, controller idle (also the safe state after a trip).
    Off = 0,
    /// C_60 with an excitation: closed-loop identification (Sec. III-B).
    Identify = 1,
    /// C_30: vibration analysis (Sec. III-C).
    Analyze = 2,
    /// C_m: tracking (Sec. IV-A).
    Track = 3,
    /// C_mp: tracking with peak filters (Sec. IV-D).
    TrackPeaks = 4,
}

impl Mode {
    /// Every mode, in wire order.
    pub const ALL: [Mode; 5] = [
        Mode::Off,
        Mode::Identify,
        Mode::Analyze,
        Mode::Track,
        Mode::TrackPeaks,
    ];

    /// The wire value.
    pub const fn as_u32(self) -> u32 {
        self as u32
    }

    /// From the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.get(v as usize).copied()
    }

    /// The name users type and read (`off`, `identify`, `analyze`, `track`, `track-peaks`).
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::Identify => "identify",
            Self::Analyze => "analyze",
            Self::Track => "track",
            Self::TrackPeaks => "track-peaks",
        }
    }

    /// The name of a wire value: the mode's name, or `mode N` for a value that is none.
    pub fn name_of(value: u32) -> String {
        Self::from_u32(value).map_or_else(|| format!("mode {value}"), |m| m.as_str().to_owned())
    }

    /// Parses a user's mode name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.as_str() == name)
    }

    /// What runs in the mode, for reports.
    pub const fn describe(self) -> &'static str {
        match self {
            Self::Off => "0 A, the controller idle",
            Self::Identify => "C_60 with an excitation: closed-loop identification",
            Self::Analyze => "C_30: vibration analysis",
            Self::Track => "C_m: tracking",
            Self::TrackPeaks => "C_mp: tracking with peak filters",
        }
    }

    /// The mode runs a controller (every mode but `off`).
    pub const fn runs_a_controller(self) -> bool {
        !matches!(self, Self::Off)
    }
}

impl From<Mode> for u32 {
    fn from(m: Mode) -> u32 {
        m.as_u32()
    }
}

impl TryFrom<u32> for Mode {
    type Error = UnknownValue;
    fn try_from(value: u32) -> Result<Self, UnknownValue> {
        Self::from_u32(value).ok_or(UnknownValue {
            field: "Mode",
            value,
        })
    }
}

impl core::fmt::Display for Mode {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why the loop went to the safe state (mode `off`, 0 A) by itself. 0 on the wire means
/// "no trip".
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[repr(u32)]
pub enum TripReason {
    /// The sensor reported out of range, or a reading beyond ±range/2.
    OutOfRange = 1,
    /// A reading that is not a finite number.
    InvalidSample = 2,
    /// No sensor sample for longer than the sensor-loss trip time.
    SensorLost = 3,
    /// Samples missing from the sensor stream (a stall longer than the sensor queue): the
    /// difference equations cannot run over samples they never saw, and resuming would put
    /// the peak filters' resonators out of phase with the disturbance.
    SensorGap = 4,
    /// The I/O process flagged the reading as a sensor fault.
    SensorFault = 5,
}

impl TripReason {
    /// Every reason, in wire order.
    pub const ALL: [TripReason; 5] = [
        TripReason::OutOfRange,
        TripReason::InvalidSample,
        TripReason::SensorLost,
        TripReason::SensorGap,
        TripReason::SensorFault,
    ];

    /// The wire value.
    pub const fn as_u32(self) -> u32 {
        self as u32
    }

    /// From the wire value.
    pub fn from_u32(v: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.as_u32() == v)
    }

    /// A short name (`out-of-range`, `sensor-gap`, ...).
    pub const fn as_str(self) -> &'static str {
        match self {
            Self::OutOfRange => "out-of-range",
            Self::InvalidSample => "invalid-sample",
            Self::SensorLost => "sensor-lost",
            Self::SensorGap => "sensor-gap",
            Self::SensorFault => "sensor-fault",
        }
    }

    /// What an operator reads.
    pub const fn describe(self) -> &'static str {
        match self {
            Self::OutOfRange => "sensor out of range",
            Self::InvalidSample => "invalid sensor reading",
            Self::SensorLost => "sensor lost for longer than the trip time",
            Self::SensorGap => {
                "samples missing from the sensor stream (a stall longer than the sensor queue)"
            }
            Self::SensorFault => "sensor fault reported by the I/O process",
        }
    }
}

impl From<TripReason> for u32 {
    fn from(r: TripReason) -> u32 {
        r.as_u32()
    }
}

impl TryFrom<u32> for TripReason {
    type Error = UnknownValue;
    fn try_from(value: u32) -> Result<Self, UnknownValue> {
        Self::from_u32(value).ok_or(UnknownValue {
            field: "TripReason",
            value,
        })
    }
}

impl core::fmt::Display for TripReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.describe())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_wire_values_round_trip() {
        for m in Mode::ALL {
            assert_eq!(Mode::parse(m.as_str()), Some(m));
            assert_eq!(Mode::try_from(m.as_u32()), Ok(m));
        }
        for r in TripReason::ALL {
            assert_eq!(TripReason::try_from(r.as_u32()), Ok(r));
        }
        assert_eq!(Mode::parse("tracking"), None);
        assert_eq!(
            Mode::try_from(9).unwrap_err().to_string(),
            "unknown Mode value 9"
        );
        assert!(TripReason::try_from(0).is_err(), "0 means no trip");
    }
}
