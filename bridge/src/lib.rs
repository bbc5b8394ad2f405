//! nanotrack-bridge: a running set seen from off the host (issue 18). The bridge
//! subscribes to the set over iceoryx2 as the analyzer does and publishes, read-only,
//! under `nanotrack/<instance>/` on Zenoh:
//!
//! - `status`: the supervisor's status JSON (1-10 Hz) with the bridge's own counters;
//! - `events`: each loop event as it comes (mode changes, trips, stalls, peak-filter
//!   swaps: the JSON of `recfile::mcap::EVENT_JSON_SCHEMA`) and each burst of deadline
//!   misses seen between two rt-loop heartbeats;
//! - `telemetry`: blocks of decimated samples (sample number, time, error, current, mode,
//!   flags) in the flat little-endian layout of [`TelemetryBlock`];
//! - `timing`: per heartbeat interval, rt-loop's percentiles and counters and the I/O
//!   process's.
//!
//! This file is the part without ports: the decimator and the block layout, the burst
//! detector, the key names, the Zenoh configuration ([`zenoh_config`], [`session_config`])
//! and the publishers' declaration ([`publisher`]), each tested (`tests/acl.rs` opens a
//! session with the very configuration the binary uses and shows what its access control
//! refuses); [`queue`] is the bounded queue between the intake and the publisher thread,
//! where a slow network's loss happens and is counted. `main.rs` is the thin shell that
//! connects both sides. Nothing here runs in or beside rt-loop's RT thread: the bridge is
//! its own process, and a slow or lost network costs it messages (dropped at its queue,
//! counted per key and published in `status`), never the loop, which it cannot reach (it
//! holds no mode client and declares no Zenoh subscriber or queryable).

pub mod queue;

pub use queue::{Capacity, OutQueue, Stream, StreamCounts, publish_all};

use bus::{RtLoopStatus, TelemetrySample};
use serde_json::{Value, json};

/// The default Zenoh endpoint the bridge listens on: loopback only.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// The telemetry block's first four bytes.
pub const BLOCK_MAGIC: [u8; 4] = *b"NTZT";
/// The block layout's version (a reader refuses another).
pub const BLOCK_VERSION: u16 = 1;
/// Bytes before the first record.
pub const BLOCK_HEADER_LEN: usize = 40;
/// Bytes per record.
pub const BLOCK_RECORD_LEN: usize = 40;

/// The keys of one instance: `nanotrack/<instance>/{status,events,telemetry,timing}`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    /// The supervisor's status JSON.
    pub status: String,
    /// Loop events and miss bursts (JSON).
    pub events: String,
    /// Decimated telemetry blocks ([`TelemetryBlock`]).
    pub telemetry: String,
    /// Timing per heartbeat interval (JSON).
    pub timing: String,
    /// `nanotrack/<instance>/**`: what the access control lets out.
    pub all: String,
}

impl Keys {
    /// The keys of `instance` (a valid bus instance name: no `/`, `*`, `$`, `?`, `#`).
    pub fn of(instance: &str) -> Self {
        let base = format!("nanotrack/{instance}");
        Self {
            status: format!("{base}/status"),
            events: format!("{base}/events"),
            telemetry: format!("{base}/telemetry"),
            timing: format!("{base}/timing"),
            all: format!("{base}/**"),
        }
    }
}

/// What the bridge is told (validated by [`BridgeSettings::validate`]).
#[derive(Clone, Debug, PartialEq)]
pub struct BridgeSettings {
    /// The loop's sample rate (Hz), from the set's settings.
    pub sample_rate_hz: f64,
    /// The decimated rate (Hz): every `sample_rate_hz / decimation_hz`-th sample is sent.
    pub decimation_hz: f64,
    /// Decimated samples per block.
    pub block_samples: usize,
    /// How often the status is published (Hz, 1-10).
    pub status_hz: f64,
    /// Deadline misses between two heartbeats that make a burst event.
    pub miss_burst: u64,
    /// Seconds of each key's messages the bridge's queue holds ([`BridgeSettings::queue_capacity`]).
    pub queue_seconds: f64,
}

/// rt-loop's heartbeats per second, one `timing` message each: about 10 in real time.
/// Only sizes the `timing` queue.
pub const HEARTBEAT_HZ: f64 = 10.0;

