//! Process faults while the loop runs in real time (issue 7, item 1): each
//! process of the set is SIGKILLed in turn and the test checks what the
//! others do about it, that the restarted process rejoins without a manual
//! cleanup (iceoryx2 dead-node cleanup when it opens the bus), and that the
//! instance leaves nothing in shared memory at the end.
//!
//! Both loops wait with `sleep-spin` so that a set does not take both cores
//! of a small CI machine; the command timeout and the sensor timeout work the
//! same with either wait strategy.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use bus::{CommandFlags, SensorFlags};
use serde_json::Value;
use testkit::{ProcessSet, leftovers, read_log, read_stdout, run, serial, status_json, wait_for};

/// What these tests start in a [`ProcessSet`] beside rt-loop, and wait for.
trait FaultSet {
    /// plant-sim in real time with the robot servo on for at most `seconds`, recording
    /// every sample to `<dir>/<label>.npy`.
    fn plant_sim_recorded(&mut self, label: &str, seconds: u32) -> usize;
    /// `analyzer live` without its terminal view.
    fn analyzer(&mut self, label: &str) -> usize;
    /// The record of the plant-sim logging as `label`.
    fn record(&self, label: &str) -> PathBuf;
    /// The pid of process `i`, as the status gives it.
    fn pid(&self, i: usize) -> u64;
    /// Waits until rt-loop and plant-sim are up and report each other.
    fn wait_running(&self) -> Value;
    /// Starts the two processes every test here kills or keeps: rt-loop and
    /// plant-sim recording as `plant-sim` for 60 s: (rt-loop, plant-sim).
    fn start_loop(&mut self) -> (usize, usize);
}

impl FaultSet for ProcessSet {
    fn plant_sim_recorded(&mut self, label: &str, seconds: u32) -> usize {
        let record = self.record(label);
        let duration = seconds.to_string();
        let extra = [
            "--servo",
            "on",
            "--duration",
            &duration,
            "--record",
            record.to_str().expect("utf-8 path"),
        ];
        self.plant_sim(label, &extra)
    }

    fn analyzer(&mut self, label: &str) -> usize {
        let instance = self.instance.clone();
        // Its flight recorder's files go to this set's directory, not the workspace's.
        let flight_dir = self.dir.join("events").display().to_string();
        let args = [
            "live",
            "--instance",
            &instance,
            "--no-tui",
            "--ring-seconds",
            "5",
            "--flight-dir",
            &flight_dir,
        ];
        self.spawn(label, "analyzer", &args)
    }

    fn record(&self, label: &str) -> PathBuf {
        self.path(&format!("{label}.npy"))
    }

    fn pid(&self, i: usize) -> u64 {
        u64::from(self.proc(i).pid())
    }

    fn wait_running(&self) -> Value {
        self.status_until(Duration::from_secs(30), |v| {
            alive(v, "rt_loop") && alive(v, "io") && v["rt_loop"]["cycles"].as_u64() > Some(0)
        })
    }

    fn start_loop(&mut self) -> (usize, usize) {
        let rt = self.rt_loop("rt-loop", &[]);
        let io = self.plant_sim_recorded("plant-sim", 60);
        (rt, io)
    }
}

/// A set on a new instance named after `tag`, returned once the processes
/// of [`FaultSet::start_loop`] run: (the set, rt-loop, plant-sim).
fn running_set(tag: &str) -> (ProcessSet, usize, usize) {
    let mut set = ProcessSet::new(tag);
    let (rt, io) = set.start_loop();
    set.wait_running();
    (set, rt, io)
}

/// Waits until the status lists the (restarted) I/O process `io` and it
/// has received over 1000 commands: rt-loop answers its samples.
fn wait_answered(set: &ProcessSet, io: usize) -> Value {
    set.status_until(Duration::from_secs(20), |v| {
        v["processes"]["io"]["pid"].as_u64() == Some(set.pid(io))
            && v["io"]["commands_received"].as_u64() > Some(1000)
    })
}

fn alive(v: &Value, who: &str) -> bool {
    v["processes"][who]["alive"] == true
}

