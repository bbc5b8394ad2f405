//! The open live analyzer: its ports (telemetry, heartbeats, events, rt-loop's interval
//! histograms for the flight recorder) and the
//! results service it serves from the telemetry [`crate::live`] keeps, and the poll loop
//! `analyzer live` (`run.rs`) and `analyzer serve` (`web.rs`) both run
//! (`LiveSession::poll_until_stopped`), each with its own work after a poll. Above `live`
//! and `results`, below the terminal view, `run` and `web`.

use crate::live::{
    CpuMeter, LiveConfig, LiveError, LiveState, POLL_INTERVAL, Periodic, TelemetryReader,
    sleep_rest_of,
};
use bus::ports::AnalysisServer;
use bus::stall::StallSummary;
use bus::{
    Bus, BusSubscriber, EventKind, IoStatus, LoopEvent, Role, RtLoopStatus, TimingHistogramInterval,
};
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// An open live analyzer: its ports and its state. Everything runs on the
/// thread that opened it (the ports are `!Send`): call [`poll`](Self::poll)
/// every [`crate::live::POLL_INTERVAL`].
#[derive(Debug)]
pub struct LiveSession {
    bus: Bus,
    reader: TelemetryReader,
    rt_status: BusSubscriber<RtLoopStatus>,
    io_status: BusSubscriber<IoStatus>,
    events: BusSubscriber<LoopEvent>,
    /// rt-loop's interval histograms, subscribed to when the flight recorder is on.
    histograms: Option<BusSubscriber<TimingHistogramInterval>>,
    server: Option<AnalysisServer>,
    /// Why the results service is not served, if it is not.
    pub server_note: Option<String>,
    /// Received telemetry.
    pub state: LiveState,
    /// The newest rt-loop heartbeat.
    pub rt: Option<RtLoopStatus>,
    /// The newest I/O heartbeat.
    pub io: Option<IoStatus>,
    /// Results requests answered.
    pub requests_served: u64,
    /// When the session was opened.
    pub started: Instant,
    started_ns: u64,
    rt_gaps_base: Option<u64>,
    /// The loop's stalls seen on `events` since the session opened.
    pub stalls: StallSummary,
    /// Trips seen on `events`.
    pub trips: u64,
    /// The newest trip event.
    pub last_trip: Option<LoopEvent>,
    /// Events this session missed (gaps in `event_seq`).
    pub events_lost: u64,
    last_event_seq: Option<u64>,
    /// The flight recorder, if on.
    pub flight: Option<crate::recorder::FlightRecorder>,
    flight_prev_mode: Option<u32>,
    flight_tracker: crate::live::SeqTracker,
    loss_watch: crate::recorder::SensorLossWatch,
}

