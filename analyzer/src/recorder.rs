//! Recordings of a running set (issue 16): the streams as MCAP records
//! ([`recfile::mcap`]), the sinks `analyzer record` writes, and the flight recorder that
//! `analyzer live` keeps of the last seconds of every stream and writes around an event.
//!
//! Nothing here runs on rt-loop's real-time thread: the analyzer reads what rt-loop
//! publishes (telemetry batches, events, heartbeats, the interval histograms its control
//! thread encodes) in its own process.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use bus::{EventKind, LoopEvent, RtLoopStatus, TimingHistogramInterval};
use recfile::mcap::{EventRecord, McapWriter, RecordingHeader, SampleRecord};
use recfile::{RECORDING, RecfileError, StreamWriter};

pub use recfile::bus_records::{event_record, histogram_record, sample_record, timing_snapshot};

/// Where a recording goes: a table file (`.npy`, `.csv`) or an MCAP file.
#[derive(Debug)]
pub enum RecordSink {
    /// NPY or CSV, one row per sample ([`RECORDING`]).
    Table(StreamWriter),
    /// MCAP: every stream (boxed: its writer is large).
    Mcap(Box<McapWriter>),
}

impl RecordSink {
    /// Creates the sink of `path` by its extension.
    pub fn create(path: &Path, header: &RecordingHeader) -> Result<Self, RecfileError> {
        Ok(match recfile::Format::from_path(path)? {
            recfile::Format::Mcap => Self::Mcap(Box::new(McapWriter::create(path, header)?)),
            _ => Self::Table(StreamWriter::create(path, &RECORDING)?),
        })
    }

    /// Writes one block of consecutive samples (`fs_hz` for the table's `time_s`).
    pub fn write_block(&mut self, block: &[SampleRecord], fs_hz: f64) -> Result<(), RecfileError> {
        match self {
            Self::Table(w) => {
                for s in block {
                    w.write_row(&[
                        s.seq as f64,
                        s.seq as f64 / fs_hz,
                        s.measurement_um,
                        s.command_a,
                        s.excitation_um,
                        f64::from(s.mode),
                        f64::from(s.recording_flags),
                    ])?;
                }
                Ok(())
            }
            Self::Mcap(w) => w.write_block(block),
        }
    }

    /// Writes an event (MCAP only).
    pub fn write_event(&mut self, event: &EventRecord) -> Result<(), RecfileError> {
        match self {
            Self::Table(_) => Ok(()),
            Self::Mcap(w) => w.write_event(event),
        }
    }

    /// Writes a timing snapshot (MCAP only).
    pub fn write_timing(&mut self, status: &RtLoopStatus) -> Result<(), RecfileError> {
        match self {
            Self::Table(_) => Ok(()),
            Self::Mcap(w) => w.write_timing(status.published_ns, &timing_snapshot(status)),
        }
    }

    /// Writes one interval of one of rt-loop's HDR histograms (MCAP only).
    pub fn write_timing_histogram(
        &mut self,
        histogram: &TimingHistogramInterval,
    ) -> Result<(), RecfileError> {
        match self {
            Self::Table(_) => Ok(()),
            Self::Mcap(w) => w.write_timing_histogram(&histogram_record(histogram)),
        }
    }

    /// Attaches a file (MCAP only).
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> Result<(), RecfileError> {
        match self {
            Self::Table(_) => Ok(()),
            Self::Mcap(w) => w.attach(name, media_type, data),
        }
    }

    /// Makes what is written readable after a kill.
    pub fn flush(&mut self) -> Result<(), RecfileError> {
        match self {
            Self::Table(w) => w.flush(),
            Self::Mcap(w) => w.flush(),
        }
    }

    /// Finishes the file; its samples.
    pub fn finish(self) -> Result<u64, RecfileError> {
        match self {
            Self::Table(w) => w.finish(),
            Self::Mcap(w) => w.finish(),
        }
    }
}

/// A ring of a fixed number of values whose memory is written once when it is made: it is
/// resident from the start, so the process's memory does not grow as the ring fills.
#[derive(Debug)]
pub struct FixedRing<T> {
    slots: Vec<T>,
    head: usize,
    len: usize,
}

impl<T: Copy + Default> FixedRing<T> {
    /// `capacity` (at least 1) slots, each written.
    pub fn new(capacity: usize) -> Self {
        let mut slots = Vec::with_capacity(capacity.max(1));
        slots.resize(capacity.max(1), T::default());
        Self {
            slots,
            head: 0,
            len: 0,
        }
    }

    /// Adds `value`, dropping the oldest when full.
    pub fn push(&mut self, value: T) {
        let capacity = self.slots.len();
        self.slots[self.head] = value;
        self.head = (self.head + 1) % capacity;
        self.len = (self.len + 1).min(capacity);
    }

    /// Values held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether it holds none.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Its slots.
    pub fn capacity(&self) -> usize {
        self.slots.len()
    }

    /// Oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        let capacity = self.slots.len();
        let start = (self.head + capacity - self.len) % capacity;
        (0..self.len).map(move |i| &self.slots[(start + i) % capacity])
    }

    /// The oldest.
    pub fn front(&self) -> Option<&T> {
        self.iter().next()
    }

    /// The newest.
    pub fn back(&self) -> Option<&T> {
        (self.len > 0).then(|| &self.slots[(self.head + self.slots.len() - 1) % self.slots.len()])
    }
}

/// Media type of an attached HdrHistogram interval log.
pub const HLOG_MEDIA_TYPE: &str = "text/plain; format=hdrhistogram-interval-log";

/// rt-loop's HDR interval logs in `dir` (`rt-loop --out DIR`): `*.hlog`, and the
/// `.NAME.hlog.partial` of a running rt-loop (flushed after every interval) under NAME.
pub fn hlog_files(dir: &Path) -> std::io::Result<Vec<(String, PathBuf)>> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let clean = name
            .strip_prefix('.')
            .and_then(|n| n.strip_suffix(".partial"))
            .unwrap_or(name);
        if clean.ends_with(".hlog") {
            files.push((clean.to_owned(), path));
        }
    }
    files.sort();
    Ok(files)
}

// ---------------------------------------------------------------------------
// The flight recorder
// ---------------------------------------------------------------------------

/// Why the flight recorder wrote a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cause {
    /// rt-loop tripped to the safe state.
    Trip,
    /// Deadline misses, short sensor losses or stalls above the configured burst within
    /// a second.
    MissBurst,
    /// The sensor stream stopped: rt-loop runs (its heartbeat comes), its last sample was
    /// in a running mode, and no sample came for [`SENSOR_LOSS_AFTER`].
    SensorLoss,
    /// Asked for (`supervisor snapshot`, the results service's snapshot request).
    Snapshot,
}

