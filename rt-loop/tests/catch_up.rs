//! After a stall of the RT thread, the controller runs over every sample it
//! missed, oldest first, and answers only the newest: its state is then
//! exactly the one of a controller that ran on time (checked bit for bit
//! against a plain `LoopController` stepped over the same readings), the
//! missed samples are in the telemetry flagged `DEADLINE_MISSED`, and the
//! catch-up makes no heap allocation.

mod common;

use bus::{TelemetrySample, command_flags, telemetry_flags};
use control::Settings;
use control::loop_controller::Mode;
use control::plant_sim::PlantSimulator;
use realtime::clock::monotonic_ns;
use realtime::timing::{TimingSet, interval_channel};
use rt_loop::handoff;
use rt_loop::shared::SharedStatus;
use rt_loop::task::{PollOutcome, RtTask, TIMING_NAMES};
use std::sync::Arc;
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
    let instance = format!("rtcatch{}", std::process::id());
    let (peers, ports) = common::open(&instance);
    let (sensor_out, command_in, telemetry_in) =
        (&peers.sensor_out, &peers.command_in, &peers.telemetry_in);
    let (_control_end, rt_end) = handoff::channel();
    let shared = Arc::new(SharedStatus::default());
    let template = TimingSet::from_names(&TIMING_NAMES).unwrap();
    let (recorder, _collector) = interval_channel(&template, 1_000_000_000, monotonic_ns());
    let params = common::params_without_timeouts();
    let mut task = RtTask::new(
        common::controller_in(&settings, Mode::TrackPeaks),
        ports,
        rt_end,
        Arc::clone(&shared),
        recorder,
        params,
    );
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
            .publish(common::sample(seq, &reading, monotonic_ns()))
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
        let outcome = task.poll();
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
    task.finish();

    let stalls = SAMPLES / STALL_EVERY - 1;
    let missed = stalls * STALL_LEN;
    assert_eq!(answers, SAMPLES - missed);
    assert_eq!(shared.caught_up.load(Relaxed), missed);
    assert_eq!(shared.sensor_gaps.load(Relaxed), 0);
    assert_eq!(catch_up_polls, stalls);
    assert_eq!(allocations, 0, "the catch-up allocated on the RT thread");
    // Every sample is in the telemetry, in order; the caught-up ones are
    // flagged as having missed their deadline.
    let late_flag = telemetry_flags::combine(0, command_flags::DEADLINE_MISSED);
    assert_eq!(telemetry.len(), SAMPLES as usize);
    for (i, sample) in telemetry.iter().enumerate() {
        let seq = i as u64 + 1;
        assert_eq!(sample.seq, seq);
        // (An answered sample may carry the flag too, if this test thread was
        // preempted: that is timing, not asserted.)
        if stalled(seq) {
            assert_ne!(sample.flags & late_flag, 0, "sample {seq}");
        }
    }
}

/// Samples `n * STALL_EVERY + 1 ..= n * STALL_EVERY + STALL_LEN` (n >= 1) are
/// published while the RT thread does not run.
fn stalled(seq: u64) -> bool {
    seq > STALL_EVERY && (1..=STALL_LEN).contains(&(seq % STALL_EVERY))
}