impl LiveSession {
    /// Opens the bus as the analyzer, subscribes and (if configured) creates
    /// the results server. A results service already served by another
    /// analyzer of the instance is noted in `server_note`, not an error.
    pub fn open(config: &LiveConfig) -> Result<Self, LiveError> {
        let state = LiveState::new(config)?;
        let flight = match &config.flight {
            Some(f) => {
                Some(crate::recorder::FlightRecorder::new(f.clone()).map_err(LiveError::Config)?)
            }
            None => None,
        };
        if let (Some(f), Some(c)) = (&flight, &config.flight) {
            eprintln!(
                "analyzer: flight recorder: the last {} s of every stream ({:.1} MB, allocated \
                 now, of which {:.2} MB rt-loop's interval histograms) -> \
                 {}/<UTC>-<cause>.mcap on a trip, a burst of {} misses/stalls in 1 s, \
                 a sensor loss or `supervisor snapshot`",
                c.seconds,
                f.bytes() as f64 / 1e6,
                f.histogram_bytes() as f64 / 1e6,
                c.dir.display(),
                c.miss_burst
            );
        }
        let bus = Bus::open(&config.instance, Role::Analyzer)?;
        let reader = TelemetryReader::new(&bus)?;
        let rt_status = bus.rt_status_subscriber()?;
        let io_status = bus.io_status_subscriber()?;
        let events = bus.event_subscriber()?;
        let histograms = match flight {
            Some(_) => Some(bus.timing_histogram_subscriber()?),
            None => None,
        };
        let (server, server_note) = if config.serve_results {
            match bus.analysis_server() {
                Ok(s) => (Some(s), None),
                Err(e) => (None, Some(format!("not serving the results service: {e}"))),
            }
        } else {
            (None, Some("results service off".to_owned()))
        };
        Ok(Self {
            bus,
            reader,
            rt_status,
            io_status,
            events,
            histograms,
            server,
            server_note,
            state,
            rt: None,
            io: None,
            requests_served: 0,
            started: Instant::now(),
            started_ns: bus::monotonic_ns(),
            rt_gaps_base: None,
            stalls: StallSummary::default(),
            trips: 0,
            last_trip: None,
            events_lost: 0,
            last_event_seq: None,
            flight,
            flight_prev_mode: None,
            flight_tracker: crate::live::SeqTracker::default(),
            loss_watch: crate::recorder::SensorLossWatch::new(bus::monotonic_ns()),
        })
    }

    /// The bus.
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Whether this session serves the results service.
    pub fn serving(&self) -> bool {
        self.server.is_some()
    }

    /// One poll: drains the telemetry, reads the heartbeats, answers pending
    /// results requests. Returns the batches received.
    pub fn poll(&mut self) -> Result<usize, LiveError> {
        let state = &mut self.state;
        let (flight, prev_mode, tracker) = (
            &mut self.flight,
            &mut self.flight_prev_mode,
            &mut self.flight_tracker,
        );
        let n = self.reader.drain(|b| {
            state.ingest(b);
            if let Some(flight) = flight.as_mut() {
                for s in b.valid() {
                    let gap = match tracker.observe(s.seq) {
                        crate::live::SeqEvent::Duplicate => continue,
                        crate::live::SeqEvent::First => false,
                        crate::live::SeqEvent::Next { lost } => lost > 0,
                        crate::live::SeqEvent::Restart => true,
                    };
                    let flags = crate::live::recording_flags(s.flags, *prev_mode, gap);
                    *prev_mode = Some(s.mode);
                    if let Some(written) =
                        flight.push_sample(crate::recorder::sample_record(s, flags))
                    {
                        report_written(&written);
                    }
                }
            }
        })?;
        let now_ns = bus::monotonic_ns();
        if n > 0 {
            self.loss_watch.samples_came(now_ns);
        } else if let Some(flight) = self.flight.as_mut() {
            if self
                .loss_watch
                .lost(now_ns, self.rt.map(|s| s.published_ns), self.state.mode)
            {
                // rt-loop runs, its controller was on, and no sample comes: the sensor
                // stream stopped (an I/O process that ended while the loop controlled).
                flight.trigger(crate::recorder::Cause::SensorLoss, 0);
            }
            if flight.awaits_samples()
                && self.loss_watch.silent_ns(now_ns) > 1_000_000_000
                && let Some(written) = flight.end_window()
            {
                // The telemetry stopped (a sensor loss, the set ended): what came is written
                // (and waits for its histograms like any window).
                report_written(&written);
            }
        }
        if let (Some(flight), Some(histograms)) = (self.flight.as_mut(), &self.histograms) {
            let _ = histograms.drain(|h| flight.push_histogram(h));
            if let Some(written) = flight.poll(now_ns) {
                report_written(&written);
            }
            while let Some(written) = flight.take_written() {
                report_written(&written);
            }
        }
        if let Ok(Some((s, _))) = self.rt_status.receive_latest() {
            if let Some(flight) = self.flight.as_mut()
                && s.published_ns >= self.started_ns
            {
                flight.push_status(&s);
            }
            if self.rt_gaps_base.is_none_or(|b| s.sensor_gaps < b) {
                self.rt_gaps_base = Some(s.sensor_gaps);
            }
            self.rt = Some(s);
        }
        if let Ok(Some((s, _))) = self.io_status.receive_latest() {
            self.io = Some(s);
        }
        let started_ns = self.started_ns;
        let _ = self.events.drain(|e| {
            // The service's history brings events from before this session: skip them.
            if e.time_ns < started_ns {
                return;
            }
            if let Some(last) = self.last_event_seq
                && e.event_seq > last + 1
            {
                self.events_lost += e.event_seq - last - 1;
            }
            self.last_event_seq = Some(e.event_seq);
            if let Some(flight) = self.flight.as_mut() {
                flight.push_event(e);
            }
            match EventKind::try_from(e.kind) {
                Ok(EventKind::Stall) => {
                    self.stalls.count += 1;
                    self.stalls.total_ns += e.duration_ns;
                    self.stalls.max_ns = self.stalls.max_ns.max(e.duration_ns);
                    self.stalls.io_zero +=
                        u64::from(e.stall_flags().intersects(bus::StallFlags::IO_ZERO_CURRENT));
                }
                Ok(EventKind::Trip) => {
                    self.trips += 1;
                    self.last_trip = Some(*e);
                }
                Ok(EventKind::ModeChange | EventKind::PeaksReplaced) | Err(_) => {}
            }
        });
        if let Some(server) = &self.server {
            let flight = &mut self.flight;
            let mut snapshot = || {
                flight.as_mut().map(|f| {
                    let (path, seq) = f.trigger(crate::recorder::Cause::Snapshot, 0);
                    (path.display().to_string(), seq)
                })
            };
            self.requests_served += crate::results::serve(server, &self.state, &mut snapshot);
        }
        Ok(n)
    }