impl Cause {
    /// The name in the file's name and the status.
    pub fn name(self) -> &'static str {
        match self {
            Self::Trip => "trip",
            Self::MissBurst => "miss-burst",
            Self::SensorLoss => "sensor-loss",
            Self::Snapshot => "snapshot",
        }
    }
}

/// The flight recorder's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct FlightConfig {
    /// Seconds of every stream kept (default 10).
    pub seconds: f64,
    /// Seconds after the event written with it (of the `seconds` kept before).
    pub after_seconds: f64,
    /// Deadline misses plus stalls within one second that count as a burst.
    pub miss_burst: u64,
    /// Directory of the event files (`out/events`).
    pub dir: PathBuf,
    /// The sample rate (Hz).
    pub fs_hz: f64,
    /// What the files' settings record says.
    pub header: RecordingHeader,
}

impl Default for FlightConfig {
    fn default() -> Self {
        Self {
            seconds: 10.0,
            after_seconds: 2.0,
            miss_burst: DEFAULT_MISS_BURST,
            dir: PathBuf::from("out/events"),
            fs_hz: 20_000.0,
            header: RecordingHeader::default(),
        }
    }
}

/// Silence of the telemetry, with rt-loop alive, that is a sensor loss.
pub const SENSOR_LOSS_AFTER: std::time::Duration = std::time::Duration::from_millis(500);

/// Age of rt-loop's newest heartbeat (10 Hz) below which rt-loop counts as running: five
/// heartbeats, so that one late heartbeat of a loaded machine does not hide a loss, while an
/// rt-loop that ended is not taken for one that waits for samples.
pub const RT_ALIVE_WITHIN: std::time::Duration = std::time::Duration::from_millis(500);

/// The sensor-loss decision of the flight recorder ([`Cause::SensorLoss`]), apart from the
/// bus so that it can be tested with a clock the test sets: every time is a
/// `CLOCK_MONOTONIC` nanosecond count ([`bus::monotonic_ns`], the clock rt-loop stamps its
/// heartbeat with) passed in by the caller.
///
/// A loss is a silence of the telemetry longer than [`SENSOR_LOSS_AFTER`] while rt-loop's
/// heartbeat still comes (within [`RT_ALIVE_WITHIN`]) and the last sample was in a running
/// mode (not off): a set that stopped, or a loop that is off, is silent as well, and is no
/// event. One loss is one file: it is reported once, and again only after samples came back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SensorLossWatch {
    last_sample_ns: u64,
    noted: bool,
}

impl SensorLossWatch {
    /// A watch that counts the silence from `now_ns` (the session's start: no sample yet).
    pub fn new(now_ns: u64) -> Self {
        Self {
            last_sample_ns: now_ns,
            noted: false,
        }
    }

    /// Samples came at `now_ns`: the stream runs, and a later silence is a new loss.
    pub fn samples_came(&mut self, now_ns: u64) {
        self.last_sample_ns = now_ns;
        self.noted = false;
    }

    /// How long no sample has come.
    pub fn silent_ns(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.last_sample_ns)
    }

    /// Whether the silence at `now_ns` is a sensor loss not reported yet (then it is
    /// reported: the next call says `false` until samples came again). `rt_heartbeat_ns`
    /// is the publication time of rt-loop's newest heartbeat, `last_mode` the mode of the
    /// newest sample (`None`: none came).
    pub fn lost(
        &mut self,
        now_ns: u64,
        rt_heartbeat_ns: Option<u64>,
        last_mode: Option<u32>,
    ) -> bool {
        let silent = self.silent_ns(now_ns) > SENSOR_LOSS_AFTER.as_nanos() as u64;
        let rt_alive = rt_heartbeat_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < RT_ALIVE_WITHIN.as_nanos() as u64);
        let running = last_mode.is_some_and(|m| m != bus::Mode::Off.as_u32());
        if silent && rt_alive && running && !self.noted {
            self.noted = true;
            return true;
        }
        false
    }
}

/// Deadline misses, short sensor losses and stalls within a second that make a burst: 5 % of
/// the samples. One vCPU steal of this project's 2-core VMs (1-7 ms, several in 10 s:
/// BENCHMARKS.md) costs 20-140 misses; a file for each would say nothing the timing
/// histograms do not.
pub const DEFAULT_MISS_BURST: u64 = 1_000;

/// Events and heartbeats kept (far more than 10 s of them on a healthy set; on a noisy one
/// the oldest go first).
pub const FLIGHT_EVENTS: usize = 4096;
/// Heartbeats kept (10 Hz: 100 s).
pub const FLIGHT_STATUSES: usize = 1024;

/// rt-loop's interval histograms a second: four names (`period`, `transport`, `compute`,
/// `sample_to_command`), one interval a second.
pub const HISTOGRAMS_PER_SECOND: usize = 4;

/// Interval histograms the flight recorder keeps for a window of `seconds`: the window's
/// seconds and three more (the interval that began before the window, the one that ends
/// after it, and the wait for it), four a second. The default 10 s keep 52 (431 KB, a
/// message is 8 296 bytes); in lockstep the window's sample time passes faster than the
/// wall clock the intervals run on, so they cover more than the window.
pub fn flight_histograms(seconds: f64) -> usize {
    (seconds.ceil() as usize + 3) * HISTOGRAMS_PER_SECOND
}

/// How long a complete window waits for the interval histogram that covers its last
/// sample: rt-loop's intervals are 1 s long and its control thread publishes one within its
/// 10 ms pace of the interval's end, so it comes within about 1.01 s; 1.5 s leaves the margin
/// of a loaded machine. Past it (rt-loop stopped, or it never publishes) the file is closed
/// with the histograms that came.
pub const HISTOGRAM_WAIT: std::time::Duration = std::time::Duration::from_millis(1500);

/// The last file the flight recorder wrote or tried to, as the status views show it (the
/// terminal view, the web view's `/api/status`, the `--no-tui` line): the engineer looking
/// at a trip wants the file's name without searching stderr.
#[derive(Clone, Debug, PartialEq)]
pub struct LastFile {
    /// The cause.
    pub cause: Cause,
    /// The file.
    pub path: PathBuf,
    /// The event's sample.
    pub event_seq: u64,
    /// Samples in it, or why it was not written.
    pub result: Result<u64, String>,
}

