//! Byte encoding of the two payloads for the Unix-socket loop.
//!
//! A socket carries bytes, so the payloads are written field by field in
//! native byte order (both ends are on one host), in their `#[repr(C)]` field
//! order; encoding costs a few ns, far below a socket hop.

use bus::{ActuatorCommand, CommandFlags, SensorFlags, SensorSample};

/// Encoded size of a [`SensorSample`] (six 8-byte fields, two 4-byte fields).
pub const SAMPLE_BYTES: usize = 56;
/// Encoded size of an [`ActuatorCommand`] (four 8-byte fields, two 4-byte fields).
pub const COMMAND_BYTES: usize = 40;

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_ne_bytes(a)
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_ne_bytes(a)
}

/// Encodes a sample.
pub fn encode_sample(s: &SensorSample) -> [u8; SAMPLE_BYTES] {
    let mut b = [0u8; SAMPLE_BYTES];
    b[0..8].copy_from_slice(&s.seq.to_ne_bytes());
    b[8..16].copy_from_slice(&s.sample_time_ns.to_ne_bytes());
    b[16..24].copy_from_slice(&s.published_ns.to_ne_bytes());
    b[24..32].copy_from_slice(&s.distance_um.to_ne_bytes());
    b[32..40].copy_from_slice(&s.applied_current_a.to_ne_bytes());
    b[40..48].copy_from_slice(&s.applied_command_seq.to_ne_bytes());
    b[48..52].copy_from_slice(&s.flags.bits().to_ne_bytes());
    b[52..56].copy_from_slice(&s._reserved.to_ne_bytes());
    b
}

/// Decodes a sample (`b` must hold [`SAMPLE_BYTES`]).
pub fn decode_sample(b: &[u8]) -> SensorSample {
    SensorSample {
        seq: u64_at(b, 0),
        sample_time_ns: u64_at(b, 8),
        published_ns: u64_at(b, 16),
        distance_um: f64::from_bits(u64_at(b, 24)),
        applied_current_a: f64::from_bits(u64_at(b, 32)),
        applied_command_seq: u64_at(b, 40),
        flags: SensorFlags::from_bits_retain(u32_at(b, 48)),
        _reserved: u32_at(b, 52),
    }
}

/// Encodes a command.
pub fn encode_command(c: &ActuatorCommand) -> [u8; COMMAND_BYTES] {
    let mut b = [0u8; COMMAND_BYTES];
    b[0..8].copy_from_slice(&c.answers_seq.to_ne_bytes());
    b[8..16].copy_from_slice(&c.sample_time_ns.to_ne_bytes());
    b[16..24].copy_from_slice(&c.published_ns.to_ne_bytes());
    b[24..32].copy_from_slice(&c.current_a.to_ne_bytes());
    b[32..36].copy_from_slice(&c.flags.bits().to_ne_bytes());
    b[36..40].copy_from_slice(&c.mode.to_ne_bytes());
    b
}

/// Decodes a command (`b` must hold [`COMMAND_BYTES`]).
pub fn decode_command(b: &[u8]) -> ActuatorCommand {
    ActuatorCommand {
        answers_seq: u64_at(b, 0),
        sample_time_ns: u64_at(b, 8),
        published_ns: u64_at(b, 16),
        current_a: f64::from_bits(u64_at(b, 24)),
        flags: CommandFlags::from_bits_retain(u32_at(b, 32)),
        mode: u32_at(b, 36),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_match_the_payloads() {
        assert_eq!(SAMPLE_BYTES, core::mem::size_of::<SensorSample>());
        assert_eq!(COMMAND_BYTES, core::mem::size_of::<ActuatorCommand>());
    }

    #[test]
    fn round_trips_every_field() {
        let s = SensorSample {
            seq: 7,
            sample_time_ns: 11,
            published_ns: 13,
            distance_um: -1.25,
            applied_current_a: 0.5,
            applied_command_seq: 6,
            flags: SensorFlags::from_bits_retain(0x30),
            _reserved: 0,
        };
        assert_eq!(decode_sample(&encode_sample(&s)), s);
        let c = ActuatorCommand {
            answers_seq: 7,
            sample_time_ns: 11,
            published_ns: 17,
            current_a: -0.75,
            flags: CommandFlags::from_bits_retain(4),
            mode: 3,
        };
        assert_eq!(decode_command(&encode_command(&c)), c);
    }
}
