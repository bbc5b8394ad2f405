//! The I/O loop: sample clock and the I/O side of the sensor/command contract.
//!
//! # One tick
//!
//! Tick `k` (`k` = 1, 2, ...) publishes sensor sample `seq = k`:
//!
//! Steps 1 and 2 are the [`CommandArbiter`]'s (pure, unit-tested in
//! [`crate::arbiter`]); this loop counts, times and reports its outcomes.
//!
//! 1. the command subscriber is drained; of the commands answering sample
//!    `k − 1` the newest *valid* one is kept (in lockstep the first one,
//!    valid or not, decides, so that no timing can change the result; further
//!    ones count as `commands_duplicate`). A command answering an older sample
//!    is stale (`commands_late`); one answering a sample not yet published, a
//!    non-finite current or `|current_a|` above `actuator.current_limit_a` is
//!    refused (`commands_refused`, the first one reported on stderr) and
//!    treated as missing. The one exception: a [`bus::CommandFlags::SAFE_STATE`]
//!    command answering the *next* sample `k` is the controller's sensor
//!    timeout ("no sample came after `k − 1`"): it is kept as the answer to
//!    sample `k` from its publication on, and applied at tick `k + 1` unless
//!    a regular answer to `k` replaces it (`early_safe_requests`);
//! 2. with the answer to `k − 1`: it is applied (0 A if it carries
//!    [`bus::CommandFlags::SAFE_STATE`]), and the robot servo follows its
//!    [`bus::CommandFlags::SERVO_ON`]. Without it (`commands_missing`, sample flag
//!    `COMMAND_LATE`) the last applied command is held; after
//!    `io.command_timeout_periods` consecutive periods without a valid command
//!    the current is forced to 0 A and the samples carry `SAFE_STATE` until a
//!    valid command arrives again (each entry and exit reported on stderr);
//! 3. the backend applies the current and samples the sensor
//!    ([`IoBackend::sample`]: the plant simulator's `step`, i.e. the command
//!    answering reading `k − 1` acts from sample `k` on; no extra delay);
//! 4. the [`SensorSample`] is published (`sample_time_ns` = the tick's wake-up;
//!    in lockstep every sample carries [`SensorFlags::LOCKSTEP`]);
//!    every `status_every` samples (or [`STATUS_MAX_INTERVAL_NS`] after the
//!    last, whichever comes first) an [`IoStatus`] heartbeat is started.
//!
//! After a tick the next one is at least half a period away
//! ([`Pacer::defer_next_to`]): a tick that woke late would otherwise be
//! followed within ns by the next, which finds the controller's answer to
//! the sample just published not there yet and counts the I/O side's own
//! delay as a controller stall (`COMMAND_LATE`, or 0 A after the
//! controller's sensor-timeout request). The grid deadlines skipped for it
//! count as deadline misses.
//!
//! Between ticks the loop polls the command subscriber, so a command is picked
//! up (and its round trip measured) as soon as it arrives, and runs the
//! background work (heartbeat slices, one-time reports, interval-log hand-off)
//! only when enough of the period is left: nothing delays a sample.
//!
//! `applied_command_seq` is the `answers_seq` of the command applied while
//! sampling; 0 before the first command and while the current is forced to
//! 0 A after a command timeout.
//!
//! # Allocation
//!
//! Everything is allocated by [`IoLoop::new`] and the set-up calls
//! ([`IoPorts::warm_up`] fills the bus's per-thread loan cache). [`IoLoop::tick`],
//! [`IoLoop::poll_commands`], [`IoLoop::background`] and the run loops do not
//! allocate (`plant-sim/tests/alloc.rs` counts them). The one-time stderr reports are
//! formatted into a stack buffer ([`crate::report`]) and cost one `write(2)`
//! each, made between ticks; they happen on state changes only.

use std::sync::atomic::{AtomicBool, Ordering};

use bus::iceoryx2::service::port_factory::PortFactory as _;
use bus::{
    ActuatorCommand, Bus, BusError, BusPublisher, BusSubscriber, IoStatus, PortError, SensorFlags,
    SensorSample,
};
use control::Settings;
use realtime::clock::sleep_until_ns;
use realtime::monotonic_ns;
use realtime::pacing::{Pacer, Tick, WaitStrategy};

