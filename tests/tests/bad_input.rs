//! Bad input on the binaries that take it (issue 7, item 2): each case gets
//! a clear message naming what is wrong, a documented non-zero exit status
//! (rt-loop, plant-sim, analyzer, supervisor: 2 = bad input, 1 = refused),
//! and changes nothing: a refused start creates nothing on the bus and
//! writes no output; a refused request leaves the running loop's mode and
//! its accepted-request count as they were.
//!
//! The unit tests of `control::config`, the supervisor's transition table
//! and `bus` check the same rules on the libraries; these run the binaries.

use std::path::Path;
use std::time::Duration;

use bus::iceoryx2::prelude::*;
use bus::iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use serde_json::Value;
use testkit::set::{RT_LOOP_STARTED, plant_sim_args, rt_loop_args, wait_until_rt_loop_started};
use testkit::{
    Proc, ProcessSet, clean_up_instance, leftovers, read_log, run, serial, status_json, temp_dir,
    unique_instance, wait_for, workspace,
};

/// The paper's config with `from` replaced by `to` (the text must occur).
fn edited(from: &str, to: &str) -> String {
    let text = std::fs::read_to_string(workspace().join("config/paper.toml")).expect("paper.toml");
    assert!(text.contains(from), "`{from}` not in config/paper.toml");
    text.replacen(from, to, 1)
}

/// One bad config: the file's text, what the message must name, and the
/// exit status of rt-loop (an unstable design is refused with 1, a config
/// that does not parse or validate with 2).
struct BadConfig {
    what: &'static str,
    text: String,
    names: &'static [&'static str],
    rt_loop_exit: i32,
    /// plant-sim simulates the plant and does not build the controller: it
    /// refuses what it parses and validates, not an unstable controller.
    plant_sim_refuses: bool,
}

fn bad_configs() -> Vec<BadConfig> {
    let case = |what, text, names, rt_loop_exit, plant_sim_refuses| BadConfig {
        what,
        text,
        names,
        rt_loop_exit,
        plant_sim_refuses,
    };
    vec![
        case(
            "invalid TOML",
            "[sampling\nfs_hz = 20000.0\n".to_owned(),
            &["TOML parse error", "line 1"],
            2,
            true,
        ),
        case(
            "unknown key",
            edited("kd = 7.7e-3", "kd = 7.7e-3\nkdd = 1.0"),
            &["unknown field `kdd`"],
            2,
            true,
        ),
        case(
            "missing key",
            edited("kt = 1.52e-4", ""),
            &["missing field `kt`"],
            2,
            true,
        ),
        case(
            "NaN value",
            edited("kp = 5.64", "kp = nan"),
            &["tracking.pid.kp", "finite", "NaN"],
            2,
            true,
        ),
        case(
            "infinite value",
            edited("current_limit_a = 5.0", "current_limit_a = inf"),
            &["actuator.current_limit_a", "finite"],
            2,
            true,
        ),
        case(
            "negative frequency",
            edited("crossover_hz = 60.0", "crossover_hz = -60.0"),
            &["identification.crossover_hz", "-60"],
            2,
            true,
        ),
        case(
            "negative sample rate",
            edited("fs_hz = 20000.0", "fs_hz = -20000.0"),
            &["sampling.fs_hz", "-20000"],
            2,
            true,
        ),
        case(
            "zeta out of range (negative)",
            edited("zeta = 0.2 ", "zeta = -0.2 "),
            &["tracking.notches[0].zeta", "damping ratio must be > 0"],
            2,
            true,
        ),
        case(
            "zeta out of range (zero)",
            edited("zeta_p = 0.005", "zeta_p = 0.0"),
            &[
                "tracking.peak_filters[0].zeta_p",
                "damping ratio must be > 0",
            ],
            2,
            true,
        ),
        // issue 13, item 11: the bounds of the safety timeouts and the
        // sample rate, and the modulus-margin floor enforced at start-up
        case(
            "a command timeout that never drives 0 A",
            edited(
                "command_timeout_periods = 4",
                "command_timeout_periods = 4294967295",
            ),
            &["io.command_timeout_periods", "4294967295", "1 ms"],
            2,
            true,
        ),
        case(
            "a sensor timeout that never commands 0 A",
            edited(
                "sensor_timeout_periods = 4 ",
                "sensor_timeout_periods = 4294967295 ",
            ),
            &["rt_loop.sensor_timeout_periods", "4294967295", "1 ms"],
            2,
            true,
        ),
        case(
            "a sensor-loss trip time of u32::MAX periods",
            edited(
                "sensor_loss_trip_periods = 2000",
                "sensor_loss_trip_periods = 4294967295",
            ),
            &["rt_loop.sensor_loss_trip_periods", "4294967295", "1 s"],
            2,
            true,
        ),
        case(
            "a sample rate whose period rounds to 0 ns",
            edited("fs_hz = 20000.0", "fs_hz = 1e12"),
            &["sampling.fs_hz", "100000 Hz"],
            2,
            true,
        ),
        case(
            "a modulus-margin floor the tracking loops do not reach",
            edited("min_modulus_margin = 0.4", "min_modulus_margin = 0.5"),
            &[
                "design refused",
                "C_m has a modulus margin of 0.471",
                "peak_design.min_modulus_margin = 0.5",
            ],
            1,
            false,
        ),
        case(
            "the printed K_i = 1.38e4 (unstable loop)",
            edited("ki = 1.38e3", "ki = 1.38e4"),
            &["design refused", "C_m", "unstable"],
            1,
            false,
        ),
    ]
}

