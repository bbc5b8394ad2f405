//! Loop timing in HDR histograms, allocation-free on record, with HdrHistogram
//! interval logs written off the RT thread.
//!
//! # Fixed range, no auto-resize
//! Every histogram covers 1 ns .. 10 s at 3 significant digits (≈ 0.1 % value
//! resolution, ~200 KiB of counters) and is created at start-up. Auto-resize is
//! off, so [`TimingHistogram::record`] is an index computation and an add: it can
//! never allocate, not even on the outlier that would have needed a resize. Values
//! above 10 s are recorded as 10 s and counted in [`TimingHistogram::saturated`].
//!
//! # Interval logging without serialising on the RT thread
//! Serialising and deflating a histogram takes ~100 µs and allocates, so the RT
//! thread must never do it. [`interval_channel`] gives the RT thread an
//! [`IntervalRecorder`] that owns the *active* [`TimingSet`], and a non-RT thread
//! an [`IntervalCollector`]. Two sets circulate: at each interval edge the RT
//! thread swaps its active set with the *spare* one and leaves the full one in a
//! *filled* ring; the logger takes it, writes it, resets it and returns it on
//! the *spare* ring. Both are single-producer single-consumer rings (rtrb): a
//! push or pop is a few atomic loads and stores, never a lock, a wait or a
//! syscall. A full ring or a missing spare just defers the rotation to the
//! next tick, making that interval slightly longer (the written interval
//! carries its true start and end). Moving a `TimingSet` through a ring moves
//! a few pointers; nothing is allocated or freed on the RT thread. At the end,
//! [`IntervalRecorder::finish`] hands over the last partial interval.
//!
//! The simpler alternative (the RT thread keeps its histograms and the whole-run
//! log is written after the loop) is [`HlogWriter::write_set`] called once at exit.
//!
//! # Log format
//! `.hlog` files are HdrHistogram interval logs as written by the Java
//! `HistogramLogWriter` and read by `HistogramLogProcessor`: a
//! `#[Histogram log format version 1.3]` comment, `#[StartTime: <s> (seconds since
//! epoch)]` and `#[BaseTime: ...]` headers (interval timestamps are seconds since
//! StartTime), the CSV legend line, then one line per histogram
//! `Tag=<name>,<start>,<length>,<max>,<base64 V2-deflate histogram>`.
//! **Values are in ns.** The `Interval_Max` column uses a max-value divisor of
//! 1.0, i.e. it is in ns too (Java's writer defaults to 1e6, i.e. ms); tools decode
//! the histogram itself and ignore that column. Every histogram of a set is
//! *tagged* with its name, so `HistogramLogProcessor -i run.hlog -tag lateness
//! -outputValueUnitRatio 1000` prints the `lateness` percentiles in µs (it
//! processes only untagged intervals without `-tag`).

use crate::clock::NS_PER_SEC;
use base64::Engine as _;
use hdrhistogram::Histogram;
use hdrhistogram::serialization::interval_log::{
    IntervalLogIterator, IntervalLogWriterBuilder, LogEntry, Tag,
};
use hdrhistogram::serialization::{Serializer as _, V2DeflateSerializer};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::io::{self, Write};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

/// Lowest discernible value (ns).
pub const LOWEST_NS: u64 = 1;
/// Highest trackable value (ns): 10 s. Larger values saturate to this.
pub const HIGHEST_NS: u64 = 10 * NS_PER_SEC;
/// Significant decimal digits.
pub const SIGNIFICANT_FIGURES: u8 = 3;

/// A fixed-range (1 ns .. 10 s, 3 digits, no auto-resize) histogram of ns values.
#[derive(Debug, Clone)]
pub struct TimingHistogram {
    hist: Histogram<u64>,
    saturated: u64,
}

impl Default for TimingHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl TimingHistogram {
    /// Allocates the histogram (start-up only).
    pub fn new() -> Self {
        let hist = Histogram::new_with_bounds(LOWEST_NS, HIGHEST_NS, SIGNIFICANT_FIGURES)
            .expect("constant histogram bounds are valid");
        debug_assert!(!hist.is_auto_resize());
        Self { hist, saturated: 0 }
    }

    /// Records one value in ns. Never allocates; values above 10 s are recorded as
    /// 10 s and counted in [`Self::saturated`], 0 is recorded in the lowest bucket.
    #[inline]
    pub fn record(&mut self, value_ns: u64) {
        let v = if value_ns > HIGHEST_NS {
            self.saturated += 1;
            HIGHEST_NS
        } else {
            value_ns
        };
        self.hist.saturating_record(v);
    }

