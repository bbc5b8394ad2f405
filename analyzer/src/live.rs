//! The live side of the analyzer: telemetry from a running set, kept in a
//! ring buffer and fed into a streaming Welch estimate; `analyzer record`
//! and `analyzer live`.
//!
//! # Reading telemetry
//!
//! rt-loop publishes one [`TelemetryBatch`] of 20 cycles per millisecond on
//! `nanotrack/<instance>/telemetry`; the subscriber's queue holds 1000
//! batches (1 s) and overflows by dropping the *oldest* batch. The reader
//! drains the whole queue every poll ([`POLL_INTERVAL`], 5 ms, with a sleep
//! in between so the analyzer costs a few per cent of a core) and checks the
//! sample numbers: every gap in `seq` is counted ([`SeqTracker`]), samples
//! are never invented silently. A decreasing `seq` means a new set was
//! started (plant-sim counts from 1 again): the ring and the spectra start
//! over, and the restart is counted.
//!
//! # The ring buffer
//!
//! [`SampleRing`] holds the last `ring_seconds` (default 60 s) of samples,
//! allocated once at start (1.2 M samples · 48 B = 58 MB at 20 kHz). It is
//! addressed by sample number (`slot = seq mod capacity`) and every slot
//! keeps its `seq`, so a lost sample is a slot whose `seq` does not match:
//! windows by sample number need no search, and lost samples inside a
//! window are counted exactly (see [`crate::results`]).
//!
//! # The live spectrum
//!
//! A [`WelchAccumulator`] is fed with `measurement_um` (the tracking error y
//! in analyze / track mode). Lost samples are filled with the last value
//! received so that the time axis stays right (a gap of a segment or more
//! restarts the estimate instead); a change of the loop mode restarts the
//! estimate as well, so the PSD always describes one mode.

use bus::{
    Bus, BusError, BusSubscriber, CommandFlags, Role, SensorFlags, TelemetryBatch, TelemetryFlags,
    TelemetrySample,
};
use recfile::recording::{FLAG_GAP, FLAG_OUT_OF_RANGE, FLAG_SATURATED, FLAG_TRIPPED};
use spectra::{SpectraError, WelchAccumulator, WelchConfig, Window};
use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Sample rate of the loop (Hz), the default of `--fs`.
pub const DEFAULT_FS_HZ: f64 = 20_000.0;

/// Seconds of telemetry the ring buffer holds by default.
pub const DEFAULT_RING_SECONDS: f64 = 60.0;

/// Time between two polls of the telemetry queue.
pub const POLL_INTERVAL: Duration = Duration::from_millis(5);

/// Default segment length of the live PSD.
pub const DEFAULT_NPERSEG: usize = 4096;

/// Default number of segments the live PSD averages.
pub const DEFAULT_SEGMENTS: usize = 16;

/// A live command that cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LiveError {
    /// A setting is out of range.
    #[error("{0}")]
    Config(String),
    /// The bus could not be opened.
    #[error("{0}")]
    Bus(BusError),
    /// Receiving failed.
    #[error("{0}")]
    Receive(String),
    /// The recording could not be written.
    #[error("{0}")]
    Recording(String),
    /// The terminal could not be set up or drawn.
    #[error("{0}")]
    Terminal(String),
}

impl From<BusError> for LiveError {
    fn from(e: BusError) -> Self {
        Self::Bus(e)
    }
}

impl From<SpectraError> for LiveError {
    fn from(e: SpectraError) -> Self {
        Self::Config(e.to_string())
    }
}

impl From<recfile::RecfileError> for LiveError {
    fn from(e: recfile::RecfileError) -> Self {
        Self::Recording(e.to_string())
    }
}

// ---------------------------------------------------------------------------
// Sequence tracking
// ---------------------------------------------------------------------------

/// What one sample number means for the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqEvent {
    /// The first sample seen (nothing before it is counted as lost).
    First,
    /// The next sample; `lost` samples were skipped before it.
    Next {
        /// Samples missing between the previous one and this one.
        lost: u64,
    },
    /// The same sample number again: ignored.
    Duplicate,
    /// A smaller sample number: a new set was started.
    Restart,
}

/// Counts received and lost samples from the sample numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SeqTracker {
    last: Option<u64>,
    /// Samples received (duplicates not counted).
    pub received: u64,
    /// Samples lost: the sum of all gaps in `seq`.
    pub lost: u64,
    /// Gaps (events of loss).
    pub gaps: u64,
    /// Times the sample numbers went backwards (a restarted set).
    pub restarts: u64,
    /// Samples whose number repeated the previous one.
    pub duplicates: u64,
}

