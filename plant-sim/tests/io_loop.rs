//! The I/O contract of `IoLoop`, in-process: the test is the controller, on
//! its own bus node in the same thread, and drives the loop tick by tick (no
//! timing involved).

use bus::{
    ActuatorCommand, Bus, BusPublisher, BusSubscriber, CommandFlags, IoStatus, Role, SensorFlags,
    SensorSample,
};
use nanotrack_io::{Answer, IoBackend, IoConfig, IoLoop, IoPorts, Reading};

/// Records what it was given; out of range above 1 A.
#[derive(Debug, Default)]
struct Mock {
    given: Vec<(f64, bool)>,
    zeroed: bool,
}

impl IoBackend for Mock {
    fn sample(&mut self, command_a: f64, servo_on: bool) -> Reading {
        self.given.push((command_a, servo_on));
        Reading {
            measured_um: self.given.len() as f64 * 1e-3,
            out_of_range: command_a.abs() > 1.0,
            applied_a: command_a,
        }
    }
    fn drive_zero(&mut self) {
        self.zeroed = true;
    }
    fn extra_flags(&self) -> SensorFlags {
        SensorFlags::SIMULATED
    }
}

struct Harness {
    io: IoLoop<Mock>,
    sensor: BusSubscriber<SensorSample>,
    command: BusPublisher<ActuatorCommand>,
    status: BusSubscriber<IoStatus>,
    _buses: (Bus, Bus),
    t: u64,
}

fn config(initial_servo: bool) -> IoConfig {
    IoConfig {
        period_ns: 50_000,
        command_timeout_periods: 4,
        current_limit_a: 5.0,
        initial_servo,
        status_every: 100,
        start_ns: 0,
        pid: 42,
    }
}

impl Harness {
    fn new(tag: &str, cfg: IoConfig) -> Self {
        let instance = format!("psu-{}-{tag}", std::process::id());
        let io_bus = Bus::open(&instance, Role::Io).unwrap();
        let ctl_bus = Bus::open(&instance, Role::RtLoop).unwrap();
        let ports = IoPorts::open(&io_bus).unwrap();
        let sensor = ctl_bus.sensor_subscriber().unwrap();
        let command = ctl_bus.command_publisher().unwrap();
        let status = ctl_bus.io_status_subscriber().unwrap();
        ports.warm_up().unwrap();
        Self {
            io: IoLoop::new(Mock::default(), ports, cfg),
            sensor,
            command,
            status,
            _buses: (io_bus, ctl_bus),
            t: 1_000_000,
        }
    }

    /// One tick; returns the sample as the controller received it.
    fn tick(&mut self) -> SensorSample {
        self.t += 50_000;
        let published = self.io.tick(self.t);
        let (got, skipped) = self
            .sensor
            .receive_latest()
            .unwrap()
            .expect("sample delivered");
        assert_eq!(skipped, 0);
        assert_eq!(got, published);
        got
    }

    fn send(&self, answers_seq: u64, current_a: f64, flags: CommandFlags) {
        self.command
            .publish(ActuatorCommand {
                answers_seq,
                sample_time_ns: 0,
                published_ns: bus::monotonic_ns(),
                current_a,
                flags,
                mode: 0,
            })
            .unwrap();
    }

    fn statuses(&self) -> Vec<IoStatus> {
        let mut v = Vec::new();
        self.status.drain(|s| v.push(*s)).unwrap();
        v
    }
}