    /// Number of values recorded.
    pub fn count(&self) -> u64 {
        self.hist.len()
    }
    /// Number of values that were above 10 s and saturated.
    pub fn saturated(&self) -> u64 {
        self.saturated
    }
    /// The underlying histogram.
    pub fn histogram(&self) -> &Histogram<u64> {
        &self.hist
    }
    /// Clears all counts (no allocation).
    pub fn reset(&mut self) {
        self.hist.reset();
        self.saturated = 0;
    }
    /// Adds another histogram's counts (same fixed range: no allocation).
    pub fn add(&mut self, other: &TimingHistogram) {
        self.hist
            .add(&other.hist)
            .expect("histograms with identical bounds always add");
        self.saturated += other.saturated;
    }
    /// Percentile summary.
    pub fn percentiles(&self, name: &str) -> Percentiles {
        Percentiles::from_histogram(name, &self.hist, self.saturated)
    }
}

/// Index of a histogram in a [`TimingSet`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TimingId(usize);

impl TimingId {
    /// Position in the set.
    pub fn index(self) -> usize {
        self.0
    }
}

/// Error building a [`TimingSet`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TimingError {
    /// The name is empty or contains ',', ' ', '\r' or '\n' (it becomes an hlog tag).
    #[error("invalid histogram name {0:?}: must be non-empty without ',', ' ', CR or LF")]
    InvalidName(String),
    /// The name is already in the set.
    #[error("duplicate histogram name {0:?}")]
    Duplicate(String),
}

/// A set of named [`TimingHistogram`]s (names are hlog tags).
#[derive(Debug, Clone, Default)]
pub struct TimingSet {
    names: Vec<String>,
    hists: Vec<TimingHistogram>,
}

impl TimingSet {
    /// An empty set.
    pub fn new() -> Self {
        Self::default()
    }

    /// A set with the given names (ids are `0..names.len()` in order).
    pub fn from_names(names: &[&str]) -> Result<Self, TimingError> {
        let mut s = Self::new();
        for n in names {
            s.add(n)?;
        }
        Ok(s)
    }

    /// Adds a histogram (start-up only: allocates).
    pub fn add(&mut self, name: &str) -> Result<TimingId, TimingError> {
        if Tag::new(name).is_none() || name.is_empty() {
            return Err(TimingError::InvalidName(name.to_string()));
        }
        if self.names.iter().any(|n| n == name) {
            return Err(TimingError::Duplicate(name.to_string()));
        }
        self.names.push(name.to_string());
        self.hists.push(TimingHistogram::new());
        Ok(TimingId(self.hists.len() - 1))
    }

    /// The id of `name`.
    pub fn id(&self, name: &str) -> Option<TimingId> {
        self.names.iter().position(|n| n == name).map(TimingId)
    }

    /// Records a value into histogram `id` (no allocation; an unknown id is ignored).
    #[inline]
    pub fn record(&mut self, id: TimingId, value_ns: u64) {
        if let Some(h) = self.hists.get_mut(id.0) {
            h.record(value_ns);
        }
    }

    /// Histogram `id`.
    pub fn get(&self, id: TimingId) -> Option<&TimingHistogram> {
        self.hists.get(id.0)
    }
    /// Histogram `id`, mutable.
    pub fn get_mut(&mut self, id: TimingId) -> Option<&mut TimingHistogram> {
        self.hists.get_mut(id.0)
    }
    /// Histogram by name.
    pub fn by_name(&self, name: &str) -> Option<&TimingHistogram> {
        self.id(name).and_then(|id| self.get(id))
    }
    /// `(name, histogram)` pairs in id order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &TimingHistogram)> {
        self.names.iter().map(String::as_str).zip(self.hists.iter())
    }
    /// Number of histograms.
    pub fn len(&self) -> usize {
        self.hists.len()
    }
    /// `true` if there are no histograms.
    pub fn is_empty(&self) -> bool {
        self.hists.is_empty()
    }
    /// Clears every histogram (no allocation).
    pub fn reset(&mut self) {
        self.hists.iter_mut().for_each(TimingHistogram::reset);
    }
    /// A set with the same names and empty histograms (allocates).
    pub fn empty_clone(&self) -> Self {
        Self {
            names: self.names.clone(),
            hists: self.hists.iter().map(|_| TimingHistogram::new()).collect(),
        }
    }
    /// Adds the counts of `other` (matched by name; names missing here are ignored).
    pub fn merge(&mut self, other: &TimingSet) {
        for (name, h) in other.iter() {
            if let Some(id) = self.id(name) {
                self.hists[id.0].add(h);
            }
        }
    }
    /// Percentile table of every histogram.
    pub fn percentiles(&self) -> PercentileTable {
        PercentileTable {
            rows: self.iter().map(|(n, h)| h.percentiles(n)).collect(),
        }
    }
}

/// Percentile summary of one histogram (all values in ns).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    /// Histogram name.
    pub name: String,
    /// Number of values.
    pub count: u64,
    /// Minimum.
    pub min_ns: u64,
    /// Median.
    pub p50_ns: u64,
    /// 90th percentile.
    pub p90_ns: u64,
    /// 99th percentile.
    pub p99_ns: u64,
    /// 99.9th percentile.
    pub p99_9_ns: u64,
    /// 99.99th percentile.
    pub p99_99_ns: u64,
    /// Maximum.
    pub max_ns: u64,
    /// Mean.
    pub mean_ns: f64,
    /// Values that saturated at 10 s.
    pub saturated: u64,
}

