//! Issue 13, item 4: a panic on rt-loop's RT thread left a zombie: the
//! control thread waited for `finished`, which a panic never set, so the
//! process went on publishing heartbeats with a stale mode and ignored
//! SIGTERM. Now a panic on any thread of rt-loop stops the process (exit 1)
//! with a message naming the thread, the timing logs written so far are
//! flushed and parseable, and the I/O process, left without commands,
//! drives 0 A after its command timeout.
//!
//! The panic is provoked by the hidden test hook `NANOTRACK_TEST_PANIC`
//! (read once at start-up): `rt` panics on the RT thread when it takes a
//! mode request, `control` on the control thread when it serves one.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use testkit::set::plant_sim_args;
use testkit::{
    Proc, Scratch, bin, clean_up_instance, read_log, run, serial, status_json, wait_for, workspace,
};

fn rt_loop_with_hook(hook: &str, instance: &str, out: &Path, dir: &Path) -> Proc {
    let mut command = Command::new(bin("rt-loop"));
    command
        .args([
            "--instance",
            instance,
            "--sched",
            "other",
            "--wait",
            "sleep-spin",
            "--no-mlock",
            "--out",
            out.to_str().unwrap(),
        ])
        .current_dir(workspace())
        .env("NANOTRACK_TEST_PANIC", hook);
    Proc::spawn_command("rt-loop", command, dir)
}

fn provoke(hook: &str) {
    let _serial = serial();
    let scratch = Scratch::new(&format!("panic{hook}"));
    let (instance, dir) = (&scratch.instance, &scratch.dir);
    let out = dir.join("out");
    let mut rt = rt_loop_with_hook(hook, instance, &out, dir);
    let mut io = Proc::spawn(
        "plant-sim",
        &plant_sim_args(instance, &["--duration", "120"]),
        dir,
    );
    assert!(
        wait_for(Duration::from_secs(30), || {
            let v = status_json(instance).1;
            v["rt_loop"]["last_seq"].as_u64() > Some(20_000)
        }),
        "the set did not come up\n{}",
        read_log(dir, "rt-loop")
    );
    // rt-loop has handed at least one timing interval (1 s) to its logs
    std::thread::sleep(Duration::from_millis(1500));

    let (code, _, err) = run("supervisor", &["--instance", instance, "mode", "analyze"]);
    println!("supervisor mode analyze: exit {code}: {}", err.trim());
    assert_ne!(code, 0, "the request was accepted: {err}");

    let started = Instant::now();
    let status = rt.wait_timeout(Duration::from_secs(10));
    let log = read_log(dir, "rt-loop");
    let Some(status) = status else {
        panic!("rt-loop still runs 10 s after the panic (a zombie)\n{log}");
    };
    println!(
        "rt-loop exited {status} {:.2} s after the request:\n{log}",
        started.elapsed().as_secs_f64()
    );
    assert_eq!(status.code(), Some(1), "{log}");
    let thread = if hook == "rt" { "rt-loop-rt" } else { "main" };
    assert!(
        log.contains(&format!(
            "rt-loop: internal error: thread '{thread}' panicked"
        )) && log.contains(&format!("NANOTRACK_TEST_PANIC={hook}")),
        "{log}"
    );

    // the I/O process, without commands, drives 0 A and says so
    assert!(
        wait_for(Duration::from_secs(5), || {
            let v = status_json(instance).1;
            v["io"]["actuator_current_a"].as_f64() == Some(0.0)
                && v["io"]["flags"]
                    .as_u64()
                    .is_some_and(|f| f & u64::from(bus::SensorFlags::SAFE_STATE.bits()) != 0)
        }),
        "plant-sim did not drive 0 A: {:#}",
        status_json(instance).1
    );
    assert!(
        io.running(),
        "plant-sim stopped\n{}",
        read_log(dir, "plant-sim")
    );

    // what rt-loop measured until then is complete and parseable
    for name in ["period", "transport", "compute", "sample_to_command"] {
        let path = out.join(format!("rt-loop-{name}.hlog"));
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e}\n{log}", path.display()));
        assert!(text.ends_with('\n'), "{}: cut short", path.display());
        let h = realtime::timing::read_hlog(&path, None)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        println!("{name}: {} values", h.len());
        assert!(!h.is_empty(), "{}: no interval written", path.display());
    }
    if hook == "rt" {
        assert!(out.join("rt-loop-timing.txt").is_file(), "no timing table");
    }

    io.terminate(Duration::from_secs(5));
    assert!(clean_up_instance(instance).is_empty());
}

#[test]
fn a_panic_on_the_rt_thread_stops_rt_loop_and_keeps_its_timing_logs() {
    provoke("rt");
}

#[test]
fn a_panic_on_the_control_thread_stops_rt_loop_and_keeps_its_timing_logs() {
    provoke("control");
}