#[test]
fn seq_starts_at_one_and_commands_act_one_sample_later() {
    let mut h = Harness::new("echo", config(false));
    let s1 = h.tick();
    assert_eq!(s1.seq, 1);
    assert_eq!(s1.applied_command_seq, 0);
    assert_eq!(s1.applied_current_a, 0.0);
    assert_eq!(
        s1.flags,
        SensorFlags::SIMULATED,
        "no command expected before sample 1"
    );
    for k in 1..=50u64 {
        let current = 0.01 * k as f64;
        h.send(k, current, CommandFlags::empty());
        assert!(matches!(h.io.poll_commands(), Answer::Held(c) if c.answers_seq == k));
        let s = h.tick();
        assert_eq!(s.seq, k + 1);
        assert_eq!(s.applied_command_seq, k);
        assert_eq!(s.applied_current_a, current);
        assert!(!s.flags.intersects(SensorFlags::COMMAND_LATE));
        assert!(s.published_ns >= s.sample_time_ns || s.sample_time_ns < 10_000_000);
    }
    // The backend got exactly the applied currents, in order, one sample late.
    assert_eq!(h.io.backend().given[0].0, 0.0);
    assert_eq!(h.io.backend().given[5].0, 0.05);
    assert_eq!(h.io.counters().commands_applied, 50);
    assert_eq!(h.io.counters().commands_missing, 0);
}

#[test]
fn missing_commands_are_held_then_time_out_to_zero_and_recover() {
    let mut h = Harness::new("timeout", config(false));
    h.tick();
    h.send(1, 0.5, CommandFlags::empty());
    let s = h.tick();
    assert_eq!(s.applied_current_a, 0.5);
    // Answers to samples 2, 3, 4 missing: hold 0.5 A, flagged late, no safe state.
    for seq in 3..=5 {
        let s = h.tick();
        assert_eq!(s.seq, seq);
        assert_eq!(s.applied_current_a, 0.5, "held at seq {seq}");
        assert_eq!(s.applied_command_seq, 1);
        assert!(s.flags.intersects(SensorFlags::COMMAND_LATE));
        assert!(!s.flags.intersects(SensorFlags::SAFE_STATE));
    }
    // Fourth consecutive period without a command: 0 A and SAFE_STATE.
    let s = h.tick();
    assert_eq!(s.seq, 6);
    assert_eq!(s.applied_current_a, 0.0);
    assert_eq!(s.applied_command_seq, 0);
    assert!(s.flags.intersects(SensorFlags::SAFE_STATE));
    assert!(h.io.in_safe_state());
    for _ in 0..10 {
        let s = h.tick();
        assert_eq!(s.applied_current_a, 0.0);
        assert!(s.flags.intersects(SensorFlags::SAFE_STATE));
    }
    assert_eq!(h.io.counters().safe_state_entries, 1);
    // A command answering the last sample brings it back.
    let last = h.io.seq();
    h.send(last, -0.25, CommandFlags::empty());
    let s = h.tick();
    assert_eq!(s.applied_current_a, -0.25);
    assert_eq!(s.applied_command_seq, last);
    assert!(
        !s.flags
            .intersects(SensorFlags::SAFE_STATE | SensorFlags::COMMAND_LATE)
    );
    assert!(!h.io.in_safe_state());
    assert_eq!(h.io.counters().commands_missing, 14);
    // The one-time reports are emitted as background work.
    while h.io.background(0, u64::MAX) {}
}