/// Asserts one refused start: exit status, the message, nothing on the bus
/// of the instance, no output directory.
fn assert_refused(
    who: &str,
    instance: &str,
    out_dir: &Path,
    (code, stderr): (i32, &str),
    exit: i32,
    names: &[&str],
    what: &str,
) {
    assert_eq!(code, exit, "{who}, {what}: exit status\n{stderr}");
    for n in names {
        assert!(
            stderr.contains(n),
            "{who}, {what}: the message does not name `{n}`:\n{stderr}"
        );
    }
    assert!(
        !stderr.contains("panicked"),
        "{who}, {what}: panicked\n{stderr}"
    );
    let left = leftovers(instance);
    assert!(left.is_empty(), "{who}, {what}: left {left:?}");
    assert!(
        !out_dir.exists(),
        "{who}, {what}: wrote {}",
        out_dir.display()
    );
}

#[test]
fn bad_configs_are_refused_by_rt_loop_plant_sim_and_analyzer_design() {
    let dir = temp_dir("cfg");
    for (i, case) in bad_configs().iter().enumerate() {
        let path = dir.join(format!("bad{i}.toml"));
        std::fs::write(&path, &case.text).unwrap();
        let config = path.to_str().unwrap();
        let out = dir.join(format!("out{i}"));
        let out_s = out.to_str().unwrap();
        let instance = unique_instance("cfg");

        let (code, _, err) = run(
            "rt-loop",
            &[
                "--config",
                config,
                "--instance",
                &instance,
                "--sched",
                "other",
                "--no-mlock",
                "--out",
                out_s,
                "--duration",
                "1",
            ],
        );
        println!("rt-loop, {}: exit {code}: {}", case.what, err.trim());
        assert!(err.starts_with("rt-loop: "), "{err}");
        assert_refused(
            "rt-loop",
            &instance,
            &out,
            (code, &err),
            case.rt_loop_exit,
            case.names,
            case.what,
        );

        let (code, _, err) = run(
            "plant-sim",
            &[
                "--config",
                config,
                "--instance",
                &instance,
                "--samples",
                "100",
                "--out",
                out_s,
                "--quiet",
            ],
        );
        if case.plant_sim_refuses {
            assert_refused(
                "plant-sim",
                &instance,
                &out,
                (code, &err),
                2,
                case.names,
                case.what,
            );
        } else {
            // it ran its 100 samples (without a controller: 0 A)
            assert_eq!(code, 0, "plant-sim, {}: {err}", case.what);
            let _ = std::fs::remove_dir_all(&out);
            assert!(clean_up_instance(&instance).is_empty());
        }

        // the design report reads the same file: an unstable design exits 1
        let (code, _, err) = run("analyzer", &["design", "--config", config]);
        let exit = if case.rt_loop_exit == 1 { 1 } else { 2 };
        assert_eq!(code, exit, "analyzer design, {}: {err}", case.what);
        if exit == 2 {
            for n in case.names {
                assert!(err.contains(n), "analyzer design, {}: {err}", case.what);
            }
        }
    }
    // an unreadable file names the path
    let missing = dir.join("no-such.toml");
    let missing = missing.to_str().unwrap();
    for bin in ["rt-loop", "plant-sim"] {
        let (code, _, err) = run(bin, &["--config", missing, "--samples", "1"]);
        let (code, err) = if bin == "rt-loop" {
            let (c, _, e) = run(bin, &["--config", missing]);
            (c, e)
        } else {
            (code, err)
        };
        assert_eq!(code, 2, "{bin}: {err}");
        assert!(err.contains("no-such.toml"), "{bin}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn invalid_instance_names_are_refused_by_every_binary() {
    for name in ["a/b", "", "-lead", &"x".repeat(33), "sp ace", "ünï"] {
        let flag = format!("--instance={name}");
        let cases: [(&str, Vec<&str>); 6] = [
            ("rt-loop", vec![&flag, "--sched", "other", "--no-mlock"]),
            ("plant-sim", vec![&flag, "--samples", "10"]),
            ("supervisor", vec![&flag, "status"]),
            ("supervisor", vec![&flag, "mode", "off"]),
            (
                "analyzer",
                vec!["live", &flag, "--no-tui", "--duration", "1"],
            ),
            (
                "analyzer",
                vec!["query", &flag, "--kind", "rms", "--last", "1"],
            ),
        ];
        for (bin, args) in cases {
            let (code, _, err) = run(bin, &args);
            println!("{bin} --instance {name:?}: exit {code}: {}", err.trim());
            assert_eq!(code, 2, "{bin} {args:?}: {err}");
            assert!(
                err.contains("instance") || err.contains("--instance"),
                "{bin} {args:?}: the message does not say it is the instance name: {err}"
            );
            assert!(!err.contains("panicked"), "{err}");
        }
    }
}

fn contract_attr(version: &str) -> AttributeSpecifier {
    AttributeSpecifier::new()
        .define(
            &AttributeKey::try_from(bus::CONTRACT_ATTRIBUTE_KEY).unwrap(),
            &AttributeValue::try_from(version).unwrap(),
        )
        .unwrap()
}

#[test]
fn a_set_of_another_contract_version_is_refused_by_every_binary() {
    // "A set of binaries of another contract version" is running: its
    // services carry another `nanotrack.contract` attribute.
    let instance = unique_instance("cv");
    let names = bus::Instance::new(&instance).unwrap().services();
    let theirs = (bus::CONTRACT_VERSION + 1).to_string();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let mut services = Vec::new();
    for name in [&names.sensor, &names.command, &names.telemetry] {
        services.push(
            node.service_builder(&ServiceName::new(name).unwrap())
                .publish_subscribe::<[u8; 8]>()
                .create_with_attributes(&contract_attr(&theirs))
                .unwrap(),
        );
    }
    let mode = node
        .service_builder(&ServiceName::new(&names.mode).unwrap())
        .request_response::<u64, u64>()
        .create_with_attributes(&contract_attr(&theirs))
        .unwrap();
    let expected = format!(
        "this binary speaks v{}, the running set speaks v{theirs}",
        bus::CONTRACT_VERSION
    );
    let cases: [(&str, Vec<&str>); 4] = [
        (
            "rt-loop",
            vec!["--instance", &instance, "--sched", "other", "--no-mlock"],
        ),
        (
            "plant-sim",
            vec!["--instance", &instance, "--samples", "10"],
        ),
        ("supervisor", vec!["--instance", &instance, "mode", "off"]),
        (
            "analyzer",
            vec![
                "live",
                "--instance",
                &instance,
                "--no-tui",
                "--duration",
                "2",
            ],
        ),
    ];
    for (bin, args) in cases {
        let (code, _, err) = run(bin, &args);
        println!(
            "{bin}: exit {code}: {}",
            err.trim().lines().last().unwrap_or("")
        );
        assert_eq!(code, 2, "{bin}: {err}");
        assert!(err.contains(&expected), "{bin}: {err}");
        assert!(err.contains("contract version mismatch"), "{bin}: {err}");
    }
    drop((mode, services, node));
    assert!(clean_up_instance(&instance).is_empty());
}

/// rt-loop and plant-sim on one instance (sleep-spin, SCHED_OTHER), and a
/// guard that stops them and checks the instance is clean.
struct RunningSet(ProcessSet);

impl RunningSet {
    fn start(tag: &str) -> Self {
        let mut set = ProcessSet::new(tag);
        set.rt_loop("rt-loop", &[]);
        set.plant_sim("plant-sim", &["--duration", "120"]);
        assert!(
            wait_for(Duration::from_secs(30), || {
                let v = status_json(&set.instance).1;
                v["processes"]["rt_loop"]["alive"] == true
                    && v["processes"]["io"]["alive"] == true
                    && v["io"]["samples_published"].as_u64() > Some(0)
            }),
            "the set did not come up"
        );
        Self(set)
    }

    /// `supervisor ARGS`, which must exit `code` with each of `named` in
    /// its output (printed).
    fn supervisor_exits(&self, args: &[&str], code: i32, named: &[&str]) {
        let (got, out) = self.0.supervisor(args);
        println!("supervisor {args:?}: exit {got}: {out}");
        assert_eq!(got, code, "supervisor {args:?}: {out}");
        for n in named {
            assert!(out.contains(n), "supervisor {args:?}: `{n}` not in\n{out}");
        }
    }

    /// (mode, accepted, rejected) and rt-loop's `status_seq` of the status
    /// now; every field must be there (a missing one is no evidence).
    fn state_and_seq(&self) -> ((Value, u64, u64), u64) {
        let v = status_json(&self.0.instance).1;
        let rt = &v["rt_loop"];
        let field = |name: &str| {
            rt[name]
                .as_u64()
                .unwrap_or_else(|| panic!("no rt_loop.{name} in the status:\n{v:#}"))
        };
        assert!(v["mode"].is_string(), "no mode in the status:\n{v:#}");
        (
            (
                v["mode"].clone(),
                field("mode_requests_accepted"),
                field("mode_requests_rejected"),
            ),
            field("status_seq"),
        )
    }

    /// (mode, accepted, rejected) now.
    fn state(&self) -> (Value, u64, u64) {
        self.state_and_seq().0
    }

    /// (mode, accepted, rejected) from an rt-loop status published after
    /// this call (a newer `status_seq` than the one seen now), so that it
    /// counts every request answered before the call.
    fn fresh_state(&self) -> (Value, u64, u64) {
        let seen = self.state_and_seq().1;
        let end = std::time::Instant::now() + Duration::from_secs(5);
        loop {
            let (state, seq) = self.state_and_seq();
            if seq > seen {
                return state;
            }
            assert!(
                std::time::Instant::now() < end,
                "no rt-loop status after {seen} within 5 s (published at 10 Hz)"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for RunningSet {
    fn drop(&mut self) {
        let left = self.0.stop();
        if !std::thread::panicking() {
            assert!(left.is_empty(), "left: {left:?}");
        }
    }
}

/// The supervisor's `mode identify` with an `excitation` of `amplitude_um`
/// over `band` (`LOW,HIGH` in Hz), then `extra`.
fn identify_request<'a>(
    excitation: &'a str,
    amplitude_um: &'a str,
    band: &'a str,
    extra: &[&'a str],
) -> Vec<&'a str> {
    [
        "mode",
        "identify",
        "--excitation",
        excitation,
        "--amplitude-um",
        amplitude_um,
        "--band",
        band,
    ]
    .into_iter()
    .chain(extra.iter().copied())
    .collect()
}

#[test]
fn refused_requests_change_nothing_on_a_running_set() {
    let _serial = serial();
    let set = RunningSet::start("req");
    let before = set.fresh_state();
    assert_eq!(before.0, "off");
    // illegal transition: off → track (tracking starts only from a settled
    // analyze or identify): refused by the supervisor, nothing sent
    set.supervisor_exits(
        &["mode", "track"],
        1,
        &["refused by the supervisor", "off → track"],
    );
    assert_eq!(
        set.fresh_state(),
        before,
        "a refused request changed the loop"
    );

    set.supervisor_exits(&["mode", "analyze"], 0, &[]);
    let before = set.fresh_state();
    assert_eq!(before.0, "analyze", "{}", read_log(&set.0.dir, "rt-loop"));
    // unknown mode: bad input, nothing sent
    set.supervisor_exits(&["mode", "tracking"], 2, &["tracking", "track-peaks"]);
    // peaks on outside tracking: not in the table either
    set.supervisor_exits(&["peaks", "on"], 1, &["refused by the supervisor"]);
    // nothing of these reached rt-loop
    let after = set.fresh_state();
    assert_eq!(after, before, "a refused request changed the loop");

    // an excitation that would saturate the current: refused by rt-loop (the
    // supervisor passes it on; rt-loop's check is the one that knows the
    // controller's gain over the band), counted as rejected, mode unchanged
    set.supervisor_exits(
        &identify_request("multisine", "1", "10,5000", &[]),
        1,
        &["excitation would saturate the current", "A limit"],
    );
    let after = set.fresh_state();
    assert_eq!(after.0, before.0, "mode changed");
    assert_eq!(after.1, before.1, "accepted count changed");
    assert_eq!(after.2, before.2 + 1, "the refusal is counted once");
    // a band above Nyquist: the same
    set.supervisor_exits(
        &identify_request("chirp", "0.01", "10,12000", &[]),
        1,
        &["excitation band must satisfy"],
    );
    let after = set.fresh_state();
    assert_eq!((after.0.clone(), after.1), (before.0.clone(), before.1));
    assert_eq!(after.2, before.2 + 2);

    // and a valid request still works afterwards
    set.supervisor_exits(&["mode", "off"], 0, &[]);
    assert!(wait_for(Duration::from_secs(5), || set.state().0 == "off"));
}

#[test]
fn bad_command_lines_exit_2_and_name_the_option() {
    let instance = unique_instance("cli");
    let cases: &[(&str, &[&str], &[&str])] = &[
        ("rt-loop", &["--mode", "tracking"], &["--mode", "tracking"]),
        (
            "rt-loop",
            &["--mode", "identify"],
            &["--mode identify needs an excitation"],
        ),
        (
            "rt-loop",
            &["--priority", "0", "--mode", "off"],
            &["--priority", "1..=99"],
        ),
        ("rt-loop", &["--duration=-1"], &["--duration"]),
        ("rt-loop", &["--wait", "nap"], &["nap", "--wait"]),
        ("plant-sim", &["--pace", "fast"], &["fast", "--pace"]),
        ("plant-sim", &["--duration", "nan"], &["--duration"]),
        (
            "plant-sim",
            &["--record", "/tmp/x.npy"],
            &["--record", "--samples or --duration"],
        ),
        ("analyzer", &["live", "--nperseg", "1"], &["--nperseg"]),
        ("analyzer", &["live", "--fs", "-20000"], &["--fs"]),
    ];
    for (bin, args, names) in cases {
        let mut all: Vec<&str> = vec!["--instance", &instance];
        if *bin == "analyzer" {
            all = vec![args[0], "--instance", &instance];
            all.extend_from_slice(&args[1..]);
        } else if *bin == "supervisor" {
            all.extend_from_slice(args);
        } else {
            all.extend_from_slice(args);
            if *bin == "rt-loop" {
                all.extend_from_slice(&["--sched", "other", "--no-mlock"]);
            }
        }
        let (code, _, err) = run(bin, &all);
        println!(
            "{bin} {args:?}: exit {code}: {}",
            err.trim().lines().next().unwrap_or("")
        );
        assert_eq!(code, 2, "{bin} {all:?}: {err}");
        for n in *names {
            assert!(err.contains(n), "{bin} {all:?}: `{n}` not in\n{err}");
        }
        assert!(leftovers(&instance).is_empty(), "{bin} {all:?}");
    }
}

#[test]
fn the_exit_statuses_are_documented_in_the_help() {
    for bin in ["rt-loop", "plant-sim", "supervisor", "analyzer"] {
        let (code, out, _) = run(bin, &["--help"]);
        assert_eq!(code, 0);
        assert!(out.contains("EXIT STATUS"), "{bin} --help:\n{out}");
        for status in ["  0  ", "  1  ", "  2  "] {
            assert!(out.contains(status), "{bin} --help: no `{status}`\n{out}");
        }
    }
}

/// Sends `request` straight to rt-loop's mode service (no supervisor in
/// between) and waits up to 5 s for the answer; `None`: no answer.
fn send_raw(instance: &str, request: bus::ModeRequest) -> Option<bus::ModeResponse> {
    let bus = bus::Bus::open(instance, bus::Role::Tool).expect("open as a tool");
    let client = bus.mode_client().expect("mode client");
    let pending = client.send_copy(request).expect("send the request");
    let end = std::time::Instant::now() + Duration::from_secs(5);
    while std::time::Instant::now() < end {
        if let Ok(Some(r)) = pending.receive()
            && r.payload().request_id == request.request_id
        {
            return Some(*r.payload());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

/// Issue 13, item 3: a count in a request reached `Vec::with_capacity`
/// unchecked, so one request with `lines = u32::MAX` (32 GiB) aborted
/// rt-loop. Every count is bounded (`bus::request_limits`) by the
/// supervisor before it sends and by rt-loop before it builds anything; the
/// refusal names the field, the value and the bound and changes nothing.
#[test]
fn a_request_with_an_unbounded_count_is_refused_and_changes_nothing() {
    let _serial = serial();
    let set = RunningSet::start("lines");
    set.supervisor_exits(&["mode", "analyze"], 0, &[]);
    let before = set.fresh_state();
    assert_eq!(before.0, "analyze");
    let bound = format!(
        "excitation.lines = 4294967295 is above the bound {}",
        bus::request_limits::MAX_EXCITATION_LINES
    );

    // the supervisor refuses it as bad input and sends nothing
    set.supervisor_exits(
        &identify_request("multisine", "0.001", "200,5000", &["--lines", "4294967295"]),
        2,
        &[&bound],
    );
    // (the counts, not the mode: a loaded machine can stall this untuned
    // set into a sensor-loss trip, which is not what is under test)
    let after = set.fresh_state();
    assert_eq!(
        (after.1, after.2),
        (before.1, before.2),
        "the supervisor sent it"
    );
    assert_ne!(after.0, "identify");

    // sent to rt-loop directly: refused by rt-loop, which stays up
    let mut excitation =
        bus::ExcitationSettings::new(bus::ExcitationKind::Multisine, 0.001, (200.0, 5000.0), 1);
    excitation.lines = u32::MAX;
    let request = bus::ModeRequest::new(77)
        .with_mode(bus::Mode::Identify)
        .with_excitation(excitation);
    let answer = send_raw(&set.0.instance, request);
    let log = read_log(&set.0.dir, "rt-loop");
    let answer = answer.unwrap_or_else(|| panic!("rt-loop did not answer\n{log}"));
    println!(
        "rt-loop, lines = u32::MAX: {:?}: {}",
        answer.reason(),
        answer.message()
    );
    assert!(!answer.is_accepted());
    assert_eq!(answer.reason(), Ok(bus::ReasonCode::InvalidExcitation));
    assert!(answer.message().contains(&bound), "{}", answer.message());
    let after = set.fresh_state();
    assert_eq!(after.1, before.1, "it was accepted");
    assert_ne!(after.0, "identify", "it changed the loop");
    assert_eq!(after.2, before.2 + 1, "the refusal is counted once");
    assert!(
        !log.contains("panicked") && !log.contains("memory allocation"),
        "{log}"
    );

    // a bounded line count still works
    excitation.lines = 24;
    excitation.amplitude_um = 0.0005;
    let answer = send_raw(
        &set.0.instance,
        bus::ModeRequest::new(78)
            .with_mode(bus::Mode::Identify)
            .with_excitation(excitation),
    )
    .expect("an answer");
    assert!(answer.is_accepted(), "{}", answer.message());
}

/// Issue 13, item 11: rt-loop and an I/O process whose sample rate or
/// current limit differ must not close the loop together. The I/O process
/// publishes both in every heartbeat (`IoStatus.period_ns`,
/// `current_limit_a`); rt-loop refuses one that differs from its own
/// settings: at start-up (the heartbeat is already there) and when one
/// appears later, exit 1 with both values named. The I/O process, left
/// without commands, holds 0 A.
#[test]
fn rt_loop_refuses_an_io_process_of_another_rate_or_current_limit() {
    let _serial = serial();
    let dir = temp_dir("iocfg");
    for (what, from, to, named) in [
        (
            "another sample rate, I/O process first",
            "fs_hz = 20000.0",
            "fs_hz = 16000.0",
            [
                "runs at 16000 Hz (period 62500 ns)",
                "this rt-loop at 20000 Hz",
            ],
        ),
        (
            "another current limit, rt-loop first",
            "current_limit_a = 5.0",
            "current_limit_a = 3.0",
            ["with a current limit of 3 A", "(period 50000 ns) with 5 A"],
        ),
    ] {
        let instance = unique_instance("iocfg");
        let config = dir.join("io.toml");
        std::fs::write(&config, edited(from, to)).unwrap();
        let io_args = plant_sim_args(
            &instance,
            &["--config", config.to_str().unwrap(), "--duration", "60"],
        );
        let rt_args = rt_loop_args(&instance, &[]);
        let io_first = what.ends_with("I/O process first");
        let mut io = None;
        if io_first {
            io = Some(Proc::spawn("plant-sim", &io_args, &dir));
            assert!(
                wait_for(Duration::from_secs(20), || {
                    status_json(&instance).1["io"]["samples_published"].as_u64() > Some(0)
                }),
                "plant-sim did not come up\n{}",
                read_log(&dir, "plant-sim")
            );
        }
        let mut rt = Proc::spawn("rt-loop", &rt_args, &dir);
        if !io_first {
            wait_until_rt_loop_started(&rt);
            io = Some(Proc::spawn("plant-sim", &io_args, &dir));
        }
        let log = rt.assert_exits(Duration::from_secs(10), 1, what);
        for n in named {
            assert!(log.contains(n), "{what}: `{n}` not in\n{log}");
        }
        assert!(log.contains("refusing to close the loop"), "{log}");
        if io_first {
            // refused before the RT thread answered a sample
            assert!(!log.contains(RT_LOOP_STARTED), "{log}");
        }
        let mut io = io.unwrap();
        assert!(
            wait_for(Duration::from_secs(5), || {
                status_json(&instance).1["io"]["actuator_current_a"].as_f64() == Some(0.0)
            }),
            "{what}: the I/O process is not at 0 A"
        );
        io.terminate(Duration::from_secs(5));
        assert!(clean_up_instance(&instance).is_empty());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