    /// Sensor samples rt-loop itself never saw since this session's first
    /// heartbeat from it (its `sensor_gaps` counter): they are part of the
    /// lost samples (rt-loop cannot publish what it did not receive), the
    /// rest were lost between rt-loop and the analyzer. Approximate: the
    /// heartbeat comes at 10 Hz.
    pub fn loop_gaps(&self) -> Option<u64> {
        Some(self.rt?.sensor_gaps.saturating_sub(self.rt_gaps_base?))
    }

    /// The loop of `analyzer live` and `analyzer serve`: polls the session and `cpu` every
    /// [`POLL_INTERVAL`] and calls `each_poll` after every poll (with whether `schedule` is
    /// due), until `each_poll` breaks, `stop` is set or `duration` seconds from the session's
    /// start have passed. A poll's or `each_poll`'s error ends it.
    pub(crate) fn poll_until_stopped(
        &mut self,
        cpu: &mut CpuMeter,
        mut schedule: Periodic,
        duration: Option<f64>,
        stop: &AtomicBool,
        mut each_poll: impl FnMut(&mut Self, &CpuMeter, bool) -> Result<ControlFlow<()>, LiveError>,
    ) -> Result<(), LiveError> {
        let deadline = duration.map(|d| self.started + Duration::from_secs_f64(d));
        loop {
            let poll = Instant::now();
            self.poll()?;
            cpu.update();
            if each_poll(self, cpu, schedule.due(poll))?.is_break() {
                return Ok(());
            }
            if stop.load(Ordering::Relaxed) || deadline.is_some_and(|d| Instant::now() >= d) {
                return Ok(());
            }
            sleep_rest_of(POLL_INTERVAL, poll);
        }
    }

    /// Writes what the flight recorder waits for now (the set is stopping).
    pub fn finish_flight(&mut self) {
        let Some(flight) = self.flight.as_mut() else {
            return;
        };
        if let Some(written) = flight.write_pending() {
            report_written(&written);
        }
        while let Some(written) = flight.take_written() {
            report_written(&written);
        }
    }