#[test]
fn invalid_commands_are_refused_and_treated_as_missing() {
    let mut h = Harness::new("refuse", config(false));
    h.tick();
    h.send(1, 0.1, CommandFlags::empty());
    h.tick();
    // Three refusals in a row (the fourth would time out): the last valid one is held.
    for bad in [f64::NAN, f64::INFINITY, 5.0001] {
        let seq = h.io.seq();
        h.send(seq, bad, CommandFlags::empty());
        assert_eq!(h.io.poll_commands(), Answer::Refused);
        let s = h.tick();
        assert_eq!(s.applied_current_a, 0.1, "{bad} must not be applied");
        assert!(s.flags.intersects(SensorFlags::COMMAND_LATE));
    }
    let seq = h.io.seq();
    h.send(seq, -0.1, CommandFlags::empty());
    assert_eq!(h.tick().applied_current_a, -0.1);
    let seq = h.io.seq();
    h.send(seq, -7.0, CommandFlags::empty());
    assert_eq!(h.tick().applied_current_a, -0.1);
    // Exactly at the limit is fine; a refused one followed by a valid one: the valid one wins.
    let seq = h.io.seq();
    h.send(seq, f64::NAN, CommandFlags::empty());
    h.send(seq, 5.0, CommandFlags::empty());
    let s = h.tick();
    assert_eq!(s.applied_current_a, 5.0);
    // Answering a sample that was not published is refused too.
    let seq = h.io.seq();
    h.send(seq + 1, 0.2, CommandFlags::empty());
    let s = h.tick();
    assert_eq!(s.applied_current_a, 5.0);
    let c = *h.io.counters();
    assert_eq!(c.commands_refused, 6);
    assert_eq!(c.commands_missing, 5);
    // SAFE_STATE command: 0 A whatever current_a says, flagged.
    let seq = h.io.seq();
    h.send(seq, f64::NAN, CommandFlags::SAFE_STATE);
    let s = h.tick();
    assert_eq!(s.applied_current_a, 0.0);
    assert_eq!(s.applied_command_seq, seq);
    assert!(s.flags.intersects(SensorFlags::SAFE_STATE));
    assert!(!s.flags.intersects(SensorFlags::COMMAND_LATE));
    while h.io.background(0, u64::MAX) {}
}

/// The controller's sensor timeout: a SAFE_STATE command answering the next,
/// unpublished sample is not refused; once that sample is out it is its
/// answer (0 A from the tick after, servo as the command says) unless the
/// regular answer to it comes, which replaces it.
#[test]
fn a_safe_request_for_the_next_sample_acts_unless_that_sample_is_answered() {
    let mut h = Harness::new("early-safe", config(false));
    let servo_on = CommandFlags::SERVO_ON;
    h.tick();
    let seq = h.io.seq();
    h.send(seq, 0.3, servo_on);
    h.send(seq + 1, 0.0, CommandFlags::SAFE_STATE | servo_on);
    // tick seq+1 applies the answer to seq; the safe request waits for seq+1
    let s = h.tick();
    assert_eq!((s.seq, s.applied_current_a), (seq + 1, 0.3));
    assert!(!s.flags.intersects(SensorFlags::SAFE_STATE));
    // nothing answers seq+1: the safe request does, at once
    let s = h.tick();
    assert_eq!(s.applied_current_a, 0.0);
    assert_eq!(s.applied_command_seq, seq + 1);
    assert!(s.flags.intersects(SensorFlags::SAFE_STATE));
    assert!(!s.flags.intersects(SensorFlags::COMMAND_LATE));
    assert!(
        s.flags.intersects(SensorFlags::SERVO_ON),
        "the servo is left as it was"
    );
    // A regular answer to the sample the request was made for replaces it.
    let seq = h.io.seq();
    h.send(seq, 0.2, servo_on);
    h.send(seq + 1, 0.0, CommandFlags::SAFE_STATE | servo_on);
    assert_eq!(h.tick().applied_current_a, 0.2);
    h.send(seq + 1, 0.25, servo_on);
    let s = h.tick();
    assert_eq!(
        (s.applied_current_a, s.applied_command_seq),
        (0.25, seq + 1)
    );
    assert!(!s.flags.intersects(SensorFlags::SAFE_STATE));
    let c = *h.io.counters();
    assert_eq!(c.early_safe_requests, 2, "{c:?}");
    assert_eq!(c.commands_refused, 0, "{c:?}");
    // Without SAFE_STATE, or further ahead than the next sample, it is refused.
    let seq = h.io.seq();
    h.send(seq + 1, 0.0, CommandFlags::empty());
    h.send(seq + 2, 0.0, CommandFlags::SAFE_STATE);
    h.tick();
    let c = *h.io.counters();
    assert_eq!((c.commands_refused, c.early_safe_requests), (2, 2), "{c:?}");
}