impl BridgeSettings {
    /// The decimation factor, or what is wrong (naming the option).
    pub fn validate(&self) -> Result<u64, String> {
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(format!(
                "sample rate {} Hz: must be positive",
                self.sample_rate_hz
            ));
        }
        if !(self.decimation_hz.is_finite()
            && self.decimation_hz > 0.0
            && self.decimation_hz <= self.sample_rate_hz)
        {
            return Err(format!(
                "--decimation-hz {}: must be in (0, {}] (the sample rate)",
                self.decimation_hz, self.sample_rate_hz
            ));
        }
        let factor = self.sample_rate_hz / self.decimation_hz;
        if (factor - factor.round()).abs() > 1e-9 * factor {
            return Err(format!(
                "--decimation-hz {}: the sample rate {} Hz is not a whole multiple of it",
                self.decimation_hz, self.sample_rate_hz
            ));
        }
        if !(1..=10_000).contains(&self.block_samples) {
            return Err(format!(
                "--block-samples {}: must be 1 to 10000",
                self.block_samples
            ));
        }
        if !(self.status_hz.is_finite() && (1.0..=10.0).contains(&self.status_hz)) {
            return Err(format!("--status-hz {}: must be 1 to 10", self.status_hz));
        }
        if self.miss_burst == 0 {
            return Err("--miss-burst 0: must be at least 1".into());
        }
        if !(self.queue_seconds.is_finite() && (0.1..=60.0).contains(&self.queue_seconds)) {
            return Err(format!(
                "--queue-seconds {}: must be 0.1 to 60",
                self.queue_seconds
            ));
        }
        Ok(factor.round() as u64)
    }

    /// The bridge's queue: `queue_seconds` of each key's messages at its rate (telemetry
    /// `decimation_hz / block_samples` blocks, `status_hz` statuses and [`HEARTBEAT_HZ`]
    /// timing messages per second), and never less than one poll can bring from the bus
    /// ([`BridgeSettings::one_poll`]): a drop at the queue then always means that the
    /// network had not taken the messages before it, never that a poll was large.
    pub fn queue_capacity(&self) -> Capacity {
        Capacity::for_seconds(
            self.queue_seconds,
            self.decimation_hz / self.block_samples as f64,
            self.status_hz,
            HEARTBEAT_HZ,
        )
        .at_least(self.one_poll())
    }

    /// The most messages one poll of the bus can bring, each stream's subscriber queue
    /// full (`bus::ports`): events, the event queue's 1024 and a miss burst per
    /// heartbeat (at the bridge's start the history of 64 comes at once, and a stalling
    /// loop sends hundreds); timing, one per heartbeat of the status queue's 4; telemetry,
    /// the blocks of the telemetry queue's 1000 batches (1 s in real time) and one that a
    /// gap ended; status, the one a poll makes.
    pub fn one_poll(&self) -> Capacity {
        let heartbeats = bus::ports::QOS_STATUS.buffer;
        let samples = bus::ports::QOS_TELEMETRY.buffer * bus::TELEMETRY_BATCH_LEN;
        let factor = (self.sample_rate_hz / self.decimation_hz).round().max(1.0) as usize;
        Capacity {
            status: 1,
            events: bus::ports::QOS_EVENTS.buffer + heartbeats,
            telemetry: (samples / factor).div_ceil(self.block_samples.max(1)) + 1,
            timing: heartbeats,
        }
    }
}

/// One decimated sample as a block carries it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockRecord {
    /// Sample number.
    pub seq: u64,
    /// Sample time, `CLOCK_MONOTONIC` ns.
    pub time_ns: u64,
    /// The tracking error e = r − y (µm): the reference r (the telemetry's
    /// `excitation_um`, 0 when no excitation runs) minus the measured distance y, as the
    /// controller computes it and as the MCAP recording's `error_um` and the NPY
    /// recording's derived `error_um` (`excitation_um − measurement_um`) carry it.
    pub error_um: f64,
    /// The commanded current (A).
    pub current_a: f64,
    /// The mode's wire value.
    pub mode: u32,
    /// The contract's telemetry flags.
    pub flags: u32,
}