    /// The one-line status of `--no-tui`.
    pub fn status_line(&mut self, cpu: &CpuMeter) -> String {
        status_line(self, cpu)
    }
}

/// Says on stderr what the flight recorder wrote, and gives the heap its writing freed back
/// to the system.
fn report_written(written: &crate::recorder::Written) {
    return_freed_heap();
    match &written.result {
        Ok(n) => eprintln!(
            "analyzer: flight recorder: {} at seq {}: wrote {} ({n} samples)",
            written.cause.name(),
            written.event_seq,
            written.path.display()
        ),
        Err(e) => eprintln!(
            "analyzer: flight recorder: {} at seq {}: not written: {e}",
            written.cause.name(),
            written.event_seq
        ),
    }
}

/// Returns the heap pages that are free back to the system.
///
/// Writing a flight file encodes the whole ring (about a megabyte at the default 1 s) and then
/// frees it; glibc keeps freed memory in its arenas, so without this a long-running analyzer
/// shows each window's encoding buffers as resident memory it never uses again (the soak test
/// saw +1.1 MiB after a window written mid-session). `malloc_trim` is glibc's: other C
/// libraries return large blocks themselves, and there this does nothing.
fn return_freed_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim takes no pointers; it only walks glibc's own arenas under their locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// The mode's name from its wire value.
pub fn mode_name(mode: Option<u32>) -> String {
    mode.map_or_else(|| "-".to_owned(), bus::Mode::name_of)
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn status_line(s: &mut LiveSession, cpu: &CpuMeter) -> String {
    use std::fmt::Write as _;
    let mut line = String::new();
    let t = s.started.elapsed().as_secs_f64();
    let mode = mode_name(s.state.mode);
    let rms = s.state.welch.rms();
    let st = &s.state;
    let _ = write!(line, "t {t:.1} s mode {mode} ");
    match rms {
        Some(r) => {
            let _ = write!(
                line,
                "rms {:.3} nm ({} seg) ",
                r * 1000.0,
                st.welch.segments()
            );
        }
        None => line.push_str("rms - nm "),
    }
    let _ = write!(
        line,
        "received {} lost {} gaps {} restarts {}",
        st.tracker.received, st.tracker.lost, st.tracker.gaps, st.tracker.restarts
    );
    if let Some(g) = s.loop_gaps() {
        let _ = write!(line, " (rt-loop missed ~{g})");
    }
    if let Some(rt) = &s.rt {
        let _ = write!(
            line,
            " | rt period p99 {:.1} max {:.1} us, round trip p99 {:.1} us, misses {}",
            us(rt.period.p99_ns),
            us(rt.period.max_ns),
            us(rt.round_trip.p99_ns),
            rt.deadline_misses
        );
    }
    let _ = write!(
        line,
        " | stalls {} (longest {:.1} ms, 0 A in {}) trips {}",
        s.stalls.count,
        s.stalls.max_ns as f64 * 1e-6,
        s.stalls.io_zero,
        s.trips
    );
    // Once there is something to say (a file waits or was written): before, the line is
    // long enough, and the recorder's directory was said at the start.
    if let Some(flight) = &s.flight
        && (flight.pending().is_some() || flight.last_file().is_some())
    {
        let _ = write!(line, " | {}", flight.status_text());
    }
    if let Some(io) = &s.io {
        let _ = write!(
            line,
            " | io period p99 {:.1} us, round trip p99 {:.1} us",
            us(io.period.p99_ns),
            us(io.round_trip.p99_ns)
        );
    }
    let _ = write!(
        line,
        " | served {} | cpu {} % (avg {:.1} %)",
        s.requests_served,
        cpu.recent_percent()
            .map_or_else(|| "-".to_owned(), |p| format!("{p:.1}")),
        cpu.average_percent()
    );
    line
}
