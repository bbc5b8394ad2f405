//! MCAP recordings (issue 16): one file with a channel per stream, readable by the field's
//! viewers and by Python's `mcap` package without this project (docs/recording.md).
//!
//! | topic | encoding | one message |
//! |---|---|---|
//! | [`TOPIC_TELEMETRY`] | [`FLAT_ENCODING`], [`TELEMETRY_LAYOUT`] | a block of samples (one telemetry batch, 20 samples at 20 kHz) |
//! | [`TOPIC_SENSOR`] | [`FLAT_ENCODING`], [`SENSOR_LAYOUT`] | the same block, as the sensor gave it |
//! | [`TOPIC_COMMAND`] | [`FLAT_ENCODING`], [`COMMAND_LAYOUT`] | the same block, the commands answering it |
//! | [`TOPIC_EVENTS`] | `json`, JSON schema [`EVENT_JSON_SCHEMA`] | one [`EventRecord`] (mode change, trip, stall, peak filters replaced, sensor loss) |
//! | [`TOPIC_TIMING`] | `json`, JSON schema [`TIMING_JSON_SCHEMA`] | one timing snapshot of rt-loop's heartbeat (percentiles, counters) |
//! | [`TOPIC_TIMING_HISTOGRAMS`] | `json`, JSON schema [`TIMING_HISTOGRAM_JSON_SCHEMA`] | one [`HistogramRecord`]: one interval of one of rt-loop's HDR histograms, base64 V2 deflate as an hlog line carries it |
//!
//! A block is a little-endian header — `first_seq: u64`, `count: u32`, `record_size: u32` —
//! followed by `count` fixed-size records whose fields the channel's schema lists (the
//! schema's data is a JSON description of the layout: a reader needs nothing else). The
//! message's log time is the sample time (`CLOCK_MONOTONIC` ns) of its first sample.
//! The metadata record [`METADATA_SETTINGS`] carries what a replay needs: the settings the
//! loop ran with (the config's TOML text) and the sample rate.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::files::partial_path;
use crate::{ErrorKind, RECORDING, RecfileError, Table};

/// Topic of the telemetry blocks.
pub const TOPIC_TELEMETRY: &str = "/nanotrack/telemetry";
/// Topic of the sensor blocks.
pub const TOPIC_SENSOR: &str = "/nanotrack/sensor";
/// Topic of the command blocks.
pub const TOPIC_COMMAND: &str = "/nanotrack/command";
/// Topic of the loop's events.
pub const TOPIC_EVENTS: &str = "/nanotrack/events";
/// Topic of the timing snapshots.
pub const TOPIC_TIMING: &str = "/nanotrack/timing";
/// Topic of rt-loop's HDR interval histograms ([`HistogramRecord`]).
pub const TOPIC_TIMING_HISTOGRAMS: &str = "/nanotrack/timing/histograms";
/// [`HistogramRecord::encoding`]: what its `histogram` text is.
pub const HISTOGRAM_ENCODING: &str = "hdrhistogram-v2-deflate+base64";
/// Name of the metadata record with the settings ([`RecordingHeader`]).
pub const METADATA_SETTINGS: &str = "nanotrack.settings";
/// Message encoding of the sample blocks: the flat little-endian layout of the module doc.
pub const FLAT_ENCODING: &str = "nanotrack.flat-le";
/// Schema encoding of the sample blocks: the schema's data is a JSON text describing the
/// layout (`header` and `record`: lists of `[name, type]`, types `u64`, `u32`, `f64`).
pub const FLAT_SCHEMA_ENCODING: &str = "nanotrack.flat-le.layout+json";
/// Bytes of a block's header.
pub const BLOCK_HEADER_LEN: usize = 16;

/// The flat layout of one block record: field names and types, in order.
#[derive(Debug, PartialEq, Eq)]
pub struct FlatLayout {
    /// Schema name.
    pub name: &'static str,
    /// `(field, type)` in record order.
    pub fields: &'static [(&'static str, &'static str)],
}

impl FlatLayout {
    /// Bytes per record.
    pub fn record_size(&self) -> usize {
        self.fields
            .iter()
            .map(|(_, t)| if *t == "u32" { 4 } else { 8 })
            .sum()
    }