/// A file the flight recorder wrote, or why it could not.
#[derive(Debug)]
pub struct Written {
    /// The cause.
    pub cause: Cause,
    /// The file.
    pub path: PathBuf,
    /// The event's sample.
    pub event_seq: u64,
    /// Samples in it, or the error.
    pub result: Result<u64, RecfileError>,
}

/// An event file whose window is written and that waits for the interval histogram that
/// covers its last sample ([`HISTOGRAM_WAIT`]): the samples went into it when the window was
/// complete (waiting with them in the ring would let the ring slide past the event), the
/// histograms are added as they come, and the file gets its name when it is closed.
#[derive(Debug)]
struct Finishing {
    writer: McapWriter,
    cause: Cause,
    path: PathBuf,
    event_seq: u64,
    /// Sample times of the window's first and last sample.
    first_ns: u64,
    last_ns: u64,
    /// The first error writing it (it is then closed as failed).
    error: Option<RecfileError>,
    /// When the wait began, and when a histogram covering `last_ns` was first seen (the
    /// caller's `CLOCK_MONOTONIC` ns, [`FlightRecorder::poll`]).
    since_ns: Option<u64>,
    covered_ns: Option<u64>,
}

impl Finishing {
    fn overlaps(&self, h: &TimingHistogramInterval) -> bool {
        h.end_ns >= self.first_ns && h.start_ns <= self.last_ns
    }

    fn add(&mut self, h: &TimingHistogramInterval) {
        if self.error.is_none() && self.overlaps(h) {
            self.error = self
                .writer
                .write_timing_histogram(&histogram_record(h))
                .err();
        }
    }

    fn close(self) -> Written {
        let result = match self.error {
            Some(e) => Err(e),
            None => self.writer.finish(),
        };
        Written {
            cause: self.cause,
            path: self.path,
            event_seq: self.event_seq,
            result,
        }
    }
}

/// A window asked for that waits for its after-part.
#[derive(Debug)]
struct Pending {
    cause: Cause,
    event_seq: u64,
    /// The last sample of the window.
    until_seq: u64,
    path: PathBuf,
}

/// The last seconds of every stream, in memory allocated once ([`FlightRecorder::bytes`]),
/// and the pending event: when its `after_seconds` have come in, the window around it goes
/// to `<dir>/<UTC>-<cause>.mcap`, with the interval histograms of its time (the file waits
/// for the one covering its end: [`HISTOGRAM_WAIT`]).
#[derive(Debug)]
pub struct FlightRecorder {
    config: FlightConfig,
    samples: FixedRing<SampleRecord>,
    events: FixedRing<LoopEvent>,
    statuses: FixedRing<RtLoopStatus>,
    /// rt-loop's interval histograms ([`flight_histograms`] of them). Never emptied, so
    /// it holds one once any came: an rt-loop that publishes them is waited for.
    histograms: FixedRing<TimingHistogramInterval>,
    pending: Option<Pending>,
    finishing: Option<Finishing>,
    /// Files closed and not yet taken ([`Self::take_written`]); at most two at a time.
    written: VecDeque<Written>,
    /// (time of a miss or stall, count) within the last second.
    misses: VecDeque<(u64, u64)>,
    last_status: Option<RtLoopStatus>,
    /// Files written (a count, not a list: the recorder's memory stays what it was at the
    /// start however many events come).
    files_written: u64,
    /// Files that could not be written.
    files_failed: u64,
    /// The newest file written or tried.
    last_file: Option<LastFile>,
    /// The newest sample when a file of each cause was last asked for (a burst or a loss
    /// again within `seconds` of it is part of what that file showed: not written again).
    last_trigger: [Option<u64>; 4],
}

impl FlightRecorder {
    /// Allocates the rings.
    pub fn new(config: FlightConfig) -> Result<Self, String> {
        if !(config.seconds.is_finite() && config.seconds > 0.0 && config.seconds <= 600.0) {
            return Err(format!(
                "--flight-seconds: between 0 and 600 s (got {})",
                config.seconds
            ));
        }
        if !(config.after_seconds.is_finite()
            && config.after_seconds >= 0.0
            && config.after_seconds < config.seconds)
        {
            return Err(format!(
                "--flight-after: at least 0 and less than --flight-seconds (got {})",
                config.after_seconds
            ));
        }
        let capacity = (config.seconds * config.fs_hz).ceil() as usize;
        Ok(Self {
            samples: FixedRing::new(capacity),
            events: FixedRing::new(FLIGHT_EVENTS),
            statuses: FixedRing::new(FLIGHT_STATUSES),
            histograms: FixedRing::new(flight_histograms(config.seconds)),
            pending: None,
            finishing: None,
            written: VecDeque::with_capacity(4),
            misses: VecDeque::with_capacity(256),
            last_status: None,
            files_written: 0,
            files_failed: 0,
            last_file: None,
            last_trigger: [None; 4],
            config,
        })
    }

    /// The bytes its rings hold at most (fixed at start).
    pub fn bytes(&self) -> usize {
        self.samples.capacity() * std::mem::size_of::<SampleRecord>()
            + FLIGHT_EVENTS * std::mem::size_of::<LoopEvent>()
            + FLIGHT_STATUSES * std::mem::size_of::<RtLoopStatus>()
            + self.histograms.capacity() * std::mem::size_of::<TimingHistogramInterval>()
    }

    /// The bytes of its ring of interval histograms (part of [`Self::bytes`]).
    pub fn histogram_bytes(&self) -> usize {
        self.histograms.capacity() * std::mem::size_of::<TimingHistogramInterval>()
    }

    /// Whether an event waits for its after-window, or its file for the histograms.
    pub fn pending(&self) -> Option<Cause> {
        self.pending
            .as_ref()
            .map(|p| p.cause)
            .or(self.finishing.as_ref().map(|f| f.cause))
    }

    /// Its settings.
    pub fn config(&self) -> &FlightConfig {
        &self.config
    }

    /// Event files written since the start.
    pub fn files_written(&self) -> u64 {
        self.files_written
    }

    /// Event files that could not be written.
    pub fn files_failed(&self) -> u64 {
        self.files_failed
    }

    /// The newest event file written or tried.
    pub fn last_file(&self) -> Option<&LastFile> {
        self.last_file.as_ref()
    }

