//! The I/O contract's conformance suite against the three I/O processes of
//! the workspace (plant-sim, io-replay fed by a plant-sim recording, the
//! driver template's loopback device), and against a driver that breaks the
//! contract (its command timeout is ten times too long), which must fail.

use std::process::{Command, Output};
use std::sync::Mutex;
use std::time::Duration;

use testkit::{Proc, bin, read_log, temp_dir, unique_instance, workspace};

/// Each suite run busy-polls a core and so does its driver: one at a time.
static TURN: Mutex<()> = Mutex::new(());

const CHECKS: [&str; 9] = [
    "sample clock",
    "host clock",
    "heartbeat",
    "sequence numbers",
    "command echo",
    "timeout -> 0 A",
    "out-of-range flag",
    "clean shutdown",
    "contract version",
];

fn suite(driver: &str, extra: &[&str]) -> (Output, String) {
    let out = Command::new(bin("io-conformance"))
        .arg("--driver")
        .arg(driver)
        .args(extra)
        .current_dir(workspace())
        .output()
        .expect("running io-conformance");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    (out, text)
}

fn assert_all_pass(driver: &str) {
    let (out, text) = suite(driver, &[]);
    assert!(out.status.success(), "{driver}: {:?}\n{text}", out.status);
    for check in CHECKS {
        assert!(
            text.lines()
                .any(|l| l.starts_with("PASS") && l[4..].trim_start().starts_with(check)),
            "{driver}: no PASS line for {check}\n{text}"
        );
    }
    assert!(!text.contains("FAIL"), "{text}");
    assert!(text.contains("RESULT: 9 of 9 checks passed"), "{text}");
}

#[test]
fn plant_sim_passes() {
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    assert_all_pass(bin("plant-sim").to_str().unwrap());
}

#[test]
fn driver_template_passes() {
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    assert_all_pass(bin("io-driver-template").to_str().unwrap());
}

/// io-replay, fed by plant-sim's recorded disturbance (its disturbance_um column).
#[test]
fn io_replay_of_a_plant_sim_recording_passes() {
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("ior");
    let trace = dir.join("disturbance.npy");
    let mut rec = Proc::spawn(
        "plant-sim",
        &[
            "--instance",
            &unique_instance("ior"),
            "--samples",
            "20000",
            "--wait",
            "sleep-spin",
            "--record",
            trace.to_str().unwrap(),
            "--quiet",
        ],
        &dir,
    );
    let status = rec
        .wait_timeout(Duration::from_secs(30))
        .expect("recording ends");
    assert!(status.success(), "{}", read_log(&dir, "plant-sim"));
    let t = recfile::read(&trace).unwrap();
    assert_eq!((t.rows(), t.schema()), (20_000, Some(&recfile::IO_RECORD)));
    let (measured, disturbance) = (
        t.require("measured_um").unwrap(),
        t.require("disturbance_um").unwrap(),
    );
    // With no controller the plant is at rest at 0 A: the reading is the
    // recorded disturbance at the sensor, quantised (2 nm).
    for r in 100..t.rows() {
        let (measured, disturbance) = (measured[r], disturbance[r]);
        assert!((measured - disturbance).abs() <= 0.001 + 1e-9, "row {r}");
    }
    let driver = format!("{} --trace {}", bin("io-replay").display(), trace.display());
    assert_all_pass(&driver);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A driver whose command timeout is 16 periods (800 µs, within the 1 ms a
/// config may set), checked against the contract's 4: the timeout check
/// fails, and so does the suite (exit 1).
#[test]
fn a_driver_with_a_long_command_timeout_fails() {
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let dir = temp_dir("iof");
    let config = dir.join("slow-timeout.toml");
    let text = std::fs::read_to_string(workspace().join("config/paper.toml")).unwrap();
    assert!(text.contains("command_timeout_periods = 4"));
    std::fs::write(
        &config,
        text.replace(
            "command_timeout_periods = 4",
            "command_timeout_periods = 16",
        ),
    )
    .unwrap();
    let driver = format!(
        "{} --config {}",
        bin("io-driver-template").display(),
        config.display()
    );
    let (out, text) = suite(&driver, &[]);
    assert_eq!(out.status.code(), Some(1), "{text}");
    let line = text
        .lines()
        .find(|l| l.contains("timeout -> 0 A"))
        .unwrap_or_else(|| panic!("{text}"));
    assert!(line.starts_with("FAIL"), "{line}");
    assert!(!text.contains("RESULT: 9 of 9"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A driver whose sample times are not this host's `CLOCK_MONOTONIC`:
/// plant-sim itself, run in a time namespace whose monotonic clock is an
/// hour ahead, or half the uptime (at most an hour) behind (`unshare --time
/// --monotonic`, root only). Its
/// sample clock is perfect, its times are not ours: the host clock check
/// fails (rt-loop would bound its waits and time its stalls by them), every
/// other check passes, the suite exits 1.
#[test]
fn a_driver_on_another_clock_fails_the_host_clock_check() {
    if !testkit::machine::is_root() {
        eprintln!("skipped: a time namespace (unshare --time) needs root");
        return;
    }
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    // The kernel refuses an offset that would take the namespace's monotonic clock below
    // zero ("Numerical result out of range"): on a machine up for less than an hour, an
    // hour behind is impossible, so behind is half the uptime (at most an hour).
    let uptime_s: f64 = std::fs::read_to_string("/proc/uptime")
        .ok()
        .and_then(|t| t.split_whitespace().next()?.parse().ok())
        .unwrap_or(0.0);
    let behind_s = (uptime_s / 2.0).min(3600.0).floor();
    let behind = format!("-{behind_s:.0}");
    let mut offsets = vec!["3600"];
    if behind_s >= 10.0 {
        offsets.push(behind.as_str());
    } else {
        eprintln!("the machine is up {uptime_s:.0} s: no room for a clock behind ours");
    }
    for offset_s in offsets {
        let driver = format!(
            "unshare --time --monotonic {offset_s} {}",
            bin("plant-sim").display()
        );
        let (out, text) = suite(&driver, &[]);
        println!("{offset_s} s:\n{text}");
        assert_eq!(out.status.code(), Some(1), "{offset_s} s: {text}");
        for check in CHECKS {
            let line = text
                .lines()
                .find(|l| l[4..].trim_start().starts_with(check))
                .unwrap_or_else(|| panic!("{offset_s} s: no line for {check}\n{text}"));
            let want = if check == "host clock" {
                "FAIL"
            } else {
                "PASS"
            };
            assert!(line.starts_with(want), "{offset_s} s: {line}\n{text}");
        }
        assert!(text.contains("not this host's CLOCK_MONOTONIC"), "{text}");
        assert!(text.contains("RESULT: 8 of 9 checks passed"), "{text}");
    }
}

/// Bad input to the suite itself: exit 2, nothing started.
#[test]
fn bad_suite_input_exits_2() {
    let (out, _) = suite("", &[]);
    assert_eq!(out.status.code(), Some(2));
    let (out, _) = suite("true", &["--oor-current-a", "9"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("current_limit_a"), "{err}");
}
