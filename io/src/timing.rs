//! Whole-run timing of the I/O loop (full-resolution HDR histograms) and the
//! `--out` interval logs.
//!
//! Quantities, all in ns:
//!
//! * `lateness`: wake-up of tick k minus its deadline (`--pace realtime` only);
//! * `period`: interval between the sample times of consecutive samples;
//! * `round_trip`: command received minus the `sample_time_ns` of the sample it
//!   answers (the whole loop as seen by the I/O side);
//! * `latency`: command received minus its `published_ns` (the bus hop);
//! * `publish`: a sample's `published_ns` minus its `sample_time_ns` (the I/O
//!   side's work before the sample leaves: the command poll, the arbiter's
//!   decision, the backend's reading, the loan). With rt-loop's `transport`
//!   and `compute` and the `latency` above it splits the `round_trip` into its
//!   hops (`bench/latency.sh`'s round-trip profile, BENCHMARKS.md);
//! * `reaction`: the controller's reaction against the sample clock's grid
//!   (`--pace realtime` only): a command's `published_ns` minus the grid
//!   deadline of the oldest sample it is the first reaction to. It holds the
//!   tick's lateness, the transport and the controller's compute; a
//!   controller stall appears once with its full length (the samples it
//!   supersedes are skipped, as a pacer skips passed deadlines). It is the
//!   loop's comparable of a bare pacing loop's lateness
//!   (`bench/latency.sh`, BENCHMARKS.md).
//!
//! With `--out DIR` three HdrHistogram interval logs (1 s intervals) are
//! written by non-real-time threads through `realtime`'s wait-free hand-off:
//! `plant-sim-period.hlog` (tags `lateness` and `period`),
//! `plant-sim-round_trip.hlog` (tags `round_trip` and `reaction`) and
//! `plant-sim-latency.hlog` (tags `latency` and `publish`).

use std::io;
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;
use std::time::{Duration, SystemTime};

use realtime::timing::{
    HlogWriter, IntervalRecorder, PercentileTable, TimingId, TimingSet, interval_channel,
    spawn_hlog_logger,
};
use recfile::files::PartialFile;

/// Names of the whole-run histograms, in table order.
pub const NAMES: [&str; 6] = [
    "lateness",
    "period",
    "round_trip",
    "latency",
    "reaction",
    "publish",
];

/// Which quantity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// Tick wake-up minus deadline.
    Lateness = 0,
    /// Interval between sample times.
    Period = 1,
    /// Sample time → command received.
    RoundTrip = 2,
    /// Command published → received.
    Latency = 3,
    /// Command published − grid deadline of the oldest sample it reacts to.
    Reaction = 4,
    /// Sample time → sample published.
    Publish = 5,
}

/// The interval recorders of the three `--out` logs (RT side).
#[derive(Debug)]
pub struct HlogRecorders {
    period: IntervalRecorder,
    round_trip: IntervalRecorder,
    latency: IntervalRecorder,
    lateness_id: TimingId,
    period_id: TimingId,
    round_trip_id: TimingId,
    reaction_id: TimingId,
    latency_id: TimingId,
    publish_id: TimingId,
}

/// The logger threads writing the `--out` logs (non-RT side).
#[derive(Debug)]
pub struct HlogLoggers {
    threads: Vec<(PathBuf, JoinHandle<io::Result<PartialFile>>)>,
}

impl HlogLoggers {
    /// Waits for every logger (after [`LoopTiming::finish_hlogs`]); returns the
    /// files written or the first error.
    pub fn join(self) -> Result<Vec<PathBuf>, String> {
        let mut written = Vec::new();
        let mut first_err = None;
        for (path, h) in self.threads {
            match h.join() {
                // The log gets its own name only now, complete.
                Ok(Ok(file)) => match file.commit() {
                    Ok(()) => written.push(path),
                    Err(e) => {
                        first_err.get_or_insert(format!("writing {}: {e}", path.display()));
                    }
                },
                Ok(Err(e)) => {
                    first_err.get_or_insert(format!("writing {}: {e}", path.display()));
                }
                Err(_) => {
                    first_err.get_or_insert(format!("the writer of {} panicked", path.display()));
                }
            }
        }
        match first_err {
            Some(e) => Err(e),
            None => Ok(written),
        }
    }
}

/// Path of the `--out` log of `name` (`period`, `round_trip`, `latency`):
/// `<program>-<name>.hlog`, the program being [`crate::report::program_name`]
/// (`plant-sim`, `io-replay`, ...).
pub fn hlog_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{}-{name}.hlog", crate::report::program_name()))
}

/// Path of the `--out` percentile table (`<program>-timing.txt`).
pub fn table_path(dir: &Path) -> PathBuf {
    dir.join(format!("{}-timing.txt", crate::report::program_name()))
}