    /// The status in one phrase, the same in the terminal view and the `--no-tui` line:
    /// what waits, how many files were written, and the newest one (cause, sample, path).
    pub fn status_text(&self) -> String {
        use std::fmt::Write as _;
        let mut text = String::from("flight recorder: ");
        if let Some(cause) = self.pending() {
            let _ = write!(text, "{} pending, ", cause.name());
        }
        let n = self.files_written;
        let _ = write!(text, "{n} event file{}", if n == 1 { "" } else { "s" });
        if self.files_failed > 0 {
            let _ = write!(text, " ({} not written)", self.files_failed);
        }
        match &self.last_file {
            None => {
                let _ = write!(text, " in {}", self.config.dir.display());
            }
            Some(f) => {
                let _ = write!(text, "; last: {} (seq {}) ", f.cause.name(), f.event_seq);
                match &f.result {
                    Ok(samples) => {
                        let _ = write!(text, "-> {} ({samples} samples)", f.path.display());
                    }
                    Err(e) => {
                        let _ = write!(text, "not written: {e}");
                    }
                }
            }
        }
        text
    }

    /// Keeps one sample. When it completes a pending event's window, the window is
    /// written: closed at once if no interval histograms come (none did so far), else kept
    /// open for the one covering its end ([`Self::poll`]). Returns a file closed now.
    pub fn push_sample(&mut self, s: SampleRecord) -> Option<Written> {
        let seq = s.seq;
        self.samples.push(s);
        match &self.pending {
            Some(p) if seq >= p.until_seq => {
                self.write_window_of_pending(!self.histograms.is_empty())
            }
            _ => None,
        }
    }

    /// Keeps one of rt-loop's interval histograms (and adds it to a file waiting for it).
    pub fn push_histogram(&mut self, h: &TimingHistogramInterval) {
        self.histograms.push(*h);
        if let Some(f) = self.finishing.as_mut() {
            f.add(h);
        }
    }

    /// Closes a file waiting for its histograms once the interval covering its last sample
    /// came (one poll later, so that the interval's other histograms, published with it,
    /// came too) or [`HISTOGRAM_WAIT`] has passed; `now_ns` is `CLOCK_MONOTONIC`. Returns
    /// the file closed.
    pub fn poll(&mut self, now_ns: u64) -> Option<Written> {
        let f = self.finishing.as_mut()?;
        let since = *f.since_ns.get_or_insert(now_ns);
        if self.histograms.iter().any(|h| h.end_ns >= f.last_ns) {
            let covered = *f.covered_ns.get_or_insert(now_ns);
            if now_ns > covered {
                return self.close_finishing();
            }
        }
        if now_ns.saturating_sub(since) >= HISTOGRAM_WAIT.as_nanos() as u64 {
            return self.close_finishing();
        }
        None
    }

    /// A file closed earlier and not returned then (a window completed while another file
    /// still waited: that one was closed first).
    pub fn take_written(&mut self) -> Option<Written> {
        self.written.pop_front()
    }

    fn close_finishing(&mut self) -> Option<Written> {
        let written = self.finishing.take()?.close();
        self.note(&written);
        Some(written)
    }

    fn note(&mut self, written: &Written) {
        match &written.result {
            Ok(_) => self.files_written += 1,
            Err(_) => self.files_failed += 1,
        }
        self.last_file = Some(LastFile {
            cause: written.cause,
            path: written.path.clone(),
            event_seq: written.event_seq,
            result: written
                .result
                .as_ref()
                .map(|n| *n)
                .map_err(ToString::to_string),
        });
    }

    /// Keeps one event; a trip, or a burst of stalls, triggers a file.
    pub fn push_event(&mut self, e: &LoopEvent) {
        self.events.push(*e);
        match EventKind::try_from(e.kind) {
            Ok(EventKind::Trip) => {
                self.trigger(Cause::Trip, e.first_seq);
            }
            Ok(EventKind::Stall) => self.note_misses(e.time_ns, 1, e.first_seq),
            _ => {}
        }
    }

    fn note_misses(&mut self, time_ns: u64, count: u64, seq: u64) {
        if self.misses.len() == 256 {
            self.misses.pop_front();
        }
        self.misses.push_back((time_ns, count));
        while self
            .misses
            .front()
            .is_some_and(|(t, _)| time_ns.saturating_sub(*t) > 1_000_000_000)
        {
            self.misses.pop_front();
        }
        let total: u64 = self.misses.iter().map(|(_, n)| n).sum();
        if total >= self.config.miss_burst {
            self.misses.clear();
            self.trigger(Cause::MissBurst, seq);
        }
    }

    /// Keeps one heartbeat; its deadline misses and short sensor losses (a sensor timeout:
    /// 0 A for a few periods) count towards a burst.
    pub fn push_status(&mut self, s: &RtLoopStatus) {
        if let Some(last) = self.last_status {
            if s.status_seq == last.status_seq {
                return;
            }
            let missed = s.deadline_misses.saturating_sub(last.deadline_misses)
                + s.sensor_losses.saturating_sub(last.sensor_losses);
            if missed > 0 {
                self.note_misses(s.published_ns, missed, s.last_seq);
            }
        }
        self.last_status = Some(*s);
        self.statuses.push(*s);
    }

    /// Asks for a file around `seq` (the newest sample if 0); returns the file and the
    /// sample it is centred on. An event while one waits is part of the same window (the
    /// first cause names the file).
    pub fn trigger(&mut self, cause: Cause, seq: u64) -> (PathBuf, u64) {
        if let Some(p) = &self.pending {
            return (p.path.clone(), p.event_seq);
        }
        let seq = if seq == 0 {
            self.samples.back().map_or(0, |s| s.seq)
        } else {
            seq
        };
        let held_off = matches!(cause, Cause::MissBurst | Cause::SensorLoss)
            && self.last_trigger[cause as usize].is_some_and(|last| {
                seq.saturating_sub(last) < (self.config.seconds * self.config.fs_hz) as u64
            });
        if held_off {
            return (PathBuf::new(), seq);
        }
        self.last_trigger[cause as usize] = Some(seq);
        let after = (self.config.after_seconds * self.config.fs_hz).round() as u64;
        let path = self
            .config
            .dir
            .join(format!("{}-{}.mcap", utc_stamp(), cause.name()));
        self.pending = Some(Pending {
            cause,
            event_seq: seq,
            until_seq: seq + after,
            path: path.clone(),
        });
        (path, seq)
    }

    /// Ends the pending event's window at what came (the telemetry stopped: a sensor loss,
    /// the I/O process ended) and writes it; like a complete window, it waits for the
    /// interval histogram covering its last sample ([`Self::poll`]). Returns a file closed
    /// now.
    pub fn end_window(&mut self) -> Option<Written> {
        self.write_window_of_pending(!self.histograms.is_empty())
    }