    /// The schema's data: the JSON description of the block.
    pub fn schema_json(&self) -> String {
        let field = |(n, t): &(&str, &str)| format!("[\"{n}\", \"{t}\"]");
        format!(
            "{{\"name\": \"{}\", \"byte_order\": \"little\", \"header\": [[\"first_seq\", \"u64\"], \
             [\"count\", \"u32\"], [\"record_size\", \"u32\"]], \"record_size\": {}, \"record\": [{}]}}",
            self.name,
            self.record_size(),
            self.fields.iter().map(field).collect::<Vec<_>>().join(", ")
        )
    }
}

/// A telemetry record (64 bytes): the loop's view of one sample. `reference_um` is the
/// excitation r, `error_um = r − y` (eq. (1)'s e), `flags` the contract's telemetry flags
/// (sensor flags in bits 0-15, command flags from bit 16: `bus::TelemetryFlags`),
/// `recording_flags` the bits of the NPY recording's `flags` column.
pub const TELEMETRY_LAYOUT: FlatLayout = FlatLayout {
    name: "nanotrack.TelemetryBlock.v1",
    fields: &[
        ("seq", "u64"),
        ("time_ns", "u64"),
        ("measurement_um", "f64"),
        ("reference_um", "f64"),
        ("error_um", "f64"),
        ("command_a", "f64"),
        ("mode", "u32"),
        ("flags", "u32"),
        ("recording_flags", "u32"),
        ("reserved", "u32"),
    ],
};

/// A sensor record (32 bytes): the reading as the I/O process gave it.
pub const SENSOR_LAYOUT: FlatLayout = FlatLayout {
    name: "nanotrack.SensorBlock.v1",
    fields: &[
        ("seq", "u64"),
        ("time_ns", "u64"),
        ("distance_um", "f64"),
        ("sensor_flags", "u32"),
        ("reserved", "u32"),
    ],
};

/// A command record (24 bytes): the controller's answer to the sample `answers_seq`.
pub const COMMAND_LAYOUT: FlatLayout = FlatLayout {
    name: "nanotrack.CommandBlock.v1",
    fields: &[
        ("answers_seq", "u64"),
        ("current_a", "f64"),
        ("command_flags", "u32"),
        ("mode", "u32"),
    ],
};

/// One loop sample as recorded: the contract's telemetry sample, flat.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SampleRecord {
    /// Sample number.
    pub seq: u64,
    /// Sample time, `CLOCK_MONOTONIC` ns.
    pub time_ns: u64,
    /// y (µm).
    pub measurement_um: f64,
    /// The command computed from it (A).
    pub command_a: f64,
    /// r, the excitation (µm).
    pub excitation_um: f64,
    /// The mode's wire value after the step.
    pub mode: u32,
    /// The contract's telemetry flags.
    pub flags: u32,
    /// The NPY recording's flag bits ([`crate::recording`]).
    pub recording_flags: u32,
}

/// One event of the loop (JSON on [`TOPIC_EVENTS`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// `mode_change`, `trip`, `stall`, `peaks_replaced`, `sensor_loss`, `snapshot`.
    pub kind: String,
    /// rt-loop's `event_seq` (0 for events the analyzer saw itself).
    pub event_seq: u64,
    /// The mode's name.
    pub mode: String,
    /// The first sample concerned (`bus::LoopEvent::first_seq`).
    pub first_seq: u64,
    /// Its sample time (ns).
    pub time_ns: u64,
    /// Stall: periods; mode change: the quiet (samples from the request to `first_seq`).
    pub periods: u64,
    /// Stall: its length (ns).
    pub duration_ns: u64,
    /// Stall: samples run late.
    pub caught_up: u64,
    /// The event's detail word (stall flags, trip reason, [`EventRecord::excited`]'s bit).
    pub detail: u32,
    /// Trip: the reason's name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// Mode change: the new mode runs with an excitation.
    #[serde(default)]
    pub excited: bool,
}

/// The JSON schema of [`EventRecord`].
pub const EVENT_JSON_SCHEMA: &str = r#"{
  "title": "nanotrack.LoopEvent",
  "type": "object",
  "properties": {
    "kind": {"type": "string", "enum": ["mode_change", "trip", "stall", "peaks_replaced", "sensor_loss", "snapshot"]},
    "event_seq": {"type": "integer", "description": "rt-loop's event number (0: seen by the analyzer)"},
    "mode": {"type": "string", "description": "the mode that ran (stall, trip) or the new mode"},
    "first_seq": {"type": "integer", "description": "the first sample concerned"},
    "time_ns": {"type": "integer", "description": "its sample time, CLOCK_MONOTONIC ns"},
    "periods": {"type": "integer", "description": "stall: length in periods; mode change: samples from the request to first_seq"},
    "duration_ns": {"type": "integer", "description": "stall: length, ns"},
    "caught_up": {"type": "integer", "description": "stall: samples run late"},
    "detail": {"type": "integer", "description": "stall flags, trip reason, or 1 for an excited mode change"},
    "reason": {"type": "string", "description": "trip: the reason"},
    "excited": {"type": "boolean", "description": "mode change: the new mode carries an excitation"}
  },
  "required": ["kind", "event_seq", "mode", "first_seq", "time_ns"]
}"#;