#[test]
fn stale_commands_are_late_and_the_newest_answer_wins() {
    let mut h = Harness::new("stale", config(false));
    h.tick();
    h.send(1, 0.1, CommandFlags::empty());
    h.tick();
    h.send(1, 0.9, CommandFlags::empty()); // stale: answers sample 1, sample 2 is out
    h.send(2, 0.2, CommandFlags::empty());
    h.io.poll_commands();
    h.send(2, 0.3, CommandFlags::empty()); // newest answer to 2
    let s = h.tick();
    assert_eq!(s.applied_current_a, 0.3);
    assert_eq!(h.io.counters().commands_late, 1);
    assert_eq!(h.io.counters().commands_received, 4);
}

#[test]
fn servo_follows_the_applied_command() {
    let mut h = Harness::new("servo", config(true));
    let s = h.tick();
    assert!(
        s.flags.intersects(SensorFlags::SERVO_ON),
        "initial --servo on"
    );
    h.send(1, 0.0, CommandFlags::empty());
    let s = h.tick();
    assert!(!s.flags.intersects(SensorFlags::SERVO_ON));
    h.send(2, 0.0, CommandFlags::SERVO_ON);
    let s = h.tick();
    assert!(s.flags.intersects(SensorFlags::SERVO_ON));
    // Held while commands are missing.
    let s = h.tick();
    assert!(s.flags.intersects(SensorFlags::SERVO_ON));
    let given: Vec<bool> = h.io.backend().given.iter().map(|g| g.1).collect();
    assert_eq!(given, [true, false, true, true]);
}

#[test]
fn heartbeat_and_shutdown() {
    let mut h = Harness::new("status", config(false));
    h.io.publish_initial_status();
    let first = h.statuses();
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].status_seq, 0);
    assert_eq!(first[0].pid, 42);
    for _ in 0..250 {
        let s = h.tick();
        h.send(s.seq, 0.5, CommandFlags::empty());
        h.io.poll_commands();
        while h.io.background(0, u64::MAX) {}
    }
    let st = h.statuses();
    assert_eq!(st.len(), 2, "a heartbeat every 100 samples: {st:?}");
    assert_eq!(st[0].status_seq, 1);
    assert_eq!(st[0].last_seq, 100);
    assert_eq!(st[1].last_seq, 200);
    assert_eq!(st[1].samples_published, 200);
    // The answer to sample 200 had not arrived when its heartbeat was started.
    assert_eq!(st[1].commands_received, 199);
    assert_eq!(st[1].actuator_current_a, 0.5);
    // Period and round trip were measured (mock clock: 50 µs between sample times).
    assert!(
        (49_000..=51_000).contains(&st[1].period.p50_ns),
        "{:?}",
        st[1]
    );
    assert!(st[1].round_trip.max_ns > 0);
    let last = h.io.shutdown();
    assert!(h.io.backend().zeroed);
    assert_eq!(last.actuator_current_a, 0.0);
    assert!(last.flags.intersects(SensorFlags::SAFE_STATE));
    let st = h.statuses();
    assert_eq!(st.last(), Some(&last));
    assert_eq!(last.last_seq, 250);
}

