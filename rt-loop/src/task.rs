//! The real-time task: the thin shell around [`LoopController`] that owns
//! the ports, the timing and the safety cut-offs. After [`RtTask::new`] it
//! never allocates, blocks or locks; its only syscalls are the clock read
//! and, with `sleep-spin`, the sleep of the wait strategy.

use crate::handoff::{Applied, Change, RtEnd, TrackPeaks};
use crate::shared::{ServoRequest, SharedStatus};
use bus::stall::{StallInput, StallTracker};
use bus::{
    ActuatorCommand, BusPublisher, BusSubscriber, CommandFlags, EventKind, LoopEvent, SensorFlags,
    SensorSample, TelemetryBatch, TelemetryFlags, TelemetrySample,
};
use control::Settings;
use control::loop_controller::{LoopController, LoopOutput, Mode, Reading, TripReason};
use realtime::clock::{Clock, MonotonicClock, sleep_until_ns};
use realtime::pacing::WaitStrategy;
use realtime::timing::{IntervalRecorder, TimingId, TimingSet};
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;

/// The most samples a running loop may lose from the sensor stream and go
/// on: as many as the I/O side holds a command for before it drives 0 A
/// (`io.command_timeout_periods` of the paper's config), a phase error of
/// at most 11° of the 150 Hz peak filter. A longer gap trips (`SensorGap`).
pub const MAX_SKIPPED_SAMPLES: u64 = 4;

/// The tracking filters' frequencies are stored for the status every this many samples
/// (10 ms at 20 kHz; the status goes out at about 10 Hz).
pub const TRACKING_STATUS_EVERY: u64 = 200;

/// Names of rt-loop's histograms (ns), in [`TimingSet`] order.
pub const TIMING_NAMES: [&str; 4] = ["period", "transport", "compute", "sample_to_command"];

/// Index of each histogram.
#[derive(Clone, Copy, Debug)]
pub struct TimingIds {
    /// Time between successive samples as rt-loop receives them.
    pub period: TimingId,
    /// Sample published (I/O side) → received here.
    pub transport: TimingId,
    /// Received → the command stamped for publishing (the controller's step; the
    /// publish itself falls in the I/O side's `latency`, command hop).
    pub compute: TimingId,
    /// The sample's time → command published: the loop's latency.
    pub sample_to_command: TimingId,
}

impl TimingIds {
    /// Looks the ids up in a set made from [`TIMING_NAMES`].
    pub fn of(set: &TimingSet) -> Self {
        let id = |n: &str| set.id(n).expect("timing set built from TIMING_NAMES");
        Self {
            period: id("period"),
            transport: id("transport"),
            compute: id("compute"),
            sample_to_command: id("sample_to_command"),
        }
    }
}

/// Ports of the RT thread.
#[derive(Debug)]
pub struct RtPorts {
    /// Sensor samples in.
    pub sensor: BusSubscriber<SensorSample>,
    /// Commands out.
    pub command: BusPublisher<ActuatorCommand>,
    /// Telemetry out.
    pub telemetry: BusPublisher<TelemetryBatch>,
}

/// Static parameters of the task.
#[derive(Clone, Copy, Debug)]
pub struct RtParams {
    /// T (ns).
    pub period_ns: u64,
    /// Sensor timeout (ns): no sample for this long → 0 A commanded.
    pub sensor_timeout_ns: u64,
    /// A sensor loss longer than this (ns) trips the loop to `off`; a
    /// shorter one is resumed from 0 A when the samples come back.
    pub sensor_trip_ns: u64,
    /// How to wait for the next sample.
    pub wait: WaitStrategy,
    /// Test hook (`NANOTRACK_TEST_PANIC=rt`, read at start-up): panic when a
    /// mode request is taken, off the per-sample path.
    pub test_panic_on_request: bool,
}

impl RtParams {
    /// The parameters of `settings` (`sampling.fs_hz`,
    /// `rt_loop.sensor_timeout_periods`, `rt_loop.sensor_loss_trip_periods`)
    /// with the wait strategy `wait`; the test hook off.
    pub fn from_settings(settings: &Settings, wait: WaitStrategy) -> Self {
        let period_ns = (settings.sample_period_s() * 1e9).round() as u64;
        Self {
            period_ns,
            sensor_timeout_ns: period_ns * u64::from(settings.rt_loop.sensor_timeout_periods),
            sensor_trip_ns: period_ns * u64::from(settings.rt_loop.sensor_loss_trip_periods),
            wait,
            test_panic_on_request: false,
        }
    }
}