/// The JSON schema of the timing snapshots (the analyzer writes rt-loop's heartbeat).
pub const TIMING_JSON_SCHEMA: &str = r##"{
  "title": "nanotrack.TimingSnapshot",
  "type": "object",
  "description": "rt-loop's heartbeat: percentiles (ns) of its HDR interval histograms over the last status interval, and its counters",
  "properties": {
    "status_seq": {"type": "integer"},
    "published_ns": {"type": "integer"},
    "cycles": {"type": "integer"},
    "last_seq": {"type": "integer"},
    "deadline_misses": {"type": "integer"},
    "stalls": {"type": "integer"},
    "caught_up": {"type": "integer"},
    "sensor_losses": {"type": "integer"},
    "period": {"$ref": "#/$defs/percentiles"},
    "transport": {"$ref": "#/$defs/percentiles"},
    "compute": {"$ref": "#/$defs/percentiles"},
    "sample_to_command": {"$ref": "#/$defs/percentiles"}
  },
  "$defs": {
    "percentiles": {
      "type": "object",
      "properties": {"p50_ns": {"type": "integer"}, "p99_ns": {"type": "integer"}, "p999_ns": {"type": "integer"}, "max_ns": {"type": "integer"}}
    }
  }
}"##;

/// One interval of one of rt-loop's HDR timing histograms (JSON on
/// [`TOPIC_TIMING_HISTOGRAMS`], log time: the interval's end). `histogram` is the
/// interval's histogram in HdrHistogram's V2 deflate encoding, base64 (standard alphabet,
/// padded): the text of an `.hlog` line's last column, so HdrHistogram's libraries
/// (`Histogram.decodeFromCompressedByteBuffer` after base64, Python `hdrh`'s
/// `HdrHistogram.decode`, Rust `hdrhistogram::serialization::Deserializer`) decode it.
/// Values in ns, 1 ns to 10 s, 3 significant digits.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HistogramRecord {
    /// The histogram: `period`, `transport`, `compute`, `sample_to_command` (rt-loop's
    /// status and docs/timing.md say what each measures).
    pub name: String,
    /// rt-loop's interval number (+1 per interval; the histograms of one interval share it).
    pub interval_seq: u64,
    /// Interval start, `CLOCK_MONOTONIC` ns (the samples' time base).
    pub start_ns: u64,
    /// Interval end, `CLOCK_MONOTONIC` ns.
    pub end_ns: u64,
    /// Values recorded in the interval (the decoded histogram's total count).
    pub total_count: u64,
    /// The largest value, ns.
    pub max_ns: u64,
    /// Values above 10 s, recorded as 10 s.
    pub saturated: u64,
    /// [`HISTOGRAM_ENCODING`].
    pub encoding: String,
    /// The histogram (base64 of the V2 deflate bytes); `None` when its encoding did not fit
    /// the bus message (`too_large`).
    pub histogram: Option<String>,
    /// Bytes of the V2 deflate encoding (before base64).
    pub encoded_bytes: u64,
    /// The encoding did not fit the bus message: the counts are here, the histogram is not
    /// (rt-loop's `--out` hlog has it).
    pub too_large: bool,
    /// Intervals of this name so far whose encoding did not fit.
    pub too_large_total: u64,
}