/// Brings a running set to `analyze` (C_30) with the robot servo on, so that
/// the actuator carries a current that a fault must take away.
fn analyze(set: &ProcessSet) {
    let (code, out) = set.supervisor(&["servo", "on"]);
    assert_eq!(code, 0, "servo on: {out}\n{}", set.logs());
    let (code, out) = set.supervisor(&["mode", "analyze"]);
    assert_eq!(code, 0, "mode analyze: {out}\n{}", set.logs());
    set.status_until(Duration::from_secs(5), |v| v["mode"] == "analyze");
}

/// The longest run of consecutive samples flagged `COMMAND_LATE` in a
/// plant-sim record: (first row, length).
fn longest_late_run(flag_column: &[f64]) -> (usize, usize) {
    let (mut best, mut start, mut len) = ((0, 0), 0, 0);
    for (r, flags) in flag_column.iter().enumerate() {
        let flags = SensorFlags::from_bits_retain(*flags as u32);
        if flags.intersects(SensorFlags::COMMAND_LATE) {
            if len == 0 {
                start = r;
            }
            len += 1;
            if len > best.1 {
                best = (start, len);
            }
        } else {
            len = 0;
        }
    }
    best
}

#[test]
fn killed_rt_loop_plant_sim_drives_0_a_and_a_restarted_rt_loop_is_brought_back_to_tracking() {
    let _serial = serial();
    let (mut set, rt, io) = running_set("krt");
    analyze(&set);
    // plant-sim's heartbeat (10 Hz) shows the loop's current applied
    set.status_until(Duration::from_secs(10), |v| {
        v["applied_current_a"].as_f64().is_some_and(|a| a != 0.0)
    });

    // SIGKILL: rt-loop gets no chance to command anything.
    set.proc_mut(rt).kill_now();
    let killed_at = Instant::now();
    // plant-sim reports the safe state in its heartbeat: 0 A applied. (Only
    // listing here: a supervisor would clean the dead node up, and the
    // restarted rt-loop is to do that itself.)
    std::thread::sleep(Duration::from_millis(500));
    let dead_node = format!("dead node nanotrack/{}/rt-loop", set.instance);
    let left = leftovers(&set.instance);
    assert!(
        left.contains(&dead_node),
        "the killed rt-loop left no dead node: {left:?}"
    );
    assert!(set.proc_mut(io).running(), "plant-sim died with rt-loop");

    // A restarted rt-loop removes the dead node itself when it opens the bus
    // (nothing else opens a node of the instance meanwhile: only listing),
    // starts in off, and the supervisor brings it back to tracking.
    let rt2 = set.rt_loop("rt-loop-restarted", &[]);
    let alive_node = format!("alive node nanotrack/{}/rt-loop", set.instance);
    assert!(
        wait_for(Duration::from_secs(20), || {
            let left = leftovers(&set.instance);
            left.contains(&alive_node) && !left.contains(&dead_node)
        }),
        "the restarted rt-loop did not replace the dead node: {:?}\n{}",
        leftovers(&set.instance),
        set.logs()
    );
    let v = set.status_until(Duration::from_secs(20), |v| {
        v["processes"]["rt_loop"]["pid"].as_u64() == Some(set.pid(rt2))
            && v["rt_loop"]["cycles"].as_u64() > Some(0)
    });
    println!(
        "rt-loop restarted {:.1} s after the kill",
        killed_at.elapsed().as_secs_f64()
    );
    assert_eq!(v["mode"], "off", "a restarted rt-loop starts in off: {v:#}");
    // At 0 A the simulated mover drifts on with the velocity it had when the
    // current was cut (P(s) is a double integrator; the flexure suspension
    // that brings a real mover to rest is not part of it), so the sensor is
    // usually out of range by now: the restarted loop holds the safe state
    // (an `analyze` would trip it out of range at once) until the I/O side
    // is re-homed. From off, tracking is refused either way and nothing
    // changes. (Re-homing means restarting plant-sim; see
    // `a_restarted_plant_sim_is_answered_from_its_first_sample`.)
    println!(
        "after the restart: sensor out of range: {}",
        v["io"]["out_of_range"]
    );
    let received = v["io"]["commands_received"].as_u64().unwrap_or(0);
    let v = set.status_until(Duration::from_secs(5), |v| {
        v["io"]["commands_received"].as_u64() > Some(received + 1000)
    });
    assert_eq!(v["mode"], "off", "{v:#}");
    let (code, out) = set.supervisor(&["mode", "track"]);
    assert_eq!(code, 1, "track straight from off: {out}");
    assert!(out.contains("refused by the supervisor"), "{out}");
    let v = status_json(&set.instance).1;
    assert_eq!(v["mode"], "off", "{v:#}");

    // The record of the first plant-sim: the kill is the longest stretch
    // without commands; from its 4th period on plant-sim applied 0 A and
    // flagged SAFE_STATE, until the restarted rt-loop's commands came.
    set.proc_mut(io).terminate(Duration::from_secs(10));
    let io_log = read_log(&set.dir, "plant-sim");
    let t = recfile::read(&set.record("plant-sim")).unwrap();
    let (seq, applied, flag_column) = (
        t.require("seq").unwrap(),
        t.require("applied_current_a").unwrap(),
        t.require("flags").unwrap(),
    );
    let (start, len) = longest_late_run(flag_column);
    let seq_of = |r: usize| seq[r] as u64;
    println!(
        "kill gap: samples {}..{} ({len} periods without a command)",
        seq_of(start),
        seq_of(start + len - 1)
    );
    assert!(
        len > 1000,
        "the longest gap ({len} samples) is not the kill\n{io_log}"
    );
    let held = applied[start - 1];
    for r in start..start + len {
        let (current, flags) = (applied[r], flag_column[r] as u32);
        if r < start + 3 {
            // periods 1-3 without a command: the last command is held
            assert_eq!(current, held, "row {r}");
        } else {
            assert_eq!(current, 0.0, "sample {} not at 0 A", seq_of(r));
            assert!(
                SensorFlags::from_bits_retain(flags).intersects(SensorFlags::SAFE_STATE),
                "sample {}",
                seq_of(r)
            );
        }
    }
    let reported = format!(
        "no command for 4 periods: actuator current forced to 0 A (sample {})",
        seq_of(start + 3)
    );
    assert!(
        io_log.contains(&reported) || io_log.contains("(further episodes are only counted)"),
        "plant-sim did not report the safe state ({reported}):\n{io_log}"
    );
    // and the samples after the gap carry the restarted rt-loop's commands
    assert!(start + len < t.rows(), "commands never came back");

    // Re-homed (a new I/O process, whose numbering starts at 1 again: the
    // restarted rt-loop follows it at once), the supervisor brings the
    // restarted rt-loop back to tracking: analyze, then track once settled.
    let io2 = set.plant_sim_recorded("plant-sim-rehomed", 60);
    wait_answered(&set, io2);
    analyze(&set);
    let tracking = wait_for(Duration::from_secs(20), || {
        let (code, _) = set.supervisor(&["mode", "track"]);
        code == 0
    });
    let v = status_json(&set.instance).1;
    assert!(tracking, "track was never accepted: {v:#}\n{}", set.logs());
    assert_eq!(v["mode"], "track", "{v:#}");

    set.finish();
}