/// The task. It reads time only through its clock `C` (the host's
/// `CLOCK_MONOTONIC` in the process; a [`realtime::clock::ManualClock`] in
/// tests, which then run with the real timeouts at exact instants).
#[derive(Debug)]
pub struct RtTask<C: Clock = MonotonicClock> {
    clock: C,
    controller: LoopController,
    ports: RtPorts,
    handoff: RtEnd,
    shared: Arc<SharedStatus>,
    timing: IntervalRecorder,
    ids: TimingIds,
    params: RtParams,
    batch: TelemetryBatch,
    last_seq: u64,
    last_receive_ns: u64,
    last_sample_time_ns: u64,
    /// `CommandFlags::SERVO_ON` of the last command: the sensor-timeout
    /// command keeps the robot's servo as it was (0 A is the safe state of
    /// the actuator; the robot is not this loop's to switch).
    last_servo_flag: CommandFlags,
    sensor_lost: bool,
    /// The I/O process said it runs in lockstep: no sample clock, so no
    /// sensor timeout and no deadline misses.
    lockstep: bool,
    /// Finds the stalls in the samples the controller steps (`bus::stall`).
    stalls: StallTracker,
    /// `event_seq` of the last event handed to the control thread.
    event_seq: u64,
}

/// One sample stepped: the controller's output, the command flags, and the
/// mode that ran when the sample came.
#[derive(Clone, Copy, Debug)]
struct Stepped {
    out: LoopOutput,
    flags: CommandFlags,
    ran: Mode,
}

/// What one call of [`RtTask::poll`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PollOutcome {
    /// A sample was answered.
    Answered,
    /// Nothing arrived.
    Idle,
    /// The sensor timed out on this call: 0 A commanded.
    SensorLost,
}

impl<C: Clock> RtTask<C> {
    /// Builds the task on `clock` ([`realtime::clock::MonotonicClock`] in the
    /// process); everything it will use is created here.
    pub fn new(
        controller: LoopController,
        ports: RtPorts,
        handoff: RtEnd,
        shared: Arc<SharedStatus>,
        timing: IntervalRecorder,
        params: RtParams,
        clock: C,
    ) -> Self {
        let ids = TimingIds::of(timing.active());
        shared.mode.store(controller.mode().as_u32(), Relaxed);
        Self {
            clock,
            controller,
            ports,
            handoff,
            shared,
            timing,
            ids,
            params,
            batch: TelemetryBatch::default(),
            last_seq: 0,
            last_receive_ns: 0,
            last_sample_time_ns: 0,
            last_servo_flag: CommandFlags::empty(),
            sensor_lost: false,
            lockstep: false,
            stalls: StallTracker::new(params.period_ns),
            event_seq: 0,
        }
    }

    /// The controller (for tests).
    pub fn controller(&self) -> &LoopController {
        &self.controller
    }

    /// Applies a pending mode request, effective from sample `effective_seq`.
    #[inline]
    fn apply_pending(&mut self, effective_seq: u64) {
        if let Some(request) = self.handoff.take() {
            if self.params.test_panic_on_request {
                panic!(
                    "NANOTRACK_TEST_PANIC=rt: the test hook's panic on the RT thread (request {})",
                    request.request_id
                );
            }
            let applied_seq = effective_seq;
            let (replaced, event, effective_seq) = match request.change {
                Change::Mode(change) => {
                    let mode = change.mode;
                    let excited =
                        !matches!(change.excitation, control::excitation::Excitation::Off);
                    let replaced = self.controller.change_mode(change);
                    // Leaving an excited mode, the new controller runs after the quiet
                    // (control::loop_controller::EXCITATION_QUIET_S).
                    let effective_seq = effective_seq + u64::from(self.controller.switch_delay());
                    self.shared.mode.store(mode.as_u32(), Relaxed);
                    self.shared.trip_reason.store(0, Relaxed);
                    self.shared.trip_seq.store(0, Relaxed);
                    let detail = if excited { bus::MODE_CHANGE_EXCITED } else { 0 };
                    (
                        Change::Mode(replaced),
                        (EventKind::ModeChange, mode, detail),
                        effective_seq,
                    )
                }
                Change::TrackPeaks(mut peaks) => {
                    let TrackPeaks { cascade, tracking } = &mut *peaks;
                    self.controller
                        .replace_track_peaks_tracking(cascade, tracking);
                    let mode = self.controller.mode();
                    (
                        Change::TrackPeaks(peaks),
                        (EventKind::PeaksReplaced, mode, 0),
                        effective_seq,
                    )
                }
            };
            self.handoff.acknowledge(Applied {
                request_id: request.request_id,
                ticket: request.ticket,
                effective_seq,
                replaced,
            });
            let (kind, mode, detail) = event;
            // `periods`: the quiet, from the request's application at `applied_seq`.
            self.send_event(
                kind,
                mode,
                effective_seq,
                detail,
                effective_seq - applied_seq,
            );
        }
    }