/// The JSON schema of [`HistogramRecord`].
pub const TIMING_HISTOGRAM_JSON_SCHEMA: &str = r#"{
  "title": "nanotrack.TimingHistogram",
  "type": "object",
  "description": "one interval of one of rt-loop's HDR timing histograms (values in ns, 1 ns to 10 s, 3 significant digits); histogram is HdrHistogram's V2 deflate encoding in base64, exactly the last column of an .hlog line, so any HdrHistogram library decodes it",
  "properties": {
    "name": {"type": "string", "description": "period, transport, compute or sample_to_command"},
    "interval_seq": {"type": "integer", "description": "rt-loop's interval number; the histograms of one interval share it"},
    "start_ns": {"type": "integer", "description": "interval start, CLOCK_MONOTONIC ns"},
    "end_ns": {"type": "integer", "description": "interval end, CLOCK_MONOTONIC ns (the message's log time)"},
    "total_count": {"type": "integer", "description": "values recorded in the interval"},
    "max_ns": {"type": "integer"},
    "saturated": {"type": "integer", "description": "values above 10 s, recorded as 10 s"},
    "encoding": {"type": "string", "const": "hdrhistogram-v2-deflate+base64"},
    "histogram": {"type": ["string", "null"], "description": "base64 of the V2 deflate bytes (cookie 0x1c849304); null when too_large"},
    "encoded_bytes": {"type": "integer", "description": "bytes of the V2 deflate encoding"},
    "too_large": {"type": "boolean", "description": "the encoding did not fit the bus message and is not carried"},
    "too_large_total": {"type": "integer", "description": "intervals of this name so far that did not fit"}
  },
  "required": ["name", "interval_seq", "start_ns", "end_ns", "total_count", "encoding", "histogram", "too_large"]
}"#;

/// What a recording says about itself (the [`METADATA_SETTINGS`] record).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordingHeader {
    /// The sample rate (Hz): `time_s = seq / f_s` of the table.
    pub sample_rate_hz: f64,
    /// The config the loop ran with, as TOML text (empty: not known).
    pub settings_toml: String,
    /// Where it was read from.
    pub settings_path: String,
    /// The instance.
    pub instance: String,
    /// What wrote the file (`analyzer record`, `flight recorder`).
    pub writer: String,
    /// Why (the flight recorder's cause), or empty.
    pub cause: String,
}

impl RecordingHeader {
    fn to_map(&self) -> BTreeMap<String, String> {
        BTreeMap::from([
            (
                "sample_rate_hz".into(),
                format!("{:?}", self.sample_rate_hz),
            ),
            ("settings_toml".into(), self.settings_toml.clone()),
            ("settings_path".into(), self.settings_path.clone()),
            ("instance".into(), self.instance.clone()),
            ("writer".into(), self.writer.clone()),
            ("cause".into(), self.cause.clone()),
        ])
    }

    fn from_map(map: &BTreeMap<String, String>) -> Result<Self, String> {
        let get = |k: &str| map.get(k).cloned().unwrap_or_default();
        let sample_rate_hz = get("sample_rate_hz")
            .parse::<f64>()
            .map_err(|_| "the settings record has no sample_rate_hz".to_owned())?;
        Ok(Self {
            sample_rate_hz,
            settings_toml: get("settings_toml"),
            settings_path: get("settings_path"),
            instance: get("instance"),
            writer: get("writer"),
            cause: get("cause"),
        })
    }
}

/// The file buffer of an [`McapWriter`] (its chunks go straight to the file: seekable, not
/// compressed, so nothing else of size is held).
const WRITE_BUFFER_BYTES: usize = 64 * 1024;

/// Writes one MCAP recording: to `.NAME.mcap.partial` beside it, renamed to NAME at
/// [`McapWriter::finish`] (a killed writer leaves no half file under the real name).
pub struct McapWriter {
    writer: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    partial: PathBuf,
    telemetry: u16,
    sensor: u16,
    command: u16,
    events: u16,
    timing: u16,
    timing_histograms: u16,
    sequence: u32,
    samples: u64,
    buffer: Vec<u8>,
}

impl std::fmt::Debug for McapWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapWriter")
            .field("path", &self.path)
            .field("samples", &self.samples)
            .finish_non_exhaustive()
    }
}

fn mcap_error(path: &Path, e: impl std::fmt::Display) -> RecfileError {
    RecfileError::new(path, ErrorKind::Mcap(e.to_string()))
}