pub use crate::arbiter::Answer;
use crate::arbiter::{ArbiterConfig, CommandArbiter, Offered, Refusal};
use crate::backend::IoBackend;
use crate::record::Recorder;
use crate::report::report;
use crate::status::{StatusQuantity, StatusWork};
use crate::timing::{HlogRecorders, LoopTiming, Quantity};

/// Samples between two [`IoStatus`] heartbeats (10 Hz at 20 kHz).
pub const STATUS_EVERY: u64 = 2000;

/// A heartbeat is also started when this long (ns of the host clock) has passed since the
/// last one: in lockstep the samples come as fast as the controller answers, and on a
/// loaded machine 2000 of them can take seconds, which the supervisor would take for an
/// I/O process gone (it switches nothing on without a heartbeat in the last 0.5 s). Twice
/// the real-time interval, so that paced at the sample clock the count comes first.
pub const STATUS_MAX_INTERVAL_NS: u64 = 200_000_000;

/// A background slice runs only if at least this much time is left before the
/// next deadline (the slowest slice, a percentile scan, takes a few µs).
pub const SLICE_BUDGET_NS: u64 = 10_000;

/// Safe-state episodes reported on stderr; later ones are only counted.
pub const MAX_EPISODE_REPORTS: u64 = 5;

/// The three ports of the I/O process.
#[derive(Debug)]
pub struct IoPorts {
    /// `sensor` publisher.
    pub sensor: BusPublisher<SensorSample>,
    /// `command` subscriber.
    pub command: BusSubscriber<ActuatorCommand>,
    /// `status/io` publisher.
    pub status: BusPublisher<IoStatus>,
}

impl IoPorts {
    /// Creates the ports on `bus` (opened as [`bus::Role::Io`]).
    pub fn open(bus: &Bus) -> Result<Self, BusError> {
        Ok(Self {
            sensor: bus.sensor_publisher()?,
            command: bus.command_subscriber()?,
            status: bus.io_status_publisher()?,
        })
    }

    /// Loans (and returns unsent) one sample on each publisher, so the first
    /// loan's allocation happens here and not in the loop, and connects to the
    /// subscribers present now. Publishes nothing.
    pub fn warm_up(&self) -> Result<(), BusError> {
        let port_err = |e: PortError| BusError::Port {
            service: "warm-up".into(),
            port: "publisher",
            detail: e.to_string(),
        };
        drop(
            self.sensor
                .inner()
                .loan_uninit()
                .map_err(|e| port_err(e.into()))?,
        );
        drop(
            self.status
                .inner()
                .loan_uninit()
                .map_err(|e| port_err(e.into()))?,
        );
        self.sensor.update_connections()?;
        self.status.update_connections()
    }
}

/// What the loop needs from the settings and the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct IoConfig {
    /// Sample period, ns.
    pub period_ns: u64,
    /// Consecutive periods without a valid command before 0 A is forced.
    pub command_timeout_periods: u32,
    /// Commands with `|current_a|` above this (A) are refused.
    pub current_limit_a: f64,
    /// Robot servo until the first command is applied.
    pub initial_servo: bool,
    /// Samples between heartbeats.
    pub status_every: u64,
    /// Process start (`CLOCK_MONOTONIC` ns) for `uptime_ns`.
    pub start_ns: u64,
    /// Process id for the heartbeat.
    pub pid: u32,
}

impl IoConfig {
    /// From the validated settings.
    pub fn from_settings(settings: &Settings, initial_servo: bool) -> Self {
        Self {
            period_ns: (settings.sample_period_s() * 1e9).round() as u64,
            command_timeout_periods: settings.io.command_timeout_periods,
            current_limit_a: settings.actuator.current_limit_a,
            initial_servo,
            status_every: STATUS_EVERY,
            start_ns: monotonic_ns(),
            pid: std::process::id(),
        }
    }
}

