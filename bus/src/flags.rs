//! The flag words of the contract as typed bit sets.
//!
//! Each is a `#[repr(transparent)]` `u32` in shared memory (the layout and
//! bit values of contract v3 are unchanged in v4 and v5). Every bit pattern is a valid
//! value: a peer of another build may set bits this one does not know, and
//! they are kept as they are (`from_bits_retain`), never a reason to panic.
//! A sensor flag cannot be tested against a command flag: the compiler
//! refuses it, where two `u32` constants of different modules would not.

use iceoryx2::prelude::ZeroCopySend;

bitflags::bitflags! {
    /// What the I/O side says about a [`crate::SensorSample`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
    #[repr(transparent)]
    pub struct SensorFlags: u32 {
        /// The distance is outside the sensor's measuring range; `distance_um` is clamped.
        const OUT_OF_RANGE = 1 << 0;
        /// The I/O stage is in safe state: the actuator current is forced to 0 A.
        const SAFE_STATE = 1 << 1;
        /// The robot servo is on.
        const SERVO_ON = 1 << 2;
        /// The sensor reported a fault; `distance_um` is not valid.
        const SENSOR_FAULT = 1 << 3;
        /// The sample comes from a model of the plant (the simulator, a replay), not
        /// from hardware.
        const SIMULATED = 1 << 4;
        /// The previous command arrived too late and was not applied.
        const COMMAND_LATE = 1 << 5;
        /// The I/O process runs in lockstep (a simulation as fast as it can go,
        /// waiting for each command): there is no sample clock, so the
        /// controller applies no sensor timeout and counts no deadline misses.
        /// A hardware driver never sets it.
        const LOCKSTEP = 1 << 6;
    }
}

bitflags::bitflags! {
    /// What the controller says about an [`crate::ActuatorCommand`].
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
    #[repr(transparent)]
    pub struct CommandFlags: u32 {
        /// Safe state requested: the I/O stage must apply 0 A whatever `current_a` says.
        const SAFE_STATE = 1 << 0;
        /// The controller output was saturated to the current limit.
        const SATURATED = 1 << 1;
        /// The robot servo shall be on.
        const SERVO_ON = 1 << 2;
        /// An excitation is added to the controller's reference (`excitation_um` of the
        /// telemetry), so `current_a` carries the loop's response to it.
        const EXCITATION_ACTIVE = 1 << 3;
        /// The controller runs with its peak filters (eq. 11): mode `track-peaks` (C_mp).
        const PEAK_FILTERS_ON = 1 << 4;
        /// The controller missed its deadline for this sample (command is late).
        const DEADLINE_MISSED = 1 << 5;
        /// Telemetry only: no command was published for this sample, because a newer
        /// sample was already queued when the controller ran over it (it caught up after
        /// a stall; see rt-loop's task). Always together with `DEADLINE_MISSED`.
        const CAUGHT_UP = 1 << 6;
    }
}

bitflags::bitflags! {
    /// What a stall was, in [`crate::LoopEvent::detail`] of an
    /// [`crate::EventKind::Stall`] event.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
    #[repr(transparent)]
    pub struct StallFlags: u32 {
        /// The I/O side drove 0 A during the stall (its command timeout, or the
        /// controller's sensor-timeout safe state): samples flagged `SAFE_STATE`
        /// while the loop ran.
        const IO_ZERO_CURRENT = 1 << 0;
        /// The I/O side held an earlier command (samples flagged `COMMAND_LATE`).
        const IO_HELD = 1 << 1;
        /// The sample clock itself stopped: a gap between sample times of two or more
        /// periods (the I/O process was descheduled).
        const CLOCK_GAP = 1 << 2;
        /// Samples were lost (a gap in `seq`).
        const SAMPLES_LOST = 1 << 3;
    }
}

/// The flag word of a [`crate::TelemetrySample`]: the sample's [`SensorFlags`]
/// (low 16 bits) and the answering command's [`CommandFlags`] (high 16 bits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[repr(transparent)]
pub struct TelemetryFlags(u32);

impl TelemetryFlags {
    /// Shift of the command's flags inside the word.
    pub const COMMAND_SHIFT: u32 = 16;

    /// The sample's and its command's flags in one word.
    ///
    /// ```
    /// use bus::{CommandFlags, SensorFlags, TelemetryFlags};
    /// let t = TelemetryFlags::combine(SensorFlags::SERVO_ON, CommandFlags::SATURATED);
    /// assert_eq!(t.sensor(), SensorFlags::SERVO_ON);
    /// assert_eq!(t.command(), CommandFlags::SATURATED);
    /// assert_eq!(t.bits(), (1 << 2) | (1 << 17));
    /// ```
    pub const fn combine(sensor: SensorFlags, command: CommandFlags) -> Self {
        Self((sensor.bits() & 0xffff) | (command.bits() << Self::COMMAND_SHIFT))
    }

    /// The word as it travels (and as recordings store it).
    pub const fn bits(self) -> u32 {
        self.0
    }

    /// A word as read from a recording or a peer: every bit kept.
    pub const fn from_bits_retain(bits: u32) -> Self {
        Self(bits)
    }

    /// The sample's flags.
    pub const fn sensor(self) -> SensorFlags {
        SensorFlags::from_bits_retain(self.0 & 0xffff)
    }

    /// The command's flags.
    pub const fn command(self) -> CommandFlags {
        CommandFlags::from_bits_retain(self.0 >> Self::COMMAND_SHIFT)
    }
}

// SAFETY: each type is a `#[repr(transparent)]` wrapper of a `u32` (which is
// `ZeroCopySend`), holds no pointer, and every bit pattern is a valid value.
unsafe impl ZeroCopySend for SensorFlags {}
// SAFETY: as above.
unsafe impl ZeroCopySend for CommandFlags {}
// SAFETY: as above.
unsafe impl ZeroCopySend for StallFlags {}
// SAFETY: as above.
unsafe impl ZeroCopySend for TelemetryFlags {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bits_are_those_of_contract_v3() {
        assert_eq!(SensorFlags::all().bits(), 0x7f);
        assert_eq!(CommandFlags::all().bits(), 0x7f);
        assert_eq!(StallFlags::all().bits(), 0xf);
        assert_eq!(SensorFlags::LOCKSTEP.bits(), 1 << 6);
        assert_eq!(CommandFlags::PEAK_FILTERS_ON.bits(), 1 << 4);
        assert_eq!(core::mem::size_of::<TelemetryFlags>(), 4);
        assert_eq!(core::mem::size_of::<SensorFlags>(), 4);
    }

    #[test]
    fn unknown_bits_of_a_peer_are_kept() {
        let f = SensorFlags::from_bits_retain(u32::MAX);
        assert!(f.contains(SensorFlags::SAFE_STATE));
        assert_eq!(f.bits(), u32::MAX);
        let t = TelemetryFlags::from_bits_retain(u32::MAX);
        assert_eq!(t.sensor().bits(), 0xffff);
        assert_eq!(t.command().bits(), 0xffff);
    }
}