impl McapWriter {
    /// Creates the file with its schemas, channels and the settings record.
    pub fn create(path: &Path, header: &RecordingHeader) -> Result<Self, RecfileError> {
        let partial = partial_path(path);
        let file =
            File::create(&partial).map_err(|e| RecfileError::new(path, ErrorKind::Write(e)))?;
        let options = mcap::WriteOptions::new()
            .compression(None)
            .profile("nanotrack")
            .library(concat!("nanotrack recfile ", env!("CARGO_PKG_VERSION")));
        // 64 KiB: a write(2) per 64 KiB is a few dozen a second at the full rate, and the
        // buffer is the bulk of what a file being written holds (the analyzer's flight
        // recorder writes a window as a burst in a long-running process; a 1 MiB buffer showed
        // in its resident memory as 1.1 MiB more after each window).
        let mut writer = options
            .create(BufWriter::with_capacity(WRITE_BUFFER_BYTES, file))
            .map_err(|e| mcap_error(path, e))?;
        let mut channel = |topic: &str, schema: &str, encoding: &str, data: &str, msg: &str| {
            let schema_id = writer
                .add_schema(schema, encoding, data.as_bytes())
                .map_err(|e| mcap_error(path, e))?;
            writer
                .add_channel(schema_id, topic, msg, &BTreeMap::new())
                .map_err(|e| mcap_error(path, e))
        };
        // The sample blocks: each layout's schema, in the flat encoding.
        let mut flat_channel = |topic: &str, layout: &FlatLayout| {
            channel(
                topic,
                layout.name,
                FLAT_SCHEMA_ENCODING,
                &layout.schema_json(),
                FLAT_ENCODING,
            )
        };
        let telemetry = flat_channel(TOPIC_TELEMETRY, &TELEMETRY_LAYOUT)?;
        let sensor = flat_channel(TOPIC_SENSOR, &SENSOR_LAYOUT)?;
        let command = flat_channel(TOPIC_COMMAND, &COMMAND_LAYOUT)?;
        // The JSON streams, each described by its JSON schema.
        let mut json_channel = |topic: &str, schema_name: &str, json_schema: &str| {
            channel(topic, schema_name, "jsonschema", json_schema, "json")
        };
        let events = json_channel(TOPIC_EVENTS, "nanotrack.LoopEvent", EVENT_JSON_SCHEMA)?;
        let timing = json_channel(TOPIC_TIMING, "nanotrack.TimingSnapshot", TIMING_JSON_SCHEMA)?;
        let timing_histograms = json_channel(
            TOPIC_TIMING_HISTOGRAMS,
            "nanotrack.TimingHistogram",
            TIMING_HISTOGRAM_JSON_SCHEMA,
        )?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: METADATA_SETTINGS.into(),
                metadata: header.to_map(),
            })
            .map_err(|e| mcap_error(path, e))?;
        Ok(Self {
            writer,
            path: path.to_path_buf(),
            partial,
            telemetry,
            sensor,
            command,
            events,
            timing,
            timing_histograms,
            sequence: 0,
            samples: 0,
            buffer: Vec::with_capacity(BLOCK_HEADER_LEN + 64 * 64),
        })
    }

    /// The file it becomes.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Samples written so far.
    pub fn samples(&self) -> u64 {
        self.samples
    }

    fn message(&mut self, channel_id: u16, log_time: u64) -> Result<(), RecfileError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.writer
            .write_to_known_channel(&header, &self.buffer)
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// Writes one block of `samples` in `layout` to `channel_id`: the block header, then
    /// each sample's record as `encode` appends it (the layout's fields, in order).
    fn write_flat_block(
        &mut self,
        samples: &[SampleRecord],
        layout: &FlatLayout,
        channel_id: u16,
        encode: impl Fn(&mut Vec<u8>, &SampleRecord),
    ) -> Result<(), RecfileError> {
        self.buffer.clear();
        self.buffer.extend_from_slice(&samples[0].seq.to_le_bytes());
        self.buffer
            .extend_from_slice(&(samples.len() as u32).to_le_bytes());
        self.buffer
            .extend_from_slice(&(layout.record_size() as u32).to_le_bytes());
        for s in samples {
            encode(&mut self.buffer, s);
        }
        self.message(channel_id, samples[0].time_ns)
    }

    /// Writes `value` as one JSON message to `channel_id` at `log_time`.
    fn write_json(
        &mut self,
        channel_id: u16,
        log_time: u64,
        value: &impl Serialize,
    ) -> Result<(), RecfileError> {
        self.buffer.clear();
        serde_json::to_writer(&mut self.buffer, value).map_err(|e| mcap_error(&self.path, e))?;
        self.message(channel_id, log_time)
    }

    /// Writes one block of consecutive samples to the telemetry, sensor and command
    /// channels (three messages whose log time is the first sample's time). `sensor_flags`
    /// and `command_flags` come from the telemetry flags (`bus::TelemetryFlags`'s halves).
    pub fn write_block(&mut self, samples: &[SampleRecord]) -> Result<(), RecfileError> {
        if samples.is_empty() {
            return Ok(());
        }
        self.write_flat_block(samples, &TELEMETRY_LAYOUT, self.telemetry, |b, s| {
            b.extend_from_slice(&s.seq.to_le_bytes());
            b.extend_from_slice(&s.time_ns.to_le_bytes());
            b.extend_from_slice(&s.measurement_um.to_le_bytes());
            b.extend_from_slice(&s.excitation_um.to_le_bytes());
            b.extend_from_slice(&(s.excitation_um - s.measurement_um).to_le_bytes());
            b.extend_from_slice(&s.command_a.to_le_bytes());
            b.extend_from_slice(&s.mode.to_le_bytes());
            b.extend_from_slice(&s.flags.to_le_bytes());
            b.extend_from_slice(&s.recording_flags.to_le_bytes());
            b.extend_from_slice(&0u32.to_le_bytes());
        })?;
        self.write_flat_block(samples, &SENSOR_LAYOUT, self.sensor, |b, s| {
            b.extend_from_slice(&s.seq.to_le_bytes());
            b.extend_from_slice(&s.time_ns.to_le_bytes());
            b.extend_from_slice(&s.measurement_um.to_le_bytes());
            b.extend_from_slice(&(s.flags & 0xffff).to_le_bytes());
            b.extend_from_slice(&0u32.to_le_bytes());
        })?;
        self.write_flat_block(samples, &COMMAND_LAYOUT, self.command, |b, s| {
            b.extend_from_slice(&s.seq.to_le_bytes());
            b.extend_from_slice(&s.command_a.to_le_bytes());
            b.extend_from_slice(&(s.flags >> 16).to_le_bytes());
            b.extend_from_slice(&s.mode.to_le_bytes());
        })?;
        self.samples += samples.len() as u64;
        Ok(())
    }

    /// Writes one event (log time: its sample time).
    pub fn write_event(&mut self, event: &EventRecord) -> Result<(), RecfileError> {
        self.write_json(self.events, event.time_ns, event)
    }

    /// Writes one timing snapshot (any JSON object; log time `time_ns`).
    pub fn write_timing(
        &mut self,
        time_ns: u64,
        snapshot: &impl Serialize,
    ) -> Result<(), RecfileError> {
        self.write_json(self.timing, time_ns, snapshot)
    }

    /// Writes one interval of one of rt-loop's HDR histograms (log time: the interval's end).
    pub fn write_timing_histogram(&mut self, record: &HistogramRecord) -> Result<(), RecfileError> {
        self.write_json(self.timing_histograms, record.end_ns, record)
    }

    /// Attaches a file's bytes (rt-loop's `.hlog` HDR interval logs).
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> Result<(), RecfileError> {
        self.writer
            .attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.into(),
                media_type: media_type.into(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(|e| mcap_error(&self.path, e))
    }

    /// Flushes what is written to the file (the partial file is readable by a linear
    /// reader after a kill, up to the last flush).
    pub fn flush(&mut self) -> Result<(), RecfileError> {
        self.writer.flush().map_err(|e| mcap_error(&self.path, e))
    }

    /// Writes the summary and footer and renames the file to its name; returns the samples.
    pub fn finish(mut self) -> Result<u64, RecfileError> {
        self.writer
            .finish()
            .map_err(|e| mcap_error(&self.path, e))?;
        let mut inner = self.writer.into_inner();
        inner
            .flush()
            .map_err(|e| RecfileError::new(&self.path, ErrorKind::Write(e)))?;
        inner
            .get_ref()
            .sync_all()
            .map_err(|e| RecfileError::new(&self.path, ErrorKind::Write(e)))?;
        std::fs::rename(&self.partial, &self.path)
            .map_err(|e| RecfileError::new(&self.path, ErrorKind::Write(e)))?;
        Ok(self.samples)
    }
}

