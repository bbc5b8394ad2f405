//! Smoke test of every `latency-bench` mode with tiny durations: each stage
//! runs, writes its summary and its HdrHistogram log, the report reads them
//! back, and bad input is refused. No timing is asserted (machine timing is
//! measured by `bench/latency.sh`, never in a test).
//!
//! The cyclictest stage needs rt-tests' `cyclictest` (Debian `rt-tests`;
//! `.ci/run` installs it). Without it the test fails, unless
//! `NANOTRACK_SKIP_CYCLICTEST=1` is set: then it checks that the stage names
//! what to install, and runs the stage and the report against a stand-in
//! `cyclictest` that prints a known histogram, so the report is still checked.

use latency_bench::summary::StageSummary;
use realtime::timing::read_hlog_by_tag;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const EXE: &str = env!("CARGO_BIN_EXE_latency-bench");

/// A scratch directory removed on drop.
struct Scratch(PathBuf);
impl Scratch {
    fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("lbtest-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
}
impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A child killed on drop (also when an assertion fails).
struct Guard(Option<Child>);
impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The opt-out of the real cyclictest (see the module doc).
const SKIP_CYCLICTEST: &str = "NANOTRACK_SKIP_CYCLICTEST";

/// Runs `latency-bench ARGS`, killing it after `timeout`.
fn run(args: &[&str], timeout: Duration) -> Output {
    run_with_path(args, timeout, None)
}

/// As [`run`], with `dir` first on `PATH` when given.
fn run_with_path(args: &[&str], timeout: Duration, dir: Option<&Path>) -> Output {
    let mut command = Command::new(EXE);
    if let Some(dir) = dir {
        let path = std::env::var_os("PATH").unwrap_or_default();
        let mut paths = vec![dir.to_path_buf()];
        paths.extend(std::env::split_paths(&path));
        command.env("PATH", std::env::join_paths(paths).unwrap());
    }
    let child = command
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut guard = Guard(Some(child));
    let t0 = Instant::now();
    loop {
        let c = guard.0.as_mut().unwrap();
        if c.try_wait().unwrap().is_some() {
            return guard.0.take().unwrap().wait_with_output().unwrap();
        }
        assert!(t0.elapsed() < timeout, "latency-bench {args:?} hung");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn ok(args: &[&str]) -> Output {
    let out = run(args, Duration::from_secs(60));
    assert_eq!(
        out.status.code(),
        Some(0),
        "latency-bench {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn hlog_has(path: &Path, tag: &str) -> u64 {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let tags = read_hlog_by_tag(&bytes).unwrap();
    tags.get(tag)
        .unwrap_or_else(|| panic!("{}: no tag {tag}", path.display()))
        .0
        .len()
}

fn samples(dir: &Path, stage: &str, hist: &str) -> u64 {
    let s = StageSummary::read(dir, stage).unwrap();
    s.histograms
        .get(hist)
        .unwrap_or_else(|| panic!("{stage}: no {hist}: {s:?}"))
        .samples
}

#[test]
fn bad_input_is_refused_with_status_2_or_1() {
    for args in [
        &["pacing", "--duration", "0", "--out", "/tmp"][..],
        &["pacing", "--duration", "abc", "--out", "/tmp"][..],
        &[
            "ping-pong",
            "--transport",
            "carrier-pigeon",
            "--out",
            "/tmp",
        ][..],
        &[
            "pacing",
            "--out",
            "/tmp",
            "--priority",
            "0",
            "--sched",
            "fifo",
        ][..],
    ] {
        let out = run(args, Duration::from_secs(10));
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains("--duration") || err.contains("--transport") || err.contains("--priority"),
            "{args:?}: {err}"
        );
    }
    // A report of a directory without stage results names the missing file.
    let empty = Scratch::new("empty");
    let out = run(
        &["report", "--dir", empty.0.to_str().unwrap()],
        Duration::from_secs(10),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("process_set.json"), "{err}");
}

#[test]
fn every_stage_and_the_report_run_with_tiny_durations() {
    let scratch = Scratch::new("stages");
    let dir = scratch.0.to_str().unwrap();
    let bin = Path::new(EXE).parent().unwrap();
    for b in ["rt-loop", "plant-sim"] {
        assert!(
            bin.join(b).exists(),
            "{b} is missing in {}: build the binaries first (./test.sh does)",
            bin.display()
        );
    }

    ok(&["pacing", "--duration", "0.2", "--out", dir]);
    // Counts, not timing: on a loaded machine a loop may get few ticks.
    assert!(samples(&scratch.0, "bare_pacing", "lateness") > 0);
    assert!(hlog_has(&scratch.0.join("bare_pacing.hlog"), "lateness") > 0);
    let alone = StageSummary::read(&scratch.0, "bare_pacing").unwrap();
    assert_eq!(alone.cpu.len(), 1, "{:?}", alone.cpu);

    // Beside a busy RT core (the like of the set's controller): the stage says so, and the
    // spinning thread's CPU is its own entry, not counted as the loop's.
    ok(&[
        "pacing",
        "--duration",
        "1",
        "--out",
        dir,
        "--core",
        "0",
        "--busy-core",
        "1",
    ]);
    let beside = StageSummary::read(&scratch.0, "bare_pacing").unwrap();
    assert!(
        beside.setup.contains("busy core 1 (SCHED_OTHER, spinning)"),
        "{}",
        beside.setup
    );
    let cpu = |name: &str| {
        beside
            .cpu
            .iter()
            .find(|c| c.process == name)
            .map(|c| c.percent_of_core)
            .unwrap_or_else(|| panic!("no CPU of {name}: {:?}", beside.cpu))
    };
    // A spinning thread and a spinning loop: each near a core, neither near two (loose
    // bounds, a loaded host still meets them; /proc counts in 10 ms ticks).
    for name in ["latency-bench", "busy core"] {
        let percent = cpu(name);
        assert!((30.0..=130.0).contains(&percent), "{name}: {percent} %");
    }
    let same = run(
        &[
            "pacing",
            "--duration",
            "0.2",
            "--out",
            dir,
            "--core",
            "0",
            "--busy-core",
            "0",
        ],
        Duration::from_secs(10),
    );
    let err = String::from_utf8_lossy(&same.stderr);
    assert_eq!(same.status.code(), Some(2), "{err}");
    assert!(err.contains("--busy-core 0: the loop's own core"), "{err}");

    for (transport, stage) in [
        ("iceoryx2", "iceoryx2_raw"),
        ("uds", "uds"),
        ("uds-blocking", "uds_blocking"),
    ] {
        ok(&[
            "ping-pong",
            "--transport",
            transport,
            "--duration",
            "1",
            "--out",
            dir,
        ]);
        // The pong answered: round trips were measured over the transport.
        assert!(samples(&scratch.0, stage, "round_trip") > 0, "{stage}");
        assert!(samples(&scratch.0, stage, "lateness") > 0, "{stage}");
        let hlog = scratch.0.join(format!("{stage}.hlog"));
        assert!(hlog_has(&hlog, "round_trip") > 0);
        assert!(hlog_has(&hlog, "reaction") > 0);
        let s = StageSummary::read(&scratch.0, stage).unwrap();
        assert_eq!(s.cpu.len(), 2, "ping and pong CPU: {s:?}");
    }

    ok(&[
        "process-set",
        "--bin",
        bin.to_str().unwrap(),
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../config/paper.toml"),
        "--duration",
        "1",
        "--out",
        dir,
    ]);
    let set = StageSummary::read(&scratch.0, "process_set").unwrap();
    assert!(set.histograms["reaction"].samples > 0, "{set:?}");
    assert!(set.histograms["rt_loop.period"].samples > 0, "{set:?}");
    assert!(set.counters.contains_key("plant_sim_commands_missing"));
    assert!(set.counters.contains_key("rt_loop_late_commands"));
    assert_eq!(set.cpu.len(), 2, "{set:?}");

    let cyclic_args = ["cyclictest", "--duration", "1", "--out", dir];
    let have_cyclictest = Command::new("cyclictest")
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    let stand_in = if have_cyclictest {
        None
    } else {
        assert_eq!(
            std::env::var(SKIP_CYCLICTEST).as_deref(),
            Ok("1"),
            "cyclictest is missing: install rt-tests (apt-get install rt-tests; .ci/run does), \
             or set {SKIP_CYCLICTEST}=1 to check the report against a stand-in"
        );
        // Without rt-tests the stage says what to install.
        let cyclic = run(&cyclic_args, Duration::from_secs(30));
        let err = String::from_utf8_lossy(&cyclic.stderr);
        assert_eq!(cyclic.status.code(), Some(1), "{err}");
        assert!(err.contains("rt-tests"), "{err}");
        // A stand-in with cyclictest's -h output: 150 wake-ups at 1 µs, 40
        // at 2 µs, 9 at 57 µs, one overflow at the 25 ms maximum.
        let bin_dir = scratch.0.join("stand-in");
        std::fs::create_dir_all(&bin_dir).unwrap();
        let script = bin_dir.join("cyclictest");
        std::fs::write(
            &script,
            "#!/bin/sh\n/bin/cat <<'EOF'\n000000 000000\n000001 000150\n000002 000040\n\
             000057 000009\n# Total: 000000200\n# Min Latencies: 00001\n\
             # Avg Latencies: 00002\n# Max Latencies: 25000\n# Histogram Overflows: 00001\nEOF\n",
        )
        .unwrap();
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
        eprintln!(
            "note: cyclictest missing, {SKIP_CYCLICTEST}=1: the report is checked against a stand-in"
        );
        Some(bin_dir)
    };
    let cyclic = run_with_path(&cyclic_args, Duration::from_secs(30), stand_in.as_deref());
    assert_eq!(
        cyclic.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&cyclic.stderr)
    );
    assert!(samples(&scratch.0, "cyclictest", "latency") > 0);
    if stand_in.is_some() {
        let c = StageSummary::read(&scratch.0, "cyclictest").unwrap();
        let d = c.histograms["latency"];
        assert_eq!(d.samples, 200, "{c:?}");
        // HdrHistogram quantiles: the 100th of 200 is a 1 µs wake-up, the
        // maximum the overflow recorded at 25 ms
        assert!((1_000..1_010).contains(&d.p50_ns), "{d:?}");
        assert!((25_000_000..25_100_000).contains(&d.max_ns), "{d:?}");
    }

    let json = scratch.0.join("report.json");
    let out = ok(&["report", "--dir", dir, "--json", json.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("== ratios"), "{text}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "rt_loop_period",
        "rt_loop_round_trip",
        "bare_pacing",
        "cyclictest",
        "iceoryx2_raw_round_trip",
        "uds_round_trip",
    ] {
        let e = &report[key];
        for field in ["p50_ns", "p99_ns", "p999_ns", "p9999_ns", "max_ns"] {
            assert!(e[field].is_u64(), "{key}.{field}: {report}");
        }
        assert!(e["samples"].as_u64().unwrap() > 0, "{key}: {report}");
    }
    for ratio in [
        "period_p99_over_bare_pacing",
        "period_p999_over_bare_pacing",
        "period_p99_over_cyclictest",
        "round_trip_p50_over_iceoryx2_raw",
        "round_trip_p99_over_iceoryx2_raw",
        "io_tick_p99_over_bare_pacing",
        "uds_p50_over_ours",
    ] {
        assert!(
            report["ratios"][ratio]["value"].is_number(),
            "{ratio}: {report}"
        );
    }
    // The stages written flat are one round; the round trip is taken apart into hops.
    assert_eq!(report["rounds"], 1);
    for hop in [
        "io_publish",
        "transport",
        "compute",
        "command_hop",
        "sum_of_hops",
    ] {
        let key = format!("{hop}_p50_us");
        assert!(
            report["round_trip_profile"][&key]["median"]
                .as_f64()
                .unwrap()
                > 0.0,
            "{key}: {report}"
        );
    }
    assert!(report["deadline_misses"].is_object());
    assert!(report["warnings"].is_object());
    for ext in ["svg", "png"] {
        let p = scratch.0.join(format!("latency-percentiles.{ext}"));
        assert!(
            std::fs::metadata(&p).unwrap().len() > 1000,
            "{}",
            p.display()
        );
    }
}
