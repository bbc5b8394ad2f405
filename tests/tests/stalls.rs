//! Stalls and trips that recover (issue 12), with the release binaries in real time:
//!
//! * rt-loop stopped (SIGSTOP) for a measured time and let go (SIGCONT) shows up as one
//!   stall of that length, with the samples it caught up and the 0 A the I/O side drove
//!   meanwhile, in its status and as an event on `nanotrack/<instance>/events`;
//! * a stop longer than the sensor queue (2048 samples) loses samples: the loop trips with
//!   its own cause (`SensorGap`) instead of resuming out of phase;
//! * `supervisor arm` brings the tripped loop back to tracking once the mover has settled
//!   on its suspension, and is refused while nothing is tripped.
//!
//! Both loop processes wait with `sleep-spin` (SCHED_OTHER), so a set does not take both
//! cores of a small CI machine.

use std::time::{Duration, Instant};

use bus::{EventKind, LoopEvent, StallFlags, TripReason};
use testkit::{Proc, ProcessSet, read_log, serial, status_json, wait_for};

/// A set of plant-sim (real time, servo on) and rt-loop, both `sleep-spin`, running
/// (2 000 cycles done); `.1` is rt-loop's index.
fn start(tag: &str) -> (ProcessSet, usize) {
    let mut set = ProcessSet::new(tag);
    let rt_loop = set.rt_loop("rt-loop", &[]);
    set.plant_sim("plant-sim", &["--servo", "on", "--duration", "120"]);
    set.status_until(Duration::from_secs(30), |v| {
        v["processes"]["rt_loop"]["alive"] == true
            && v["processes"]["io"]["alive"] == true
            && v["rt_loop"]["cycles"].as_u64() > Some(2_000)
    });
    (set, rt_loop)
}

/// Stops rt-loop for `pause`; returns how long it was stopped, as measured here.
fn stop_for(rt_loop: &Proc, pause: Duration) -> Duration {
    let started = Instant::now();
    rt_loop.signal(libc::SIGSTOP);
    std::thread::sleep(pause);
    rt_loop.signal(libc::SIGCONT);
    started.elapsed()
}

/// The events the subscriber has received (it was made before the fault, so nothing falls
/// out of the service's 64-event history for a late joiner).
fn events(
    subscriber: &bus::BusSubscriber<LoopEvent>,
    until: impl Fn(&[LoopEvent]) -> bool,
) -> Vec<LoopEvent> {
    let mut got = Vec::new();
    wait_for(Duration::from_secs(5), || {
        subscriber
            .drain(|e| got.push(*e))
            .expect("receiving events");
        until(&got)
    });
    got
}

#[test]
fn a_stopped_rt_loop_shows_as_one_stall_of_the_stopped_length() {
    let _serial = serial();
    let (set, rt_loop) = start("stall");
    let (code, out) = set.supervisor(&["mode", "analyze"]);
    assert_eq!(code, 0, "analyze: {out}");
    set.status_until(Duration::from_secs(5), |v| v["mode"] == "analyze");
    let bus = bus::Bus::open(&set.instance, bus::Role::Tool).expect("bus");
    let subscriber = bus.event_subscriber().expect("event subscriber");
    // 40 ms: 800 samples, inside the 2048-sample queue and below the 100 ms
    // sensor-loss trip time; far beyond the I/O side's 4-period command timeout.
    let stopped = stop_for(set.proc(rt_loop), Duration::from_millis(40));
    let stopped_ms = stopped.as_secs_f64() * 1e3;
    let v = set.status_until(Duration::from_secs(5), |v| {
        v["rt_loop"]["stalls"]["max_ms"].as_f64() >= Some(stopped_ms - 1.0)
    });
    assert_eq!(v["mode"], "analyze", "no trip: {v:#}\n{}", set.logs());
    assert!(v["trip"].is_null(), "{v:#}");

    let long_stall = |e: &LoopEvent| {
        e.kind == u32::from(EventKind::Stall) && e.duration_ns as f64 * 1e-6 >= stopped_ms - 1.0
    };
    let all = events(&subscriber, |got| got.iter().any(long_stall));
    let longest = all
        .iter()
        .filter(|e| e.kind == u32::from(EventKind::Stall))
        .max_by_key(|e| e.duration_ns)
        .copied()
        .unwrap_or_else(|| panic!("no stall event among {all:?}\n{}", set.logs()));
    let ms = longest.duration_ns as f64 * 1e-6;
    // From the first sample the plant held the old command at to the first
    // driven again: the stop, plus at most the wake-up of the thread.
    assert!(
        ms >= stopped_ms - 1.0 && ms <= stopped_ms + 30.0,
        "stall of {ms:.3} ms for a stop of {stopped_ms:.3} ms: {longest:?}"
    );
    let periods = longest.periods as f64;
    assert!((periods - ms * 20.0).abs() <= 1.0, "{longest:?}");
    // The controller ran over the samples it missed (every one the I/O side
    // published meanwhile: all 20 per ms unless plant-sim, SCHED_OTHER on a
    // busy machine, itself lost ticks), and the I/O side drove 0 A after its
    // command timeout.
    assert!(
        longest.caught_up <= longest.periods && longest.caught_up as f64 >= 0.5 * 20.0 * stopped_ms,
        "caught up {} in a stall of {periods} periods after a {stopped_ms:.1} ms stop: {longest:?}",
        longest.caught_up
    );
    assert!(
        StallFlags::from_bits_retain(longest.detail).intersects(StallFlags::IO_ZERO_CURRENT),
        "{longest:?}"
    );
    assert_eq!(longest.mode, u32::from(bus::Mode::Analyze));
    assert_eq!(
        v["rt_loop"]["stalls"]["max_ms"]
            .as_f64()
            .map(|m| (m * 1e3).round()),
        Some((ms * 1e3).round()),
        "status and event agree"
    );
    drop(subscriber);
    drop(bus);
    set.finish();
}

