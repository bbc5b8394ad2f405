//! The sensor timeout and the sensor-loss trip act at exact instants of the
//! task's clock: with the paper's parameters (4 periods → 0 A; 2000 periods
//! → trip), a silence of 3 periods changes nothing, the 4th period commands
//! 0 A once, samples back within 100 ms resume the loop as it was, and a
//! longer silence trips it to `off` (`SensorLost`) when the samples return.
//! The clock is a `ManualClock`, so none of this depends on how the test
//! thread is scheduled.

mod common;

use bus::CommandFlags;
use control::Settings;
use control::loop_controller::{Mode, TripReason};
use control::plant_sim::PlantSimulator;
use realtime::clock::Clock;
use rt_loop::task::{PollOutcome, RtTask};
use std::sync::atomic::Ordering::Relaxed;

#[test]
fn the_sensor_timeout_and_the_loss_trip_act_at_their_periods() {
    let settings = Settings::paper();
    let timeout_periods = u64::from(settings.rt_loop.sensor_timeout_periods);
    let trip_periods = u64::from(settings.rt_loop.sensor_loss_trip_periods);
    assert_eq!((timeout_periods, trip_periods), (4, 2000));
    let mut rt = common::task_under_test(
        "rttimeout",
        common::controller_in(&settings, Mode::TrackPeaks),
    );
    let (peers, shared, clock) = (&rt.peers, &rt.shared, &rt.clock);
    let mut sim = PlantSimulator::new(&settings).unwrap();
    sim.set_servo(true);
    let mut seq = 0u64;
    let mut applied_a = 0.0;
    // one sample of the I/O side, answered at its own time
    let mut exchange = |task: &mut RtTask<_>, at_ns: u64, applied_a: f64| {
        seq += 1;
        let reading = sim.step(applied_a);
        peers
            .sensor_out
            .publish(common::sample(seq, &reading, at_ns))
            .unwrap();
        assert_eq!(task.poll(at_ns), PollOutcome::Answered, "sample {seq}");
        let command = peers.command_in.receive().unwrap().expect("an answer");
        assert_eq!(command.answers_seq, seq);
        peers.telemetry_in.drain(|_| {}).unwrap();
        command
    };
    for _ in 0..2000 {
        applied_a = exchange(&mut rt.task, common::tick(clock), applied_a).current_a;
    }
    let last_answer_ns = clock.now_ns();
    let last_seq = shared.last_seq.load(Relaxed);

    // silent for 3 periods and a little: nothing happens
    clock.set(last_answer_ns + 3 * common::PERIOD_NS + 1);
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::Idle);
    assert!(peers.command_in.receive().unwrap().is_none());
    // 4 periods exactly: 0 A, once, answering the missing sample, servo kept
    clock.set(last_answer_ns + timeout_periods * common::PERIOD_NS);
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::SensorLost);
    let zero = peers
        .command_in
        .receive()
        .unwrap()
        .expect("the 0 A command");
    assert_eq!((zero.answers_seq, zero.current_a), (last_seq + 1, 0.0));
    assert!(zero.flags.intersects(CommandFlags::SAFE_STATE));
    assert!(zero.flags.intersects(CommandFlags::SERVO_ON));
    clock.advance(10 * common::PERIOD_NS);
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::Idle, "0 A once");
    assert!(peers.command_in.receive().unwrap().is_none());
    assert_eq!(shared.sensor_losses.load(Relaxed), 1);

    // back within the trip time (100 ms): the loop runs on in its mode
    clock.set(last_answer_ns + trip_periods * common::PERIOD_NS);
    let resumed = exchange(&mut rt.task, clock.now_ns(), 0.0);
    assert_eq!(resumed.mode, Mode::TrackPeaks.as_u32());
    assert!(!resumed.flags.intersects(CommandFlags::SAFE_STATE));
    assert!(resumed.flags.intersects(CommandFlags::PEAK_FILTERS_ON));
    assert_eq!(shared.trip_reason.load(Relaxed), 0);
    applied_a = resumed.current_a;
    for _ in 0..100 {
        applied_a = exchange(&mut rt.task, common::tick(clock), applied_a).current_a;
    }

    // silent for one period more than the trip time: tripped when it returns
    let last_answer_ns = clock.now_ns();
    clock.set(last_answer_ns + timeout_periods * common::PERIOD_NS);
    assert_eq!(rt.task.poll(clock.now_ns()), PollOutcome::SensorLost);
    let _ = peers
        .command_in
        .receive()
        .unwrap()
        .expect("the 0 A command");
    clock.set(last_answer_ns + (trip_periods + 1) * common::PERIOD_NS);
    let tripped = exchange(&mut rt.task, clock.now_ns(), 0.0);
    assert_eq!(tripped.mode, Mode::Off.as_u32());
    assert_eq!(tripped.current_a, 0.0);
    assert!(tripped.flags.intersects(CommandFlags::SAFE_STATE));
    assert_eq!(
        shared.trip_reason.load(Relaxed),
        TripReason::SensorLost.as_u32()
    );
    assert_eq!(shared.sensor_losses.load(Relaxed), 2);
    // the flags say what the loop does now, not what ran before the trip
    assert!(!tripped.flags.intersects(CommandFlags::PEAK_FILTERS_ON));
    rt.task.finish();
}