impl BlockRecord {
    /// The record of a telemetry sample.
    pub fn of(s: &TelemetrySample) -> Self {
        Self {
            seq: s.seq,
            time_ns: s.time_ns,
            // The same expression as the recordings' (recfile: `excitation_um -
            // measurement_um`), so that a block's value equals the recorded one bit for bit.
            error_um: s.excitation_um - s.measurement_um,
            current_a: s.command_a,
            mode: s.mode,
            flags: s.flags.bits(),
        }
    }
}

/// A block of decimated telemetry: `count` records whose sample numbers step by
/// `decimation` exactly (a gap ends a block).
///
/// Layout, little-endian, [`BLOCK_HEADER_LEN`] bytes of header then `count` records of
/// [`BLOCK_RECORD_LEN`] bytes (docs/zenoh.md):
///
/// | offset | type | field |
/// |---|---|---|
/// | 0 | `[u8; 4]` | magic `NTZT` |
/// | 4 | u16 | version (1) |
/// | 6 | u16 | header length (40) |
/// | 8 | u16 | record length (40) |
/// | 10 | u16 | reserved (0) |
/// | 12 | u32 | count |
/// | 16 | u32 | decimation (sample numbers step by it) |
/// | 20 | u32 | reserved (0) |
/// | 24 | f64 | the loop's sample rate (Hz) |
/// | 32 | u64 | the first record's sample number |
///
/// A record: `seq` u64, `time_ns` u64, `error_um` f64, `current_a` f64, `mode` u32,
/// `flags` u32.
#[derive(Clone, Debug, PartialEq)]
pub struct TelemetryBlock {
    /// The loop's sample rate (Hz).
    pub sample_rate_hz: f64,
    /// Sample numbers step by this.
    pub decimation: u32,
    /// The records.
    pub records: Vec<BlockRecord>,
}

/// Why bytes are not a telemetry block.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BlockError {
    /// Fewer bytes than the header or its count needs.
    #[error("telemetry block of {0} bytes: too short")]
    Short(usize),
    /// Not `NTZT`.
    #[error("telemetry block magic {0:?}: not NTZT")]
    Magic([u8; 4]),
    /// Another layout version or lengths.
    #[error(
        "telemetry block version {version}, header {header} B, record {record} B: this reader knows version 1, 40 B, 40 B"
    )]
    Layout {
        /// The block's version.
        version: u16,
        /// Its header length.
        header: u16,
        /// Its record length.
        record: u16,
    },
}

impl TelemetryBlock {
    /// The block as bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(BLOCK_HEADER_LEN + self.records.len() * BLOCK_RECORD_LEN);
        out.extend_from_slice(&BLOCK_MAGIC);
        out.extend_from_slice(&BLOCK_VERSION.to_le_bytes());
        out.extend_from_slice(&(BLOCK_HEADER_LEN as u16).to_le_bytes());
        out.extend_from_slice(&(BLOCK_RECORD_LEN as u16).to_le_bytes());
        out.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&(self.records.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.decimation.to_le_bytes());
        out.extend_from_slice(&0u32.to_le_bytes());
        out.extend_from_slice(&self.sample_rate_hz.to_le_bytes());
        out.extend_from_slice(&self.records.first().map_or(0, |r| r.seq).to_le_bytes());
        for r in &self.records {
            out.extend_from_slice(&r.seq.to_le_bytes());
            out.extend_from_slice(&r.time_ns.to_le_bytes());
            out.extend_from_slice(&r.error_um.to_le_bytes());
            out.extend_from_slice(&r.current_a.to_le_bytes());
            out.extend_from_slice(&r.mode.to_le_bytes());
            out.extend_from_slice(&r.flags.to_le_bytes());
        }
        out
    }

    /// Reads a block (what a subscriber in Rust does; tools/zenoh_rms.py does the same
    /// in Python).
    pub fn decode(bytes: &[u8]) -> Result<Self, BlockError> {
        let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]);
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
        let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
        let f64_at = |o: usize| f64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
        if bytes.len() < BLOCK_HEADER_LEN {
            return Err(BlockError::Short(bytes.len()));
        }
        let magic: [u8; 4] = bytes[..4].try_into().expect("4 bytes");
        if magic != BLOCK_MAGIC {
            return Err(BlockError::Magic(magic));
        }
        let (version, header, record) = (u16_at(4), u16_at(6), u16_at(8));
        if version != BLOCK_VERSION
            || usize::from(header) != BLOCK_HEADER_LEN
            || usize::from(record) != BLOCK_RECORD_LEN
        {
            return Err(BlockError::Layout {
                version,
                header,
                record,
            });
        }
        let count = u32_at(12) as usize;
        if bytes.len() < BLOCK_HEADER_LEN + count * BLOCK_RECORD_LEN {
            return Err(BlockError::Short(bytes.len()));
        }
        let records = (0..count)
            .map(|k| {
                let o = BLOCK_HEADER_LEN + k * BLOCK_RECORD_LEN;
                BlockRecord {
                    seq: u64_at(o),
                    time_ns: u64_at(o + 8),
                    error_um: f64_at(o + 16),
                    current_a: f64_at(o + 24),
                    mode: u32_at(o + 32),
                    flags: u32_at(o + 36),
                }
            })
            .collect();
        Ok(Self {
            sample_rate_hz: f64_at(24),
            decimation: u32_at(16),
            records,
        })
    }
}