impl SeqTracker {
    /// Accounts for sample `seq`.
    pub fn observe(&mut self, seq: u64) -> SeqEvent {
        let event = match self.last {
            None => SeqEvent::First,
            Some(last) if seq == last => {
                self.duplicates += 1;
                return SeqEvent::Duplicate;
            }
            Some(last) if seq < last => {
                self.restarts += 1;
                SeqEvent::Restart
            }
            Some(last) => {
                let lost = seq - last - 1;
                if lost > 0 {
                    self.lost += lost;
                    self.gaps += 1;
                }
                SeqEvent::Next { lost }
            }
        };
        self.last = Some(seq);
        self.received += 1;
        event
    }

    /// The last sample number seen.
    pub fn last(&self) -> Option<u64> {
        self.last
    }
}

// ---------------------------------------------------------------------------
// Ring buffer
// ---------------------------------------------------------------------------

/// The last `capacity` samples by sample number (see the module doc).
pub struct SampleRing {
    slots: Vec<TelemetrySample>,
    newest: Option<u64>,
    first: u64,
}

impl fmt::Debug for SampleRing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SampleRing")
            .field("capacity", &self.slots.len())
            .field("held", &self.held())
            .finish_non_exhaustive()
    }
}

impl SampleRing {
    /// Allocates `capacity` slots (at least 1).
    pub fn new(capacity: usize) -> Self {
        Self {
            // Zeroed memory: `seq` 0 is never a valid sample number.
            slots: vec![TelemetrySample::default(); capacity.max(1)],
            newest: None,
            first: 0,
        }
    }

    /// Slots.
    pub fn capacity(&self) -> usize {
        self.slots.len()
    }

    /// Forgets every sample (a restarted set); keeps the allocation.
    pub fn clear(&mut self) {
        for s in &mut self.slots {
            s.seq = 0;
        }
        self.newest = None;
        self.first = 0;
    }

    /// Stores a sample; sample numbers must increase (the caller checks).
    pub fn push(&mut self, sample: &TelemetrySample) {
        if self.newest.is_none() {
            self.first = sample.seq;
        }
        let cap = self.slots.len() as u64;
        self.slots[(sample.seq % cap) as usize] = *sample;
        self.newest = Some(sample.seq);
    }

    /// The range of sample numbers `(first, last)` the ring covers (received
    /// or lost), `None` before the first sample.
    pub fn held(&self) -> Option<(u64, u64)> {
        let newest = self.newest?;
        let cap = self.slots.len() as u64;
        let oldest = newest.saturating_add(1).saturating_sub(cap).max(self.first);
        Some((oldest, newest))
    }

    /// The newest sample number.
    pub fn newest(&self) -> Option<u64> {
        self.newest
    }

    /// Sample `seq`, if it is held and was received.
    pub fn get(&self, seq: u64) -> Option<&TelemetrySample> {
        let (lo, hi) = self.held()?;
        if seq < lo || seq > hi {
            return None;
        }
        let s = &self.slots[(seq % self.slots.len() as u64) as usize];
        (s.seq == seq).then_some(s)
    }
}

// ---------------------------------------------------------------------------
// Live state
// ---------------------------------------------------------------------------

/// Settings of the live reader.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveConfig {
    /// Instance name.
    pub instance: String,
    /// Sample rate (Hz).
    pub fs_hz: f64,
    /// Seconds the ring buffer holds.
    pub ring_seconds: f64,
    /// Segment length of the live PSD (≤ [`bus::ANALYSIS_MAX_NPERSEG`]).
    pub nperseg: usize,
    /// Segment window.
    pub window: Window,
    /// Segments the live PSD averages.
    pub segments: usize,
    /// Serve the results service.
    pub serve_results: bool,
    /// The flight recorder (`None`: off).
    pub flight: Option<crate::recorder::FlightConfig>,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            instance: bus::DEFAULT_INSTANCE.to_owned(),
            fs_hz: DEFAULT_FS_HZ,
            ring_seconds: DEFAULT_RING_SECONDS,
            nperseg: DEFAULT_NPERSEG,
            window: Window::Hann,
            segments: DEFAULT_SEGMENTS,
            serve_results: true,
            flight: None,
        }
    }
}

impl LiveConfig {
    /// Checks every field, naming the flag.
    pub fn validate(&self) -> Result<(), LiveError> {
        let bad = |m: String| Err(LiveError::Config(m));
        if !(self.fs_hz.is_finite() && self.fs_hz > 0.0) {
            return bad(format!(
                "--fs: must be a finite number > 0 (got {})",
                self.fs_hz
            ));
        }
        if !(self.ring_seconds.is_finite() && self.ring_seconds > 0.0) {
            return bad(format!(
                "--ring-seconds: must be a finite number > 0 (got {})",
                self.ring_seconds
            ));
        }
        let samples = self.ring_seconds * self.fs_hz;
        if samples > 1e9 {
            return bad(format!(
                "--ring-seconds: {} s at {} Hz is {samples:.0} samples, more than 10⁹",
                self.ring_seconds, self.fs_hz
            ));
        }
        if !(2..=bus::ANALYSIS_MAX_NPERSEG).contains(&self.nperseg) {
            return bad(format!(
                "--nperseg: must be 2..={} (got {})",
                bus::ANALYSIS_MAX_NPERSEG,
                self.nperseg
            ));
        }
        if self.segments == 0 {
            return bad("--segments: at least 1".into());
        }
        Ok(())
    }