impl Percentiles {
    /// Summarises `h` (values are HDR "highest equivalent" values: within 0.1 %).
    pub fn from_histogram(name: &str, h: &Histogram<u64>, saturated: u64) -> Self {
        let empty = h.is_empty();
        let q = |q: f64| if empty { 0 } else { h.value_at_quantile(q) };
        Self {
            name: name.to_string(),
            count: h.len(),
            min_ns: if empty { 0 } else { h.min() },
            p50_ns: q(0.5),
            p90_ns: q(0.9),
            p99_ns: q(0.99),
            p99_9_ns: q(0.999),
            p99_99_ns: q(0.9999),
            max_ns: if empty { 0 } else { h.max() },
            mean_ns: if empty { 0.0 } else { h.mean() },
            saturated,
        }
    }
}

/// Rows of [`Percentiles`]; `Display` prints a text table in µs.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PercentileTable {
    /// One row per histogram.
    pub rows: Vec<Percentiles>,
}

impl fmt::Display for PercentileTable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let w = self
            .rows
            .iter()
            .map(|r| r.name.len())
            .max()
            .unwrap_or(4)
            .max(4);
        writeln!(
            f,
            "{:<w$} {:>10} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}  (µs)",
            "name", "count", "p50", "p90", "p99", "p99.9", "p99.99", "max"
        )?;
        let us = |ns: u64| ns as f64 / 1e3;
        for r in &self.rows {
            write!(
                f,
                "{:<w$} {:>10} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                r.name,
                r.count,
                us(r.p50_ns),
                us(r.p90_ns),
                us(r.p99_ns),
                us(r.p99_9_ns),
                us(r.p99_99_ns),
                us(r.max_ns)
            )?;
            if r.saturated > 0 {
                write!(f, "  ({} saturated at 10 s)", r.saturated)?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Wait-free interval hand-off
// ---------------------------------------------------------------------------

/// A finished interval: the histograms recorded between `start_ns` and `end_ns`
/// (`CLOCK_MONOTONIC`).
#[derive(Debug)]
pub struct IntervalSnapshot {
    /// The interval's histograms.
    pub set: TimingSet,
    /// Interval start (monotonic ns).
    pub start_ns: u64,
    /// Interval end (monotonic ns).
    pub end_ns: u64,
}

/// What only the end of the run needs: the last (partial) interval and the
/// closed flag. `finish` runs after the loop, off the RT path, so a lock is
/// fine here; the RT path itself only touches the two rings.
#[derive(Debug, Default)]
struct Tail {
    last: Mutex<Option<IntervalSnapshot>>,
    closed: AtomicBool,
}

/// Result of [`IntervalRecorder::maybe_rotate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rotation {
    /// The interval edge has not been reached.
    NotDue,
    /// The interval was handed to the collector; a fresh set is active.
    Rotated,
    /// Edge reached but the collector has not returned the spare yet (or held a
    /// slot at that instant): still recording into the same interval; retried on
    /// the next call.
    Deferred,
}

/// Creates the RT-side recorder and the logger-side collector for intervals of
/// `interval_ns`, with histograms named like `template`'s, starting at `now_ns`.
/// Allocates two sets (start-up only).
///
/// # Panics
/// If `interval_ns` is 0.
pub fn interval_channel(
    template: &TimingSet,
    interval_ns: u64,
    now_ns: u64,
) -> (IntervalRecorder, IntervalCollector) {
    assert!(interval_ns > 0, "interval must be > 0");
    // Two single-producer single-consumer rings (rtrb: wait-free push/pop):
    // finished intervals to the collector, reset sets back to the recorder.
    let (filled_tx, filled_rx) = rtrb::RingBuffer::new(2);
    let (mut spare_tx, spare_rx) = rtrb::RingBuffer::new(2);
    spare_tx
        .push(template.empty_clone())
        .expect("a new ring has room");
    let tail = Arc::new(Tail::default());
    let rec = IntervalRecorder {
        active: template.empty_clone(),
        interval_start_ns: now_ns,
        interval_ns,
        next_edge_ns: now_ns + interval_ns,
        filled: filled_tx,
        spares: spare_rx,
        tail: Arc::clone(&tail),
        rotations: 0,
        deferred: 0,
        finished: false,
    };
    let col = IntervalCollector {
        filled: filled_rx,
        spares: spare_tx,
        tail,
        done: false,
    };
    (rec, col)
}

/// RT side: owns the active [`TimingSet`]. `record` and `maybe_rotate` never
/// allocate, block or make a syscall.
#[derive(Debug)]
pub struct IntervalRecorder {
    active: TimingSet,
    interval_start_ns: u64,
    interval_ns: u64,
    next_edge_ns: u64,
    filled: rtrb::Producer<IntervalSnapshot>,
    spares: rtrb::Consumer<TimingSet>,
    tail: Arc<Tail>,
    rotations: u64,
    deferred: u64,
    finished: bool,
}

impl IntervalRecorder {
    /// Records into the active interval.
    #[inline]
    pub fn record(&mut self, id: TimingId, value_ns: u64) {
        self.active.record(id, value_ns);
    }

    /// The active set (e.g. to record via [`TimingSet::get_mut`]).
    pub fn active_mut(&mut self) -> &mut TimingSet {
        &mut self.active
    }
    /// The active set.
    pub fn active(&self) -> &TimingSet {
        &self.active
    }

    /// Rotates if the interval edge (on the grid `start + k * interval`) has passed.
    /// Call once per loop iteration at a quiet moment (after the output is sent).
    #[inline]
    pub fn maybe_rotate(&mut self, now_ns: u64) -> Rotation {
        if now_ns < self.next_edge_ns {
            return Rotation::NotDue;
        }
        self.rotate(now_ns)
    }

    /// Hands the active interval (ending at `now_ns`) to the collector if the spare
    /// set is available; never waits.
    pub fn rotate(&mut self, now_ns: u64) -> Rotation {
        if self.filled.slots() == 0 {
            self.deferred += 1;
            return Rotation::Deferred;
        }
        let Ok(fresh) = self.spares.pop() else {
            self.deferred += 1;
            return Rotation::Deferred;
        };
        let full = core::mem::replace(&mut self.active, fresh);
        // Room was checked above and only this thread pushes.
        let _ = self.filled.push(IntervalSnapshot {
            set: full,
            start_ns: self.interval_start_ns,
            end_ns: now_ns,
        });
        self.interval_start_ns = now_ns;
        if now_ns >= self.next_edge_ns {
            let behind = (now_ns - self.next_edge_ns) / self.interval_ns + 1;
            self.next_edge_ns += behind * self.interval_ns;
        }
        self.rotations += 1;
        Rotation::Rotated
    }

    /// Intervals handed over so far.
    pub fn rotations(&self) -> u64 {
        self.rotations
    }
    /// Rotation attempts that had to be deferred.
    pub fn deferred(&self) -> u64 {
        self.deferred
    }

    /// Hands over the last (partial) interval ending at `now_ns` and closes the
    /// channel. Call after the loop (may briefly block on the logger; not RT).
    pub fn finish(mut self, now_ns: u64) {
        self.finish_inner(now_ns);
    }

    fn finish_inner(&mut self, now_ns: u64) {
        if self.finished {
            return;
        }
        self.finished = true;
        let set = core::mem::take(&mut self.active);
        let mut last = self.tail.last.lock().unwrap_or_else(|p| p.into_inner());
        *last = Some(IntervalSnapshot {
            set,
            start_ns: self.interval_start_ns,
            end_ns: now_ns,
        });
        drop(last);
        self.tail.closed.store(true, Ordering::Release);
    }
}

impl Drop for IntervalRecorder {
    fn drop(&mut self) {
        self.finish_inner(crate::clock::monotonic_ns());
    }
}

/// Logger side: receives finished intervals and recycles their sets.
#[derive(Debug)]
pub struct IntervalCollector {
    filled: rtrb::Consumer<IntervalSnapshot>,
    spares: rtrb::Producer<TimingSet>,
    tail: Arc<Tail>,
    done: bool,
}

impl IntervalCollector {
    /// Takes a finished interval, if any (never blocks). After the recorder has
    /// finished, returns the remaining interval(s) and then reports [`Self::is_done`].
    pub fn try_recv(&mut self) -> Option<IntervalSnapshot> {
        if self.done {
            return None;
        }
        // Read `closed` before looking at the ring: once closed, nothing more
        // is pushed, so an empty ring then means only `last` remains.
        let closed = self.tail.closed.load(Ordering::Acquire);
        if let Ok(s) = self.filled.pop() {
            return Some(s);
        }
        if closed {
            self.done = true;
            return self
                .tail
                .last
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .take();
        }
        None
    }

    /// Returns a written interval's set (reset here, on the logger thread) as the
    /// recorder's next spare.
    pub fn recycle(&mut self, mut snapshot: IntervalSnapshot) {
        if self.done {
            return;
        }
        snapshot.set.reset();
        // With two circulating sets there is always room; an extra set is
        // simply dropped here, on the logger thread.
        let _ = self.spares.push(snapshot.set);
    }

    /// `true` once the recorder has finished and every interval was received.
    pub fn is_done(&self) -> bool {
        self.done
    }
}

/// Spawns a (non-RT) thread that writes every interval from `collector` to
/// `writer`, polling every `poll`. Returns the writer's output when the recorder
/// has finished (or the first I/O error).
pub fn spawn_hlog_logger<W: Write + Send + 'static>(
    mut collector: IntervalCollector,
    mut writer: HlogWriter<W>,
    poll: Duration,
) -> std::thread::JoinHandle<io::Result<W>> {
    std::thread::Builder::new()
        .name("hlog-writer".into())
        .spawn(move || {
            loop {
                while let Some(s) = collector.try_recv() {
                    writer.write_snapshot(&s)?;
                    collector.recycle(s);
                }
                if collector.is_done() {
                    break;
                }
                std::thread::sleep(poll);
            }
            writer.into_inner()
        })
        .expect("spawning the hlog writer thread")
}