/// Keeps every `factor`-th sample (those whose number is a multiple of it) and hands out
/// full blocks; a lost decimated sample ends the block it would have continued, so each
/// block is contiguous.
#[derive(Debug)]
pub struct Decimator {
    factor: u64,
    block_samples: usize,
    sample_rate_hz: f64,
    pending: Vec<BlockRecord>,
    last_seq: Option<u64>,
    /// Samples missing from the stream the bridge read (sequence gaps).
    pub samples_lost: u64,
    /// Samples read.
    pub samples_in: u64,
}

impl Decimator {
    /// A decimator by `factor` into blocks of `block_samples`.
    pub fn new(factor: u64, block_samples: usize, sample_rate_hz: f64) -> Self {
        Self {
            factor: factor.max(1),
            block_samples: block_samples.max(1),
            sample_rate_hz,
            pending: Vec::with_capacity(block_samples),
            last_seq: None,
            samples_lost: 0,
            samples_in: 0,
        }
    }

    /// Takes one sample; a block when one is complete (or ended by a gap).
    pub fn push(&mut self, s: &TelemetrySample) -> Option<TelemetryBlock> {
        let mut out = None;
        match self.last_seq {
            Some(last) if s.seq <= last => {
                // A restarted loop (seq from 1 again): what was pending belongs to the old run.
                if s.seq < last {
                    out = self.take();
                } else {
                    return None;
                }
            }
            Some(last) if s.seq > last + 1 => self.samples_lost += s.seq - last - 1,
            _ => {}
        }
        self.last_seq = Some(s.seq);
        self.samples_in += 1;
        if !s.seq.is_multiple_of(self.factor) {
            return out;
        }
        if let Some(previous) = self.pending.last()
            && s.seq != previous.seq + self.factor
        {
            let ended = self.take();
            self.pending.push(BlockRecord::of(s));
            return out.or(ended);
        }
        self.pending.push(BlockRecord::of(s));
        if self.pending.len() >= self.block_samples {
            return out.or_else(|| self.take());
        }
        out
    }

    /// The pending samples as a block (at the end of a run), if any.
    pub fn take(&mut self) -> Option<TelemetryBlock> {
        if self.pending.is_empty() {
            return None;
        }
        let records = std::mem::replace(&mut self.pending, Vec::with_capacity(self.block_samples));
        Some(TelemetryBlock {
            sample_rate_hz: self.sample_rate_hz,
            decimation: self.factor as u32,
            records,
        })
    }
}

/// Finds bursts of deadline misses in rt-loop's heartbeats: `threshold` or more misses
/// between two consecutive heartbeats.
#[derive(Debug)]
pub struct MissBursts {
    threshold: u64,
    last: Option<(u64, u64, u64)>,
}

impl MissBursts {
    /// A detector for bursts of at least `threshold` misses per heartbeat interval.
    pub fn new(threshold: u64) -> Self {
        Self {
            threshold,
            last: None,
        }
    }