    /// Whether an event's window waits for samples (not a file for its histograms).
    pub fn awaits_samples(&self) -> bool {
        self.pending.is_some()
    }

    /// Writes and closes now (the set stopped): a file waiting for its histograms, then the
    /// pending event's window, also when its after-window is not complete. Returns the last
    /// file closed; one closed before it is kept for [`Self::take_written`].
    pub fn write_pending(&mut self) -> Option<Written> {
        let waiting = self.close_finishing();
        match self.write_window_of_pending(false) {
            Some(written) => {
                self.written.extend(waiting);
                Some(written)
            }
            None => waiting,
        }
    }

    /// Writes the pending window; closes it at once unless `wait` (then it waits for its
    /// histograms in `finishing`). A file that waited already is closed first (kept for
    /// [`Self::take_written`]).
    fn write_window_of_pending(&mut self, wait: bool) -> Option<Written> {
        let Pending {
            cause,
            event_seq,
            path,
            ..
        } = self.pending.take()?;
        if let Some(earlier) = self.close_finishing() {
            self.written.push_back(earlier);
        }
        let finishing = match self.write_window(&path, cause, event_seq) {
            Ok(f) => f,
            Err(e) => {
                let written = Written {
                    cause,
                    path,
                    event_seq,
                    result: Err(e),
                };
                self.note(&written);
                return Some(written);
            }
        };
        let covered = self
            .histograms
            .iter()
            .any(|h| h.end_ns >= finishing.last_ns);
        self.finishing = Some(finishing);
        if wait && !covered {
            return None;
        }
        self.close_finishing()
    }

    /// Creates the window's file and writes every stream the rings hold around the event,
    /// with the interval histograms that overlap its samples' time; the file stays open
    /// (`.partial`) for those still to come.
    fn write_window(
        &self,
        path: &Path,
        cause: Cause,
        event_seq: u64,
    ) -> Result<Finishing, RecfileError> {
        std::fs::create_dir_all(&self.config.dir).map_err(|e| RecfileError {
            path: path.to_path_buf(),
            kind: recfile::ErrorKind::Write(e),
        })?;
        let mut header = self.config.header.clone();
        header.writer = "analyzer flight recorder".into();
        header.cause = format!("{} at seq {event_seq}", cause.name());
        let mut w = McapWriter::create(path, &header)?;
        let first_time = self.samples.front().map_or(0, |s| s.time_ns);
        let mut block = Vec::with_capacity(bus::TELEMETRY_BATCH_LEN);
        for s in self.samples.iter() {
            block.push(*s);
            if block.len() == bus::TELEMETRY_BATCH_LEN {
                w.write_block(&block)?;
                block.clear();
            }
        }
        w.write_block(&block)?;
        for e in self.events.iter() {
            if e.time_ns >= first_time {
                w.write_event(&event_record(e))?;
            }
        }
        if cause == Cause::Snapshot || cause == Cause::SensorLoss || cause == Cause::MissBurst {
            w.write_event(&EventRecord {
                kind: if cause == Cause::Snapshot {
                    "snapshot".into()
                } else {
                    cause.name().replace('-', "_")
                },
                first_seq: event_seq,
                time_ns: self
                    .samples
                    .iter()
                    .find(|s| s.seq >= event_seq)
                    .map_or(0, |s| s.time_ns),
                ..EventRecord::default()
            })?;
        }
        for s in self.statuses.iter() {
            if s.published_ns >= first_time {
                w.write_timing(s.published_ns, &timing_snapshot(s))?;
            }
        }
        let mut finishing = Finishing {
            writer: w,
            cause,
            path: path.to_path_buf(),
            event_seq,
            first_ns: first_time,
            last_ns: self.samples.back().map_or(0, |s| s.time_ns),
            error: None,
            since_ns: None,
            covered_ns: None,
        };
        for h in self.histograms.iter() {
            finishing.add(h);
        }
        match finishing.error.take() {
            Some(e) => Err(e),
            None => Ok(finishing),
        }
    }
}

/// The wall-clock time as `YYYYMMDDTHHMMSS.mmmZ` (UTC), for file names.
pub fn utc_stamp() -> String {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    let secs = now.as_secs();
    let (days, rest) = (secs / 86_400, secs % 86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}T{:02}{:02}{:02}.{:03}Z",
        rest / 3600,
        rest / 60 % 60,
        rest % 60,
        now.subsec_millis()
    )
}