    /// Hands an event to the control thread (dropped and counted if its ring
    /// is full: the RT thread never waits).
    #[inline]
    fn send_event(
        &mut self,
        kind: EventKind,
        mode: Mode,
        first_seq: u64,
        detail: u32,
        periods: u64,
    ) {
        self.event_seq += 1;
        let event = LoopEvent {
            event_seq: self.event_seq,
            kind: kind.into(),
            mode: mode.as_u32(),
            first_seq,
            periods,
            time_ns: self.last_sample_time_ns,
            detail,
            ..LoopEvent::default()
        };
        if !self.handoff.send_event(event) {
            self.shared.events_dropped.fetch_add(1, Relaxed);
        }
    }

    /// Latches a trip of the running mode `ran` at sample `seq` for the status
    /// and publishes it as an event.
    #[inline]
    fn note_trip(&mut self, reason: TripReason, ran: Mode, seq: u64) {
        self.shared.trip_reason.store(reason as u32, Relaxed);
        self.shared.trip_seq.store(seq, Relaxed);
        self.shared.trip_mode.store(ran.as_u32(), Relaxed);
        self.send_event(EventKind::Trip, ran, seq, reason as u32, 0);
    }

    /// Trips the running controller to the safe state (no-op when off).
    fn trip(&mut self, reason: TripReason, seq: u64) {
        let ran = self.controller.mode();
        if ran != Mode::Off {
            self.controller.trip(reason);
            self.note_trip(reason, ran, seq);
        }
    }

    /// Feeds the stall tracker; a stall that ends here is counted and
    /// published.
    #[inline]
    fn track_stalls(&mut self, sample: &SensorSample, stepped: &Stepped) {
        let input = StallInput {
            seq: sample.seq,
            sample_time_ns: sample.sample_time_ns,
            sensor_flags: sample.flags,
            command_flags: stepped.flags,
            running: stepped.ran != Mode::Off,
        };
        if let Some(stall) = self.stalls.observe(&input) {
            self.count_stall(&stall, stepped.ran);
        }
    }

    fn count_stall(&mut self, stall: &bus::stall::Stall, ran: Mode) {
        let s = &self.shared;
        s.stalls.fetch_add(1, Relaxed);
        s.stall_total_ns.fetch_add(stall.duration_ns, Relaxed);
        s.stall_max_ns.fetch_max(stall.duration_ns, Relaxed);
        if stall.io_zero_current() {
            s.stalls_io_zero.fetch_add(1, Relaxed);
        }
        self.event_seq += 1;
        if !self
            .handoff
            .send_event(stall.to_event(self.event_seq, ran.as_u32()))
        {
            self.shared.events_dropped.fetch_add(1, Relaxed);
        }
    }

    fn servo_flag(&self, sample_flags: SensorFlags) -> CommandFlags {
        let on = match self.shared.servo_request() {
            ServoRequest::Off => false,
            ServoRequest::On => true,
            ServoRequest::FollowIo => sample_flags.intersects(SensorFlags::SERVO_ON),
        };
        if on {
            CommandFlags::SERVO_ON
        } else {
            CommandFlags::empty()
        }
    }