/// Counters of the loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Sensor samples published (a failed publish leaves a gap in `seq`).
    pub samples_published: u64,
    /// Sensor publishes that failed.
    pub publish_failures: u64,
    /// Commands received (all, valid or not).
    pub commands_received: u64,
    /// Commands applied.
    pub commands_applied: u64,
    /// Ticks without a valid answer to the previous sample (held or 0 A).
    pub commands_missing: u64,
    /// Commands answering an older sample than the last published one (stale).
    pub commands_late: u64,
    /// Further valid answers to a sample that already had one (they replace it
    /// in realtime pace, are ignored in lockstep).
    pub commands_duplicate: u64,
    /// Commands refused (non-finite or over-limit current, or answering a
    /// sample not yet published).
    pub commands_refused: u64,
    /// Safe-state commands answering the sample not yet published (the
    /// controller's sensor timeout; see the module doc): not refused.
    pub early_safe_requests: u64,
    /// Receive errors on the command port.
    pub receive_errors: u64,
    /// Times the command timeout forced 0 A.
    pub safe_state_entries: u64,
    /// Sample deadlines skipped because a tick was more than a period late.
    pub deadline_misses: u64,
    /// Heartbeats published.
    pub status_published: u64,
    /// Heartbeat publishes that failed.
    pub status_failures: u64,
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// The requested number of samples was published.
    Samples,
    /// SIGINT / SIGTERM (the stop flag).
    Signal,
    /// Lockstep: no answer to sample `seq` within the timeout.
    ControllerTimeout {
        /// The unanswered sample.
        seq: u64,
    },
}

#[derive(Debug, Default)]
struct Reports {
    safe_entered: Option<u64>,
    safe_left: Option<(u64, u64)>,
    refusal: Option<(Refusal, ActuatorCommand, u64)>,
    refusal_reported: bool,
    episodes_reported: u64,
}

/// Samples whose grid deadlines are kept for the `reaction` histogram (3.2 ms at 20 kHz).
const REACTION_RING: usize = 64;

/// The I/O process's loop around an [`IoBackend`].
#[derive(Debug)]
pub struct IoLoop<B: IoBackend> {
    backend: B,
    ports: IoPorts,
    cfg: IoConfig,
    /// Last published `seq` (0: none yet).
    seq: u64,
    last_sample: SensorSample,
    /// Grid deadline of the tick now being served (set by [`Self::note_tick`]; 0 in lockstep).
    tick_deadline_ns: u64,
    /// When the last heartbeat was started (host clock, ns).
    status_started_ns: u64,
    /// `(seq, grid deadline)` of the last [`REACTION_RING`] samples, at `seq % REACTION_RING`.
    recent_deadlines: [(u64, u64); REACTION_RING],
    /// The oldest published sample no command has reacted to yet: `(seq, grid deadline)`.
    awaiting_reaction: Option<(u64, u64)>,
    /// Which command drives the actuator (choice, validation, hold, timeout).
    arbiter: CommandArbiter,
    /// The previous tick had its answer (the controller is keeping up).
    last_answered: bool,
    /// Flags of the pace: [`SensorFlags::LOCKSTEP`] in lockstep.
    pace_flags: SensorFlags,
    counters: Counters,
    reports: Reports,
    timing: LoopTiming,
    status: StatusWork,
    status_seq: u64,
    record: Option<Recorder>,
}

impl<B: IoBackend> IoLoop<B> {
    /// A loop that has published nothing yet; allocates every buffer.
    pub fn new(backend: B, ports: IoPorts, cfg: IoConfig) -> Self {
        let arbiter = CommandArbiter::new(ArbiterConfig {
            command_timeout_periods: cfg.command_timeout_periods,
            current_limit_a: cfg.current_limit_a,
            initial_servo: cfg.initial_servo,
        });
        Self {
            backend,
            ports,
            cfg,
            seq: 0,
            last_sample: SensorSample::default(),
            tick_deadline_ns: 0,
            // The start-up heartbeat is published as the loop is made.
            status_started_ns: monotonic_ns(),
            recent_deadlines: [(0, 0); REACTION_RING],
            awaiting_reaction: None,
            arbiter,
            last_answered: false,
            pace_flags: SensorFlags::empty(),
            counters: Counters::default(),
            reports: Reports::default(),
            timing: LoopTiming::new(),
            status: StatusWork::new(),
            status_seq: 0,
            record: None,
        }
    }

    /// Adds the `--out` interval logs.
    pub fn set_hlogs(&mut self, hlogs: HlogRecorders) {
        self.timing.set_hlogs(hlogs);
    }

    /// Adds the `--record` buffer.
    pub fn set_recorder(&mut self, recorder: Recorder) {
        self.record = Some(recorder);
    }

    /// Touches every preallocated buffer (histograms, record buffer), for when
    /// `mlockall` was refused and pages would otherwise fault in the loop.
    pub fn prefault(&mut self) {
        self.timing.prefault();
        self.status.prefault();
        if let Some(r) = &mut self.record {
            r.prefault();
        }
    }