    /// Ring capacity in samples.
    pub fn ring_capacity(&self) -> usize {
        (self.ring_seconds * self.fs_hz).round().max(1.0) as usize
    }

    /// The live PSD's Welch parameters (50 % overlap).
    pub fn welch(&self) -> WelchConfig {
        WelchConfig::new(self.fs_hz, self.nperseg, self.window)
    }
}

/// Telemetry received so far: counters, the ring buffer, the live PSD.
#[derive(Debug)]
pub struct LiveState {
    /// Sample rate (Hz).
    pub fs_hz: f64,
    /// Sample numbers seen, losses.
    pub tracker: SeqTracker,
    /// The last seconds of samples.
    pub ring: SampleRing,
    /// The live PSD of `measurement_um`.
    pub welch: WelchAccumulator,
    /// Batches received.
    pub batches: u64,
    /// The publisher's own count of batches it could not send (last batch).
    pub publisher_dropped_batches: u32,
    /// Mode wire value of the newest sample.
    pub mode: Option<u32>,
    /// Telemetry flags of the newest sample.
    pub flags: u32,
    /// Times the live PSD was restarted (mode change, long gap, restart).
    pub psd_restarts: u64,
    last_y: f64,
}

impl LiveState {
    /// Allocates the ring and the Welch accumulator.
    pub fn new(config: &LiveConfig) -> Result<Self, LiveError> {
        config.validate()?;
        Ok(Self {
            fs_hz: config.fs_hz,
            tracker: SeqTracker::default(),
            ring: SampleRing::new(config.ring_capacity()),
            welch: WelchAccumulator::new(config.welch(), config.segments)?,
            batches: 0,
            publisher_dropped_batches: 0,
            mode: None,
            flags: 0,
            psd_restarts: 0,
            last_y: 0.0,
        })
    }

    fn restart_psd(&mut self) {
        if self.welch.total_segments() > 0 || self.welch.segments() > 0 {
            self.psd_restarts += 1;
        }
        self.welch.reset();
    }

    /// Takes in one batch.
    pub fn ingest(&mut self, batch: &TelemetryBatch) {
        self.batches += 1;
        self.publisher_dropped_batches = batch.dropped_batches;
        for s in batch.valid() {
            self.ingest_sample(s);
        }
    }

    /// Takes in one sample.
    pub fn ingest_sample(&mut self, s: &TelemetrySample) {
        match self.tracker.observe(s.seq) {
            SeqEvent::Duplicate => return,
            SeqEvent::Restart => {
                self.ring.clear();
                self.restart_psd();
            }
            SeqEvent::First => {}
            SeqEvent::Next { lost } => {
                if lost >= self.welch.config().nperseg as u64 {
                    self.restart_psd();
                } else {
                    for _ in 0..lost {
                        self.welch.push(self.last_y);
                    }
                }
            }
        }
        if self.mode.is_some_and(|m| m != s.mode) {
            self.restart_psd();
        }
        self.mode = Some(s.mode);
        self.flags = s.flags.bits();
        self.ring.push(s);
        self.welch.push(s.measurement_um);
        self.last_y = s.measurement_um;
    }
}

/// The telemetry subscriber with its drain loop.
#[derive(Debug)]
pub struct TelemetryReader {
    subscriber: BusSubscriber<TelemetryBatch>,
}

impl TelemetryReader {
    /// Subscribes to the telemetry of `bus`'s instance.
    pub fn new(bus: &Bus) -> Result<Self, LiveError> {
        Ok(Self {
            subscriber: bus.telemetry_subscriber()?,
        })
    }

    /// Drains every queued batch into `f`, oldest first; returns how many.
    pub fn drain(&self, f: impl FnMut(&TelemetryBatch)) -> Result<usize, LiveError> {
        self.subscriber
            .drain(f)
            .map_err(|e| LiveError::Receive(format!("telemetry: {e}")))
    }
}

// ---------------------------------------------------------------------------
// CPU use
// ---------------------------------------------------------------------------

/// CPU time (user + system) this process has used so far.
pub fn process_cpu_time() -> Duration {
    // SAFETY: getrusage writes into the zeroed struct we pass.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: valid pointer; RUSAGE_SELF always exists.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    if rc != 0 {
        return Duration::ZERO;
    }
    let tv = |t: libc::timeval| Duration::new(t.tv_sec as u64, t.tv_usec as u32 * 1000);
    tv(usage.ru_utime) + tv(usage.ru_stime)
}