    /// Steps the controller over one sample (validation, gap accounting, the
    /// sensor-loss trip, pending requests) and returns its output and the
    /// command flags, or `None` for a stale or repeated sample. Arithmetic on
    /// the sample's fields saturates: no value a peer writes can panic it.
    #[inline]
    fn step_sample(&mut self, sample: &SensorSample, received_ns: u64) -> Option<Stepped> {
        if sample.seq <= self.last_seq {
            if sample.seq == 1 && self.last_seq > 1 {
                // A new I/O process: its sample clock starts again at 1.
                self.new_io_session();
            } else {
                // Stale or repeated: never answer a sample twice.
                self.shared.invalid_samples.fetch_add(1, Relaxed);
                return None;
            }
        }
        if self.last_seq != 0 && sample.seq > self.last_seq.saturating_add(1) {
            // Lost before they reached us (a stall longer than the sensor
            // queue, or a publish the I/O side failed): the controller cannot
            // run over samples it never saw. A few are a small phase error
            // of the resonators (2.7° per sample at 150 Hz); more would leave
            // them out of phase with the lines, so a running loop trips
            // (`SensorGap`).
            let lost = sample.seq - self.last_seq - 1;
            self.shared.sensor_gaps.fetch_add(lost, Relaxed);
            if lost > MAX_SKIPPED_SAMPLES {
                self.trip(TripReason::SensorGap, sample.seq);
            }
        }
        // A gap longer than the trip time latches the safe state; a shorter
        // one is resumed as is: the controller keeps its state (its integral
        // still balances the slow disturbance) and the I/O process applies
        // the new command from the next sample.
        if self.sensor_lost
            && received_ns.saturating_sub(self.last_receive_ns) > self.params.sensor_trip_ns
        {
            self.trip(TripReason::SensorLost, sample.seq);
        }
        self.apply_pending(sample.seq);
        let ran = self.controller.mode();
        // A reading the I/O process flags as a sensor fault is no reading: the
        // controller trips on it with its own cause (`SensorFault`).
        let reading = if sample.flags.intersects(SensorFlags::SENSOR_FAULT) {
            Reading::Fault
        } else {
            Reading::of(
                sample.distance_um,
                sample.flags.intersects(SensorFlags::OUT_OF_RANGE),
            )
        };
        let out = self.controller.step(reading);
        let mut flags = self.servo_flag(sample.flags);
        self.last_servo_flag = flags & CommandFlags::SERVO_ON;
        if out.saturated {
            flags |= CommandFlags::SATURATED;
        }
        if out.mode == Mode::Off {
            flags |= CommandFlags::SAFE_STATE;
        }
        if out.excitation_um != 0.0 {
            flags |= CommandFlags::EXCITATION_ACTIVE;
        }
        // From the controller's output alone: after a trip the loop is off,
        // whatever ran before.
        if out.mode == Mode::TrackPeaks {
            flags |= CommandFlags::PEAK_FILTERS_ON;
        }
        if let Some(reason) = out.tripped {
            self.note_trip(reason, ran, sample.seq);
        }
        self.lockstep = sample.flags.intersects(SensorFlags::LOCKSTEP);
        self.last_seq = sample.seq;
        self.last_sample_time_ns = sample.sample_time_ns;
        Some(Stepped { out, flags, ran })
    }

    /// The I/O process was restarted (its numbering began again at 1): the
    /// plant's state is unknown to the controller, so a running loop goes to
    /// the safe state (`SensorLost`; the operator brings it back), and the
    /// new numbering is followed from here.
    fn new_io_session(&mut self) {
        self.shared.io_restarts.fetch_add(1, Relaxed);
        self.trip(TripReason::SensorLost, self.last_seq);
        if let Some(stall) = self.stalls.restart() {
            self.count_stall(&stall, self.controller.mode());
        }
        self.last_seq = 0;
        self.last_receive_ns = 0;
        self.last_sample_time_ns = 0;
        self.sensor_lost = false;
    }

    /// Runs the controller over a sample whose command can no longer be on
    /// time because a newer sample is already queued (this thread was
    /// descheduled). Its difference equations still see every sample in
    /// order, so that the controller's state is the one it would have had
    /// running on time: skipping samples instead would leave the peak
    /// filters' resonators (eq. 11) behind the disturbance's phase by the
    /// length of the stall (at 150 Hz, 54 degrees per millisecond), and
    /// C_mp's lightly damped loop would ring for hundreds of ms after every
    /// stall (`cargo run --release -p control --example stall_cost`). No
    /// command is published for it (the I/O process has held the last one);
    /// it goes into the telemetry with `DEADLINE_MISSED` and counts as a
    /// deadline miss.
    #[inline]
    fn catch_up(&mut self, sample: SensorSample, received_ns: u64) {
        let Some(mut stepped) = self.step_sample(&sample, received_ns) else {
            return;
        };
        stepped.flags |= CommandFlags::DEADLINE_MISSED | CommandFlags::CAUGHT_UP;
        if !self.lockstep {
            self.shared.deadline_misses.fetch_add(1, Relaxed);
        }
        self.shared.caught_up.fetch_add(1, Relaxed);
        self.track_stalls(&sample, &stepped);
        self.push_telemetry(&sample, &stepped.out, stepped.flags);
    }