/// An MCAP recording read back.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct McapRecording {
    /// The settings record.
    pub header: RecordingHeader,
    /// Every sample of the telemetry channel, in file order.
    pub samples: Vec<SampleRecord>,
    /// The events.
    pub events: Vec<EventRecord>,
    /// The timing snapshots (JSON).
    pub timing: Vec<serde_json::Value>,
    /// rt-loop's HDR interval histograms.
    pub timing_histograms: Vec<HistogramRecord>,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Attachments' names.
    pub attachments: Vec<String>,
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}
fn f64_at(b: &[u8], at: usize) -> f64 {
    f64::from_bits(u64_at(b, at))
}

/// Decodes one telemetry block.
fn telemetry_block(data: &[u8], out: &mut Vec<SampleRecord>) -> Result<(), String> {
    if data.len() < BLOCK_HEADER_LEN {
        return Err(format!("a telemetry block of {} bytes", data.len()));
    }
    let count = u32_at(data, 8) as usize;
    let size = u32_at(data, 12) as usize;
    if size != TELEMETRY_LAYOUT.record_size() || data.len() != BLOCK_HEADER_LEN + count * size {
        return Err(format!(
            "a telemetry block of {} bytes says {count} records of {size} bytes",
            data.len()
        ));
    }
    for r in data[BLOCK_HEADER_LEN..].chunks_exact(size) {
        out.push(SampleRecord {
            seq: u64_at(r, 0),
            time_ns: u64_at(r, 8),
            measurement_um: f64_at(r, 16),
            excitation_um: f64_at(r, 24),
            command_a: f64_at(r, 40),
            mode: u32_at(r, 48),
            flags: u32_at(r, 52),
            recording_flags: u32_at(r, 56),
        });
    }
    Ok(())
}