/// Share of one core this process uses: over the last interval (≥ 1 s) and
/// since it was created.
#[derive(Clone, Copy, Debug)]
pub struct CpuMeter {
    start_wall: Instant,
    start_cpu: Duration,
    mark_wall: Instant,
    mark_cpu: Duration,
    recent: Option<f64>,
}

impl Default for CpuMeter {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuMeter {
    /// Starts measuring now.
    pub fn new() -> Self {
        let now = Instant::now();
        let cpu = process_cpu_time();
        Self {
            start_wall: now,
            start_cpu: cpu,
            mark_wall: now,
            mark_cpu: cpu,
            recent: None,
        }
    }

    /// Closes the current interval if it is at least a second long.
    pub fn update(&mut self) {
        let now = Instant::now();
        let wall = now - self.mark_wall;
        if wall >= Duration::from_secs(1) {
            let cpu = process_cpu_time();
            self.recent = Some(percent(cpu.saturating_sub(self.mark_cpu), wall));
            self.mark_wall = now;
            self.mark_cpu = cpu;
        }
    }

    /// % of a core over the last closed interval (`None` in the first second).
    pub fn recent_percent(&self) -> Option<f64> {
        self.recent
    }

    /// % of a core since the meter started.
    pub fn average_percent(&self) -> f64 {
        percent(
            process_cpu_time().saturating_sub(self.start_cpu),
            self.start_wall.elapsed(),
        )
    }
}

fn percent(cpu: Duration, wall: Duration) -> f64 {
    if wall.is_zero() {
        0.0
    } else {
        100.0 * cpu.as_secs_f64() / wall.as_secs_f64()
    }
}

// ---------------------------------------------------------------------------
// Signals
// ---------------------------------------------------------------------------

/// A flag set by SIGINT, SIGTERM, SIGHUP or SIGQUIT (`realtime::signals`):
/// a second signal waits for the files to be finished, a third ends the
/// process at once (exit 1).
pub fn stop_on_signals() -> Result<Arc<AtomicBool>, LiveError> {
    realtime::signals::StopSignals::install(true)
        .map(|s| Arc::clone(s.flag()))
        .map_err(|e| LiveError::Config(format!("cannot install a signal handler: {e}")))
}

pub(crate) fn sleep_rest_of(period: Duration, since: Instant) {
    if let Some(rest) = period.checked_sub(since.elapsed()) {
        std::thread::sleep(rest);
    }
}

/// Something a polling loop does every `period` (redraw, publish): due at most once per poll,
/// and after a stall longer than a period it is next due a whole period after that poll,
/// not in a burst of catch-ups.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Periodic {
    next: Instant,
    period: Duration,
}

impl Periodic {
    /// First due at `first`, then every `period`.
    pub(crate) fn starting_at(first: Instant, period: Duration) -> Self {
        Self {
            next: first,
            period,
        }
    }

    /// Whether it is due at the poll of `now`; if so, when it is next due moves on.
    pub(crate) fn due(&mut self, now: Instant) -> bool {
        if now < self.next {
            return false;
        }
        self.next += self.period;
        if self.next < now {
            self.next = now + self.period;
        }
        true
    }
}

// ---------------------------------------------------------------------------
// analyzer record
// ---------------------------------------------------------------------------

/// When `analyzer record` stops (besides SIGINT / SIGTERM).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RecordLimit {
    /// Until a signal.
    Unlimited,
    /// After this many seconds.
    Seconds(f64),
    /// After this many rows.
    Samples(u64),
}

/// What `analyzer record` is asked.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordOptions {
    /// The files (`.npy`, `.csv` or `.mcap`), all of the same samples.
    pub out: Vec<PathBuf>,
    /// What an MCAP file's settings record says (the config the set runs with).
    pub header: recfile::mcap::RecordingHeader,
    /// rt-loop's `--out` directory: its HDR interval logs (`*.hlog`) are attached to the
    /// MCAP files at the end.
    pub hlog_dir: Option<PathBuf>,
    /// Instance name.
    pub instance: String,
    /// When to stop.
    pub limit: RecordLimit,
    /// Sample rate for the `time_s` column (`seq / fs`).
    pub fs_hz: f64,
}

/// What a recording run did.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordSummary {
    /// The files.
    pub out: Vec<PathBuf>,
    /// Events written to the MCAP files.
    pub events: u64,
    /// HDR interval logs attached to them (`--hlog-dir`).
    pub attached: usize,
    /// rt-loop's interval histograms written to the MCAP files (one per name and interval).
    pub histograms: u64,
    /// Timing snapshots written to the MCAP files.
    pub snapshots: u64,
    /// Rows written.
    pub rows: u64,
    /// Sample numbers of the first and last row.
    pub seq_range: Option<(u64, u64)>,
    /// Samples lost between the first and the last row (gaps in `seq`).
    pub lost: u64,
    /// Restarts of the set seen during the recording.
    pub restarts: u64,
    /// Whether a signal ended it.
    pub interrupted: bool,
    /// Wall time, s.
    pub seconds: f64,
    /// Mean CPU use, % of a core.
    pub cpu_percent: f64,
}