    /// Adds one sample to the telemetry batch; publishes the batch when full
    /// (a subscriber that fell behind costs a counted drop, never a wait).
    #[inline]
    fn push_telemetry(&mut self, sample: &SensorSample, out: &LoopOutput, flags: CommandFlags) {
        self.batch.push(TelemetrySample {
            seq: sample.seq,
            time_ns: sample.sample_time_ns,
            measurement_um: sample.distance_um,
            command_a: out.command_a,
            excitation_um: out.excitation_um,
            mode: out.mode.as_u32(),
            flags: TelemetryFlags::combine(sample.flags, flags),
        });
        if self.batch.is_full() {
            if self.ports.telemetry.publish(self.batch).is_err() {
                self.shared.telemetry_drops.fetch_add(1, Relaxed);
                self.batch.dropped_batches = self.batch.dropped_batches.wrapping_add(1);
            }
            self.batch.count = 0;
        }
    }

    /// Handles the newest sample: steps the controller, publishes the
    /// command, records timing and telemetry.
    #[inline]
    fn answer(&mut self, sample: SensorSample, received_ns: u64) {
        let Some(mut stepped) = self.step_sample(&sample, received_ns) else {
            return;
        };
        let published_ns = self.clock.now_ns();
        let late = !self.lockstep
            && published_ns > sample.sample_time_ns.saturating_add(self.params.period_ns);
        if late {
            stepped.flags |= CommandFlags::DEADLINE_MISSED;
            self.shared.deadline_misses.fetch_add(1, Relaxed);
        }
        let Stepped { out, flags, .. } = stepped;
        let command = ActuatorCommand {
            answers_seq: sample.seq,
            sample_time_ns: sample.sample_time_ns,
            published_ns,
            current_a: out.command_a,
            flags,
            mode: out.mode.as_u32(),
        };
        // A failed publish leaves the I/O process without a command: it holds
        // the last one and, after its timeout, drives 0 A by itself.
        let _ = self.ports.command.publish(command);
        // The next command's chunk is loaned now, off the path from the next sample to
        // its answer (`BusPublisher::loan_ahead`); a failure here is the next publish's.
        let _ = self.ports.command.loan_ahead();

        let done_ns = self.clock.now_ns();
        if self.last_receive_ns != 0 {
            self.timing.record(
                self.ids.period,
                received_ns.saturating_sub(self.last_receive_ns),
            );
        }
        self.timing.record(
            self.ids.transport,
            received_ns.saturating_sub(sample.published_ns),
        );
        self.timing
            .record(self.ids.compute, published_ns.saturating_sub(received_ns));
        self.timing.record(
            self.ids.sample_to_command,
            published_ns.saturating_sub(sample.sample_time_ns),
        );

        self.track_stalls(&sample, &stepped);
        self.push_telemetry(&sample, &out, flags);

        self.last_receive_ns = received_ns;
        self.sensor_lost = false;
        self.shared.cycles.fetch_add(1, Relaxed);
        self.shared.last_seq.store(sample.seq, Relaxed);
        self.shared.set_actuator_current_a(out.command_a);
        self.shared.mode.store(out.mode.as_u32(), Relaxed);
        self.shared.flags.store(flags.bits(), Relaxed);
        if sample.seq.is_multiple_of(TRACKING_STATUS_EVERY) {
            self.shared.store_tracking(self.controller.tracking());
        }
        self.timing.maybe_rotate(done_ns);
    }