    /// Takes a heartbeat; the burst event (JSON) when its interval had one.
    pub fn observe(&mut self, s: &RtLoopStatus) -> Option<Value> {
        let previous = self
            .last
            .replace((s.status_seq, s.deadline_misses, s.last_seq));
        let (status_seq, misses, last_seq) = previous?;
        if s.status_seq <= status_seq || s.deadline_misses < misses {
            return None;
        }
        let new = s.deadline_misses - misses;
        (new >= self.threshold).then(|| {
            json!({
                "kind": "deadline_miss_burst",
                "misses": new,
                "deadline_misses": s.deadline_misses,
                "first_seq": last_seq + 1,
                "last_seq": s.last_seq,
                "mode": bus::Mode::name_of(s.mode),
                "published_ns": s.published_ns,
            })
        })
    }
}

/// The I/O process's heartbeat as timing JSON: the percentiles of its sample clock's
/// period, of the command's transport and of the sample→command round trip over its
/// status interval, and its counters.
pub fn io_timing(s: &bus::IoStatus) -> Value {
    let p = |t: &bus::TimingStats| json!({"p50_ns": t.p50_ns, "p99_ns": t.p99_ns, "p999_ns": t.p999_ns, "max_ns": t.max_ns});
    json!({
        "status_seq": s.status_seq,
        "published_ns": s.published_ns,
        "last_seq": s.last_seq,
        "deadline_misses": s.deadline_misses,
        "commands_missing": s.commands_missing,
        "commands_late": s.commands_late,
        "period": p(&s.period),
        "transport": p(&s.latency),
        "round_trip": p(&s.round_trip),
    })
}

/// The Zenoh configuration (JSON5 object text): peer mode, listening on `listen`,
/// connecting to `connect`, no multicast scouting (nothing announced on the LAN), and an
/// access control that lets out only puts under `nanotrack/<instance>/**` and lets in
/// only subscribers' declarations (of any key: a watcher of `nanotrack/**`, every cell,
/// is declared wider than this instance's keys, and a declaration of interest carries
/// no data in): no put, query or queryable from the network is taken, and the bridge
/// declares no subscriber of its own.
pub fn zenoh_config(keys: &Keys, listen: &[String], connect: &[String]) -> String {
    let list = |v: &[String]| serde_json::to_string(v).expect("strings");
    format!(
        r#"{{
  "mode": "peer",
  "listen": {{ "endpoints": {listen} }},
  "connect": {{ "endpoints": {connect} }},
  "scouting": {{ "multicast": {{ "enabled": false }} }},
  "access_control": {{
    "enabled": true,
    "default_permission": "deny",
    "rules": [
      {{ "id": "publish", "permission": "allow", "flows": ["egress"], "messages": ["put"], "key_exprs": ["{all}"] }},
      {{ "id": "watchers", "permission": "allow", "flows": ["ingress"], "messages": ["declare_subscriber"], "key_exprs": ["**"] }}
    ],
    "subjects": [ {{ "id": "anyone" }} ],
    "policies": [ {{ "rules": ["publish", "watchers"], "subjects": ["anyone"] }} ]
  }}
}}"#,
        listen = list(listen),
        connect = list(connect),
        all = keys.all,
    )
}

/// The Zenoh configuration the bridge opens its session with: [`zenoh_config`] parsed.
/// One function for the binary and the tests, so that the access control a test shows
/// working is the one the bridge runs with. The error names what Zenoh refused.
pub fn session_config(
    keys: &Keys,
    listen: &[String],
    connect: &[String],
) -> Result<zenoh::Config, String> {
    zenoh::Config::from_json5(&zenoh_config(keys, listen, connect)).map_err(|e| e.to_string())
}

/// A publisher of the bridge on `key`, with congestion control `Block`: when the network
/// is slow, `put` waits for room in Zenoh's transmission queue instead of dropping the
/// message there, where nothing reports it (with `Drop`, zenoh 1.10's `put` returns `Ok`
/// for a message it then drops: docs/zenoh.md, "What is counted"). Only the bridge's
/// publisher thread calls `put`; the intake hands it messages through [`OutQueue`], which
/// drops and counts what a blocked publisher cannot take. A link that stays blocked for
/// Zenoh's `wait_before_close` (5 s) is closed by Zenoh (that watcher reconnects).
pub fn publisher(
    session: &zenoh::Session,
    key: &str,
) -> zenoh::Result<zenoh::pubsub::Publisher<'static>> {
    use zenoh::Wait;
    session
        .declare_publisher(key.to_owned())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
}

