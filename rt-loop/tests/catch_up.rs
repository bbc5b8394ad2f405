//! After a stall of the RT thread, the controller runs over every sample it
//! missed, oldest first, and answers only the newest: its state is then
//! exactly the one of a controller that ran on time (checked bit for bit
//! against a plain `LoopController` stepped over the same readings), the
//! missed samples are in the telemetry flagged `DEADLINE_MISSED`, and the
//! catch-up makes no heap allocation.

mod common;

use bus::{CommandFlags, TelemetrySample};
use control::Settings;
use control::loop_controller::Mode;
use control::plant_sim::PlantSimulator;
use realtime::clock::Clock;
use rt_loop::task::PollOutcome;
use std::sync::atomic::Ordering::Relaxed;
use testkit::alloc::{CountingAllocator, start_counting, stop_counting};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator::new();

/// Samples of the run; a stall of `STALL_LEN` samples every `STALL_EVERY`.
const SAMPLES: u64 = 20_000;
const STALL_EVERY: u64 = 1_000;
const STALL_LEN: u64 = 20;

#[test]
fn a_stalled_controller_runs_over_every_missed_sample_and_answers_the_newest() {
    let settings = Settings::paper();
    let mut rt = common::task_under_test(
        "rtcatch",
        common::controller_in(&settings, Mode::TrackPeaks),
    );
    let (peers, shared, clock) = (&rt.peers, &rt.shared, &rt.clock);
    let (sensor_out, command_in, telemetry_in) =
        (&peers.sensor_out, &peers.command_in, &peers.telemetry_in);
    // The same controller, stepped over every reading in order: what the
    // task's controller must equal after each answer.
    let mut reference = common::controller_in(&settings, Mode::TrackPeaks);
    let mut sim = PlantSimulator::new(&settings).unwrap();
    sim.set_servo(true);

    let mut telemetry: Vec<TelemetrySample> = Vec::with_capacity(SAMPLES as usize);
    let mut applied_a = 0.0;
    let mut answers = 0u64;
    let mut allocations = 0u64;
    let mut catch_up_polls = 0u64;
    for seq in 1..=SAMPLES {
        let reading = sim.step(applied_a);
        sensor_out
            .publish(common::sample(seq, &reading, common::tick(clock)))
            .unwrap();
        let expected = reference.step(reading.reading());
        // Stalled: the sample stays queued, the I/O side holds the current.
        if stalled(seq) {
            continue;
        }
        let catching_up = seq > STALL_EVERY && seq % STALL_EVERY == STALL_LEN + 1;
        if catching_up {
            catch_up_polls += 1;
            start_counting();
        }
        let outcome = rt.task.poll(clock.now_ns());
        if catching_up {
            allocations += stop_counting().allocations;
        }
        assert_eq!(outcome, PollOutcome::Answered, "sample {seq}");
        let command = command_in.receive().unwrap().expect("one command");
        assert!(
            command_in.receive().unwrap().is_none(),
            "only the newest sample is answered"
        );
        assert_eq!(command.answers_seq, seq);
        assert_eq!(
            command.current_a.to_bits(),
            expected.command_a.to_bits(),
            "sample {seq}: the controller's state is not the one of an on-time run"
        );
        answers += 1;
        applied_a = command.current_a;
        telemetry_in
            .drain(|batch| telemetry.extend_from_slice(batch.valid()))
            .unwrap();
    }
    rt.task.finish();

    let stalls = SAMPLES / STALL_EVERY - 1;
    let missed = stalls * STALL_LEN;
    assert_eq!(answers, SAMPLES - missed);
    assert_eq!(shared.caught_up.load(Relaxed), missed);
    assert_eq!(shared.sensor_gaps.load(Relaxed), 0);
    assert_eq!(catch_up_polls, stalls);
    assert_eq!(allocations, 0, "the catch-up allocated on the RT thread");
    // Every sample is in the telemetry, in order; the caught-up ones are
    // flagged as having missed their deadline.
    let late = CommandFlags::DEADLINE_MISSED;
    assert_eq!(telemetry.len(), SAMPLES as usize);
    for (i, sample) in telemetry.iter().enumerate() {
        let seq = i as u64 + 1;
        assert_eq!(sample.seq, seq);
        // On the test's clock an answered sample is on time, always.
        if stalled(seq) {
            assert!(sample.flags.command().intersects(late), "sample {seq}");
        } else {
            assert!(!sample.flags.command().intersects(late), "sample {seq}");
        }
    }
}