#[test]
fn killed_plant_sim_rt_loop_commands_0_a_and_the_supervisor_shows_it() {
    let _serial = serial();
    let (mut set, _, io) = running_set("kio");
    analyze(&set);
    std::thread::sleep(Duration::from_millis(300));
    // A subscriber on the command service, as a second I/O reader would be.
    let tool = bus::Bus::open(&set.instance, bus::Role::Tool).expect("tool node");
    let commands = tool.command_subscriber().expect("command subscriber");
    let sensor = tool.sensor_subscriber().expect("sensor subscriber");
    // The loop drives a current before the kill. On a loaded machine the
    // newest command can be the 0 A of a sensor timeout (plant-sim held off
    // its core for more than 4 periods, shorter than the trip time): look
    // again until the newest command is a driven one.
    let mut last_sample = None;
    let mut before = None;
    let driving = wait_for(Duration::from_secs(5), || {
        std::thread::sleep(Duration::from_millis(50));
        while let Ok(Some(s)) = sensor.receive() {
            last_sample = Some(s);
        }
        while let Ok(Some(c)) = commands.receive() {
            before = Some(c);
        }
        before.is_some_and(|c| c.current_a != 0.0 && !c.flags.intersects(CommandFlags::SAFE_STATE))
    });
    let before = before.expect("commands flow before the kill");
    assert!(driving, "the loop never drove a current: last {before:?}");
    assert!(last_sample.is_some());

    set.proc_mut(io).kill_now();
    std::thread::sleep(Duration::from_millis(500));
    // the last sample plant-sim published before it died, and rt-loop's last command
    let mut last_sample = last_sample.unwrap();
    while let Ok(Some(s)) = sensor.receive() {
        last_sample = s;
    }
    let mut last = before;
    while let Ok(Some(c)) = commands.receive() {
        last = c;
    }
    let delay_us = last.published_ns.saturating_sub(last_sample.sample_time_ns) as f64 / 1e3;
    println!(
        "plant-sim SIGKILLed after sample {}; rt-loop's last command answers {} with {} A, \
         flags {:#x}, {delay_us:.0} µs after that sample's time",
        last_sample.seq, last.answers_seq, last.current_a, last.flags
    );
    assert_eq!(last.current_a, 0.0, "{last:?}");
    assert!(last.flags.intersects(CommandFlags::SAFE_STATE), "{last:?}");
    assert_eq!(
        last.flags & CommandFlags::SERVO_ON,
        before.flags & CommandFlags::SERVO_ON,
        "the robot's servo is left as it was: {last:?} after {before:?}"
    );
    assert_eq!(
        last.answers_seq,
        last_sample.seq + 1,
        "the 0 A command answers the first missing sample"
    );
    // it waited the sensor timeout (4 periods) and did not wait for the trip time (100 ms)
    assert!((200.0..100_000.0).contains(&delay_us), "{delay_us} µs");
    let rt_log = read_log(&set.dir, "rt-loop");
    assert!(
        rt_log.contains("no sensor sample for the timeout: commanded 0 A"),
        "{rt_log}"
    );
    let v = status_json(&set.instance).1;
    assert_eq!(v["processes"]["io"]["state"], "dead", "{v:#}");
    assert_eq!(v["processes"]["io"]["alive"], false, "{v:#}");
    assert_eq!(v["processes"]["rt_loop"]["alive"], true, "{v:#}");
    assert_eq!(v["rt_loop"]["actuator_current_a"], 0.0, "{v:#}");
    drop((commands, sensor, tool));

    // A restarted plant-sim rejoins; the samples were gone for longer than the
    // trip time (100 ms), so rt-loop latched the safe state: mode off.
    let io2 = set.plant_sim_recorded("plant-sim-restarted", 60);
    let v = set.status_until(Duration::from_secs(20), |v| {
        v["processes"]["io"]["pid"].as_u64() == Some(set.pid(io2)) && v["mode"] == "off"
    });
    assert_eq!(v["processes"]["io"]["alive"], true);
    let rt_log = read_log(&set.dir, "rt-loop");
    assert!(
        rt_log.contains("sensor lost for longer than the trip time: safe state (0 A, mode off)"),
        "{rt_log}"
    );
    set.finish();
}