/// A flight recorder of 0.01 s writing into a fresh directory of its own (`tag` and the
/// process id), for the tests of the views that show it.
#[cfg(test)]
pub(crate) fn test_recorder(tag: &str) -> (FlightRecorder, PathBuf) {
    let dir = std::env::temp_dir().join(format!("flight-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let recorder = FlightRecorder::new(FlightConfig {
        seconds: 0.01,
        after_seconds: 0.0,
        dir: dir.clone(),
        ..FlightConfig::default()
    })
    .unwrap();
    (recorder, dir)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::TripReason;

    fn sample(seq: u64) -> SampleRecord {
        SampleRecord {
            seq,
            time_ns: seq * 50_000,
            measurement_um: seq as f64 * 1e-3,
            mode: 2,
            ..SampleRecord::default()
        }
    }

    /// Pushes the samples `seqs`, checking that none of them completes a file (`why` says
    /// why none may).
    fn push_samples_completing_none(
        fr: &mut FlightRecorder,
        seqs: impl IntoIterator<Item = u64>,
        why: &str,
    ) {
        for seq in seqs {
            assert!(
                fr.push_sample(sample(seq)).is_none(),
                "a file was completed at sample {seq}: {why}"
            );
        }
    }

    /// The path `flight-<name>-<pid>` in the temporary directory, for one test, with
    /// nothing there (whatever an earlier run left is removed; the recorder makes it).
    fn empty_temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("flight-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    /// A recorder of 0.05 s (1000 samples at 20 kHz), 0.01 s after the event, writing into
    /// `dir`.
    fn small_recorder(dir: &Path) -> FlightRecorder {
        FlightRecorder::new(FlightConfig {
            seconds: 0.05,
            after_seconds: 0.01,
            dir: dir.to_path_buf(),
            header: RecordingHeader {
                sample_rate_hz: 20_000.0,
                ..RecordingHeader::default()
            },
            ..FlightConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn the_fixed_ring_keeps_the_newest_in_order() {
        let mut ring = FixedRing::<u64>::new(3);
        assert!(ring.is_empty() && ring.front().is_none() && ring.back().is_none());
        ring.push(1);
        ring.push(2);
        assert_eq!(ring.iter().copied().collect::<Vec<_>>(), [1, 2]);
        for v in 3..=7 {
            ring.push(v);
        }
        assert_eq!(ring.iter().copied().collect::<Vec<_>>(), [5, 6, 7]);
        assert_eq!(
            (ring.front(), ring.back(), ring.len()),
            (Some(&5), Some(&7), 3)
        );
    }

    #[test]
    fn the_stamp_is_a_utc_time() {
        let s = utc_stamp();
        assert_eq!(s.len(), "20261224T031500.123Z".len(), "{s}");
        assert!(
            s.starts_with("20") && s.ends_with('Z') && s.as_bytes()[8] == b'T',
            "{s}"
        );
    }

    #[test]
    fn a_trip_writes_the_window_around_it_once_the_after_part_came() {
        let dir = empty_temp_dir("trip");
        let mut fr = small_recorder(&dir);
        assert_eq!(fr.samples.capacity(), 1000);
        push_samples_completing_none(&mut fr, 1..=3000, "nothing was triggered");
        fr.push_event(&LoopEvent {
            event_seq: 1,
            kind: EventKind::Trip.into(),
            mode: 2,
            first_seq: 3000,
            time_ns: 3000 * 50_000,
            detail: TripReason::OutOfRange as u32,
            ..LoopEvent::default()
        });
        assert_eq!(fr.pending(), Some(Cause::Trip));
        push_samples_completing_none(&mut fr, 3001..3200, "the window ends at 3200");
        let written = fr
            .push_sample(sample(3200))
            .expect("the after-window is complete");
        assert_eq!(written.result.as_ref().unwrap(), &1000);
        assert!(written.path.to_str().unwrap().ends_with("-trip.mcap"));
        let back = recfile::mcap::read_mcap(&written.path).unwrap();
        assert_eq!(back.samples.first().unwrap().seq, 2201);
        assert_eq!(back.samples.last().unwrap().seq, 3200);
        assert!(back.samples.iter().any(|s| s.seq == 3000));
        assert_eq!(back.events.len(), 1);
        assert_eq!(back.events[0].reason.as_deref(), Some("out-of-range"));
        assert!(back.header.cause.contains("trip at seq 3000"));
        // Memory is what was allocated at the start.
        assert!(fr.samples.capacity() == 1000 && fr.samples.len() == 1000);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// One interval of rt-loop's `name` histogram, `count` values, encoded as rt-loop does.
    fn interval(
        seq: u64,
        name: &str,
        start_ns: u64,
        end_ns: u64,
        count: u64,
    ) -> TimingHistogramInterval {
        let mut h = realtime::timing::TimingHistogram::new();
        for k in 0..count {
            h.record(40_000 + k % 20_000);
        }
        let mut encoder = realtime::timing::V2Encoder::new();
        let mut message = TimingHistogramInterval {
            interval_seq: seq,
            start_ns,
            end_ns,
            total_count: h.count(),
            max_ns: h.histogram().max(),
            ..TimingHistogramInterval::default()
        };
        message.set_name(name).unwrap();
        assert!(message.set_encoding(encoder.encode(&h).unwrap()));
        message
    }

    /// Counts of a recorded histogram, decoded from its base64 as any HdrHistogram
    /// library would.
    fn decoded_count(record: &recfile::mcap::HistogramRecord) -> u64 {
        use base64::Engine as _;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(record.histogram.as_deref().unwrap())
            .unwrap();
        realtime::timing::decode_v2(&bytes).unwrap().len()
    }

    const NAMES: [&str; 2] = ["period", "compute"];

    /// A recorder of 0.05 s (1000 samples), 0.01 s after the event, that has seen rt-loop's
    /// histograms: intervals of 20 ms (sample times `seq · 50 µs`), two names each.
    fn recorder_with_histograms(dir: &Path) -> FlightRecorder {
        let mut fr = small_recorder(dir);
        for seq in 1..=3000 {
            assert!(fr.push_sample(sample(seq)).is_none());
            // An interval ends every 400 samples (20 ms).
            if seq % 400 == 0 {
                push_intervals(&mut fr, seq / 400, seq);
            }
        }
        fr
    }

    /// Interval `interval_seq` of both histograms ([`NAMES`]): the 400 samples (20 ms) up to
    /// sample `last_seq`.
    fn push_intervals(fr: &mut FlightRecorder, interval_seq: u64, last_seq: u64) {
        for name in NAMES {
            fr.push_histogram(&interval(
                interval_seq,
                name,
                (last_seq - 400) * 50_000,
                last_seq * 50_000,
                400,
            ));
        }
    }

    #[test]
    fn an_event_file_waits_for_the_histogram_covering_its_window_and_holds_those_of_its_window() {
        let dir = empty_temp_dir("hist");
        let mut fr = recorder_with_histograms(&dir);
        let (path, _) = fr.trigger(Cause::Trip, 3000);
        // The window is complete at 3200: it waits for its histograms.
        push_samples_completing_none(&mut fr, 3001..=3200, "it waits for its histograms");
        // The samples are written, under the temporary name until it is closed.
        assert!(!path.exists());
        assert_eq!(fr.pending(), Some(Cause::Trip));
        let t0 = 1_000_000_000_000;
        assert!(fr.poll(t0).is_none());
        assert!(
            fr.poll(t0 + 500_000_000).is_none(),
            "the interval has not come"
        );
        // The interval covering samples 2801..=3200 (its end is the window's last sample).
        push_intervals(&mut fr, 8, 3200);
        assert!(
            fr.poll(t0 + 500_000_001).is_none(),
            "one poll for the rest of the interval"
        );
        let written = fr.poll(t0 + 505_000_000).expect("closed");
        assert_eq!(written.result.as_ref().unwrap(), &1000);
        assert!(path.exists());
        let back = recfile::mcap::read_mcap(&path).unwrap();
        let window = (
            back.samples[0].time_ns,
            back.samples.last().unwrap().time_ns,
        );
        assert_eq!(back.samples[0].seq, 2201);
        // Intervals 6 (2000..2400), 7 and 8 overlap samples 2201..=3200; 5 and before do not.
        let mut got: Vec<(u64, &str)> = back
            .timing_histograms
            .iter()
            .map(|h| (h.interval_seq, h.name.as_str()))
            .collect();
        got.sort_unstable();
        assert_eq!(
            got,
            [
                (6, "compute"),
                (6, "period"),
                (7, "compute"),
                (7, "period"),
                (8, "compute"),
                (8, "period")
            ]
        );
        for h in &back.timing_histograms {
            assert!(h.end_ns >= window.0 && h.start_ns <= window.1, "{h:?}");
            assert_eq!((h.total_count, decoded_count(h)), (400, 400));
        }
        assert!(fr.poll(t0 + 600_000_000).is_none() && fr.pending().is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_event_file_is_closed_after_the_wait_when_its_histogram_does_not_come() {
        let dir = empty_temp_dir("wait");
        let mut fr = recorder_with_histograms(&dir);
        let (path, _) = fr.trigger(Cause::Snapshot, 3000);
        push_samples_completing_none(&mut fr, 3001..=3200, "it waits for its histograms");
        let t0 = 5_000_000_000;
        assert!(fr.poll(t0).is_none());
        let wait = HISTOGRAM_WAIT.as_nanos() as u64;
        assert!(fr.poll(t0 + wait - 1).is_none());
        let written = fr.poll(t0 + wait).expect("closed after the wait");
        assert!(written.result.is_ok() && path.exists());
        let back = recfile::mcap::read_mcap(&path).unwrap();
        assert_eq!(
            back.timing_histograms.len(),
            4,
            "intervals 6 and 7, what came"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_window_completed_while_a_file_waits_closes_that_file_first() {
        let dir = empty_temp_dir("two");
        let mut fr = recorder_with_histograms(&dir);
        let (first, _) = fr.trigger(Cause::Trip, 3000);
        for seq in 3001..=3200 {
            fr.push_sample(sample(seq));
        }
        let (second, _) = fr.trigger(Cause::Snapshot, 3300);
        assert_ne!(first, second);
        push_samples_completing_none(&mut fr, 3201..=3499, "the second window ends at 3500");
        // The second window is complete: the first file is closed (taken later), the
        // second waits.
        assert!(fr.push_sample(sample(3500)).is_none());
        let closed = fr.take_written().expect("the first file");
        assert_eq!(
            (closed.cause, closed.path.as_path()),
            (Cause::Trip, first.as_path())
        );
        assert!(first.exists() && !second.exists());
        // The set stops: the waiting one is written as it is.
        let last = fr.write_pending().expect("the second file");
        assert_eq!(last.path, second);
        assert!(second.exists() && fr.take_written().is_none());
        assert_eq!(fr.files_written(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_window_ended_by_silence_waits_for_its_histograms_too() {
        let dir = empty_temp_dir("end");
        let mut fr = recorder_with_histograms(&dir);
        let (path, _) = fr.trigger(Cause::SensorLoss, 0);
        assert!(fr.awaits_samples());
        // No sample comes any more: the window is what came.
        assert!(
            fr.end_window().is_none(),
            "waits for the interval covering sample 3000"
        );
        assert!(!fr.awaits_samples() && fr.pending() == Some(Cause::SensorLoss));
        push_intervals(&mut fr, 8, 3200);
        assert!(fr.poll(7).is_none());
        let written = fr.poll(8).expect("closed once the interval came");
        assert_eq!(written.result.unwrap(), 1000);
        let back = recfile::mcap::read_mcap(&path).unwrap();
        assert_eq!(back.samples.last().unwrap().seq, 3000);
        assert!(back.timing_histograms.iter().any(|h| h.interval_seq == 8));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_recorders_memory_is_fixed_and_its_histograms_are_part_of_it() {
        let fr = FlightRecorder::new(FlightConfig::default()).unwrap();
        assert_eq!(fr.histograms.capacity(), 52);
        assert_eq!(std::mem::size_of::<TimingHistogramInterval>(), 8_296);
        assert_eq!(fr.histogram_bytes(), 52 * 8_296);
        println!(
            "flight recorder of 10 s: {} bytes, of which {} the interval histograms",
            fr.bytes(),
            fr.histogram_bytes()
        );
        assert_eq!(
            FlightRecorder::new(FlightConfig {
                seconds: 600.0,
                ..FlightConfig::default()
            })
            .unwrap()
            .histogram_bytes(),
            603 * 4 * 8_296
        );
    }

    #[test]
    fn a_burst_of_stalls_triggers_and_single_ones_do_not() {
        let mut fr = burst_recorder(3);
        let stall = |seq: u64, time_ns: u64| LoopEvent {
            kind: EventKind::Stall.into(),
            first_seq: seq,
            time_ns,
            ..LoopEvent::default()
        };
        fr.push_event(&stall(10, 0));
        fr.push_event(&stall(20, 2_000_000_000));
        fr.push_event(&stall(30, 4_000_000_000));
        assert_eq!(fr.pending(), None);
        fr.push_event(&stall(40, 4_100_000_000));
        fr.push_event(&stall(50, 4_200_000_000));
        assert_eq!(fr.pending(), Some(Cause::MissBurst));
    }

    /// A heartbeat at `t_ms` with rt-loop's counters so far.
    fn heartbeat(status_seq: u64, t_ms: u64, misses: u64, losses: u64) -> RtLoopStatus {
        RtLoopStatus {
            status_seq,
            published_ns: t_ms * 1_000_000,
            last_seq: t_ms * 20,
            deadline_misses: misses,
            sensor_losses: losses,
            ..RtLoopStatus::default()
        }
    }

    fn burst_recorder(miss_burst: u64) -> FlightRecorder {
        FlightRecorder::new(FlightConfig {
            miss_burst,
            dir: std::env::temp_dir(),
            ..FlightConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn deadline_misses_below_the_burst_within_a_second_do_not_trigger() {
        let mut fr = burst_recorder(100);
        // The first heartbeat is the base: the misses before the analyzer came are not a
        // burst now.
        fr.push_status(&heartbeat(1, 10_000, 5_000, 40));
        fr.push_status(&heartbeat(2, 10_100, 5_050, 40));
        fr.push_status(&heartbeat(3, 10_200, 5_080, 49));
        assert_eq!(fr.pending(), None, "99 in 0.2 s, the burst is 100");
        // rt-loop restarted: its counters start again, nothing is counted from the drop.
        fr.push_status(&heartbeat(4, 10_300, 0, 0));
        assert_eq!(fr.pending(), None);
    }

    #[test]
    fn deadline_misses_and_sensor_losses_at_the_burst_trigger_a_miss_burst() {
        let mut fr = burst_recorder(100);
        fr.push_status(&heartbeat(1, 10_000, 0, 0));
        fr.push_status(&heartbeat(2, 10_100, 60, 0));
        assert_eq!(fr.pending(), None);
        fr.push_status(&heartbeat(3, 10_200, 90, 10));
        assert_eq!(fr.pending(), Some(Cause::MissBurst));
        // Centred on the newest sample the burst's heartbeat names.
        assert_eq!(fr.pending.as_ref().unwrap().event_seq, 10_200 * 20);
        assert!(
            fr.pending
                .as_ref()
                .unwrap()
                .path
                .to_str()
                .unwrap()
                .ends_with("-miss-burst.mcap"),
            "{:?}",
            fr.pending
        );
    }

    #[test]
    fn deadline_misses_spread_over_more_than_a_second_do_not_trigger() {
        let mut fr = burst_recorder(100);
        fr.push_status(&heartbeat(1, 10_000, 0, 0));
        // 60 and 60, 1.1 s apart: 120 in all, never 100 within a second.
        fr.push_status(&heartbeat(2, 10_100, 60, 0));
        fr.push_status(&heartbeat(3, 11_200, 120, 0));
        assert_eq!(fr.pending(), None);
        // Then, from 1.1 s after those, 20 every 0.3 s for 3 s: 200 in all, at most 80
        // within any second.
        let mut misses = 120;
        for k in 0..10 {
            misses += 20;
            fr.push_status(&heartbeat(4 + k, 12_300 + 300 * k, misses, 0));
        }
        assert_eq!(fr.pending(), None);
    }

    #[test]
    fn a_repeated_heartbeat_is_counted_and_kept_once() {
        let mut fr = burst_recorder(100);
        fr.push_status(&heartbeat(1, 10_000, 0, 0));
        let second = heartbeat(2, 10_100, 60, 0);
        // `receive_latest` hands the same heartbeat to every poll until the next comes.
        for _ in 0..5 {
            fr.push_status(&second);
        }
        assert_eq!(fr.pending(), None, "60 misses, not 300");
        assert_eq!(fr.statuses.len(), 2, "one timing snapshot per heartbeat");
        fr.push_status(&heartbeat(3, 10_200, 99, 0));
        assert_eq!(fr.pending(), None, "99 misses in all");
        fr.push_status(&heartbeat(4, 10_300, 100, 0));
        assert_eq!(fr.pending(), Some(Cause::MissBurst));
    }

    const MS: u64 = 1_000_000;
    /// A running mode (track).
    const TRACK: Option<u32> = Some(3);

    #[test]
    fn a_sensor_loss_is_reported_once_per_loss() {
        let t0 = 100_000 * MS;
        let mut w = SensorLossWatch::new(t0);
        w.samples_came(t0);
        // rt-loop's heartbeat keeps coming (10 Hz), the samples do not.
        let rt = |now: u64| Some(now - now % (100 * MS));
        assert!(!w.lost(t0 + 400 * MS, rt(t0 + 400 * MS), TRACK), "not yet");
        assert!(w.lost(t0 + 600 * MS, rt(t0 + 600 * MS), TRACK));
        for k in 7..50 {
            let now = t0 + k * 100 * MS;
            assert!(!w.lost(now, rt(now), TRACK), "the same loss, at {k}00 ms");
        }
        assert_eq!(w.silent_ns(t0 + 5_000 * MS), 5_000 * MS);
        // The samples came back and stopped again: a second loss.
        let t1 = t0 + 6_000 * MS;
        w.samples_came(t1);
        assert!(!w.lost(t1 + 300 * MS, rt(t1 + 300 * MS), TRACK));
        assert!(w.lost(t1 + 501 * MS, rt(t1 + 501 * MS), TRACK));
        assert!(!w.lost(t1 + 900 * MS, rt(t1 + 900 * MS), TRACK));
    }

    #[test]
    fn no_sensor_loss_while_the_loop_is_off_or_rt_loop_is_gone() {
        let t0 = 100_000 * MS;
        let now = t0 + 2_000 * MS;
        let mut w = SensorLossWatch::new(t0);
        w.samples_came(t0);
        let off = Some(bus::Mode::Off.as_u32());
        assert!(!w.lost(now, Some(now - 50 * MS), off), "the loop is off");
        assert!(
            !w.lost(now, Some(now - 50 * MS), None),
            "no sample ever came"
        );
        assert!(!w.lost(now, None, TRACK), "no heartbeat from rt-loop");
        assert!(
            !w.lost(now, Some(now - 600 * MS), TRACK),
            "rt-loop ended too: the set stopped"
        );
        // None of these used up the report: the loss, once it is one, is reported.
        assert!(w.lost(now, Some(now - 50 * MS), TRACK));
    }

    #[test]
    fn no_sensor_loss_while_samples_flow() {
        let t0 = 100_000 * MS;
        let mut w = SensorLossWatch::new(t0);
        // 10 s of polls every 10 ms; a batch every 1 ms, so most polls find one, and a
        // hiccup of 400 ms every 2 s (a slow I/O process, not a lost one).
        for k in 0..1_000u64 {
            let now = t0 + k * 10 * MS;
            if k % 200 < 160 {
                w.samples_came(now);
            } else {
                assert!(!w.lost(now, Some(now - 20 * MS), TRACK), "poll {k}");
            }
        }
    }

    #[test]
    fn a_file_not_written_is_counted_and_said() {
        let blocker = std::env::temp_dir().join(format!("flight-blocker-{}", std::process::id()));
        std::fs::write(&blocker, "a file, not a directory").unwrap();
        let mut fr = FlightRecorder::new(FlightConfig {
            seconds: 0.01,
            after_seconds: 0.0,
            dir: blocker.join("events"),
            ..FlightConfig::default()
        })
        .unwrap();
        fr.push_sample(sample(1));
        fr.trigger(Cause::Trip, 1);
        assert!(fr.write_pending().unwrap().result.is_err());
        assert_eq!((fr.files_written(), fr.files_failed()), (0, 1));
        let last = fr.last_file().unwrap();
        assert_eq!((last.cause, last.event_seq), (Cause::Trip, 1));
        let text = fr.status_text();
        assert!(
            text.contains("0 event files (1 not written); last: trip (seq 1) not written:"),
            "{text}"
        );
        std::fs::remove_file(&blocker).unwrap();
    }

    #[test]
    fn bad_settings_are_refused_naming_the_flag() {
        let no_window = FlightConfig {
            seconds: 0.0,
            ..FlightConfig::default()
        };
        let after_longer_than_window = FlightConfig {
            after_seconds: 20.0,
            ..FlightConfig::default()
        };
        for (config, flag) in [
            (no_window, "--flight-seconds"),
            (after_longer_than_window, "--flight-after"),
        ] {
            let e = FlightRecorder::new(config).unwrap_err();
            assert!(e.contains(flag), "{e}");
        }
    }
}