#[test]
fn a_stall_beyond_the_sensor_queue_trips_with_its_cause_and_arm_brings_tracking_back() {
    let _serial = serial();
    let (set, rt_loop) = start("gaparm");
    // Off, nothing tripped, no mode given: nothing to arm.
    let (code, out) = set.supervisor(&["arm"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("no trip is latched"), "{out}");
    // With a mode, arm is the safe start: C_30 from 0 A, settled, then C_m.
    let (code, out) = set.supervisor(&["arm", "--mode", "track"]);
    assert_eq!(code, 0, "{out}\n{}", set.logs());
    set.status_until(Duration::from_secs(5), |v| v["mode"] == "track");
    // Running: nothing to arm.
    let (code, out) = set.supervisor(&["arm"]);
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("the loop runs track: nothing to arm"), "{out}");
    let bus = bus::Bus::open(&set.instance, bus::Role::Tool).expect("bus");
    let subscriber = bus.event_subscriber().expect("event subscriber");
    // 250 ms: 5 000 samples against a queue of 2 048; the oldest are lost.
    stop_for(set.proc(rt_loop), Duration::from_millis(250));
    let v = set.status_until(Duration::from_secs(5), |v| !v["trip"].is_null());
    assert_eq!(v["mode"], "off", "{v:#}");
    assert_eq!(v["trip"]["cause"], "SensorGap", "{v:#}\n{}", set.logs());
    assert_eq!(v["trip"]["mode"], "track", "{v:#}");
    assert!(v["sensor_gaps"].as_u64() >= Some(2_000), "{v:#}");
    let log = read_log(&set.dir, "rt-loop");
    assert!(
        log.contains("samples missing from the sensor stream"),
        "rt-loop names the cause:\n{log}"
    );
    let is_trip = |e: &LoopEvent| e.kind == u32::from(EventKind::Trip);
    let trip = events(&subscriber, |got| got.iter().any(is_trip))
        .into_iter()
        .find(is_trip)
        .expect("a trip event");
    assert_eq!(trip.detail, u32::from(TripReason::SensorGap));
    assert_eq!(trip.mode, u32::from(bus::Mode::Track));
    assert_eq!(Some(trip.first_seq), v["rt_loop"]["trip"]["seq"].as_u64());
    drop(subscriber);
    drop(bus);

    // Re-arming: the mover settles at 0 A on its suspension, then C_30, then C_m.
    let started = Instant::now();
    let (code, out) = set.supervisor(&["arm", "--wait-ms", "10000"]);
    assert_eq!(code, 0, "arm: {out}\n{}", set.logs());
    assert!(out.contains("SensorGap"), "{out}");
    let v = set.status_until(Duration::from_secs(5), |v| v["mode"] == "track");
    assert!(v["trip"].is_null(), "the trip is cleared: {v:#}");
    let cycles = v["rt_loop"]["cycles"].as_u64().unwrap_or(0);
    // Tracking holds: still track a second later, no new trip, cycles go on.
    std::thread::sleep(Duration::from_secs(1));
    let later = status_json(&set.instance).1;
    assert_eq!(later["mode"], "track", "{later:#}\n{}", set.logs());
    assert!(later["trip"].is_null(), "{later:#}");
    assert!(later["rt_loop"]["cycles"].as_u64() > Some(cycles + 5_000));
    eprintln!(
        "armed back to track in {:.1} s: {out}",
        started.elapsed().as_secs_f64()
    );
    set.finish();
}