/// Whether every endpoint is on loopback (`tcp/127.x.y.z:port`, `tcp/[::1]:port`,
/// `tcp/localhost:port`).
pub fn loopback_only(endpoints: &[String]) -> bool {
    endpoints.iter().all(|e| {
        let address = e.split_once('/').map_or(e.as_str(), |(_, a)| a);
        address.starts_with("127.")
            || address.starts_with("[::1]")
            || address.starts_with("localhost:")
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::TelemetryFlags;

    fn sample(seq: u64) -> TelemetrySample {
        TelemetrySample {
            seq,
            time_ns: 1_000 + seq * 50_000,
            measurement_um: seq as f64 * 1e-3,
            command_a: -(seq as f64),
            excitation_um: 0.0,
            mode: 3,
            flags: TelemetryFlags::default(),
        }
    }

    #[test]
    fn a_block_reads_back_as_written() {
        let block = TelemetryBlock {
            sample_rate_hz: 20_000.0,
            decimation: 20,
            records: (1..=3).map(|k| BlockRecord::of(&sample(20 * k))).collect(),
        };
        let bytes = block.encode();
        assert_eq!(bytes.len(), BLOCK_HEADER_LEN + 3 * BLOCK_RECORD_LEN);
        assert_eq!(&bytes[..4], b"NTZT");
        assert_eq!(u64::from_le_bytes(bytes[32..40].try_into().unwrap()), 20);
        assert_eq!(TelemetryBlock::decode(&bytes), Ok(block));
        assert_eq!(
            TelemetryBlock::decode(&bytes[..39]),
            Err(BlockError::Short(39))
        );
        assert_eq!(
            TelemetryBlock::decode(&bytes[..100]),
            Err(BlockError::Short(100))
        );
        let mut other = bytes.clone();
        other[4] = 2;
        assert!(matches!(
            TelemetryBlock::decode(&other),
            Err(BlockError::Layout { version: 2, .. })
        ));
        other[0] = b'X';
        assert!(matches!(
            TelemetryBlock::decode(&other),
            Err(BlockError::Magic(_))
        ));
    }

    /// The block's error is the recordings' e = r − y (recfile: `excitation_um −
    /// measurement_um`), not y: with an excitation running the two differ by r, and
    /// without one in sign.
    #[test]
    fn a_records_error_is_the_reference_minus_the_measurement() {
        let s = TelemetrySample {
            excitation_um: 0.25,
            ..sample(7)
        };
        assert_eq!(
            BlockRecord::of(&s).error_um,
            s.excitation_um - s.measurement_um
        );
        assert_eq!(BlockRecord::of(&sample(7)).error_um, -0.007);
    }

    #[test]
    fn the_decimator_keeps_every_nth_sample_in_contiguous_blocks() {
        let mut d = Decimator::new(20, 5, 20_000.0);
        let mut blocks = Vec::new();
        for seq in 1..=400 {
            blocks.extend(d.push(&sample(seq)));
        }
        // 400 samples → 20 decimated (20, 40, ..., 400) → four blocks of five.
        assert_eq!(blocks.len(), 4);
        let seqs: Vec<u64> = blocks
            .iter()
            .flat_map(|b| b.records.iter().map(|r| r.seq))
            .collect();
        assert_eq!(seqs, (1..=20).map(|k| 20 * k).collect::<Vec<_>>());
        assert_eq!(blocks[1].records[0], BlockRecord::of(&sample(120)));
        assert_eq!((d.samples_in, d.samples_lost), (400, 0));

        // A gap over a decimated sample ends the block; the lost samples are counted.
        let mut d = Decimator::new(20, 5, 20_000.0);
        let mut blocks = Vec::new();
        for seq in (1..=50).chain(70..=130) {
            blocks.extend(d.push(&sample(seq)));
        }
        blocks.extend(d.take());
        let runs: Vec<Vec<u64>> = blocks
            .iter()
            .map(|b| b.records.iter().map(|r| r.seq).collect())
            .collect();
        assert_eq!(runs, vec![vec![20, 40], vec![80, 100, 120]]);
        assert_eq!(d.samples_lost, 19);
        for b in &blocks {
            assert!(b.records.windows(2).all(|w| w[1].seq == w[0].seq + 20));
        }
        // A duplicate is ignored; a restarted loop ends the old run's block.
        let mut d = Decimator::new(1, 10, 20_000.0);
        assert!(d.push(&sample(5)).is_none());
        assert!(d.push(&sample(5)).is_none());
        let ended = d.push(&sample(1)).expect("the old run's block");
        assert_eq!(ended.records.len(), 1);
        assert_eq!(d.samples_in, 2);
    }

    #[test]
    fn a_burst_is_the_misses_of_one_heartbeat_interval() {
        let beat = |status_seq, deadline_misses, last_seq| RtLoopStatus {
            status_seq,
            deadline_misses,
            last_seq,
            ..RtLoopStatus::default()
        };
        let mut bursts = MissBursts::new(10);
        assert!(bursts.observe(&beat(1, 0, 2000)).is_none());
        assert!(bursts.observe(&beat(2, 9, 4000)).is_none());
        let burst = bursts.observe(&beat(3, 30, 6000)).expect("21 misses");
        assert_eq!(burst["misses"], 21);
        assert_eq!(burst["first_seq"], 4001);
        assert_eq!(burst["last_seq"], 6000);
        // A restarted rt-loop (counters from 0) is no burst.
        assert!(bursts.observe(&beat(1, 0, 10)).is_none());
    }

    #[test]
    fn settings_are_refused_naming_the_option() {
        let good = BridgeSettings {
            sample_rate_hz: 20_000.0,
            decimation_hz: 1_000.0,
            block_samples: 50,
            status_hz: 2.0,
            miss_burst: 20,
            queue_seconds: 2.0,
        };
        assert_eq!(good.validate(), Ok(20));
        // 20 blocks/s of 50 at 1 kHz, 2 statuses/s, 10 heartbeats/s, for 2 s; events
        // as many as one poll can bring (the event queue's 1024 and 4 miss bursts).
        assert_eq!(
            good.queue_capacity(),
            Capacity {
                status: 4,
                events: 1028,
                telemetry: 40,
                timing: 20,
            }
        );
        // 0.1 s would hold 2 blocks; one poll can bring the 1 s of the telemetry queue:
        // 1000 decimated samples in 20 blocks, and one that a gap ended.
        let short = BridgeSettings {
            queue_seconds: 0.1,
            ..good.clone()
        };
        assert_eq!(short.queue_capacity().telemetry, 21);
        assert_eq!(short.queue_capacity().timing, 4);
        let bad = |f: fn(&mut BridgeSettings), what: &str| {
            let mut s = good.clone();
            f(&mut s);
            let e = s.validate().unwrap_err();
            assert!(e.contains(what), "{e}");
        };
        bad(|s| s.decimation_hz = 3_000.0, "--decimation-hz");
        bad(|s| s.decimation_hz = 40_000.0, "--decimation-hz");
        bad(|s| s.decimation_hz = f64::NAN, "--decimation-hz");
        bad(|s| s.block_samples = 0, "--block-samples");
        bad(|s| s.status_hz = 20.0, "--status-hz");
        bad(|s| s.miss_burst = 0, "--miss-burst");
        bad(|s| s.queue_seconds = 0.0, "--queue-seconds");
        bad(|s| s.queue_seconds = f64::INFINITY, "--queue-seconds");
    }

    #[test]
    fn the_zenoh_configuration_lets_out_the_instance_only() {
        let keys = Keys::of("cell-7");
        assert_eq!(keys.telemetry, "nanotrack/cell-7/telemetry");
        let text = zenoh_config(&keys, &[DEFAULT_LISTEN.into()], &[]);
        assert!(
            text.contains(r#""endpoints": ["tcp/127.0.0.1:7447"]"#),
            "{text}"
        );
        assert!(text.contains(r#""key_exprs": ["nanotrack/cell-7/**"]"#));
        assert!(text.contains(r#""default_permission": "deny""#));
        // The text is a configuration Zenoh takes (what it enforces: tests/acl.rs).
        let config = session_config(&keys, &[DEFAULT_LISTEN.into()], &[]).expect("a config");
        assert_eq!(config.get_json("access_control/enabled").unwrap(), "true");
        assert!(loopback_only(&[
            DEFAULT_LISTEN.into(),
            "tcp/[::1]:7448".into()
        ]));
        assert!(!loopback_only(&["tcp/0.0.0.0:7447".into()]));
    }
}