    /// Publishes a heartbeat with `status_seq` 0 before the first sample: tells
    /// a supervisor the I/O process is up (and warms the status port).
    pub fn publish_initial_status(&mut self) {
        let msg = self.status_counters();
        let _ = self.publish_status(msg);
    }

    // ---- the contract ------------------------------------------------------------------

    /// Receives every queued command (the [`CommandArbiter`] keeps one; see
    /// the module doc), counts and times what became of each, and returns the
    /// state of the answer to the last published sample.
    pub fn poll_commands(&mut self) -> Answer {
        loop {
            let cmd = match self.ports.command.receive() {
                Ok(Some(cmd)) => cmd,
                Ok(None) => break,
                Err(_) => {
                    self.counters.receive_errors += 1;
                    break;
                }
            };
            let now = monotonic_ns();
            self.counters.commands_received += 1;
            match self.arbiter.offer(&cmd) {
                Offered::EarlySafe => self.counters.early_safe_requests += 1,
                Offered::Refused(why) => self.refuse(why, cmd),
                Offered::Late => {
                    self.counters.commands_late += 1;
                    self.note_reaction(&cmd);
                }
                Offered::Duplicate | Offered::Replaced => self.counters.commands_duplicate += 1,
                Offered::Accepted => {
                    // The first valid answer to this sample: the round trip is measured here.
                    self.note_reaction(&cmd);
                    let round_trip = now.saturating_sub(self.last_sample.sample_time_ns);
                    let latency = now.saturating_sub(cmd.published_ns);
                    self.timing.record(Quantity::RoundTrip, round_trip);
                    self.timing.record(Quantity::Latency, latency);
                    self.status.record(StatusQuantity::RoundTrip, round_trip);
                    self.status.record(StatusQuantity::Latency, latency);
                }
            }
        }
        self.arbiter.answer()
    }

    /// Records the controller's reaction against the sample clock's grid
    /// (`reaction`, `--pace realtime` only): a command answering sample `j`
    /// is a reaction to every sample up to `j` not reacted to yet; its
    /// lateness is taken against the grid deadline of the oldest of them,
    /// the one that waited longest. The others are superseded, as a pacer
    /// skips the deadlines a late wake-up has passed, so a controller stall
    /// shows up once with its full length (as a stalled pacer's tick does),
    /// whether the controller answers the sample it missed or a newer one.
    #[inline]
    fn note_reaction(&mut self, cmd: &ActuatorCommand) {
        let Some((oldest_seq, deadline)) = self.awaiting_reaction else {
            return;
        };
        if cmd.answers_seq < oldest_seq {
            return;
        }
        self.timing.record(
            Quantity::Reaction,
            cmd.published_ns.saturating_sub(deadline),
        );
        let next = cmd.answers_seq + 1;
        self.awaiting_reaction = if next > self.seq {
            None
        } else {
            // The ring holds the last REACTION_RING samples; an older one
            // (a reaction more than that many samples behind) is taken at
            // the oldest deadline still known, a lower bound.
            let lowest = self.seq.saturating_sub(REACTION_RING as u64 - 1).max(next);
            let (s, d) = self.recent_deadlines[(lowest % REACTION_RING as u64) as usize];
            (s == lowest).then_some((s, d))
        };
    }

    fn refuse(&mut self, why: Refusal, cmd: ActuatorCommand) {
        self.counters.commands_refused += 1;
        if !self.reports.refusal_reported && self.reports.refusal.is_none() {
            self.reports.refusal = Some((why, cmd, self.seq));
        }
    }

    /// Publishes the next sample at `sample_time_ns` (see the module doc).
    pub fn tick(&mut self, sample_time_ns: u64) -> SensorSample {
        self.poll_commands();
        self.publish_next(sample_time_ns)
    }