    /// Commands 0 A once when the sensor has been silent for the timeout.
    fn sensor_timeout(&mut self, now_ns: u64) -> bool {
        if self.sensor_lost || self.last_receive_ns == 0 || self.lockstep {
            return false;
        }
        if now_ns.saturating_sub(self.last_receive_ns) < self.params.sensor_timeout_ns {
            return false;
        }
        self.sensor_lost = true;
        // The 0 A command answers the sample that is missing (last + 1): the
        // I/O process keeps it as the answer to that sample once it publishes
        // it (docs/io-driver.md, tick step 1), so 0 A acts from the tick
        // after unless the regular answer to that sample, which is newer,
        // replaces it (as when the I/O process merely stalled).
        let _ = self.ports.command.publish(ActuatorCommand {
            answers_seq: self.last_seq.saturating_add(1),
            sample_time_ns: self.last_sample_time_ns,
            published_ns: now_ns,
            current_a: 0.0,
            flags: CommandFlags::SAFE_STATE | self.last_servo_flag,
            mode: self.controller.mode().as_u32(),
        });
        self.shared.sensor_losses.fetch_add(1, Relaxed);
        self.shared.set_actuator_current_a(0.0);
        true
    }

    /// One poll at time `now_ns` (the clock read just before it: the
    /// samples' receive time, and the time the sensor timeout is judged at):
    /// runs the controller over every queued sample, oldest first, and
    /// answers the newest (`catch_up` for the older ones); if none
    /// arrived, checks the sensor timeout and pending requests. Never waits.
    #[inline]
    pub fn poll(&mut self, now_ns: u64) -> PollOutcome {
        let first = self.ports.sensor.receive();
        let now = now_ns;
        match first {
            Ok(Some(mut newest)) => {
                // One sample of look-ahead: a sample is answered only if no
                // newer one is queued behind it.
                while let Ok(Some(next)) = self.ports.sensor.receive() {
                    self.catch_up(newest, now);
                    newest = next;
                }
                self.answer(newest, now);
                PollOutcome::Answered
            }
            Ok(None) | Err(_) => {
                // The timing interval ends on time while no sample comes too (before the
                // first, a lost sensor, a lockstep I/O side that paused): its histograms
                // reach the control thread, and the recordings and event files, within a
                // second of its end. A rotation is two wait-free ring operations.
                self.timing.maybe_rotate(now);
                if self.last_receive_ns == 0 || self.sensor_lost {
                    // Not running: requests take effect from the next sample.
                    self.apply_pending(self.last_seq.saturating_add(1));
                }
                if self.sensor_timeout(now) {
                    PollOutcome::SensorLost
                } else {
                    PollOutcome::Idle
                }
            }
        }
    }

    /// Waits (per the strategy) for the next sample and answers it, or
    /// returns on timeout / idle. With `sleep-spin` the thread sleeps until
    /// `margin` before the next sample is due, then spins.
    #[inline]
    pub fn wait_and_poll(&mut self) -> PollOutcome {
        if let WaitStrategy::SleepSpin { spin_margin_ns } = self.params.wait
            && self.last_sample_time_ns != 0
            && !self.sensor_lost
            && !self.lockstep
        {
            // Bounded by one period from now: a sample time far in the future
            // (a driver whose clock is not this host's CLOCK_MONOTONIC) must
            // not put the thread to sleep beyond the next sample.
            let now = self.clock.now_ns();
            let due = self
                .last_sample_time_ns
                .saturating_add(self.params.period_ns)
                .min(now.saturating_add(self.params.period_ns));
            let wake = due.saturating_sub(spin_margin_ns);
            if wake > now {
                sleep_until_ns(wake);
            }
        }
        loop {
            let outcome = self.poll(self.clock.now_ns());
            if outcome != PollOutcome::Idle || self.shared.stop.load(Relaxed) {
                return outcome;
            }
            // Before the first sample, return so the caller can pace its
            // polling; once running, keep polling (the timeout is checked in
            // `poll`), even while the sensor is lost: it may come back any
            // moment and must be answered at once.
            if self.last_receive_ns == 0 {
                return PollOutcome::Idle;
            }
            core::hint::spin_loop();
        }
    }

    /// Runs until `shared.stop`; then finishes the timing intervals.
    pub fn run(mut self) -> Self {
        while !self.shared.stop.load(Relaxed) {
            if self.wait_and_poll() == PollOutcome::Idle
                && (self.last_receive_ns == 0 || self.sensor_lost)
            {
                // Not running: poll at a relaxed pace (100 µs) to spare the core.
                sleep_until_ns(self.clock.now_ns() + 100_000);
            }
        }
        self
    }

    /// Ends the timing record (hands the last interval to the collector).
    pub fn finish(self) {
        let now = self.clock.now_ns();
        self.shared.finished.store(true, Relaxed);
        self.timing.finish(now);
    }
}
