//! Soak (issue 7, item 3): the whole set in real time with the analyzer and
//! an active supervisor, for `NANOTRACK_SOAK_SECONDS` (default 20 s, the CI
//! variant; `bench/soak.sh 600` runs the 10-minute soak of BENCHMARKS.md).
//!
//! Measured and checked:
//! - telemetry lost between rt-loop and the analyzer: the samples rt-loop's
//!   controller ran over (the answered ones plus those caught up after a
//!   stall; each goes into a telemetry batch of 20; a last, partial batch
//!   is never published) against the samples the analyzer received. The
//!   telemetry queue holds 1 s of batches, so nothing is lost unless the
//!   analyzer stalls for a second; the bound checked is 0.1 % of the samples
//!   (the exact count is printed);
//! - resident memory (VmRSS) of each process, sampled every second: after a
//!   warm-up (the analyzer's ring filled) it may grow by at most 1 MiB, with
//!   the analyzer's flight recorder writing a snapshot 2 s after the warm-up
//!   (and every 60 s after): each file it names is written;
//! - the loop is soaked in the mode asked for: every supervisor request is
//!   accepted (exit 0), every status taken from then to the end shows that
//!   mode (and the peak filters for `track-peaks`), and the loop never trips
//!   to off;
//! - the controller ran over every sample the I/O process published that
//!   reached it (answered + caught up + sensor gaps = samples published,
//!   exactly), and the gaps are at most 1 % of them: the bound is what the
//!   machine delivered, not the wall clock (a host that steals the vCPU for
//!   milliseconds makes plant-sim skip ticks, fewer samples; a stall of
//!   rt-loop longer than its 2048-deep queue, 102 ms, loses samples, but
//!   in a running mode one over 100 ms trips it, which fails the test anyway);
//! - deadline misses of rt-loop and plant-sim: counted and printed (timing
//!   is the machine's, see BENCHMARKS.md; no timing is asserted);
//! - every process runs to the end and stops cleanly; nothing is left in
//!   shared memory.
//!
//! `NANOTRACK_SOAK_WAIT` = `spin` (run.sh's layout) or `sleep-spin` (the
//! default, lighter on a CI machine); `NANOTRACK_SOAK_MODE` = `analyze`,
//! `track` or `track-peaks` (the default; a trip to off fails the test: the
//! loop is then safe, but what was soaked is no longer the mode asked for;
//! BENCHMARKS.md has untuned runs that tripped after a stall of both loops,
//! `bench/soak.sh` prints the figures before the assertions);
//! `NANOTRACK_SOAK_OUT` = a directory for
//! `rss.csv`, `summary.txt` and the timing files; `NANOTRACK_SOAK_SCHED` =
//! `other` (the default) or `fifo`: rt-loop SCHED_FIFO as the tuned run.sh
//! starts it, inside `NANOTRACK_RT_CPUSET` when `rt-tune hold
//! --shield-core 1` set it.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use testkit::{
    CleanOnDrop, Proc, clean_up_instance, number_after, read_log, read_stdout, rss_kib, run,
    serial, status_json, temp_dir, wait_for,
};

/// Growth of resident memory allowed after the warm-up, KiB.
const RSS_GROWTH_LIMIT_KIB: u64 = 1024;
/// Telemetry samples lost in transit allowed, as a fraction of the cycles.
const TELEMETRY_LOSS_LIMIT: f64 = 1e-3;

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_owned())
}

