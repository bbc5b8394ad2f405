//! Issue 13, item 4: no value that comes over the bus can panic rt-loop's
//! RT task or make it hang. The test plays an I/O process that writes the
//! extremes: `seq = u64::MAX`, sample times far in the future and at 0,
//! publish times beyond the sample time, every flag bit. Run in a debug
//! build (`cargo test -p rt-loop --test bus_values`, overflow checks on),
//! where an unchecked `+`, `-` or `*` on such a value panics.

#[allow(dead_code)]
mod common;

use bus::{SensorFlags, SensorSample};
use control::Settings;
use control::loop_controller::Mode;
use realtime::clock::{MonotonicClock, monotonic_ns};
use realtime::pacing::WaitStrategy;
use realtime::timing::{TimingSet, interval_channel};
use rt_loop::handoff;
use rt_loop::shared::SharedStatus;
use rt_loop::task::{PollOutcome, RtParams, RtTask, TIMING_NAMES};
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::{Duration, Instant};

fn sample(seq: u64, sample_time_ns: u64, published_ns: u64, flags: u32) -> SensorSample {
    SensorSample {
        seq,
        sample_time_ns,
        published_ns,
        distance_um: 0.01,
        applied_current_a: 0.0,
        applied_command_seq: seq.saturating_sub(1),
        // every bit pattern a peer may write, unknown bits included
        flags: SensorFlags::from_bits_retain(flags),
        _reserved: 0,
    }
}

#[test]
fn extreme_sample_numbers_and_times_neither_panic_nor_hang_the_rt_task() {
    let settings = Settings::paper();
    let instance = format!("rtvals{}", std::process::id());
    let (peers, ports) = common::open(&instance);
    let (_control, rt_end) = handoff::channel();
    let shared = Arc::new(SharedStatus::default());
    let template = TimingSet::from_names(&TIMING_NAMES).unwrap();
    let (recorder, _collector) = interval_channel(&template, 1_000_000_000, monotonic_ns());
    // the real timeouts (4 periods, 2000 periods) and the sleeping wait,
    // whose sleep is computed from the sample times
    let params = RtParams {
        period_ns: 50_000,
        sensor_timeout_ns: 200_000,
        sensor_trip_ns: 100_000_000,
        wait: WaitStrategy::SleepSpin {
            spin_margin_ns: 20_000,
        },
        test_panic_on_request: false,
    };
    let mut task = RtTask::new(
        common::controller_in(&settings, Mode::Analyze),
        ports,
        rt_end,
        Arc::clone(&shared),
        recorder,
        params,
        MonotonicClock,
    );
    let mut answered = Vec::new();
    let drain = |answered: &mut Vec<u64>| {
        while let Some(c) = peers.command_in.receive().unwrap() {
            answered.push(c.answers_seq);
        }
        peers.telemetry_in.drain(|_| {}).unwrap();
    };
    let mut send = |task: &mut RtTask, s: SensorSample| {
        peers.sensor_out.publish(s).unwrap();
        let outcome = task.poll(monotonic_ns());
        drain(&mut answered);
        outcome
    };
    // a real-time stream (no SIMULATED flag: the wall-clock stall rules apply)
    for seq in 1..=100 {
        let now = monotonic_ns();
        assert_eq!(
            send(&mut task, sample(seq, now, now, 0)),
            PollOutcome::Answered
        );
    }
    // the I/O side says it drove 0 A, at time 0: a stall opens at time 0
    assert_eq!(
        send(&mut task, sample(101, 0, 0, SensorFlags::SAFE_STATE.bits())),
        PollOutcome::Answered
    );
    // the largest sample number, stamped at the end of time
    let far = u64::MAX - 1;
    assert_eq!(
        send(&mut task, sample(u64::MAX, far, u64::MAX, 0)),
        PollOutcome::Answered
    );
    assert_eq!(shared.last_seq.load(Relaxed), u64::MAX);
    assert_eq!(
        task.controller().mode(),
        Mode::Off,
        "a gap of 2^64 samples trips"
    );
    // the sleeping wait is bounded by one period from now, and the sensor
    // timeout still fires: no hang on a sample time in the far future
    let t0 = Instant::now();
    let outcome = task.wait_and_poll();
    assert_eq!(outcome, PollOutcome::SensorLost);
    assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
    // it answered the missing sample after u64::MAX with 0 A: saturated
    let command = peers
        .command_in
        .receive()
        .unwrap()
        .expect("the 0 A command");
    assert_eq!((command.answers_seq, command.current_a), (u64::MAX, 0.0));
    // the same number again, then time running backwards to 0
    assert_eq!(
        send(&mut task, sample(u64::MAX, 0, 0, 0)),
        PollOutcome::Answered
    );
    assert_eq!(
        send(&mut task, sample(u64::MAX, u64::MAX, 0, u32::MAX)),
        PollOutcome::Answered
    );
    // a new I/O process (seq from 1) at time 0, then every flag bit
    assert_eq!(
        send(&mut task, sample(1, 0, u64::MAX, 0)),
        PollOutcome::Answered
    );
    assert_eq!(
        send(&mut task, sample(2, u64::MAX, 0, u32::MAX)),
        PollOutcome::Answered
    );
    assert_eq!(
        send(&mut task, sample(3, 1, 1, SensorFlags::LOCKSTEP.bits())),
        PollOutcome::Answered
    );
    assert_eq!(
        send(&mut task, sample(u64::MAX - 1, far, far, 0)),
        PollOutcome::Answered
    );
    let t0 = Instant::now();
    let _ = task.wait_and_poll();
    assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
    assert_eq!(task.controller().mode(), Mode::Off);
    task.finish();
    println!(
        "answered {answered:?}; stalls {}, gaps {}, losses {}",
        shared.stalls.load(Relaxed),
        shared.sensor_gaps.load(Relaxed),
        shared.sensor_losses.load(Relaxed)
    );
}