/// Reads a whole MCAP recording (also a `.partial` one a killed writer left: read
/// linearly, up to its last whole record).
pub fn read_mcap(path: &Path) -> Result<McapRecording, RecfileError> {
    let bytes = std::fs::read(path).map_err(|e| RecfileError::new(path, ErrorKind::Read(e)))?;
    let err = |e: String| mcap_error(path, e);
    let partial = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.ends_with(".partial"));
    let options = if partial {
        enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic)
    } else {
        enumset::EnumSet::empty()
    };
    let reader = mcap::read::ChunkFlattener::new_with_options(&bytes, options)
        .map_err(|e| err(e.to_string()))?;
    let mut out = McapRecording::default();
    let mut header = None;
    let mut channels: BTreeMap<u16, String> = BTreeMap::new();
    for record in reader {
        let record = match record {
            Ok(r) => r,
            // A partial file ends in the middle of a record.
            Err(_) if partial => break,
            Err(e) => return Err(err(e.to_string())),
        };
        use mcap::records::Record;
        match record {
            Record::Channel(c) => {
                channels.insert(c.id, c.topic);
            }
            Record::Metadata(m) if m.name == METADATA_SETTINGS => {
                header = Some(RecordingHeader::from_map(&m.metadata).map_err(err)?);
            }
            Record::Attachment { header, .. } => out.attachments.push(header.name),
            Record::Message { header: h, data } => {
                let topic = channels
                    .get(&h.channel_id)
                    .ok_or_else(|| err(format!("a message on unknown channel {}", h.channel_id)))?;
                *out.messages.entry(topic.clone()).or_default() += 1;
                match topic.as_str() {
                    TOPIC_TELEMETRY => telemetry_block(&data, &mut out.samples).map_err(err)?,
                    TOPIC_EVENTS => out.events.push(
                        serde_json::from_slice(&data)
                            .map_err(|e| err(format!("an event that is not an event: {e}")))?,
                    ),
                    TOPIC_TIMING => out.timing.push(
                        serde_json::from_slice(&data)
                            .map_err(|e| err(format!("a timing snapshot: {e}")))?,
                    ),
                    TOPIC_TIMING_HISTOGRAMS => out.timing_histograms.push(
                        serde_json::from_slice(&data)
                            .map_err(|e| err(format!("a timing histogram: {e}")))?,
                    ),
                    _ => {}
                }
            }
            _ => {}
        }
    }
    out.header = header.ok_or_else(|| {
        err(format!(
            "no {METADATA_SETTINGS} metadata record: not a nanotrack recording"
        ))
    })?;
    Ok(out)
}