/// Lockstep: of two answers to one sample the first is applied, whatever the
/// timing (the controller runs on its own thread and bus node).
#[test]
fn lockstep_applies_the_first_answer() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let instance = format!("psu-{}-first", std::process::id());
    let io_bus = Bus::open(&instance, Role::Io).unwrap();
    let ports = IoPorts::open(&io_bus).unwrap();
    let mut io = IoLoop::new(Mock::default(), ports, config(false));
    let done = Arc::new(AtomicBool::new(false));
    let ctl_done = Arc::clone(&done);
    let ctl_instance = instance.clone();
    let controller = std::thread::spawn(move || {
        let bus = Bus::open(&ctl_instance, Role::RtLoop).unwrap();
        let sensor = bus.sensor_subscriber().unwrap();
        let command = bus.command_publisher().unwrap();
        while !ctl_done.load(Ordering::Relaxed) {
            if let Some((s, _)) = sensor.receive_latest().unwrap() {
                for current_a in [0.1, 0.9] {
                    command
                        .publish(ActuatorCommand {
                            answers_seq: s.seq,
                            current_a,
                            ..Default::default()
                        })
                        .unwrap();
                }
            }
        }
    });
    let never = AtomicBool::new(false);
    assert!(io.wait_for_controller(10_000_000_000, &never));
    let end = io.run_lockstep(2_000_000_000, Some(500), &never);
    done.store(true, Ordering::Relaxed);
    controller.join().unwrap();
    assert_eq!(end, nanotrack_io::RunEnd::Samples);
    let given = &io.backend().given;
    assert_eq!(given.len(), 500);
    assert!(given[1..].iter().all(|g| g.0 == 0.1), "{given:?}");
    let c = io.counters();
    assert_eq!(c.commands_applied, 499);
    // Every second answer that arrived was classified and none applied. The
    // second answer to the last applied sample may come only after the run
    // ended (those to sample 500 are never read): at most one is missing.
    assert_eq!(c.commands_refused, 0, "{c:?}");
    assert_eq!(
        c.commands_duplicate + c.commands_late,
        c.commands_received - c.commands_applied,
        "{c:?}"
    );
    assert!(c.commands_duplicate + c.commands_late >= 498, "{c:?}");
}

#[test]
fn reaction_is_taken_against_the_grid_deadline_of_the_oldest_sample_not_reacted_to() {
    let mut h = Harness::new("reaction", config(false));
    let deadline = |k: u64| 10_000_000 + k * 50_000;
    let answer_at = |h: &Harness, seq: u64, published_ns: u64| {
        h.command
            .publish(ActuatorCommand {
                answers_seq: seq,
                published_ns,
                ..Default::default()
            })
            .unwrap();
    };
    let tick = |h: &mut Harness, k: u64| {
        h.io.note_tick(&realtime::pacing::Tick {
            deadline_ns: deadline(k),
            woke_ns: deadline(k) + 100,
            lateness_ns: 100,
            missed_periods: 0,
        });
        h.tick();
    };
    // On time: 3 µs after its deadline.
    tick(&mut h, 1);
    answer_at(&h, 1, deadline(1) + 3_000);
    h.io.poll_commands();
    // A stall: samples 2, 3, 4 unanswered, then the answer to 4 reacts to all
    // of them; its lateness counts from sample 2's deadline, once.
    for k in 2..=4 {
        tick(&mut h, k);
    }
    answer_at(&h, 4, deadline(4) + 1_000);
    h.io.poll_commands();
    // A late answer (to 5 when 6 is out) reacts to 5; then 6 is answered.
    tick(&mut h, 5);
    tick(&mut h, 6);
    answer_at(&h, 5, deadline(5) + 60_000);
    answer_at(&h, 6, deadline(6) + 20_000);
    h.io.poll_commands();
    // A repeated answer is no reaction.
    answer_at(&h, 6, deadline(6) + 40_000);
    h.io.poll_commands();

    let r =
        h.io.timing()
            .whole()
            .by_name("reaction")
            .unwrap()
            .histogram();
    assert_eq!(r.len(), 4);
    let close = |v: u64, want: u64| v.abs_diff(want) <= want / 500 + 1;
    assert!(close(r.min(), 3_000), "{}", r.min());
    assert!(
        close(r.max(), deadline(4) + 1_000 - deadline(2)),
        "{}",
        r.max()
    );
    assert_eq!(r.count_between(59_000, 61_000), 1);
    assert_eq!(r.count_between(19_900, 20_100), 1);
}