/// Creates the three log files in `dir` (which must exist), writes their
/// headers and starts one logger thread each. Call before the real-time set-up
/// so the threads inherit neither the core nor the policy of the loop.
pub fn create_hlogs(
    dir: &Path,
    comment: &str,
    interval: Duration,
) -> io::Result<(HlogRecorders, HlogLoggers)> {
    let start_mono = realtime::monotonic_ns();
    let start_wall = SystemTime::now();
    let interval_ns = interval.as_nanos() as u64;
    let mut threads = Vec::new();
    let mut open = |name: &str, tags: &[&str]| -> io::Result<(IntervalRecorder, TimingSet)> {
        let template = TimingSet::from_names(tags).map_err(|e| io::Error::other(e.to_string()))?;
        let (rec, col) = interval_channel(&template, interval_ns, start_mono);
        let path = hlog_path(dir, name);
        let file = PartialFile::create(&path)
            .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
        let writer = HlogWriter::new(file, start_mono, start_wall, Some(comment))?;
        threads.push((
            path,
            spawn_hlog_logger(col, writer, Duration::from_millis(200)),
        ));
        Ok((rec, template))
    };
    let (period, pt) = open("period", &["lateness", "period"])?;
    let (round_trip, rt) = open("round_trip", &["round_trip", "reaction"])?;
    let (latency, lt) = open("latency", &["latency", "publish"])?;
    let id = |set: &TimingSet, n: &str| set.id(n).expect("name was just added");
    Ok((
        HlogRecorders {
            lateness_id: id(&pt, "lateness"),
            period_id: id(&pt, "period"),
            round_trip_id: id(&rt, "round_trip"),
            reaction_id: id(&rt, "reaction"),
            latency_id: id(&lt, "latency"),
            publish_id: id(&lt, "publish"),
            period,
            round_trip,
            latency,
        },
        HlogLoggers { threads },
    ))
}

/// Whole-run histograms plus the optional interval logs.
#[derive(Debug)]
pub struct LoopTiming {
    whole: TimingSet,
    ids: [TimingId; NAMES.len()],
    hlogs: Option<HlogRecorders>,
}

impl Default for LoopTiming {
    fn default() -> Self {
        Self::new()
    }
}

impl LoopTiming {
    /// Allocates the histograms (start-up only).
    pub fn new() -> Self {
        let whole = TimingSet::from_names(&NAMES).expect("constant names are valid");
        let ids = NAMES.map(|n| whole.id(n).expect("present"));
        Self {
            whole,
            ids,
            hlogs: None,
        }
    }

    /// Adds the `--out` interval logs.
    pub fn set_hlogs(&mut self, hlogs: HlogRecorders) {
        self.hlogs = Some(hlogs);
    }

    /// Records a value. No allocation.
    #[inline]
    pub fn record(&mut self, q: Quantity, value_ns: u64) {
        self.whole.record(self.ids[q as usize], value_ns);
        if let Some(h) = &mut self.hlogs {
            match q {
                Quantity::Lateness => h.period.record(h.lateness_id, value_ns),
                Quantity::Period => h.period.record(h.period_id, value_ns),
                Quantity::RoundTrip => h.round_trip.record(h.round_trip_id, value_ns),
                Quantity::Latency => h.latency.record(h.latency_id, value_ns),
                Quantity::Reaction => h.round_trip.record(h.reaction_id, value_ns),
                Quantity::Publish => h.latency.record(h.publish_id, value_ns),
            }
        }
    }

    /// Hands finished intervals to the loggers when an interval edge has
    /// passed. Never allocates or blocks.
    #[inline]
    pub fn maybe_rotate(&mut self, now_ns: u64) {
        if let Some(h) = &mut self.hlogs {
            h.period.maybe_rotate(now_ns);
            h.round_trip.maybe_rotate(now_ns);
            h.latency.maybe_rotate(now_ns);
        }
    }

    /// Writes every counter page (call at start-up when `mlockall` was refused).
    pub fn prefault(&mut self) {
        self.whole.reset();
        if let Some(h) = &mut self.hlogs {
            h.period.active_mut().reset();
            h.round_trip.active_mut().reset();
            h.latency.active_mut().reset();
        }
    }

    /// Hands the last partial intervals to the loggers and closes them (exit).
    pub fn finish_hlogs(&mut self, now_ns: u64) {
        if let Some(h) = self.hlogs.take() {
            h.period.finish(now_ns);
            h.round_trip.finish(now_ns);
            h.latency.finish(now_ns);
        }
    }

    /// The whole-run histograms.
    pub fn whole(&self) -> &TimingSet {
        &self.whole
    }

    /// Percentile table of the whole run (p50, p90, p99, p99.9, p99.99, max).
    pub fn table(&self) -> PercentileTable {
        self.whole.percentiles()
    }
}