    /// [`IoLoop::tick`] without its first step, the command poll, for a caller that
    /// polled just before: the real-time loop's wait ends on a poll that found the
    /// deadline passed (a poll costs about 0.16 µs here, on the way from the tick to
    /// the sample leaving).
    fn publish_next(&mut self, sample_time_ns: u64) -> SensorSample {
        let seq = self.seq + 1;
        let decision = self.arbiter.decide(seq);
        if seq > 1 {
            self.last_answered = decision.answered;
            if decision.answered {
                self.counters.commands_applied += 1;
            } else {
                self.counters.commands_missing += 1;
            }
        }
        if decision.entered_safe {
            self.counters.safe_state_entries += 1;
            self.reports.safe_entered = Some(seq);
        }
        if let Some(samples) = decision.left_safe_after {
            self.reports.safe_left = Some((seq, samples));
        }
        let (current_a, command_seq, servo) =
            (decision.current_a, decision.command_seq, decision.servo);
        let mut flags = decision.flags;
        let reading = self.backend.sample(current_a, servo);
        flags |= self.backend.extra_flags() | self.pace_flags;
        if reading.out_of_range {
            flags |= SensorFlags::OUT_OF_RANGE;
        }
        let init = SensorSample {
            seq,
            sample_time_ns,
            published_ns: 0,
            distance_um: reading.measured_um,
            applied_current_a: reading.applied_a,
            applied_command_seq: command_seq,
            flags,
            _reserved: 0,
        };
        let mut published_ns = 0;
        match self.ports.sensor.publish_with(init, |s| {
            published_ns = monotonic_ns();
            s.published_ns = published_ns;
        }) {
            Ok(_) => self.counters.samples_published += 1,
            Err(_) => self.counters.publish_failures += 1,
        }
        // The next sample's chunk is loaned now, off the path from its tick to its
        // publish (`BusPublisher::loan_ahead`); a failure here is the next publish's.
        let _ = self.ports.sensor.loan_ahead();
        let sample = SensorSample {
            published_ns,
            ..init
        };
        if published_ns != 0 {
            self.timing.record(
                Quantity::Publish,
                published_ns.saturating_sub(sample_time_ns),
            );
        }
        if self.seq > 0 {
            let period = sample_time_ns.saturating_sub(self.last_sample.sample_time_ns);
            self.timing.record(Quantity::Period, period);
            self.status.record(StatusQuantity::Period, period);
        }
        self.seq = seq;
        self.last_sample = sample;
        self.arbiter.published(seq);
        let deadline = core::mem::take(&mut self.tick_deadline_ns);
        if deadline != 0 {
            self.recent_deadlines[(seq % REACTION_RING as u64) as usize] = (seq, deadline);
            self.awaiting_reaction.get_or_insert((seq, deadline));
        }
        if let Some(r) = &mut self.record {
            let truth = self.backend.model_truth();
            r.push([
                seq as f64,
                reading.measured_um,
                reading.applied_a,
                truth.z_um,
                f64::from(flags.bits()),
                truth.disturbance_um,
            ]);
        }
        if seq.is_multiple_of(self.cfg.status_every)
            || (published_ns.saturating_sub(self.status_started_ns) >= STATUS_MAX_INTERVAL_NS
                && !self.status.pending())
        {
            let msg = self.status_counters();
            if self.status.begin(msg) {
                self.status_started_ns = published_ns;
            }
        }
        sample
    }

    /// Records a pacer tick's lateness and skipped deadlines.
    #[inline]
    pub fn note_tick(&mut self, tick: &Tick) {
        self.timing.record(Quantity::Lateness, tick.lateness_ns);
        self.tick_deadline_ns = tick.deadline_ns;
        self.counters.deadline_misses += tick.missed_periods;
    }

    // ---- background work ---------------------------------------------------------------

    /// Runs one slice of background work if at least [`SLICE_BUDGET_NS`] is left
    /// until `until_ns`. Returns whether a slice ran.
    pub fn background(&mut self, now_ns: u64, until_ns: u64) -> bool {
        if until_ns.saturating_sub(now_ns) < SLICE_BUDGET_NS {
            return false;
        }
        self.timing.maybe_rotate(now_ns);
        if self.emit_one_report() {
            return true;
        }
        if self.status.pending() {
            if let Some(msg) = self.status.step() {
                let _ = self.publish_status(msg);
            }
            return true;
        }
        false
    }