// ---------------------------------------------------------------------------
// hlog writing and reading
// ---------------------------------------------------------------------------

/// Writes HdrHistogram interval logs (V2 deflate, values in ns, see module docs).
pub struct HlogWriter<W: Write> {
    out: W,
    serializer: V2DeflateSerializer,
    start_mono_ns: u64,
    intervals: u64,
}

impl<W: Write> fmt::Debug for HlogWriter<W> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HlogWriter")
            .field("start_mono_ns", &self.start_mono_ns)
            .field("intervals", &self.intervals)
            .finish_non_exhaustive()
    }
}

impl<W: Write> HlogWriter<W> {
    /// Writes the header. `start_mono_ns` and `start_wall` are the same instant on
    /// the monotonic and wall clocks (StartTime / BaseTime); interval timestamps
    /// are written relative to it.
    pub fn new(
        mut out: W,
        start_mono_ns: u64,
        start_wall: SystemTime,
        comment: Option<&str>,
    ) -> io::Result<Self> {
        let mut serializer = V2DeflateSerializer::new();
        let mut b = IntervalLogWriterBuilder::new();
        b.add_comment(concat!(
            "[Logged with nanotrack realtime ",
            env!("CARGO_PKG_VERSION"),
            "]"
        ));
        b.add_comment("[Histogram log format version 1.3]");
        if let Some(c) = comment {
            b.add_comment(c);
        }
        b.add_comment(
            "[Values in ns; Interval_Max column in ns (max value divisor 1.0); \
             one tagged histogram per name]",
        );
        b.with_start_time(start_wall).with_base_time(start_wall);
        drop(b.begin_log_with(&mut out, &mut serializer)?);
        out.write_all(
            b"\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"\n",
        )?;
        out.flush()?;
        Ok(Self {
            out,
            serializer,
            start_mono_ns,
            intervals: 0,
        })
    }