/// Samples `n * STALL_EVERY + 1 ..= n * STALL_EVERY + STALL_LEN` (n >= 1) are
/// published while the RT thread does not run.
fn stalled(seq: u64) -> bool {
    seq > STALL_EVERY && (1..=STALL_LEN).contains(&(seq % STALL_EVERY))
}

/// What the real I/O process does while the controller is stalled: it holds
/// the last current for `io.command_timeout_periods` (4) samples, then drives
/// 0 A, flagging its samples `COMMAND_LATE`, then also `SAFE_STATE`
/// (plant-sim's `IoLoop`). The
/// controller runs over those samples too (they carry the plant's response
/// to the 0 A), and its state after the catch-up is still that of an on-time
/// controller over the same readings, bit for bit; the stall is counted as
/// one at 0 A.
#[test]
fn a_stall_during_which_the_io_side_drives_zero_is_caught_up_exactly() {
    const TIMEOUT: u64 = 4;
    let settings = Settings::paper();
    assert_eq!(u64::from(settings.io.command_timeout_periods), TIMEOUT);
    let mut rt = common::task_under_test(
        "rtcatch0",
        common::controller_in(&settings, Mode::TrackPeaks),
    );
    let (peers, shared, clock) = (&rt.peers, &rt.shared, &rt.clock);
    let mut reference = common::controller_in(&settings, Mode::TrackPeaks);
    let mut sim = PlantSimulator::new(&settings).unwrap();
    sim.set_servo(true);
    let (mut applied_a, mut unanswered, mut zero_samples) = (0.0, 0u64, 0u64);
    for seq in 1..=SAMPLES {
        // the I/O side: the answer to seq - 1, held, or 0 A after the timeout
        let safe = unanswered >= TIMEOUT;
        let reading = sim.step(if safe { 0.0 } else { applied_a });
        let mut sample = common::sample(seq, &reading, common::tick(clock));
        if unanswered > 0 {
            sample.flags |= bus::SensorFlags::COMMAND_LATE;
            sample.applied_command_seq = seq - 1 - unanswered;
        }
        if safe {
            sample.flags |= bus::SensorFlags::SAFE_STATE;
            sample.applied_command_seq = 0;
            zero_samples += 1;
        }
        peers.sensor_out.publish(sample).unwrap();
        let expected = reference.step(reading.reading());
        if stalled(seq) {
            unanswered += 1;
            continue;
        }
        assert_eq!(
            rt.task.poll(clock.now_ns()),
            PollOutcome::Answered,
            "sample {seq}"
        );
        let command = peers.command_in.receive().unwrap().expect("one command");
        assert_eq!(command.answers_seq, seq);
        assert_eq!(
            command.current_a.to_bits(),
            expected.command_a.to_bits(),
            "sample {seq}: after a stall at 0 A the state is not the one of an on-time run"
        );
        assert!(
            !command.flags.intersects(CommandFlags::SAFE_STATE),
            "sample {seq}"
        );
        unanswered = 0;
        applied_a = command.current_a;
    }
    rt.task.finish();
    let stalls = SAMPLES / STALL_EVERY - 1;
    // 20 samples not answered: the samples after the first three of them
    // hold it (late), from the fourth on 0 A, up to and with the first
    // sample after the stall (published before the controller runs again)
    assert_eq!(zero_samples, stalls * (STALL_LEN + 1 - TIMEOUT));
    assert_eq!(shared.caught_up.load(Relaxed), stalls * STALL_LEN);
    assert_eq!(shared.sensor_gaps.load(Relaxed), 0);
    assert_eq!(shared.mode.load(Relaxed), Mode::TrackPeaks.as_u32());
    assert_eq!(shared.stalls_io_zero.load(Relaxed), stalls);
}