#[test]
fn soak_realtime_set_with_analyzer_and_supervisor() {
    let _serial = serial();
    let seconds: u64 = env_or("NANOTRACK_SOAK_SECONDS", "20")
        .parse()
        .expect("NANOTRACK_SOAK_SECONDS: whole seconds");
    assert!(seconds >= 10, "a soak needs at least 10 s");
    let wait = env_or("NANOTRACK_SOAK_WAIT", "sleep-spin");
    let dir = temp_dir("soak");
    let out: PathBuf = std::env::var("NANOTRACK_SOAK_OUT")
        .map(PathBuf::from)
        .unwrap_or_else(|_| dir.join("out"));
    std::fs::create_dir_all(&out).unwrap();
    let out_s = out.to_str().unwrap().to_owned();
    let clean = CleanOnDrop::unique("soak");
    let instance = clean.name();
    // the analyzer's ring is filled after `ring` seconds: RSS is compared from then on
    let ring = (seconds / 4).clamp(5, 60);
    let ring_s = ring.to_string();
    let duration = seconds.to_string();
    let flight_dir = dir.join("events").to_str().unwrap().to_owned();

    let rt_sched = env_or("NANOTRACK_SOAK_SCHED", "other");
    assert!(
        ["other", "fifo"].contains(&rt_sched.as_str()),
        "NANOTRACK_SOAK_SCHED: other or fifo (got {rt_sched})"
    );
    let rt_cpuset = std::env::var_os("NANOTRACK_RT_CPUSET").map(PathBuf::from);
    let mut rt = Proc::spawn_in(
        "rt-loop",
        "rt-loop",
        &[
            "--instance",
            instance,
            "--core",
            "1",
            "--sched",
            &rt_sched,
            "--wait",
            &wait,
            "--out",
            &out_s,
        ],
        &dir,
        0,
        rt_cpuset.as_deref(),
    );
    let layout = format!(
        "{wait}, rt-loop {rt_sched}{}",
        if rt_cpuset.is_some() {
            " in the shield's RT cpuset"
        } else {
            ""
        }
    );
    let mut an = Proc::spawn_niced(
        "analyzer",
        "analyzer",
        &[
            "live",
            "--instance",
            instance,
            "--no-tui",
            "--ring-seconds",
            &ring_s,
            // Its flight recorder's files go to this soak's directory, not the
            // workspace's out/events.
            "--flight-dir",
            &flight_dir,
        ],
        &dir,
        19,
    );
    let mut watch = Proc::spawn_niced(
        "supervisor-watch",
        "supervisor",
        &["--instance", instance, "watch", "--interval-ms", "1000"],
        &dir,
        19,
    );
    // the analyzer subscribes before the first sample exists, so it sees
    // every telemetry batch rt-loop publishes
    assert!(
        wait_for(Duration::from_secs(30), || {
            let v = status_json(instance).1;
            v["processes"]["analyzer"]["alive"] == true
                && v["processes"]["rt_loop"]["alive"] == true
        }),
        "rt-loop / analyzer did not come up:\n{}\n{}",
        read_log(&dir, "rt-loop"),
        read_log(&dir, "analyzer")
    );
    std::thread::sleep(Duration::from_millis(500));
    let mut io = Proc::spawn_as(
        "plant-sim",
        "plant-sim",
        &[
            "--instance",
            instance,
            "--pace",
            "realtime",
            "--core",
            "0",
            "--sched",
            "other",
            "--wait",
            &wait,
            "--servo",
            "on",
            "--duration",
            &duration,
            "--out",
            &out_s,
        ],
        &dir,
    );
    let started = Instant::now();
    assert!(
        wait_for(
            Duration::from_secs(10),
            || status_json(instance).1["io"]["samples_published"].as_u64() > Some(0)
        ),
        "plant-sim did not come up:\n{}",
        read_log(&dir, "plant-sim")
    );

    // the supervisor brings the loop to tracking with peak filters (C_mp)
    let sup = |args: &[&str]| {
        let mut all = vec!["--instance", instance];
        all.extend_from_slice(args);
        let (code, o, e) = run("supervisor", &all);
        (code, format!("{o}{e}").trim().to_owned())
    };
    let mut requests = String::new();
    let mode = env_or("NANOTRACK_SOAK_MODE", "track-peaks");
    let (steps, peaks): (&[&[&str]], bool) = match mode.as_str() {
        "analyze" => (&[&["mode", "analyze"]], false),
        "track" => (&[&["mode", "analyze"], &["mode", "track"]], false),
        "track-peaks" => (
            &[&["mode", "analyze"], &["mode", "track"], &["peaks", "on"]],
            true,
        ),
        other => panic!("NANOTRACK_SOAK_MODE: analyze, track or track-peaks (got {other})"),
    };
    // The last mode a step asked for: a trip on this untuned VM (the host takes the cores
    // for milliseconds; a reading out of range during a switch) is recovered as an
    // operator would, `supervisor arm --mode` back to it, and the step asked again.
    let mut last_mode = "analyze";
    for args in steps {
        // The supervisor's guard refuses (nothing sent) while the I/O
        // status shows the safe state or the loop has not settled: on an
        // untuned, loaded machine a moment of plant-sim without a timely
        // command raises SAFE_STATE. Such a refusal is asked again for up to
        // 10 s, as an operator would; rt-loop's refusals are not.
        let asked = Instant::now();
        let (code, text) = loop {
            let (code, text) = sup(args);
            let _ = writeln!(
                requests,
                "supervisor {}: exit {code}: {text}",
                args.join(" ")
            );
            if code == 0
                || !text.contains("refused by the supervisor")
                || asked.elapsed() > Duration::from_secs(10)
            {
                break (code, text);
            }
            if text.contains("off → ") && args[0] != "arm" {
                let (armed, armed_text) = sup(&["arm", "--mode", last_mode]);
                let _ = writeln!(
                    requests,
                    "supervisor arm --mode {last_mode}: exit {armed}: {armed_text}"
                );
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        if args[0] == "mode" {
            last_mode = args[1];
        }
        assert_eq!(
            code,
            0,
            "supervisor {} was not accepted ({text}):\n{requests}\n{}",
            args.join(" "),
            read_log(&dir, "rt-loop")
        );
    }
    print!("{requests}");
    // the mode the loop is soaked in, from the status, now and every 5 s to
    // the end (rt-loop's log below names every change)
    let check_mode = |v: &serde_json::Value, when: f64| {
        assert!(!v.is_null(), "no status at {when:.0} s");
        assert_eq!(
            (
                v["rt_loop"]["mode"].as_str(),
                v["rt_loop"]["peak_filters_on"].as_bool()
            ),
            (Some(mode.as_str()), Some(peaks)),
            "the loop left {mode} at {when:.0} s:\n{v:#}\n{}",
            read_log(&dir, "rt-loop")
        );
    };
    // the status is published at 10 Hz: the last request's mode shows within 2 s
    let mut now_status = serde_json::Value::Null;
    wait_for(Duration::from_secs(2), || {
        now_status = status_json(instance).1;
        now_status["rt_loop"]["mode"].as_str() == Some(mode.as_str())
    });
    check_mode(&now_status, started.elapsed().as_secs_f64());

    // resident memory every second until plant-sim ends
    let pids = [
        ("rt-loop", rt.pid()),
        ("plant-sim", io.pid()),
        ("analyzer", an.pid()),
        ("supervisor", watch.pid()),
    ];
    let mut rss: Vec<(f64, [u64; 4])> = Vec::new();
    let mut last_status = serde_json::Value::Null;
    let mut io_status = None;
    // plant-sim publishes `seconds` of samples; a tick more than a period
    // late skips samples, so on a loaded machine the wall time is longer
    let limit = Duration::from_secs(2 * seconds + 60);
    // resident memory counts from the warm-up on (the analyzer's ring filled)
    let warm = (ring as f64 + 5.0).max(0.2 * seconds as f64);
    // The flight recorder writes a file in the middle of a long-running analyzer (a trip,
    // a burst of misses on a loaded host, an operator's snapshot): one is asked for 2 s
    // after the warm-up and every 60 s after, inside the memory bound.
    let mut next_snapshot = warm + 2.0;
    let mut snapshots = Vec::new();
    while started.elapsed() < limit {
        if started.elapsed().as_secs_f64() >= next_snapshot
            && started.elapsed().as_secs_f64() + 3.0 < seconds as f64
        {
            let (code, text) = sup(&["snapshot"]);
            let _ = writeln!(requests, "supervisor snapshot: exit {code}: {text}");
            assert_eq!(code, 0, "supervisor snapshot: {text}");
            // the file it names: a snapshot's own, or a window already pending that holds
            // the seconds asked for (a miss burst on a loaded host)
            let file = text
                .rsplit_once(" to ")
                .map(|(_, f)| PathBuf::from(f.trim()))
                .unwrap_or_else(|| panic!("supervisor snapshot names no file: {text}"));
            snapshots.push(file);
            next_snapshot += 60.0;
        }
        if let Some(s) = io.wait_timeout(Duration::from_secs(1)) {
            io_status = Some(s);
            break;
        }
        let mut row = [0; 4];
        for (i, (name, pid)) in pids.iter().enumerate() {
            row[i] = rss_kib(*pid).unwrap_or_else(|| {
                panic!(
                    "{name} (pid {pid}) is gone after {:.0} s:\n{}",
                    started.elapsed().as_secs_f64(),
                    read_log(&dir, name)
                )
            });
        }
        rss.push((started.elapsed().as_secs_f64(), row));
        if rss.len().is_multiple_of(5) {
            let v = status_json(instance).1;
            // Once plant-sim has published its last sample, rt-loop ends the session (off,
            // from sample `seconds · 20 kHz + 1`) while plant-sim may still be writing its
            // summary: not a mode the loop left (CI saw it at 22 s of a 20 s soak).
            let session_over = v["rt_loop"]["last_seq"]
                .as_u64()
                .is_some_and(|q| q >= seconds * 20_000);
            if !session_over {
                check_mode(&v, started.elapsed().as_secs_f64());
            }
            last_status = v;
        }
    }

    if io_status.is_none() {
        io_status = io.terminate(Duration::from_secs(10));
    }
    assert!(
        io_status.is_some_and(|s| s.success()),
        "plant-sim: {io_status:?}\n{}",
        read_log(&dir, "plant-sim")
    );
    // the analyzer drains its queue, then everything stops cleanly
    std::thread::sleep(Duration::from_secs(1));
    let an_status = an.terminate(Duration::from_secs(10));
    let rt_status = rt.terminate(Duration::from_secs(10));
    let watch_status = watch.terminate(Duration::from_secs(10));
    let (rt_log, io_log) = (read_log(&dir, "rt-loop"), read_log(&dir, "plant-sim"));
    let an_out = read_stdout(&dir, "analyzer");
    assert!(
        an_status.is_some_and(|s| s.success()),
        "analyzer {an_status:?}\n{an_out}"
    );
    assert!(
        rt_status.is_some_and(|s| s.success()),
        "rt-loop {rt_status:?}\n{rt_log}"
    );
    assert!(watch_status.is_some(), "supervisor watch did not stop");

    let summary_line = an_out
        .lines()
        .rev()
        .find(|l| l.starts_with("analyzer: live:"))
        .unwrap_or_else(|| panic!("no analyzer summary:\n{an_out}"));
    let received = number_after(summary_line, "received ").unwrap();
    let analyzer_lost = number_after(summary_line, "lost ").unwrap();
    let cycles = number_after(&rt_log, "stopped after ").unwrap();
    let rt_misses = number_after(&rt_log, "deadline misses ").unwrap();
    let sensor_gaps = number_after(&rt_log, "sensor gaps ").unwrap();
    let telemetry_drops = number_after(&rt_log, "telemetry drops ").unwrap();
    let io_line = io_log
        .lines()
        .rev()
        .find(|l| l.contains("commands received"))
        .unwrap_or("");
    let io_misses = number_after(io_line, "deadline misses ").unwrap_or(0);
    let io_missing = number_after(io_line, "missing ").unwrap_or(0);
    // plant-sim: "done after N samples (PUBLISHED): ..."
    let io_published = number_after(io_line, "samples (")
        .unwrap_or_else(|| panic!("no samples published in plant-sim's report:\n{io_log}"));
    // every sample the controller ran over (answered, or caught up after a
    // stall) went into a batch; a last partial batch (< 20) is not published
    let caught_up = number_after(&rt_log, "caught up after a stall ").unwrap();
    let stepped = cycles + caught_up;
    let published = stepped / bus::TELEMETRY_BATCH_LEN as u64 * bus::TELEMETRY_BATCH_LEN as u64;
    let transit_lost = published.saturating_sub(received);

    let mut text = String::new();
    let _ = writeln!(
        text,
        "soak {seconds} s ({layout}), instance {instance}; {} RSS samples",
        rss.len()
    );
    let _ = writeln!(text, "{requests}");
    let base = rss.iter().find(|(t, _)| *t >= warm).map(|(_, r)| *r);
    let mut growth = [0i64; 4];
    for (i, (name, _)) in pids.iter().enumerate() {
        let first = rss.first().map_or(0, |(_, r)| r[i]);
        let max = rss.iter().map(|(_, r)| r[i]).max().unwrap_or(0);
        let last = rss.last().map_or(0, |(_, r)| r[i]);
        let at_warm = base.map_or(first, |b| b[i]);
        // Only while the session runs: plant-sim publishes its last sample no earlier than
        // `seconds` after it was started, and 0.5 s later the analyzer's flight recorder
        // takes the silence for a sensor loss and writes its window (CI saw the analyzer
        // 1.1 MiB larger at 21 s of a 20 s soak, plant-sim not yet exited).
        let max_after = rss
            .iter()
            .filter(|(t, _)| *t >= warm && *t <= seconds as f64)
            .map(|(_, r)| r[i])
            .max()
            .unwrap_or(at_warm);
        growth[i] = max_after as i64 - at_warm as i64;
        let _ = writeln!(
            text,
            "RSS {name:<10} first {first} KiB, at {warm:.0} s {at_warm} KiB, max {max} KiB, last {last} KiB, growth after warm-up {} KiB",
            growth[i]
        );
    }
    let _ = writeln!(
        text,
        "telemetry: rt-loop cycles {cycles} + {caught_up} caught up (published in full batches {published}), analyzer received {received}, lost in transit {transit_lost}; \
         analyzer's own gap count {analyzer_lost} (includes the {sensor_gaps} samples rt-loop never saw); rt-loop telemetry publish failures {telemetry_drops}"
    );
    let _ = writeln!(
        text,
        "deadline misses: rt-loop {rt_misses} of {cycles} cycles ({:.3} %), plant-sim ticks late {io_misses}, periods without a timely command {io_missing}",
        100.0 * rt_misses as f64 / cycles.max(1) as f64
    );
    let trips: Vec<&str> = rt_log
        .lines()
        .filter(|l| l.contains("safe state (0 A, mode off)"))
        .collect();
    let _ = writeln!(text, "trips to off: {} {trips:?}", trips.len());
    let _ = writeln!(
        text,
        "last status: mode {}, rt p99 period {} ns, round trip p99 {} ns",
        last_status["mode"],
        last_status["rt_loop"]["timing"]["period"]["p99_ns"],
        last_status["rt_loop"]["timing"]["round_trip"]["p99_ns"]
    );
    print!("{text}");
    let mut csv = String::from("t_s,rt_loop_kib,plant_sim_kib,analyzer_kib,supervisor_kib\n");
    for (t, r) in &rss {
        let _ = writeln!(csv, "{t:.1},{},{},{},{}", r[0], r[1], r[2], r[3]);
    }
    std::fs::write(out.join("rss.csv"), csv).unwrap();
    std::fs::write(out.join("summary.txt"), &text).unwrap();

    // the loop was soaked in its mode: no trip, and the only mode changes
    // rt-loop reports while plant-sim ran are the requested ones, the last
    // one `mode` (after plant-sim's end `supervisor watch` commands off, as
    // it must when the I/O process is gone: from a sample never published)
    assert!(
        trips.is_empty(),
        "the loop tripped to off\n{text}\n{rt_log}"
    );
    let changes: Vec<&str> = rt_log
        .lines()
        .filter_map(|l| l.strip_prefix("rt-loop: mode "))
        .filter_map(|l| l.split_once(" from sample "))
        .filter(|(_, from)| from.trim().parse::<u64>().is_ok_and(|n| n <= io_published))
        .map(|(m, _)| m)
        .collect();
    assert_eq!(
        changes.last().copied(),
        Some(mode.as_str()),
        "mode changes {changes:?}\n{rt_log}"
    );
    assert!(
        changes.len() <= steps.len(),
        "mode changes {changes:?}\n{rt_log}"
    );
    // the controller ran over every sample the I/O process published that
    // reached it, and nearly all reached it (see the module doc)
    assert_eq!(
        stepped + sensor_gaps,
        io_published,
        "rt-loop's answered + caught up + gaps against plant-sim's samples published\n{text}\n{io_line}"
    );
    assert!(
        io_published > 0 && sensor_gaps as f64 <= 0.01 * io_published as f64,
        "rt-loop ran over {stepped} of {io_published} samples published ({sensor_gaps} gaps)\n{text}"
    );
    assert!(
        received <= published,
        "the analyzer received more than rt-loop published"
    );
    assert!(
        (transit_lost as f64) <= TELEMETRY_LOSS_LIMIT * stepped as f64,
        "{transit_lost} telemetry samples lost of {stepped}\n{text}"
    );
    for (i, (name, _)) in pids.iter().enumerate() {
        assert!(
            growth[i] <= RSS_GROWTH_LIMIT_KIB as i64,
            "{name} grew by {} KiB after the warm-up\n{text}",
            growth[i]
        );
    }
    assert!(!snapshots.is_empty(), "no snapshot asked for\n{text}");
    for file in &snapshots {
        assert!(
            file.is_file(),
            "the snapshot's {} was not written\n{text}\n{an_out}",
            file.display()
        );
    }
    let left = clean_up_instance(instance);
    assert!(left.is_empty(), "left: {left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