    /// Creates `path`'s temporary file (`recfile::files::PartialFile`,
    /// renamed to `path` by [`HlogWriter::commit`]) and writes the header,
    /// with `now` as the start.
    pub fn create(
        path: &Path,
        comment: Option<&str>,
    ) -> io::Result<HlogWriter<recfile::files::PartialFile>> {
        let f = recfile::files::PartialFile::create(path)?;
        HlogWriter::new(f, crate::clock::monotonic_ns(), SystemTime::now(), comment)
    }

    /// Writes every histogram of `set` as one interval `[start_ns, end_ns]`
    /// (monotonic ns), tagged with its name, and flushes.
    pub fn write_set(&mut self, set: &TimingSet, start_ns: u64, end_ns: u64) -> io::Result<()> {
        let start = Duration::from_nanos(start_ns.saturating_sub(self.start_mono_ns));
        let len = Duration::from_nanos(end_ns.saturating_sub(start_ns));
        for (name, h) in set.iter() {
            let mut w = IntervalLogWriterBuilder::new()
                .begin_log_with(&mut self.out, &mut self.serializer)?;
            w.write_histogram(h.histogram(), start, len, Tag::new(name))
                .map_err(|e| io::Error::other(e.to_string()))?;
        }
        self.intervals += 1;
        // Whole lines on disk after every interval: a log cut by any stop
        // (even SIGKILL) ends with a complete interval.
        self.out.flush()
    }

    /// Writes a received interval.
    pub fn write_snapshot(&mut self, s: &IntervalSnapshot) -> io::Result<()> {
        self.write_set(&s.set, s.start_ns, s.end_ns)
    }

    /// Intervals written.
    pub fn intervals(&self) -> u64 {
        self.intervals
    }

    /// Flushes and returns the output.
    pub fn into_inner(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}

impl HlogWriter<recfile::files::PartialFile> {
    /// Flushes the log and gives it its own name (until then it is
    /// `.NAME.partial`, complete up to its last interval).
    pub fn commit(self) -> io::Result<()> {
        self.into_inner()?.commit()
    }
}

/// Encodes histograms as HdrHistogram's V2 deflate bytes, the encoding an hlog line
/// carries in base64 (cookie `0x1c849304`, then zlib over the V2 header and counts), so
/// that a histogram can travel in a flat message: rt-loop's control thread publishes each
/// interval's histograms this way (`bus::TimingHistogramInterval`). The serializer and its
/// output buffer are made once and reused; deflating still allocates and takes about
/// 100 µs, so this is for a non-RT thread only.
pub struct V2Encoder {
    serializer: V2DeflateSerializer,
    buffer: Vec<u8>,
}

impl fmt::Debug for V2Encoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("V2Encoder")
            .field("buffer_capacity", &self.buffer.capacity())
            .finish_non_exhaustive()
    }
}