impl McapRecording {
    /// The telemetry as the NPY recording's table ([`RECORDING`]'s columns,
    /// `time_s = seq / f_s`).
    pub fn to_table(&self, path: &Path) -> Table {
        let fs = self.header.sample_rate_hz;
        let col = |f: &dyn Fn(&SampleRecord) -> f64| self.samples.iter().map(f).collect();
        let columns: Vec<Option<Vec<f64>>> = vec![
            Some(col(&|s| s.seq as f64)),
            Some(col(&|s| s.seq as f64 / fs)),
            Some(col(&|s| s.measurement_um)),
            Some(col(&|s| s.command_a)),
            Some(col(&|s| s.excitation_um)),
            Some(col(&|s| f64::from(s.mode))),
            Some(col(&|s| f64::from(s.recording_flags))),
        ];
        Table::from_parts(
            path,
            "MCAP recording",
            &RECORDING,
            columns,
            self.samples.len(),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_have_the_sizes_the_doc_gives() {
        assert_eq!(TELEMETRY_LAYOUT.record_size(), 64);
        assert_eq!(SENSOR_LAYOUT.record_size(), 32);
        assert_eq!(COMMAND_LAYOUT.record_size(), 24);
        let schema: serde_json::Value =
            serde_json::from_str(&TELEMETRY_LAYOUT.schema_json()).unwrap();
        assert_eq!(schema["record_size"], 64);
        assert_eq!(schema["record"][2][0], "measurement_um");
        serde_json::from_str::<serde_json::Value>(EVENT_JSON_SCHEMA).unwrap();
        serde_json::from_str::<serde_json::Value>(TIMING_JSON_SCHEMA).unwrap();
        let schema: serde_json::Value = serde_json::from_str(TIMING_HISTOGRAM_JSON_SCHEMA).unwrap();
        assert_eq!(
            schema["properties"]["encoding"]["const"],
            HISTOGRAM_ENCODING
        );
        // Every field of the record is in the schema, and the schema names no other.
        let record = serde_json::to_value(HistogramRecord::default()).unwrap();
        let fields: Vec<_> = record.as_object().unwrap().keys().collect();
        let described: Vec<_> = schema["properties"].as_object().unwrap().keys().collect();
        assert_eq!(
            fields.iter().collect::<std::collections::BTreeSet<_>>(),
            described.iter().collect()
        );
    }

    #[test]
    fn a_recording_reads_back_as_written() {
        let dir = std::env::temp_dir().join(format!("recfile-mcap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("r.mcap");
        let header = RecordingHeader {
            sample_rate_hz: 20_000.0,
            settings_toml: "[sampling]\nfs_hz = 20000.0\n".into(),
            settings_path: "config/paper.toml".into(),
            instance: "t".into(),
            writer: "test".into(),
            cause: String::new(),
        };
        let mut w = McapWriter::create(&path, &header).unwrap();
        let samples: Vec<SampleRecord> = (1..=45)
            .map(|seq| SampleRecord {
                seq,
                time_ns: seq * 50_000,
                measurement_um: (seq as f64).sin() * 1e-3,
                command_a: -(seq as f64) * 1e-4,
                excitation_um: 0.1 / seq as f64,
                mode: 2,
                flags: 0x0002_0004,
                recording_flags: u32::from(seq == 7),
            })
            .collect();
        for block in samples.chunks(20) {
            w.write_block(block).unwrap();
        }
        let event = EventRecord {
            kind: "trip".into(),
            event_seq: 3,
            mode: "analyze".into(),
            first_seq: 40,
            time_ns: 2_000_000,
            reason: Some("out-of-range".into()),
            ..EventRecord::default()
        };
        w.write_event(&event).unwrap();
        w.write_timing(2_100_000, &serde_json::json!({"status_seq": 1}))
            .unwrap();
        let histogram = HistogramRecord {
            name: "compute".into(),
            interval_seq: 2,
            start_ns: 1_000_000,
            end_ns: 2_000_000,
            total_count: 20,
            max_ns: 3_100,
            encoding: HISTOGRAM_ENCODING.into(),
            histogram: Some("HISThpIkAAAAAQ==".into()),
            encoded_bytes: 11,
            ..HistogramRecord::default()
        };
        w.write_timing_histogram(&histogram).unwrap();
        assert!(partial_path(&path).exists() && !path.exists());
        assert_eq!(w.finish().unwrap(), 45);
        assert!(path.exists() && !partial_path(&path).exists());
        let back = read_mcap(&path).unwrap();
        assert_eq!(back.header, header);
        assert_eq!(back.samples, samples);
        assert_eq!(back.events, vec![event]);
        assert_eq!(back.timing.len(), 1);
        assert_eq!(back.timing_histograms, vec![histogram]);
        assert_eq!(back.messages[TOPIC_TIMING_HISTOGRAMS], 1);
        assert_eq!(back.messages[TOPIC_SENSOR], 3);
        let table = back.to_table(&path);
        assert_eq!(table.rows(), 45);
        assert_eq!(table.column("time_s").unwrap()[19], 20.0 / 20_000.0);
        assert_eq!(table.column("flags").unwrap()[6], 1.0);
        // Through the one reader as well.
        let read = crate::read(&path).unwrap();
        assert_eq!(
            read.column("measurement_um"),
            table.column("measurement_um")
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_file_that_is_not_a_recording_is_refused_naming_why() {
        let dir = std::env::temp_dir().join(format!("recfile-mcap-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.mcap");
        std::fs::write(&path, b"not an mcap file at all").unwrap();
        let e = read_mcap(&path).unwrap_err().to_string();
        assert!(e.contains("bad.mcap") && e.contains("MCAP"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