    fn emit_one_report(&mut self) -> bool {
        let r = &mut self.reports;
        if let Some(seq) = r.safe_entered.take() {
            if r.episodes_reported < MAX_EPISODE_REPORTS {
                report(format_args!(
                    "no command for {} periods: actuator current forced to 0 A (sample {seq})",
                    self.cfg.command_timeout_periods
                ));
            }
            return true;
        }
        if let Some((seq, samples)) = r.safe_left.take() {
            if r.episodes_reported < MAX_EPISODE_REPORTS {
                r.episodes_reported += 1;
                report(format_args!(
                    "commands are back: safe state left at sample {seq} after {samples} samples at 0 A{}",
                    if r.episodes_reported == MAX_EPISODE_REPORTS {
                        " (further episodes are only counted)"
                    } else {
                        ""
                    }
                ));
            }
            return true;
        }
        if let Some((why, cmd, seq)) = r.refusal.take() {
            r.refusal_reported = true;
            match why {
                Refusal::NonFinite | Refusal::OverLimit => report(format_args!(
                    "refused the command answering sample {}: current_a = {} A ({}, limit ±{} A); \
                     treated as missing, further refusals are only counted",
                    cmd.answers_seq,
                    cmd.current_a,
                    if why == Refusal::NonFinite {
                        "not finite"
                    } else {
                        "over the current limit"
                    },
                    self.cfg.current_limit_a
                )),
                Refusal::Unpublished => report(format_args!(
                    "refused a command answering sample {}, which was not published (last \
                     published: {seq}); further refusals are only counted",
                    cmd.answers_seq
                )),
            }
            return true;
        }
        false
    }

    fn status_counters(&mut self) -> IoStatus {
        let c = &self.counters;
        let msg = IoStatus {
            status_seq: self.status_seq,
            published_ns: 0,
            uptime_ns: 0,
            samples_published: c.samples_published,
            last_seq: self.seq,
            commands_received: c.commands_received,
            commands_missing: c.commands_missing,
            commands_late: c.commands_late,
            deadline_misses: c.deadline_misses,
            actuator_current_a: self.last_sample.applied_current_a,
            pid: self.cfg.pid,
            flags: self.last_sample.flags,
            period_ns: self.cfg.period_ns,
            current_limit_a: self.cfg.current_limit_a,
            command_timeout_periods: self.cfg.command_timeout_periods,
            ..IoStatus::default()
        };
        self.status_seq += 1;
        msg
    }

    /// Stamps and publishes a heartbeat; returns it as published.
    fn publish_status(&mut self, mut msg: IoStatus) -> IoStatus {
        msg.published_ns = monotonic_ns();
        msg.uptime_ns = msg.published_ns.saturating_sub(self.cfg.start_ns);
        match self.ports.status.publish(msg) {
            Ok(_) => self.counters.status_published += 1,
            Err(_) => self.counters.status_failures += 1,
        }
        msg
    }

    // ---- run loops ---------------------------------------------------------------------

    /// `--pace realtime`: one sample per period at absolute deadlines until
    /// `max_samples` were published or `stop` is set.
    pub fn run_realtime(
        &mut self,
        strategy: WaitStrategy,
        max_samples: Option<u64>,
        stop: &AtomicBool,
    ) -> RunEnd {
        self.arbiter.set_first_answer_wins(false);
        self.pace_flags = SensorFlags::empty();
        let mut pacer = Pacer::new(self.cfg.period_ns, strategy);
        loop {
            let deadline = pacer.next_deadline_ns();
            self.wait_for_deadline(deadline, strategy);
            // The deadline has passed: returns at once with the grid bookkeeping.
            let tick = pacer.wait_next();
            if stop.load(Ordering::Relaxed) {
                return RunEnd::Signal;
            }
            self.note_tick(&tick);
            // `wait_for_deadline` returned on a poll that found the deadline passed.
            self.publish_next(tick.woke_ns);
            // A late tick must not be followed at once by the next one: the
            // controller gets at least half a period to answer the sample
            // just published (`Pacer::defer_next_to`), else an on-time
            // answer is counted missing and the I/O side's own delay shows
            // up as a controller stall.
            let answer_window_ns = self.cfg.period_ns / 2;
            let deferred = pacer.defer_next_to(monotonic_ns().saturating_add(answer_window_ns));
            self.counters.deadline_misses += deferred;
            if max_samples.is_some_and(|n| self.seq >= n) {
                return RunEnd::Samples;
            }
        }
    }

    /// Between two ticks: polls for the answer to the sample just published and
    /// runs background slices once it is in (or when the controller is not
    /// keeping up anyway), without ever passing `deadline_ns`.
    fn wait_for_deadline(&mut self, deadline_ns: u64, strategy: WaitStrategy) {
        if let WaitStrategy::SleepSpin { spin_margin_ns } = strategy {
            // Nothing is picked up while asleep: do the background work first.
            let wake = deadline_ns.saturating_sub(spin_margin_ns);
            self.poll_commands();
            while self.background(monotonic_ns(), wake) {}
            if monotonic_ns() < wake {
                sleep_until_ns(wake);
            }
        }
        loop {
            let answer = self.poll_commands();
            let now = monotonic_ns();
            if now >= deadline_ns {
                return;
            }
            if answer != Answer::Waiting || !self.last_answered {
                self.background(now, deadline_ns);
            }
            core::hint::spin_loop();
        }
    }