impl Default for V2Encoder {
    fn default() -> Self {
        Self::new()
    }
}

impl V2Encoder {
    /// A serializer and a 16 KiB buffer (the largest encoding of rt-loop's intervals
    /// measured is under 3 KiB; the buffer grows for a larger one).
    pub fn new() -> Self {
        Self {
            serializer: V2DeflateSerializer::new(),
            buffer: Vec::with_capacity(16 * 1024),
        }
    }

    /// `h` encoded; the bytes are valid until the next call.
    pub fn encode(&mut self, h: &TimingHistogram) -> io::Result<&[u8]> {
        self.buffer.clear();
        self.serializer
            .serialize(h.histogram(), &mut self.buffer)
            .map_err(|e| io::Error::other(format!("V2 deflate encoding: {e:?}")))?;
        Ok(&self.buffer)
    }
}

/// Decodes HdrHistogram V2 (deflate or plain) bytes, as [`V2Encoder::encode`] writes them
/// and as an hlog line carries them (after base64).
pub fn decode_v2(bytes: &[u8]) -> Result<Histogram<u64>, HlogError> {
    hdrhistogram::serialization::Deserializer::new()
        .deserialize(&mut &bytes[..])
        .map_err(|e| HlogError::Decode(format!("{e:?}")))
}

/// Error reading an hlog.
#[derive(Debug, thiserror::Error)]
pub enum HlogError {
    /// Reading the file failed.
    #[error("reading hlog: {0}")]
    Io(io::Error),
    /// A line could not be parsed (byte offset).
    #[error("hlog parse error at byte {0}")]
    Parse(usize),
    /// An interval's histogram could not be decoded.
    #[error("hlog histogram decode error: {0}")]
    Decode(String),
}

/// Decodes an hlog into one merged histogram per tag (`""` for untagged), with
/// the number of intervals merged.
pub fn read_hlog_by_tag(
    bytes: &[u8],
) -> Result<BTreeMap<String, (Histogram<u64>, usize)>, HlogError> {
    let mut out: BTreeMap<String, (Histogram<u64>, usize)> = BTreeMap::new();
    let mut deser = hdrhistogram::serialization::Deserializer::new();
    for entry in IntervalLogIterator::new(bytes) {
        let entry = entry.map_err(|e| match e {
            hdrhistogram::serialization::interval_log::LogIteratorError::ParseError { offset } => {
                HlogError::Parse(offset)
            }
        })?;
        let LogEntry::Interval(ilh) = entry else {
            continue;
        };
        let raw = base64::engine::general_purpose::STANDARD
            .decode(ilh.encoded_histogram())
            .map_err(|e| HlogError::Decode(e.to_string()))?;
        let h: Histogram<u64> = deser
            .deserialize(&mut raw.as_slice())
            .map_err(|e| HlogError::Decode(format!("{e:?}")))?;
        let tag = ilh
            .tag()
            .map(|t| t.as_str().to_string())
            .unwrap_or_default();
        let slot = out.entry(tag).or_insert_with(|| {
            let mut m = Histogram::new(SIGNIFICANT_FIGURES).expect("valid sigfig");
            m.auto(true);
            (m, 0)
        });
        slot.0
            .add(&h)
            .map_err(|e| HlogError::Decode(format!("{e:?}")))?;
        slot.1 += 1;
    }
    Ok(out)
}

/// Reads an hlog and merges its intervals: those tagged `tag`, or all when `None`.
pub fn read_hlog(path: &Path, tag: Option<&str>) -> Result<Histogram<u64>, HlogError> {
    let bytes = std::fs::read(path).map_err(HlogError::Io)?;
    read_hlog_bytes(&bytes, tag)
}