/// `analyzer live --no-tui` prints `... received N lost L ...` once a second.
fn analyzer_counts(dir: &Path, label: &str) -> Option<(u64, u64)> {
    let text = read_stdout(dir, label);
    let line = text.lines().rev().find(|l| l.contains("received "))?;
    Some((
        testkit::number_after(line, "received ")?,
        testkit::number_after(line, " lost ")?,
    ))
}

/// rt-loop's deadline misses per sample it saw, over `n` consecutive
/// windows of about a second each (from its 10 Hz status).
fn miss_rates(set: &ProcessSet, n: usize) -> Vec<f64> {
    let read = || {
        let v = status_json(&set.instance).1;
        (
            v["rt_loop"]["deadline_misses"]
                .as_u64()
                .unwrap_or_else(|| panic!("no deadline_misses: {v:#}")),
            v["rt_loop"]["last_seq"]
                .as_u64()
                .unwrap_or_else(|| panic!("no last_seq: {v:#}")),
        )
    };
    let mut last = read();
    (0..n)
        .map(|_| {
            std::thread::sleep(Duration::from_secs(1));
            let now = read();
            let rate = (now.0 - last.0) as f64 / (now.1 - last.1).max(1) as f64;
            last = now;
            rate
        })
        .collect()
}

/// Allowed rise of the miss rate: one host stall of 10 ms in a 1 s window
/// (the VM deschedules a vCPU for 1-7 ms several times in 10 s: README).
const ONE_STALL_PER_WINDOW: f64 = 200.0 / 20_000.0;