    /// Lockstep start-up: waits until a controller is connected (a subscriber
    /// on `sensor` and a publisher on `command`), so sample 1 is not published
    /// to nobody. Returns `false` on timeout or stop.
    pub fn wait_for_controller(&self, timeout_ns: u64, stop: &AtomicBool) -> bool {
        let give_up = monotonic_ns().saturating_add(timeout_ns);
        loop {
            let sensor_readers = self
                .ports
                .sensor
                .service()
                .dynamic_config()
                .number_of_subscribers();
            let command_writers = self
                .ports
                .command
                .service()
                .dynamic_config()
                .number_of_publishers();
            if sensor_readers > 0 && command_writers > 0 {
                return self.ports.sensor.update_connections().is_ok();
            }
            if stop.load(Ordering::Relaxed) || monotonic_ns() >= give_up {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }

    /// `--pace lockstep`: publish sample k, wait for its answer (or a refusal),
    /// step; as fast as the controller answers. No clock reading influences any
    /// value: every sample gets exactly the answer to the previous one.
    pub fn run_lockstep(
        &mut self,
        answer_timeout_ns: u64,
        max_samples: Option<u64>,
        stop: &AtomicBool,
    ) -> RunEnd {
        self.arbiter.set_first_answer_wins(true);
        // Tells the controller there is no sample clock (no sensor timeout).
        self.pace_flags = SensorFlags::LOCKSTEP;
        loop {
            if stop.load(Ordering::Relaxed) {
                return RunEnd::Signal;
            }
            self.tick(monotonic_ns());
            if max_samples.is_some_and(|n| self.seq >= n) {
                return RunEnd::Samples;
            }
            let give_up = monotonic_ns().saturating_add(answer_timeout_ns);
            let mut polls = 0u32;
            while self.poll_commands() == Answer::Waiting {
                polls = polls.wrapping_add(1);
                if polls.is_multiple_of(64) {
                    if stop.load(Ordering::Relaxed) {
                        return RunEnd::Signal;
                    }
                    if monotonic_ns() >= give_up {
                        return RunEnd::ControllerTimeout { seq: self.seq };
                    }
                }
                core::hint::spin_loop();
            }
            let now = monotonic_ns();
            while self.background(now, u64::MAX) {}
        }
    }

    /// Clean shutdown: the actuator is driven to 0 A, pending reports are
    /// written, a last heartbeat (0 A, `SAFE_STATE`) is published and the
    /// interval logs are closed. Returns that heartbeat. Not real-time.
    pub fn shutdown(&mut self) -> IoStatus {
        self.backend.drive_zero();
        self.arbiter.drive_zero();
        self.last_sample.applied_current_a = 0.0;
        self.last_sample.flags |= SensorFlags::SAFE_STATE;
        while self.emit_one_report() {}
        if let Some(msg) = self.status.finish() {
            let _ = self.publish_status(msg);
        }
        let msg = self.status_counters();
        self.status.begin(msg);
        let last = self.status.finish().unwrap_or(msg);
        let last = self.publish_status(last);
        self.timing.finish_hlogs(monotonic_ns());
        last
    }

    // ---- accessors ---------------------------------------------------------------------

    /// Counters so far.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }
    /// Last published `seq` (0: none).
    pub fn seq(&self) -> u64 {
        self.seq
    }
    /// The last sample published.
    pub fn last_sample(&self) -> &SensorSample {
        &self.last_sample
    }
    /// Whether the command timeout currently forces 0 A.
    pub fn in_safe_state(&self) -> bool {
        self.arbiter.in_safe_state()
    }
    /// Whole-run timing.
    pub fn timing(&self) -> &LoopTiming {
        &self.timing
    }
    /// The record buffer.
    pub fn recorder(&self) -> Option<&Recorder> {
        self.record.as_ref()
    }
    /// The backend.
    pub fn backend(&self) -> &B {
        &self.backend
    }
    /// The ports.
    pub fn ports(&self) -> &IoPorts {
        &self.ports
    }
    /// Heartbeat edges skipped because the previous one was still being built.
    pub fn status_deferred(&self) -> u64 {
        self.status.deferred_edges()
    }
}