impl fmt::Display for RecordSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "recorded {} samples", self.rows)?;
        if let Some((a, b)) = self.seq_range {
            write!(f, " (seq {a}..={b})")?;
        }
        let files: Vec<String> = self.out.iter().map(|p| p.display().to_string()).collect();
        write!(
            f,
            " to {} in {:.1} s; lost {} samples",
            files.join(", "),
            self.seconds,
            self.lost
        )?;
        if self.events > 0 || self.snapshots > 0 {
            write!(
                f,
                "; {} events, {} timing snapshots",
                self.events, self.snapshots
            )?;
        }
        if self.histograms > 0 {
            write!(f, "; {} HDR interval histograms", self.histograms)?;
        }
        if self.attached > 0 {
            write!(f, "; {} HDR interval logs attached", self.attached)?;
        }
        if self.restarts > 0 {
            write!(f, "; the set restarted {} time(s)", self.restarts)?;
        }
        if self.interrupted {
            write!(f, "; ended by a signal")?;
        }
        write!(f, "; cpu {:.1} %", self.cpu_percent)
    }
}

/// The recording's flag bits for one telemetry sample (see
/// [`recfile::recording`]): saturated from the command, out of range from the
/// sensor, tripped when the command carries the safe state and the previous
/// sample's mode was not off, gap when samples are missing before it.
pub fn recording_flags(flags: TelemetryFlags, prev_mode: Option<u32>, gap: bool) -> u32 {
    let (sensor, command) = (flags.sensor(), flags.command());
    let mut out = 0;
    if command.intersects(CommandFlags::SATURATED) {
        out |= FLAG_SATURATED;
    }
    if sensor.intersects(SensorFlags::OUT_OF_RANGE) {
        out |= FLAG_OUT_OF_RANGE;
    }
    if command.intersects(CommandFlags::SAFE_STATE) && prev_mode.is_some_and(|m| m != 0) {
        out |= FLAG_TRIPPED;
    }
    if gap {
        out |= FLAG_GAP;
    }
    out
}

/// One telemetry sample as a recording row (`time_s = seq / fs`).
pub fn to_row(s: &TelemetrySample, fs_hz: f64, flags: u32) -> recfile::Sample {
    recfile::Sample {
        seq: s.seq,
        time_s: s.seq as f64 / fs_hz,
        measurement_um: s.measurement_um,
        command_a: s.command_a,
        excitation_um: s.excitation_um,
        mode: s.mode,
        flags,
    }
}

/// How often `analyzer record` flushes its file (and the NPY header's row
/// count): what a SIGKILL can lose at most.
pub const FLUSH_EVERY: Duration = Duration::from_millis(250);

/// Runs `f` on every sink; the first error.
fn write_all(
    sinks: &mut [crate::recorder::RecordSink],
    mut f: impl FnMut(&mut crate::recorder::RecordSink) -> Result<(), recfile::RecfileError>,
) -> Result<(), recfile::RecfileError> {
    sinks.iter_mut().try_for_each(&mut f)
}

/// rt-loop's interval histograms as `analyzer record` takes them in.
#[derive(Debug, Default)]
struct HistogramIntake {
    /// Written to the sinks.
    written: u64,
    /// The newest interval's end (`CLOCK_MONOTONIC` ns).
    newest_end_ns: Option<u64>,
}

impl HistogramIntake {
    /// Writes every queued interval that overlaps the recording (the service's history
    /// brings the newest interval from before it: one that ended before `started_ns` is
    /// skipped); the first write error.
    fn drain(
        &mut self,
        histograms: &Option<bus::BusSubscriber<bus::TimingHistogramInterval>>,
        started_ns: u64,
        sinks: &mut [crate::recorder::RecordSink],
    ) -> Result<(), recfile::RecfileError> {
        let Some(histograms) = histograms else {
            return Ok(());
        };
        let mut result = Ok(());
        let _ = histograms.drain(|h| {
            if h.end_ns < started_ns || result.is_err() {
                return;
            }
            self.newest_end_ns = Some(self.newest_end_ns.map_or(h.end_ns, |e| e.max(h.end_ns)));
            result = write_all(sinks, |sink| sink.write_timing_histogram(h));
            if result.is_ok() {
                self.written += 1;
            }
        });
        result
    }
}