#[test]
fn killed_analyzer_costs_the_loop_nothing_and_a_restarted_one_reattaches() {
    let _serial = serial();
    let mut set = ProcessSet::new("kan");
    set.start_loop();
    let an = set.analyzer("analyzer");
    set.wait_running();
    analyze(&set);
    let v = set.status_until(Duration::from_secs(20), |v| {
        alive(v, "analyzer") && v["processes"]["analyzer"]["pid"].as_u64() == Some(set.pid(an))
    });
    assert!(
        wait_for(Duration::from_secs(10), || analyzer_counts(
            &set.dir, "analyzer"
        )
        .is_some_and(|(r, _)| r > 0)),
        "the analyzer received nothing:\n{}",
        read_stdout(&set.dir, "analyzer")
    );
    let drops_before = v["telemetry_drops"].as_u64().expect("telemetry_drops");
    let cycles_before = v["rt_loop"]["cycles"].as_u64().unwrap();
    // the miss rate with the analyzer: its spread on this machine is the
    // yardstick for the rate after the kill
    let before = miss_rates(&set, 4);

    set.proc_mut(an).kill_now();
    let after = miss_rates(&set, 4);
    let mut sorted = after.clone();
    sorted.sort_by(f64::total_cmp);
    let median_after = (sorted[1] + sorted[2]) / 2.0;
    let max_before = before.iter().copied().fold(0.0, f64::max);
    let min_before = before.iter().copied().fold(1.0, f64::min);
    // The kill costs the loop nothing: the typical window after it is no
    // worse than the worst with the analyzer, plus the spread measured
    // between the windows with the analyzer (the machine's own noise: on a
    // VM shared with other builds it was 0.08-0.22 misses per sample) and one
    // host stall; the median ignores one stall that lands after the kill.
    let bound = max_before + (max_before - min_before) + ONE_STALL_PER_WINDOW;
    println!(
        "deadline misses per sample, analyzer alive {before:.4?}, killed {after:.4?}; \
         median after {median_after:.4} <= {bound:.4}"
    );
    assert!(
        median_after <= bound,
        "the miss rate rose after the analyzer was killed: {before:?} -> {after:?} (bound {bound})"
    );
    // rt-loop publishes into a queue nobody reads any more: the publish does
    // not fail (safe overflow), so no telemetry drop is counted; what it
    // publishes while no analyzer subscribes is delivered to nobody.
    let v = status_json(&set.instance).1;
    assert_eq!(v["processes"]["analyzer"]["alive"], false, "{v:#}");
    assert_eq!(v["mode"], "analyze", "{v:#}");
    assert!(v["rt_loop"]["cycles"].as_u64().unwrap() > cycles_before + 10_000);
    assert_eq!(
        v["telemetry_drops"].as_u64(),
        Some(drops_before),
        "rt-loop's telemetry publish failed after the analyzer died: {v:#}"
    );

    // A restarted analyzer reattaches: it receives, serves the results
    // service again (one server allowed: the dead one's port is gone) and
    // counts its losses from its first sample on.
    let an2 = set.analyzer("analyzer-restarted");
    set.status_until(Duration::from_secs(20), |v| {
        v["processes"]["analyzer"]["pid"].as_u64() == Some(set.pid(an2))
    });
    assert!(
        wait_for(Duration::from_secs(10), || analyzer_counts(
            &set.dir,
            "analyzer-restarted"
        )
        .is_some_and(|(r, _)| r >= 20_000)),
        "the restarted analyzer did not receive:\n{}\n{}",
        read_stdout(&set.dir, "analyzer-restarted"),
        read_log(&set.dir, "analyzer-restarted")
    );
    let (code, out, err) = run(
        "analyzer",
        &[
            "query",
            "--instance",
            &set.instance,
            "--kind",
            "rms",
            "--last",
            "0.5",
        ],
    );
    assert_eq!(code, 0, "query the restarted analyzer: {out}{err}");
    let (received, lost) = analyzer_counts(&set.dir, "analyzer-restarted").unwrap();
    println!("restarted analyzer: received {received}, lost {lost}; query: {out}");
    // it counts from its first sample on: what was published while no
    // analyzer ran is not its loss; the queue holds 1 s, so it loses at
    // most the soak's bound (0.1 %) on a machine that stalls it
    assert!(received >= 20_000, "{received}");
    assert!(
        lost as f64 <= 1e-3 * received as f64,
        "the restarted analyzer lost {lost} of {received}\n{}",
        read_stdout(&set.dir, "analyzer-restarted")
    );
    set.finish();
}

