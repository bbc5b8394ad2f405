//! The library against a scripted rt-loop and I/O process in this test process (their own
//! bus nodes on a thread): the guards from the live status (settling, sensor range), the
//! rt-loop's refusal passed on verbatim, the robot-servo split, and the mode epoch. The real
//! process set cannot hold `analyze` for a second on a loaded 2-core machine, the scripted
//! one can.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bus::{
    Bus, ExcitationKind, ExcitationSettings, IoStatus, Mode, ModeRequest, ModeResponse, ReasonCode,
    Role, RtLoopStatus, SensorFlags,
};
use supervisor::{ProcessState, RefusalCode, Request, Supervisor};
use testkit::unique_instance;

#[derive(Debug, Default)]
struct Script {
    mode: u32,
    io_flags: SensorFlags,
    /// Refuse the next request with this.
    refuse: Option<(ReasonCode, String)>,
    /// Every request served, in order.
    seen: Vec<ModeRequest>,
    accepted: u64,
    rejected: u64,
    /// Stop publishing the I/O heartbeat.
    io_silent: bool,
}

/// A scripted rt-loop (mode server + heartbeat) and I/O heartbeat; stops on drop.
struct FakeSet {
    script: Arc<Mutex<Script>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for FakeSet {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn fake_set(instance: &str) -> FakeSet {
    let script = Arc::new(Mutex::new(Script {
        io_flags: SensorFlags::SIMULATED,
        ..Script::default()
    }));
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let thread = {
        let (script, stop, instance) =
            (Arc::clone(&script), Arc::clone(&stop), instance.to_owned());
        std::thread::spawn(move || {
            let rt = Bus::open(&instance, Role::RtLoop).unwrap();
            let io = Bus::open(&instance, Role::Io).unwrap();
            let server = rt.mode_server().unwrap();
            let rt_status = rt.rt_status_publisher().unwrap();
            let io_status = io.io_status_publisher().unwrap();
            ready_tx.send(()).unwrap();
            let start = Instant::now();
            let seq = || 1 + (start.elapsed().as_micros() / 50) as u64;
            let pid = std::process::id();
            let (mut status_seq, mut last_beat) = (0u64, Instant::now() - Duration::from_secs(1));
            while !stop.load(Ordering::Relaxed) {
                while let Some(active) = server.receive().unwrap() {
                    let r = *active.payload();
                    let mut s = script.lock().unwrap();
                    s.seen.push(r);
                    let current = Mode::try_from(s.mode).unwrap();
                    let response = if let Some((code, msg)) = s.refuse.take() {
                        s.rejected += 1;
                        ModeResponse::rejected(r.request_id, code, current, &msg)
                    } else {
                        let mut mode = r.requested_mode().unwrap().unwrap_or(current);
                        if let Some(p) = r.requested_peak_filters() {
                            mode = if p { Mode::TrackPeaks } else { Mode::Track };
                        }
                        s.mode = mode.into();
                        s.accepted += 1;
                        ModeResponse::accepted(r.request_id, seq(), mode)
                    };
                    drop(s);
                    active.send_copy(response).unwrap();
                }
                if last_beat.elapsed() >= Duration::from_millis(100) {
                    last_beat = Instant::now();
                    status_seq += 1;
                    let s = script.lock().unwrap();
                    let now = bus::monotonic_ns();
                    rt_status
                        .publish(RtLoopStatus {
                            status_seq,
                            published_ns: now,
                            last_seq: seq(),
                            mode: s.mode,
                            pid,
                            mode_requests_accepted: s.accepted,
                            mode_requests_rejected: s.rejected,
                            ..RtLoopStatus::default()
                        })
                        .unwrap();
                    if !s.io_silent {
                        io_status
                            .publish(IoStatus {
                                status_seq,
                                published_ns: now,
                                last_seq: seq(),
                                flags: s.io_flags,
                                pid,
                                ..IoStatus::default()
                            })
                            .unwrap();
                    }
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    ready_rx.recv_timeout(Duration::from_secs(20)).unwrap();
    FakeSet {
        script,
        stop,
        thread: Some(thread),
    }
}

fn connected(instance: &str) -> Supervisor {
    let mut sup = Supervisor::connect(instance).unwrap();
    sup.wait_for(
        |s| s.rt_loop.state == ProcessState::Running && s.io_process.state == ProcessState::Running,
        Duration::from_secs(10),
    )
    .unwrap_or_else(|s| panic!("the fake set never showed up: {}", s.report()));
    sup
}

#[test]
fn tracking_waits_for_a_settled_loop_with_the_sensor_in_range() {
    let instance = unique_instance("tr");
    let fake = fake_set(&instance);
    let mut sup = connected(&instance);

    let e = sup.request(Mode::Track).unwrap_err();
    assert_eq!(e.code, RefusalCode::NotAllowed, "{e}");
    let ack = sup.request(Mode::Analyze).unwrap();
    assert_eq!(ack.mode, Mode::Analyze);
    assert!(ack.effective_seq > 0);
    let e = sup.request(Mode::Track).unwrap_err();
    assert_eq!(e.code, RefusalCode::NotSettled, "{e}");
    let e = sup.request(Request::peak_filters(true)).unwrap_err();
    assert_eq!(e.code, RefusalCode::NotAllowed, "{e}");
    assert_eq!(
        fake.script.lock().unwrap().seen.len(),
        1,
        "refused requests were sent"
    );

    // settled after 1 s in analyze (the epoch starts at the acknowledgement)
    let t0 = Instant::now();
    let st = sup
        .wait_for(|s| s.settled(), Duration::from_secs(3))
        .unwrap_or_else(|s| panic!("never settled: {}", s.report()));
    assert!(
        t0.elapsed() >= Duration::from_millis(850),
        "{:?}",
        t0.elapsed()
    );
    assert!(st.in_mode_for().unwrap() >= supervisor::SETTLE_TIME);

    // but not with the sensor out of range
    fake.script.lock().unwrap().io_flags |= SensorFlags::OUT_OF_RANGE;
    let st = sup
        .wait_for(|s| !s.settled(), Duration::from_secs(2))
        .unwrap();
    assert!(st.io.unwrap().flags.intersects(SensorFlags::OUT_OF_RANGE));
    let e = sup.request(Mode::Track).unwrap_err();
    assert_eq!(e.code, RefusalCode::SensorNotInRange, "{e}");
    assert!(e.message.contains("OUT_OF_RANGE"), "{e}");

    fake.script.lock().unwrap().io_flags &= !SensorFlags::OUT_OF_RANGE;
    sup.wait_for(|s| s.settled(), Duration::from_secs(2))
        .unwrap();
    let ack = sup.request(Mode::Track).unwrap();
    assert_eq!(ack.mode, Mode::Track);
    let ack = sup.request(Request::peak_filters(true)).unwrap();
    assert_eq!(ack.mode, Mode::TrackPeaks);
    let st = sup
        .wait_for(
            |s| s.mode() == Some(Mode::TrackPeaks),
            Duration::from_secs(2),
        )
        .unwrap();
    assert_eq!(st.to_json()["mode"], "track-peaks");
    let ack = sup.request(Request::peak_filters(false)).unwrap();
    assert_eq!(ack.mode, Mode::Track);
    assert!(sup.request(Mode::Off).is_ok());
}

#[test]
fn another_clients_change_restarts_the_mode_epoch() {
    let instance = unique_instance("ep");
    let _fake = fake_set(&instance);
    let mut other = connected(&instance);
    other.request(Mode::Analyze).unwrap();

    // this supervisor has not seen the start of analyze: it counts from the first heartbeat
    // that shows it
    let mut sup = connected(&instance);
    sup.wait_for(|s| s.mode() == Some(Mode::Analyze), Duration::from_secs(2))
        .unwrap();
    // another client re-applies analyze: the accepted counter in the next heartbeat rises
    // without a request of ours, so the epoch starts again
    other.request(Mode::Analyze).unwrap();
    let st = sup
        .wait_for(
            |s| s.rt.is_some_and(|r| r.mode_requests_accepted == 2),
            Duration::from_secs(2),
        )
        .unwrap();
    let epoch = st.mode_epoch.unwrap();
    assert_eq!(epoch.mode, Mode::Analyze);
    assert_eq!(
        epoch.since_status_seq,
        st.rt.unwrap().status_seq,
        "{epoch:?}"
    );
    assert_eq!(
        sup.request(Mode::Track).unwrap_err().code,
        RefusalCode::NotSettled
    );
    // request_when_settled keeps watching until the guard allows it
    let t0 = Instant::now();
    let ack = sup
        .request_when_settled(Mode::Track, Duration::from_secs(3))
        .unwrap();
    assert_eq!(ack.mode, Mode::Track);
    assert!(
        t0.elapsed() >= Duration::from_millis(700),
        "{:?}",
        t0.elapsed()
    );
    // a short timeout gives up with the reason
    sup.request(Mode::Analyze).unwrap();
    let e = sup
        .request_when_settled(Mode::Track, Duration::from_millis(100))
        .unwrap_err();
    assert_eq!(e.code, RefusalCode::NotSettled);
}

#[test]
fn request_when_clear_waits_out_a_moment_of_safe_state_and_refuses_a_lasting_one() {
    let instance = unique_instance("cl");
    let fake = fake_set(&instance);
    let mut sup = connected(&instance);
    sup.request(Mode::Analyze).unwrap();
    sup.wait_for(|s| s.settled(), Duration::from_secs(3))
        .unwrap_or_else(|s| panic!("never settled: {}", s.report()));

    // a heartbeat taken during a stall shows SAFE_STATE: the plain request is refused ...
    fake.script.lock().unwrap().io_flags |= SensorFlags::SAFE_STATE;
    sup.wait_for(|s| !s.settled(), Duration::from_secs(2))
        .unwrap();
    let e = sup.request(Mode::Track).unwrap_err();
    assert_eq!(e.code, RefusalCode::SensorNotInRange, "{e}");
    // ... and so is one that lasts past the timeout, with the guard's reason, nothing sent
    let sent = fake.script.lock().unwrap().seen.len();
    let e = sup
        .request_when_clear(Mode::Track, Duration::from_millis(300))
        .unwrap_err();
    assert_eq!(e.code, RefusalCode::SensorNotInRange, "{e}");
    assert!(e.message.contains("SAFE_STATE"), "{e}");
    assert_eq!(
        fake.script.lock().unwrap().seen.len(),
        sent,
        "a refused request was sent"
    );

    // the moment passes 0.5 s later: the request goes once the guard allows it
    let script = Arc::clone(&fake.script);
    let clear = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(500));
        script.lock().unwrap().io_flags &= !SensorFlags::SAFE_STATE;
    });
    let t0 = Instant::now();
    let ack = sup
        .request_when_clear(Mode::Track, Duration::from_secs(5))
        .unwrap_or_else(|e| panic!("refused after the SAFE_STATE went: {e}"));
    assert_eq!(ack.mode, Mode::Track);
    assert!(
        t0.elapsed() >= Duration::from_millis(450),
        "sent before the SAFE_STATE went: {:?}",
        t0.elapsed()
    );
    assert_eq!(fake.script.lock().unwrap().seen.len(), sent + 1);
    clear.join().unwrap();
}

#[test]
fn the_rt_loops_refusal_is_passed_on_verbatim() {
    let instance = unique_instance("rf");
    let fake = fake_set(&instance);
    let mut sup = connected(&instance);
    let text =
        "excitation would saturate the current: up to 7.31 A in identify against the 2 A limit";
    fake.script.lock().unwrap().refuse = Some((ReasonCode::InvalidExcitation, text.to_owned()));
    let request = Request::mode(Mode::Identify).with_excitation(ExcitationSettings::new(
        ExcitationKind::Chirp,
        3.0,
        (10.0, 3000.0),
        3,
    ));
    let e = sup.request(request).unwrap_err();
    assert_eq!(e.code, RefusalCode::RtLoop(ReasonCode::InvalidExcitation));
    assert_eq!(e.message, text);
    assert_eq!(e.code.exit(), app::Exit::Failed);
    assert!(e.to_string().contains(text));
}

#[test]
fn a_servo_switch_goes_after_the_loop_change_and_only_if_that_was_accepted() {
    let instance = unique_instance("sv");
    let fake = fake_set(&instance);
    let mut sup = connected(&instance);

    sup.request(Request::mode(Mode::Analyze).with_robot_servo(true))
        .unwrap();
    {
        let s = fake.script.lock().unwrap();
        assert_eq!(s.seen.len(), 2);
        assert_eq!(s.seen[0].requested_mode(), Ok(Some(Mode::Analyze)));
        assert_eq!(s.seen[0].requested_robot_servo(), None);
        assert_eq!(s.seen[1].requested_mode(), Ok(None));
        assert_eq!(s.seen[1].requested_robot_servo(), Some(true));
    }
    fake.script.lock().unwrap().refuse = Some((ReasonCode::Busy, "busy".into()));
    let e = sup
        .request(Request::mode(Mode::Off).with_robot_servo(false))
        .unwrap_err();
    assert_eq!(e.code, RefusalCode::RtLoop(ReasonCode::Busy));
    assert_eq!(
        fake.script.lock().unwrap().seen.len(),
        3,
        "the servo part was sent after a refusal"
    );
    // servo alone: one request
    sup.request(Request::robot_servo(false)).unwrap();
    assert_eq!(fake.script.lock().unwrap().seen.len(), 4);
}

#[test]
fn no_io_heartbeat_refuses_switching_a_controller_on_but_not_off() {
    let instance = unique_instance("io");
    let fake = fake_set(&instance);
    let mut sup = connected(&instance);
    fake.script.lock().unwrap().io_silent = true;
    let st = sup
        .wait_for(
            |s| s.io_process.state == ProcessState::Stalled,
            Duration::from_secs(3),
        )
        .unwrap_or_else(|s| panic!("{}", s.report()));
    assert!(st.io_process.alive());
    let e = sup.request(Mode::Analyze).unwrap_err();
    assert_eq!(e.code, RefusalCode::IoNotRunning, "{e}");
    assert!(sup.request(Mode::Off).is_ok());
    assert!(sup.request(Request::robot_servo(true)).is_ok());
}