/// Runs `analyzer record` until the limit or `stop`; the file is finished
/// on every path (also on an error after it was created).
pub fn record(options: &RecordOptions, stop: &AtomicBool) -> Result<RecordSummary, LiveError> {
    if !(options.fs_hz.is_finite() && options.fs_hz > 0.0) {
        return Err(LiveError::Config(format!(
            "--fs: must be a finite number > 0 (got {})",
            options.fs_hz
        )));
    }
    match options.limit {
        RecordLimit::Seconds(s) if !(s.is_finite() && s > 0.0) => {
            return Err(LiveError::Config(format!(
                "--duration: must be a finite number of seconds > 0 (got {s})"
            )));
        }
        RecordLimit::Samples(0) => {
            return Err(LiveError::Config("--samples: at least 1".into()));
        }
        _ => {}
    }
    if options.out.is_empty() {
        return Err(LiveError::Config("--out: at least one file".into()));
    }
    for out in &options.out {
        recfile::Format::from_path(out)?;
    }
    let bus = Bus::open(&options.instance, Role::Analyzer)?;
    let reader = TelemetryReader::new(&bus)?;
    let rt_status = bus.rt_status_subscriber()?;
    let events = bus.event_subscriber()?;
    // Only an MCAP file carries them.
    let histograms = if options
        .out
        .iter()
        .any(|o| matches!(recfile::Format::from_path(o), Ok(recfile::Format::Mcap)))
    {
        Some(bus.timing_histogram_subscriber()?)
    } else {
        None
    };
    let mut sinks = Vec::with_capacity(options.out.len());
    for out in &options.out {
        match crate::recorder::RecordSink::create(out, &options.header) {
            Ok(sink) => sinks.push(sink),
            Err(e) => {
                for sink in sinks {
                    let _ = sink.finish();
                }
                return Err(e.into());
            }
        }
    }
    let cpu = CpuMeter::new();
    let start = Instant::now();
    let started_ns = bus::monotonic_ns();
    let mut tracker = SeqTracker::default();
    let mut first_seq = None;
    let mut last_seq = None;
    let mut prev_mode = None;
    let mut write_error = None;
    let mut warned = false;
    let mut last_flush = Instant::now();
    let mut rows = 0u64;
    let mut block = Vec::with_capacity(bus::TELEMETRY_BATCH_LEN);
    let mut last_status_seq = None;
    let (mut event_count, mut snapshots) = (0u64, 0u64);
    // rt-loop's interval histograms: written, and the newest interval's end.
    let mut intervals = HistogramIntake::default();
    let mut last_time_ns = None;
    let target = match options.limit {
        RecordLimit::Samples(n) => n,
        _ => u64::MAX,
    };
    let deadline = match options.limit {
        RecordLimit::Seconds(s) => Some(start + Duration::from_secs_f64(s)),
        _ => None,
    };
    loop {
        let poll = Instant::now();
        reader.drain(|batch| {
            if write_error.is_some() {
                return;
            }
            block.clear();
            for s in batch.valid() {
                if rows >= target {
                    break;
                }
                let event = tracker.observe(s.seq);
                let gap = match event {
                    SeqEvent::Duplicate => continue,
                    SeqEvent::First => false,
                    SeqEvent::Next { lost } => lost > 0,
                    SeqEvent::Restart => true,
                };
                let flags = recording_flags(s.flags, prev_mode, gap);
                block.push(crate::recorder::sample_record(s, flags));
                rows += 1;
                first_seq.get_or_insert(s.seq);
                last_seq = Some(s.seq);
                last_time_ns = Some(s.time_ns);
                prev_mode = Some(s.mode);
            }
            if let Err(e) = write_all(&mut sinks, |sink| sink.write_block(&block, options.fs_hz)) {
                write_error = Some(e);
            }
        })?;
        // The service's history brings events from before the recording: skipped.
        let _ = events.drain(|e| {
            if e.time_ns < started_ns || write_error.is_some() {
                return;
            }
            let record = crate::recorder::event_record(e);
            event_count += 1;
            if let Err(err) = write_all(&mut sinks, |sink| sink.write_event(&record)) {
                write_error = Some(err);
            }
        });
        if write_error.is_none()
            && let Err(e) = intervals.drain(&histograms, started_ns, &mut sinks)
        {
            write_error = Some(e);
        }
        if let Ok(Some((status, _))) = rt_status.receive_latest()
            && last_status_seq != Some(status.status_seq)
            && status.published_ns >= started_ns
            && write_error.is_none()
        {
            last_status_seq = Some(status.status_seq);
            snapshots += 1;
            if let Err(e) = write_all(&mut sinks, |sink| sink.write_timing(&status)) {
                write_error = Some(e);
            }
        }
        if write_error.is_some() || rows >= target || stop.load(Ordering::Relaxed) {
            break;
        }
        if last_flush.elapsed() >= FLUSH_EVERY {
            last_flush = Instant::now();
            if let Err(e) = write_all(&mut sinks, |sink| sink.flush()) {
                write_error = Some(e);
                break;
            }
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        if !warned && first_seq.is_none() && start.elapsed() > Duration::from_secs(2) {
            warned = true;
            eprintln!(
                "analyzer: waiting for telemetry on {} (is rt-loop running with --instance {}?)",
                bus.names().telemetry,
                options.instance
            );
        }
        sleep_rest_of(POLL_INTERVAL, poll);
    }
    let interrupted = stop.load(Ordering::Relaxed);
    // The interval covering the last samples ends up to a second after them: waited for
    // (HISTOGRAM_WAIT at most), unless a signal ended the recording or rt-loop publishes
    // none.
    if let Some(last) = last_time_ns
        && write_error.is_none()
        && !interrupted
        && intervals.newest_end_ns.is_some()
    {
        let give_up = Instant::now() + crate::recorder::HISTOGRAM_WAIT;
        while intervals.newest_end_ns.is_some_and(|end| end < last)
            && Instant::now() < give_up
            && !stop.load(Ordering::Relaxed)
        {
            let poll = Instant::now();
            if let Err(e) = intervals.drain(&histograms, started_ns, &mut sinks) {
                write_error = Some(e);
                break;
            }
            sleep_rest_of(POLL_INTERVAL, poll);
        }
        // The interval's other names, published with it.
        std::thread::sleep(POLL_INTERVAL);
        if write_error.is_none()
            && let Err(e) = intervals.drain(&histograms, started_ns, &mut sinks)
        {
            write_error = Some(e);
        }
    }
    let mut finish_error = None;
    let mut attached = 0;
    if let Some(dir) = &options.hlog_dir {
        match crate::recorder::hlog_files(dir) {
            Ok(files) => {
                for (name, path) in files {
                    match std::fs::read(&path) {
                        Ok(data) => {
                            if let Err(e) = write_all(&mut sinks, |sink| {
                                sink.attach(&name, crate::recorder::HLOG_MEDIA_TYPE, &data)
                            }) {
                                finish_error.get_or_insert(e);
                            }
                            attached += 1;
                        }
                        Err(e) => eprintln!("analyzer: cannot attach {}: {e}", path.display()),
                    }
                }
            }
            Err(e) => eprintln!("analyzer: --hlog-dir {}: {e}", dir.display()),
        }
        if attached == 0 {
            eprintln!(
                "analyzer: no rt-loop *.hlog in {} (rt-loop --out DIR writes them)",
                dir.display()
            );
        }
    }
    for sink in sinks {
        if let Err(e) = sink.finish() {
            finish_error.get_or_insert(e);
        }
    }
    if let Some(e) = write_error.or(finish_error) {
        return Err(e.into());
    }
    Ok(RecordSummary {
        out: options.out.clone(),
        attached,
        histograms: intervals.written,
        events: event_count,
        snapshots,
        rows,
        seq_range: first_seq.zip(last_seq),
        lost: tracker.lost,
        restarts: tracker.restarts,
        interrupted,
        seconds: start.elapsed().as_secs_f64(),
        cpu_percent: cpu.average_percent(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, y: f64) -> TelemetrySample {
        TelemetrySample {
            seq,
            measurement_um: y,
            mode: 2,
            ..Default::default()
        }
    }

    #[test]
    fn tracker_counts_gaps_restarts_and_duplicates() {
        let mut t = SeqTracker::default();
        assert_eq!(t.observe(10), SeqEvent::First);
        assert_eq!(t.observe(11), SeqEvent::Next { lost: 0 });
        assert_eq!(t.observe(15), SeqEvent::Next { lost: 3 });
        assert_eq!(t.observe(15), SeqEvent::Duplicate);
        assert_eq!(t.observe(3), SeqEvent::Restart);
        assert_eq!(t.observe(5), SeqEvent::Next { lost: 1 });
        assert_eq!((t.received, t.lost, t.gaps), (5, 4, 2));
        assert_eq!((t.restarts, t.duplicates), (1, 1));
    }

    #[test]
    fn ring_is_addressed_by_seq_and_knows_lost_slots() {
        let mut r = SampleRing::new(8);
        assert_eq!(r.held(), None);
        for seq in [5, 6, 7, 9, 10] {
            r.push(&sample(seq, seq as f64));
        }
        assert_eq!(r.held(), Some((5, 10)));
        assert!(r.get(8).is_none());
        assert_eq!(r.get(9).unwrap().measurement_um, 9.0);
        for seq in 11..=20 {
            r.push(&sample(seq, 0.0));
        }
        assert_eq!(r.held(), Some((13, 20)));
        assert!(r.get(12).is_none() && r.get(13).is_some() && r.get(21).is_none());
        r.clear();
        r.push(&sample(2, 0.0));
        assert_eq!(r.held(), Some((2, 2)));
        assert!(r.get(1).is_none());
    }

    #[test]
    fn flags_map_to_the_recording_bits() {
        let sat = TelemetryFlags::combine(SensorFlags::empty(), CommandFlags::SATURATED);
        assert_eq!(recording_flags(sat, Some(3), false), FLAG_SATURATED);
        let oor = TelemetryFlags::combine(SensorFlags::OUT_OF_RANGE, CommandFlags::empty());
        assert_eq!(
            recording_flags(oor, None, true),
            FLAG_OUT_OF_RANGE | FLAG_GAP
        );
        let safe = TelemetryFlags::combine(SensorFlags::empty(), CommandFlags::SAFE_STATE);
        assert_eq!(recording_flags(safe, Some(3), false), FLAG_TRIPPED);
        assert_eq!(recording_flags(safe, Some(0), false), 0);
    }

    #[test]
    fn state_fills_short_gaps_for_the_psd_and_restarts_on_mode_change() {
        let config = LiveConfig {
            nperseg: 16,
            segments: 4,
            ring_seconds: 1.0,
            fs_hz: 100.0,
            ..LiveConfig::default()
        };
        let mut st = LiveState::new(&config).unwrap();
        for seq in 1..=41 {
            if seq % 10 != 0 {
                st.ingest_sample(&sample(seq, (seq as f64).sin()));
            }
        }
        assert_eq!(st.tracker.lost, 4);
        // 41 positions pushed (37 received + 4 held): segments at 16, 24, 32, 40.
        assert_eq!(st.welch.total_segments(), 4);
        let mut other = sample(42, 0.0);
        other.mode = 3;
        st.ingest_sample(&other);
        assert_eq!(st.welch.total_segments(), 0);
        assert_eq!(st.psd_restarts, 1);
    }

    #[test]
    fn a_periodic_job_is_due_once_per_period_and_not_in_a_burst_after_a_stall() {
        let start = Instant::now();
        let ms = Duration::from_millis;
        let mut job = Periodic::starting_at(start + ms(250), ms(250));
        assert!(!job.due(start));
        assert!(job.due(start + ms(250)));
        assert!(!job.due(start + ms(260)), "once per period");
        assert!(job.due(start + ms(510)));
        assert!(!job.due(start + ms(749)));
        assert!(
            job.due(start + ms(755)),
            "on the period's grid, not 250 ms after a late poll"
        );
        // A stall of 2 s: due once, then a whole period after that poll.
        assert!(job.due(start + ms(2_750)));
        assert!(!job.due(start + ms(2_900)));
        assert!(job.due(start + ms(3_000)));
    }

    #[test]
    fn config_validation_names_the_flag() {
        let nperseg_too_large = LiveConfig {
            nperseg: 8192,
            ..LiveConfig::default()
        };
        let no_ring = LiveConfig {
            ring_seconds: 0.0,
            ..LiveConfig::default()
        };
        for (bad, flag) in [
            (nperseg_too_large, "--nperseg"),
            (no_ring, "--ring-seconds"),
        ] {
            let message = bad.validate().unwrap_err().to_string();
            assert!(message.contains(flag), "{message}");
        }
        assert_eq!(LiveConfig::default().ring_capacity(), 1_200_000);
    }

    /// CPU time of the whole process from `CLOCK_PROCESS_CPUTIME_ID`, a
    /// clock the meter does not use (it reads `getrusage`).
    fn clock_process_cpu() -> Duration {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes the timespec it is given.
        assert_eq!(
            unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) },
            0
        );
        Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
    }

    #[test]
    fn cpu_meter_reports_the_share_an_independent_clock_measures() {
        // The meter's start and end readings are bracketed by readings of
        // the process CPU clock and the wall clock, so its share must lie
        // between the smallest and the largest the brackets allow (other
        // tests' threads count on both sides alike); getrusage has µs
        // resolution.
        let (cpu_a, wall_a) = (clock_process_cpu(), Instant::now());
        let m = CpuMeter::new();
        let (cpu_b, wall_b) = (clock_process_cpu(), Instant::now());
        let mut x = 0u64;
        while wall_b.elapsed() < Duration::from_millis(200) {
            x = x.wrapping_mul(31).wrapping_add(1);
        }
        std::hint::black_box(x);
        let (cpu_c, wall_c) = (clock_process_cpu(), Instant::now());
        let p = m.average_percent();
        let (cpu_d, wall_d) = (clock_process_cpu(), Instant::now());
        let slack = Duration::from_micros(2);
        let share = |cpu: Duration, wall: Duration| 100.0 * cpu.as_secs_f64() / wall.as_secs_f64();
        let low = share((cpu_c - cpu_b).saturating_sub(slack), wall_d - wall_a);
        let high = share(cpu_d - cpu_a + slack, wall_c - wall_b);
        println!("cpu meter {p:.2} %, bracket {low:.2}..{high:.2} %");
        assert!(low <= p && p <= high, "{p} outside {low}..{high}");
        // the bracket is far narrower than the factor 2 the old 10-250 %
        // window let pass
        assert!(
            low > 0.0 && high < 1.5 * low,
            "bracket too wide: {low}..{high}"
        );
    }
}