/// [`read_hlog`] on bytes.
pub fn read_hlog_bytes(bytes: &[u8], tag: Option<&str>) -> Result<Histogram<u64>, HlogError> {
    let mut merged = Histogram::new(SIGNIFICANT_FIGURES).expect("valid sigfig");
    merged.auto(true);
    for (t, (h, _)) in read_hlog_by_tag(bytes)? {
        if tag.is_none_or(|want| want == t) {
            merged
                .add(&h)
                .map_err(|e| HlogError::Decode(format!("{e:?}")))?;
        }
    }
    Ok(merged)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_saturates_and_counts() {
        let mut h = TimingHistogram::new();
        h.record(0);
        h.record(1_000);
        h.record(HIGHEST_NS);
        h.record(HIGHEST_NS + 1);
        h.record(u64::MAX);
        assert_eq!(h.count(), 5);
        assert_eq!(h.saturated(), 2);
        assert!(h.histogram().equivalent(h.histogram().max(), HIGHEST_NS));
        assert!(!h.histogram().is_auto_resize());
        h.reset();
        assert_eq!(h.count(), 0);
        assert_eq!(h.saturated(), 0);
    }

    #[test]
    fn percentiles_and_table() {
        let mut s = TimingSet::from_names(&["lateness", "compute"]).unwrap();
        let lat = s.id("lateness").unwrap();
        for v in 1..=10_000u64 {
            s.record(lat, v * 1_000); // 1 µs .. 10 ms
        }
        let t = s.percentiles();
        let r = &t.rows[0];
        assert_eq!(r.count, 10_000);
        assert!((r.p50_ns as f64 - 5e6).abs() / 5e6 < 0.002, "{r:?}");
        assert!((r.p99_ns as f64 - 9.9e6).abs() / 9.9e6 < 0.002);
        assert!((r.max_ns as f64 - 1e7).abs() / 1e7 < 0.002);
        assert_eq!(t.rows[1].count, 0);
        let text = t.to_string();
        assert_eq!(text.lines().count(), 3);
        assert!(text.contains("p99.99"));
        let json = serde_json::to_string(&t).unwrap();
        let back: PercentileTable = serde_json::from_str(&json).unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn names_are_validated() {
        let mut s = TimingSet::new();
        assert!(s.add("ok_name").is_ok());
        assert_eq!(
            s.add("ok_name"),
            Err(TimingError::Duplicate("ok_name".into()))
        );
        assert!(matches!(s.add("a b"), Err(TimingError::InvalidName(_))));
        assert!(matches!(s.add("a,b"), Err(TimingError::InvalidName(_))));
        assert!(matches!(s.add(""), Err(TimingError::InvalidName(_))));
    }

    fn set_with(vals: &[(&str, &[u64])]) -> TimingSet {
        let names: Vec<&str> = vals.iter().map(|(n, _)| *n).collect();
        let mut s = TimingSet::from_names(&names).unwrap();
        for (n, vs) in vals {
            let id = s.id(n).unwrap();
            for v in *vs {
                s.record(id, *v);
            }
        }
        s
    }

    #[test]
    fn hlog_round_trip() {
        let mut buf = Vec::new();
        let t0 = 1_000 * NS_PER_SEC;
        {
            let mut w = HlogWriter::new(&mut buf, t0, SystemTime::now(), Some("test")).unwrap();
            let a = set_with(&[("lateness", &[100, 200, 300]), ("compute", &[5_000])]);
            let b = set_with(&[("lateness", &[400, 50_000_000]), ("compute", &[])]);
            w.write_set(&a, t0, t0 + NS_PER_SEC).unwrap();
            w.write_set(&b, t0 + NS_PER_SEC, t0 + 2 * NS_PER_SEC)
                .unwrap();
            assert_eq!(w.intervals(), 2);
            w.into_inner().unwrap();
        }
        let text = String::from_utf8(buf.clone()).unwrap();
        assert!(text.contains("#[StartTime: "), "{text}");
        assert!(text.contains("#[BaseTime: "));
        assert!(text.contains("#[Histogram log format version 1.3]"));
        assert!(text.contains("\"StartTimestamp\",\"Interval_Length\""));
        assert!(text.contains("Tag=lateness,1.000,1.000,50"), "{text}");
        assert!(
            text.lines()
                .any(|l| l.starts_with("Tag=compute,0.000,1.000,"))
        );

        let lat = read_hlog_bytes(&buf, Some("lateness")).unwrap();
        assert_eq!(lat.len(), 5);
        assert!(lat.equivalent(lat.max(), 50_000_000));
        assert!(lat.equivalent(lat.min(), 100));
        let all = read_hlog_bytes(&buf, None).unwrap();
        assert_eq!(all.len(), 6);
        let by = read_hlog_by_tag(&buf).unwrap();
        assert_eq!(by["lateness"].1, 2);
        assert_eq!(by["compute"].0.len(), 1);
        assert!(read_hlog_bytes(b"garbage,line\n", None).is_err());
    }

    #[test]
    fn a_v2_encoding_decodes_to_the_same_counts_and_is_the_hlog_lines_histogram() {
        // A loop-like spread: 20 000 periods around 50 µs, a tail, two stalls, a value
        // beyond the 10 s range (saturated).
        let mut h = TimingHistogram::new();
        for k in 0..20_000u64 {
            h.record(49_000 + (k * 7_919) % 2_000);
        }
        for v in [
            80_000,
            250_000,
            1_200_000,
            7_000_000,
            3 * NS_PER_SEC,
            20 * NS_PER_SEC,
        ] {
            h.record(v);
        }
        let mut encoder = V2Encoder::new();
        let bytes = encoder.encode(&h).unwrap().to_vec();
        assert_eq!(
            &bytes[..4],
            &[0x1c, 0x84, 0x93, 0x14],
            "the V2 deflate cookie"
        );
        let back = decode_v2(&bytes).unwrap();
        assert_eq!(back.len(), h.count());
        assert_eq!(back.max(), h.histogram().max());
        assert_eq!(back.min(), h.histogram().min());
        let pairs = |x: &Histogram<u64>| {
            x.iter_recorded()
                .map(|v| (v.value_iterated_to(), v.count_at_value()))
                .collect::<Vec<_>>()
        };
        assert_eq!(pairs(&back), pairs(h.histogram()), "every bucket's count");
        assert!(pairs(&back).len() > 60, "the spread is many buckets");

        // The same bytes an hlog line of that interval carries in base64.
        let mut set = TimingSet::from_names(&["period"]).unwrap();
        set.get_mut(set.id("period").unwrap()).unwrap().add(&h);
        let mut log = Vec::new();
        let mut w = HlogWriter::new(&mut log, 0, SystemTime::now(), None).unwrap();
        w.write_set(&set, 0, NS_PER_SEC).unwrap();
        drop(w);
        let text = String::from_utf8(log).unwrap();
        let line = text.lines().find(|l| l.starts_with("Tag=period,")).unwrap();
        let b64 = line.rsplit(',').next().unwrap();
        let from_log = base64::engine::general_purpose::STANDARD
            .decode(b64)
            .unwrap();
        assert_eq!(from_log, bytes);

        // The encoder's buffer is reused: a second, empty histogram encodes on its own.
        let empty = encoder.encode(&TimingHistogram::new()).unwrap().to_vec();
        assert_eq!(decode_v2(&empty).unwrap().len(), 0);
        assert!(
            decode_v2(&bytes[..bytes.len() / 2]).is_err(),
            "a cut encoding fails"
        );
    }

    #[test]
    fn interval_channel_rotates_and_finishes() {
        let template = TimingSet::from_names(&["lat"]).unwrap();
        let id = template.id("lat").unwrap();
        let t0 = 10 * NS_PER_SEC;
        let (mut rec, mut col) = interval_channel(&template, NS_PER_SEC, t0);
        rec.record(id, 1);
        assert_eq!(rec.maybe_rotate(t0 + 10), Rotation::NotDue);
        assert!(col.try_recv().is_none());
        assert_eq!(rec.maybe_rotate(t0 + NS_PER_SEC), Rotation::Rotated);
        rec.record(id, 2);
        rec.record(id, 3);
        // Spare not returned yet: the next edge is deferred, the interval grows.
        assert_eq!(rec.maybe_rotate(t0 + 2 * NS_PER_SEC), Rotation::Deferred);
        let s1 = col.try_recv().unwrap();
        assert_eq!((s1.start_ns, s1.end_ns), (t0, t0 + NS_PER_SEC));
        assert_eq!(s1.set.by_name("lat").unwrap().count(), 1);
        col.recycle(s1);
        rec.record(id, 4);
        assert_eq!(rec.maybe_rotate(t0 + 2 * NS_PER_SEC + 5), Rotation::Rotated);
        assert_eq!(rec.deferred(), 1);
        rec.record(id, 5);
        rec.finish(t0 + 2 * NS_PER_SEC + 100);
        let s2 = col.try_recv().unwrap();
        assert_eq!(s2.set.by_name("lat").unwrap().count(), 3);
        assert_eq!(s2.start_ns, t0 + NS_PER_SEC);
        col.recycle(s2);
        // The last (partial) interval: recorded after the second rotation.
        let s3 = col.try_recv().unwrap();
        assert_eq!(s3.set.by_name("lat").unwrap().count(), 1);
        assert_eq!(s3.end_ns, t0 + 2 * NS_PER_SEC + 100);
        assert!(col.is_done());
        assert!(col.try_recv().is_none());
    }

    #[test]
    fn logger_thread_writes_all_intervals() {
        let template = TimingSet::from_names(&["lat", "work"]).unwrap();
        let lat = template.id("lat").unwrap();
        let start = crate::clock::monotonic_ns();
        let (mut rec, col) = interval_channel(&template, 2_000_000, start);
        let writer = HlogWriter::new(Vec::new(), start, SystemTime::now(), None).unwrap();
        let handle = spawn_hlog_logger(col, writer, Duration::from_micros(200));
        let mut n = 0u64;
        let end = start + 50_000_000;
        while crate::clock::monotonic_ns() < end {
            rec.record(lat, 1_000 + n % 1000);
            n += 1;
            rec.maybe_rotate(crate::clock::monotonic_ns());
            std::thread::sleep(Duration::from_micros(50));
        }
        let rotations = rec.rotations();
        rec.finish(crate::clock::monotonic_ns());
        let buf = handle.join().unwrap().unwrap();
        let by = read_hlog_by_tag(&buf).unwrap();
        assert_eq!(by["lat"].0.len(), n);
        assert_eq!(by["lat"].1 as u64, rotations + 1);
        assert_eq!(by["work"].0.len(), 0);
        assert!(rotations >= 5, "rotations {rotations}");
    }
}