/// Asserts that `supervisor watch` logging as `label` shows the loop in
/// analyze within 10 s.
fn assert_watch_shows_analyze(set: &ProcessSet, label: &str) {
    assert!(
        wait_for(Duration::from_secs(10), || read_stdout(&set.dir, label)
            .contains("mode analyze")),
        "{}",
        read_stdout(&set.dir, label)
    );
}

#[test]
fn killed_supervisor_leaves_the_mode_and_a_restarted_one_sees_the_true_state() {
    let _serial = serial();
    let (mut set, _, _) = running_set("ksv");
    analyze(&set);
    let instance = set.instance.clone();
    let watch_args = ["--instance", &instance, "watch", "--interval-ms", "200"];
    let watch = set.spawn("supervisor-watch", "supervisor", &watch_args);
    assert_watch_shows_analyze(&set, "supervisor-watch");

    set.proc_mut(watch).kill_now();
    let node = format!("dead node nanotrack/{}/supervisor", set.instance);
    assert!(
        wait_for(Duration::from_secs(2), || leftovers(&set.instance)
            .contains(&node)),
        "{:?}",
        leftovers(&set.instance)
    );
    // The loop does not depend on its supervisor: it keeps its mode and runs on.
    // (Progress, not a rate: a loaded machine may give it less than real time.)
    let before = status_json(&set.instance).1;
    let cycles_before = before["rt_loop"]["cycles"].as_u64().unwrap();
    std::thread::sleep(Duration::from_secs(1));
    let v = set.status_until(Duration::from_secs(10), |v| {
        alive(v, "rt_loop") && v["rt_loop"]["cycles"].as_u64() > Some(cycles_before + 10_000)
    });
    assert_eq!(v["mode"], "analyze", "{v:#}");
    assert!(
        v["rt_loop"]["cycles"].as_u64().unwrap() > cycles_before + 10_000,
        "{v:#}"
    );
    assert!(
        !leftovers(&set.instance).contains(&node),
        "status cleaned it up"
    );

    // A restarted watch reattaches and shows the true state at once.
    let watch2 = set.spawn("supervisor-watch-restarted", "supervisor", &watch_args);
    assert_watch_shows_analyze(&set, "supervisor-watch-restarted");
    assert!(set.proc_mut(watch2).running());
    // and it can still drive the loop
    let (code, out) = set.supervisor(&["mode", "off"]);
    assert_eq!(code, 0, "{out}");
    set.status_until(Duration::from_secs(5), |v| v["mode"] == "off");
    set.finish();
}

/// A restarted I/O process numbers its samples from 1 again. rt-loop
/// follows the new numbering at once (`seq` back to 1 = a new sample clock;
/// a loop still running goes to off: the plant's state is unknown), so the
/// new plant-sim is answered from its first samples, not only once its
/// numbering passes the old one.
#[test]
fn a_restarted_plant_sim_is_answered_from_its_first_sample() {
    let _serial = serial();
    let (mut set, _, io) = running_set("rio");
    // 3 s of samples: the old numbering reaches about 60 000
    std::thread::sleep(Duration::from_secs(3));
    let old_last = status_json(&set.instance).1["io"]["last_seq"]
        .as_u64()
        .unwrap();
    set.proc_mut(io).kill_now();
    let io2 = set.plant_sim_recorded("plant-sim-restarted", 60);
    let v = wait_answered(&set, io2);
    let published = v["io"]["samples_published"].as_u64().unwrap();
    println!(
        "old run ended at sample {old_last}; the new one had {published} samples when answered"
    );
    assert!(
        published < old_last,
        "commands came only after the new numbering passed the old one: {v:#}"
    );
    assert_eq!(v["mode"], "off", "{v:#}");
    set.finish();
}
