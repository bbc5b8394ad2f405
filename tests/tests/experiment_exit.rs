//! Issue 13, item 9: every exit path of `supervisor experiment paper` leaves
//! the loop in a safe mode with the excitation off. The experiment used to
//! stop on an error (or die on a signal) with the loop in whatever mode the
//! step had asked for: tracking, or identification with its excitation on.
//! Now it asks for analyze (C_30, a request without excitation: the
//! excitation is off) or, where that is refused (the I/O process gone), for
//! off (0 A). Checked on the real set in real time, in the tracking phase:
//! the I/O process SIGKILLed (the telemetry stops: the record's wait ends at
//! its silence timeout, the guard refuses analyze, the loop is left off),
//! and the supervisor sent SIGTERM (it stops at its next wait, exit 6, and
//! leaves the loop in analyze).

use std::path::PathBuf;
use std::time::Duration;

use testkit::set::{plant_sim_args, rt_loop_args};
use testkit::{CleanOnDrop, Proc, read_log, serial, status_json, temp_dir, wait_for};

struct Set {
    dir: PathBuf,
    rt: Proc,
    io: Proc,
    sup: Proc,
    /// Last, so that it is cleaned up after the processes are killed.
    instance: CleanOnDrop,
}

impl Set {
    fn logs(&self) -> String {
        format!(
            "--- supervisor\n{}\n--- rt-loop\n{}\n--- plant-sim\n{}",
            read_log(&self.dir, "supervisor"),
            read_log(&self.dir, "rt-loop"),
            read_log(&self.dir, "plant-sim")
        )
    }

    /// Waits up to `within` for the experiment to end, prints the logs and
    /// asserts that it exited with `code` (else fails saying `failure`): the
    /// logs.
    fn assert_experiment_exits(&mut self, within: Duration, code: i32, failure: &str) -> String {
        let exit = self.sup.exit_code_within(within);
        let logs = self.logs();
        println!("{logs}");
        assert_eq!(exit, Some(code), "{failure}\n{logs}");
        logs
    }
}

/// The set in real time, the experiment started, and running its tracking
/// phase (C_m, after the two C_30 records).
fn start_in_tracking(tag: &str) -> Set {
    let clean = CleanOnDrop::unique(tag);
    let instance = clean.name();
    let dir = temp_dir(tag);
    let rt = Proc::spawn(
        "rt-loop",
        &rt_loop_args(instance, &["--mode", "analyze"]),
        &dir,
    );
    let io = Proc::spawn(
        "plant-sim",
        &plant_sim_args(instance, &["--duration", "600"]),
        &dir,
    );
    assert!(
        wait_for(Duration::from_secs(30), || {
            status_json(instance).1["rt_loop"]["last_seq"].as_u64() > Some(20_000)
        }),
        "the set did not run\n{}",
        read_log(&dir, "rt-loop")
    );
    let sup = Proc::spawn(
        "supervisor",
        &["--instance", instance, "experiment", "paper"],
        &dir,
    );
    let set = Set {
        dir,
        rt,
        io,
        sup,
        instance: clean,
    };
    assert!(
        wait_for(Duration::from_secs(120), || {
            status_json(set.instance.name()).1["mode"] == "track"
        }),
        "the experiment did not reach its tracking phase\n{}",
        set.logs()
    );
    set
}

#[test]
fn the_io_process_killed_mid_experiment_leaves_the_loop_off() {
    let _serial = serial();
    let mut set = start_in_tracking("expkill");
    set.io.kill_now();
    let logs = set.assert_experiment_exits(
        Duration::from_secs(60),
        5,
        "the experiment did not stop on the lost telemetry",
    );
    let v = status_json(set.instance.name()).1;
    assert_eq!(
        v["mode"], "off",
        "the loop was not left safe: {v:#}\n{logs}"
    );
    assert_eq!(v["rt_loop"]["actuator_current_a"], 0.0, "{v:#}");
    assert!(
        read_log(&set.dir, "supervisor").contains("left the loop off"),
        "{logs}"
    );
    set.rt.terminate(Duration::from_secs(5));
}

#[test]
fn a_signal_to_the_experiment_leaves_the_loop_in_analyze() {
    let _serial = serial();
    let mut set = start_in_tracking("expsig");
    set.sup.signal(libc::SIGTERM);
    // a second signal (as after a Ctrl-C on run.sh) waits for the safe mode
    std::thread::sleep(Duration::from_millis(3));
    set.sup.signal(libc::SIGINT);
    let logs = set.assert_experiment_exits(
        Duration::from_secs(30),
        6,
        "the experiment did not stop cleanly on SIGTERM",
    );
    let v = status_json(set.instance.name()).1;
    // Left in analyze; on a loaded machine a stall in analyze may since have
    // tripped it to off, which is safe as well, but only a trip that came
    // in analyze (the mode the experiment left it in) is accepted.
    let tripped_in_analyze = v["mode"] == "off" && v["trip"]["mode"] == "analyze";
    assert!(
        v["mode"] == "analyze" || tripped_in_analyze,
        "the loop was not left safe: {v:#}\n{logs}"
    );
    assert_eq!(v["rt_loop"]["peak_filters_on"], false, "{v:#}");
    assert!(
        read_log(&set.dir, "supervisor").contains("left the loop in analyze"),
        "{logs}"
    );
    set.io.terminate(Duration::from_secs(5));
    set.rt.terminate(Duration::from_secs(5));
}
