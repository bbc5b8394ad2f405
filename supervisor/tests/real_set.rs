//! Against the real process set (rt-loop and plant-sim, real time, SCHED_OTHER, each test on
//! its own instance, one set at a time): `status --json`, the mode round trip, and the
//! detection of a dead process by `Supervisor::status` and by `watch`.

mod common;

use std::time::{Duration, Instant};

use bus::{Mode, ReasonCode};
use common::{RealSet, Watcher, run_supervisor};
use supervisor::{ProcessState, RefusalCode, Request};
use testkit::serial;

#[test]
fn status_json_against_a_running_set() {
    let _serial = serial();
    let set = RealSet::start("js");
    let (code, out, err) = run_supervisor(&["--instance", &set.instance, "status", "--json"]);
    assert_eq!(code, 0, "stdout:\n{out}\nstderr:\n{err}\n{}", set.logs());
    let v: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("not one JSON object ({e}):\n{out}"));
    println!("{}", serde_json::to_string_pretty(&v).unwrap());

    assert_eq!(v["instance"], set.instance.as_str());
    assert_eq!(v["mode"], "off");
    assert!(v["actuator_current_a"].is_number(), "{v}");
    assert!(v["deadline_misses"].is_u64(), "{v}");
    assert!(v["telemetry_drops"].is_u64(), "{v}");
    let p = &v["processes"];
    assert_eq!(p["rt_loop"]["alive"], true);
    assert_eq!(p["rt_loop"]["pid"], set.rt.pid());
    assert_eq!(p["rt_loop"]["state"], "running");
    assert_eq!(p["io"]["alive"], true);
    assert_eq!(p["io"]["pid"], set.io.pid());
    assert_eq!(p["io"]["state"], "running");
    assert_eq!(p["analyzer"]["alive"], false);
    assert_eq!(p["analyzer"]["pid"], serde_json::Value::Null);
    for who in ["rt_loop", "io"] {
        let age = p[who]["heartbeat_age_ms"].as_f64().unwrap();
        assert!((0.0..=500.0).contains(&age), "{who} heartbeat {age} ms old");
    }
    // the heartbeats in detail
    assert_eq!(v["rt_loop"]["pid"], set.rt.pid());
    assert!(v["rt_loop"]["cycles"].as_u64().unwrap() > 0, "{v}");
    assert!(v["rt_loop"]["timing"]["round_trip"]["p99_ns"].is_u64());
    assert_eq!(v["io"]["pid"], set.io.pid());
    assert!(v["io"]["samples_published"].as_u64().unwrap() > 0);
    assert!(
        v["io"]["flag_names"]
            .as_array()
            .unwrap()
            .contains(&"SIMULATED".into())
    );

    // and the human-readable form
    let (code, out, _) = run_supervisor(&["--instance", &set.instance, "status"]);
    assert_eq!(code, 0);
    assert!(out.contains("rt-loop      running pid"), "{out}");
    assert!(out.contains("io           running pid"), "{out}");
}