/// The sensor queue is [`bus::SENSOR_QUEUE_DEPTH`] (2048) samples deep: a stall
/// that queues exactly that many is caught up over every one of them (no
/// sample lost, no trip); one that queues more loses the oldest, and the
/// controller does not skip them silently: the loop trips (`SensorGap`),
/// with the lost samples counted.
#[test]
fn the_sensor_queue_holds_a_full_stall_and_a_longer_one_trips() {
    let settings = Settings::paper();
    let mut rt =
        common::task_under_test("rtqueue", common::controller_in(&settings, Mode::Analyze));
    let (peers, shared, clock) = (&rt.peers, &rt.shared, &rt.clock);
    let mut reference = common::controller_in(&settings, Mode::Analyze);
    let mut sim = PlantSimulator::new(&settings).unwrap();
    let depth = bus::SENSOR_QUEUE_DEPTH as u64;
    let mut seq = 0u64;
    let mut applied_a = 0.0;
    let mut publish = |seq: u64, applied_a: f64| {
        let reading = sim.step(applied_a);
        peers
            .sensor_out
            .publish(common::sample(seq, &reading, common::tick(clock)))
            .unwrap();
        reference.step(reading.reading())
    };
    // on time for a while
    for _ in 0..1000 {
        seq += 1;
        let expected = publish(seq, applied_a);
        assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::Answered);
        let c = peers.command_in.receive().unwrap().expect("command");
        assert_eq!(c.current_a.to_bits(), expected.command_a.to_bits());
        applied_a = c.current_a;
    }
    // a stall that fills the queue exactly (the last sample is answered)
    // During a stall the I/O side holds the last command for its command
    // timeout (4 periods), then drives 0 A (plant-sim's io_loop); holding
    // the current for 100 ms pushes the mover out of range.
    let io_current = |k: u64, held_a: f64| if k < 4 { held_a } else { 0.0 };
    let mut expected = None;
    for k in 0..depth {
        seq += 1;
        expected = Some(publish(seq, io_current(k, applied_a)));
    }
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::Answered);
    let c = peers.command_in.receive().unwrap().expect("command");
    assert!(peers.command_in.receive().unwrap().is_none());
    assert_eq!(c.answers_seq, seq);
    assert_eq!(
        c.current_a.to_bits(),
        expected.unwrap().command_a.to_bits(),
        "a full queue was not caught up exactly"
    );
    assert_eq!(shared.caught_up.load(Relaxed), depth - 1);
    assert_eq!(shared.sensor_gaps.load(Relaxed), 0);
    assert_eq!(shared.trip_reason.load(Relaxed), 0);
    assert_eq!(shared.mode.load(Relaxed), Mode::Analyze.as_u32());
    applied_a = c.current_a;
    // a stall 10 samples longer than the queue: the oldest 10 are lost
    for k in 0..depth + 10 {
        seq += 1;
        let _ = publish(seq, io_current(k, applied_a));
    }
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::Answered);
    let c = peers.command_in.receive().unwrap().expect("command");
    assert_eq!(c.answers_seq, seq);
    assert_eq!(shared.sensor_gaps.load(Relaxed), 10, "the lost samples");
    assert_eq!(
        shared.trip_reason.load(Relaxed),
        control::loop_controller::TripReason::SensorGap.as_u32(),
        "samples lost from an overflowing queue must trip"
    );
    assert_eq!(shared.mode.load(Relaxed), Mode::Off.as_u32());
    assert_eq!(c.current_a, 0.0);
    assert!(c.flags.intersects(CommandFlags::SAFE_STATE));
    rt.task.finish();
}