#[test]
fn mode_round_trip() {
    let _serial = serial();
    let set = RealSet::start("mr");
    let mut sup = set.supervisor();
    let before = sup
        .wait_for(|s| s.rt.is_some() && s.io.is_some(), Duration::from_secs(5))
        .unwrap();
    assert_eq!(before.mode(), Some(Mode::Off));
    let counts = |s: &supervisor::SystemStatus| {
        let r = s.rt.unwrap();
        (r.mode_requests_accepted, r.mode_requests_rejected)
    };

    // track from off: refused by the supervisor, with a reason, nothing sent
    let e = sup.request(Mode::Track).unwrap_err();
    println!("track from off: {e}");
    assert_eq!(e.code, RefusalCode::NotAllowed);
    assert!(e.code.by_supervisor());
    assert!(e.message.contains("off → track"), "{e}");
    assert!(e.message.contains("settled"), "{e}");
    // identify without an excitation: refused the same way
    let e = sup.request(Mode::Identify).unwrap_err();
    assert_eq!(e.code, RefusalCode::ExcitationRequired, "{e}");
    let later = sup
        .wait_for(
            |s| s.rt.unwrap().status_seq > before.rt.unwrap().status_seq,
            Duration::from_secs(2),
        )
        .unwrap();
    assert_eq!(
        counts(&later),
        counts(&before),
        "a refused request reached rt-loop"
    );

    // analyze: acknowledged with the sample it took effect at
    let ack = sup
        .request(Mode::Analyze)
        .unwrap_or_else(|e| panic!("{e}\n{}", set.logs()));
    println!("analyze: {ack:?}");
    assert_eq!(ack.mode, Mode::Analyze);
    assert!(ack.effective_seq > 0 && ack.effective_seq != bus::ModeResponse::NOT_APPLIED);

    // peaks on from analyze: refused by the supervisor (peak filters belong to tracking).
    // On a loaded machine the loop may already have tripped back to off (sensor timeout);
    // either way the supervisor refuses it before sending.
    let e = sup.request(Request::peak_filters(true)).unwrap_err();
    println!("peaks on: {e}");
    assert_eq!(e.code, RefusalCode::NotAllowed);
    assert!(e.message.contains("→ peaks on"), "{e}");

    // the rt-loop's own refusal comes back verbatim (band above Nyquist), nothing changes
    let (code, out, err) = run_supervisor(&[
        "--instance",
        &set.instance,
        "mode",
        "identify",
        "--excitation",
        "chirp",
        "--amplitude-um",
        "0.01",
        "--band",
        "10,12000",
    ]);
    println!("identify, band to 12 kHz: exit {code}: {out}{err}");
    assert_eq!(code, 1, "{out}{err}");
    assert!(
        err.contains("refused by rt-loop (InvalidExcitation): excitation band must satisfy"),
        "{err}"
    );
    let direct = sup
        .request(
            Request::mode(Mode::Identify).with_excitation(bus::ExcitationSettings::new(
                bus::ExcitationKind::Chirp,
                0.01,
                (10.0, 12_000.0),
                1,
            )),
        )
        .unwrap_err();
    assert_eq!(
        direct.code,
        RefusalCode::RtLoop(ReasonCode::InvalidExcitation)
    );
    assert!(
        direct.message.starts_with("excitation band must satisfy"),
        "{direct}"
    );

    // the CLI: ack on stdout, exit 0; refusals exit 1 with the reason
    let (code, out, err) = run_supervisor(&["--instance", &set.instance, "mode", "analyze"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("mode analyze from sample"), "{out}");
    let (code, _, err) = run_supervisor(&["--instance", &set.instance, "peaks", "on"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("refused by the supervisor (not-allowed)"),
        "{err}"
    );
    let (code, out, err) = run_supervisor(&["--instance", &set.instance, "servo", "on"]);
    assert_eq!(code, 0, "{out}{err}");
    let (code, out, err) = run_supervisor(&["--instance", &set.instance, "mode", "off"]);
    assert_eq!(code, 0, "{out}{err}");
    let after_off = bus::monotonic_ns();
    let st = sup
        .wait_for(
            |s| {
                s.mode() == Some(Mode::Off)
                    && s.rt.is_some_and(|r| {
                        r.published_ns > after_off
                            && r.flags.intersects(bus::CommandFlags::SERVO_ON)
                    })
            },
            Duration::from_secs(2),
        )
        .unwrap_or_else(|s| panic!("off with the servo on never showed: {}", s.report()));
    let rt = st.rt.unwrap();
    assert!(rt.mode_requests_accepted >= 4, "{}", st.report());
    assert_eq!(
        rt.mode_requests_rejected, 2,
        "rejected: the two identify requests with the band above Nyquist"
    );
}

#[test]
fn a_killed_plant_sim_is_reported_dead_by_status() {
    let _serial = serial();
    let mut set = RealSet::start("dd");
    let mut sup = set.supervisor();
    sup.wait_for(
        |s| s.io_process.state == ProcessState::Running && s.rt_loop.state == ProcessState::Running,
        Duration::from_secs(5),
    )
    .unwrap_or_else(|s| panic!("{}", s.report()));
    let pid = set.io.pid();

    let t0 = Instant::now();
    set.io.kill();
    let st = sup
        .wait_for(|s| !s.io_process.alive(), Duration::from_secs(5))
        .unwrap_or_else(|s| panic!("still alive after 5 s: {}", s.report()));
    let latency = t0.elapsed();
    println!(
        "plant-sim SIGKILLed: reported {} by Supervisor::status after {:.1} ms",
        st.io_process.state.name(),
        latency.as_secs_f64() * 1e3
    );
    set.io.reap();
    assert_eq!(st.io_process.state, ProcessState::Dead, "{}", st.report());
    assert_eq!(st.io_process.pid(), Some(pid as i32));
    assert!(st.rt_loop.alive());
    assert!(
        latency <= Duration::from_millis(250),
        "death detected after {latency:?} (requirement 100 ms, 250 ms allowed for CI noise)"
    );
    // a fresh supervisor (which cleans up dead nodes on connect) still names it
    let (code, out, _) = run_supervisor(&["--instance", &set.instance, "status", "--json"]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["processes"]["io"]["state"], "dead", "{v}");
    assert_eq!(v["processes"]["io"]["pid"], pid);
    assert_eq!(v["processes"]["io"]["alive"], false);
    assert_eq!(code, 0, "rt-loop still runs");
}

#[test]
fn watch_reports_a_dead_plant_sim_and_commands_off() {
    let _serial = serial();
    let mut set = RealSet::start("wp");
    let mut watch = Watcher::spawn(&["--instance", &set.instance, "watch", "--interval-ms", "200"]);
    watch.expect(
        &["mode off", "rt-loop running", "io running"],
        Duration::from_secs(10),
    );
    let pid = set.io.pid().to_string();

    let t0 = Instant::now();
    set.io.kill();
    let seen = watch.expect(&["io (pid", &pid, "DIED"], Duration::from_secs(5));
    let latency = seen.saturating_duration_since(t0);
    println!(
        "plant-sim SIGKILLed: watch printed its death after {:.1} ms",
        latency.as_secs_f64() * 1e3
    );
    set.io.reap();
    watch.expect(&["commanding off to rt-loop"], Duration::from_secs(2));
    watch.expect(&["rt-loop acknowledged off"], Duration::from_secs(5));
    watch.expect(&["io dead pid", &pid], Duration::from_secs(2));
    assert_eq!(watch.interrupt(), Some(0), "watch exit status on Ctrl-C");
    println!("{}", watch.seen.join("\n"));
    assert!(latency <= Duration::from_millis(250), "{latency:?}");
}

#[test]
fn watch_reports_a_dead_rt_loop_and_the_io_safe_state() {
    let _serial = serial();
    let mut set = RealSet::start("wr");
    let mut watch = Watcher::spawn(&["--instance", &set.instance, "watch", "--interval-ms", "200"]);
    watch.expect(&["rt-loop running", "io running"], Duration::from_secs(10));
    let pid = set.rt.pid().to_string();

    let t0 = Instant::now();
    set.rt.kill();
    let seen = watch.expect(&["rt-loop (pid", &pid, "DIED"], Duration::from_secs(5));
    let latency = seen.saturating_duration_since(t0);
    println!(
        "rt-loop SIGKILLed: watch printed its death after {:.1} ms",
        latency.as_secs_f64() * 1e3
    );
    set.rt.reap();
    watch.expect(&["I/O process forces 0 A"], Duration::from_secs(2));
    watch.expect(
        &["confirmed: the I/O process reports SAFE_STATE, applied current +0.0000 A"],
        Duration::from_secs(3),
    );
    // with the rt-loop gone a mode request is not sent: exit 5
    let (code, _, err) = run_supervisor(&["--instance", &set.instance, "mode", "analyze"]);
    assert_eq!(code, 5, "{err}");
    assert!(
        err.contains("rt-loop") && err.contains("not running"),
        "{err}"
    );
    assert_eq!(watch.interrupt(), Some(0));
    println!("{}", watch.seen.join("\n"));
    assert!(latency <= Duration::from_millis(250), "{latency:?}");
}
