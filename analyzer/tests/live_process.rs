//! `analyzer record` and `analyzer live` against a real process set
//! (rt-loop + plant-sim, the binaries `./test.sh` builds first, located by
//! `testkit`).
//!
//! plant-sim runs in lockstep: every sensor sample is answered by rt-loop, so
//! the telemetry's `seq` is contiguous by construction and every gap the
//! analyzer reports would be its own loss. Lockstep runs as fast as the two
//! processes go (about 7× real time here), which makes it the harder case for
//! the reader; with `--pace realtime` on a loaded 2-core machine rt-loop
//! itself misses sensor samples, and those gaps would (rightly) be counted.

use bus::{AnalysisKind, AnalysisRequest};
use recfile::{Column, Recording};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Children that are stopped (SIGTERM, then SIGKILL) on every path.
#[derive(Default)]
struct Children(Vec<(&'static str, Child)>);

impl Children {
    fn spawn(&mut self, name: &'static str, cmd: &mut Command) -> usize {
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        self.0.push((name, child));
        self.0.len() - 1
    }

    fn wait(&mut self, i: usize, timeout: Duration) -> std::process::ExitStatus {
        let end = Instant::now() + timeout;
        let (name, child) = &mut self.0[i];
        loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                return status;
            }
            assert!(
                Instant::now() < end,
                "{name} did not finish within {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop_all(&mut self) {
        for (_, child) in &mut self.0 {
            if child.try_wait().ok().flatten().is_none() {
                // SAFETY: kill(2) on our own child's pid.
                unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
            }
        }
        let end = Instant::now() + Duration::from_secs(3);
        for (_, child) in &mut self.0 {
            while child.try_wait().ok().flatten().is_none() && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
            if child.try_wait().ok().flatten().is_none() {
                let _ = child.kill();
                let _ = child.wait();
            }
        }
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        self.stop_all();
    }
}

fn log_file(dir: &Path, name: &str) -> Stdio {
    Stdio::from(std::fs::File::create(dir.join(name)).expect("log file"))
}

fn read(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}

#[test]
fn record_and_live_against_a_real_set() {
    let (rt_loop, plant_sim) = (testkit::bin("rt-loop"), testkit::bin("plant-sim"));
    let analyzer = env!("CARGO_BIN_EXE_analyzer");
    let instance = format!("lp{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("nanotrack-live-process-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("rec.npy");
    let mut children = Children::default();

    children.spawn(
        "rt-loop",
        Command::new(&rt_loop)
            .args([
                "--instance",
                &instance,
                "--sched",
                "other",
                "--mode",
                "analyze",
            ])
            .arg("--no-mlock")
            .current_dir(testkit::workspace())
            .stdout(log_file(&dir, "rt-loop.out"))
            .stderr(log_file(&dir, "rt-loop.err")),
    );
    let record = children.spawn(
        "analyzer record",
        Command::new(analyzer)
            .args([
                "record",
                "--instance",
                &instance,
                "--samples",
                "40000",
                "--out",
            ])
            .arg(&out)
            .stdout(log_file(&dir, "record.out"))
            .stderr(log_file(&dir, "record.err")),
    );
    // Let the recorder subscribe before the samples flow (it would also
    // start in the middle of the stream).
    std::thread::sleep(Duration::from_millis(1500));
    children.spawn(
        "plant-sim",
        Command::new(&plant_sim)
            .args([
                "--instance",
                &instance,
                "--pace",
                "lockstep",
                "--servo",
                "on",
            ])
            .args(["--sched", "other", "--duration", "3000", "--quiet"])
            .current_dir(testkit::workspace())
            .stdout(log_file(&dir, "plant-sim.out"))
            .stderr(log_file(&dir, "plant-sim.err")),
    );

    let status = children.wait(record, Duration::from_secs(120));
    let stdout = read(&dir, "record.out");
    let diagnostics = || {
        format!(
            "record: {stdout}{}\nrt-loop: {}\nplant-sim: {}",
            read(&dir, "record.err"),
            read(&dir, "rt-loop.err"),
            read(&dir, "plant-sim.err")
        )
    };
    assert!(status.success(), "{status}: {}", diagnostics());
    assert!(
        stdout.contains("recorded 40000 samples") && stdout.contains("lost 0 samples"),
        "{}",
        diagnostics()
    );
    let rec = Recording::from_table(recfile::read(&out).unwrap()).unwrap();
    assert_eq!(rec.len(), 40_000);
    let seq = rec.column(Column::Seq);
    assert!(
        seq.windows(2).all(|w| w[1] == w[0] + 1.0),
        "seq is not contiguous"
    );
    assert!(
        rec.column(Column::Mode).iter().all(|&m| m == 2.0),
        "mode analyze"
    );
    assert!(
        rec.column(Column::Flags).iter().all(|&f| f == 0.0),
        "no flag set"
    );

    // `analyzer live` on the same set, asked through the results service.
    let live = children.spawn(
        "analyzer live",
        Command::new(analyzer)
            .args([
                "live",
                "--instance",
                &instance,
                "--no-tui",
                "--duration",
                "15",
                "--flight-dir",
                dir.join("events").to_str().unwrap(),
            ])
            .stdout(log_file(&dir, "live.out"))
            .stderr(log_file(&dir, "live.err")),
    );
    // Asked until it holds the last second (a loaded machine runs the
    // simulated clock slower than real time; plant-sim skips deadlines).
    let asked = std::time::Instant::now();
    let mut requests = 0;
    let r = loop {
        requests += 1;
        std::thread::sleep(Duration::from_millis(500));
        let answer = analyzer::results::query(
            &instance,
            &AnalysisRequest::new(42, AnalysisKind::Rms).with_last_seconds(1.0),
            Duration::from_secs(10),
        );
        let timed_out = asked.elapsed() > Duration::from_secs(12);
        match answer {
            // Not serving yet: the analyzer is still starting.
            Err(e) if timed_out => panic!("{e}: {}", read(&dir, "live.err")),
            Err(_) => requests -= 1,
            Ok(r) if r.is_ok() || timed_out => break r,
            Ok(_) => {}
        }
    };
    assert!(r.is_ok(), "{r:?}");
    assert_eq!((r.request_id, r.samples, r.lost_samples), (42, 20_000, 0));
    assert!(r.rms.is_finite() && r.rms > 0.0, "{r:?}");
    let status = children.wait(live, Duration::from_secs(30));
    let live_out = read(&dir, "live.out");
    assert!(
        status.success(),
        "{status}: {live_out}{}",
        read(&dir, "live.err")
    );
    let summary = live_out.lines().last().unwrap_or_default();
    assert!(
        summary.contains("lost 0,") && summary.contains(&format!("served {requests} requests")),
        "{live_out}"
    );
    assert!(
        live_out
            .lines()
            .any(|l| l.contains("cpu ") && l.contains("mode analyze")),
        "{live_out}"
    );
    children.stop_all();
    let _ = std::fs::remove_dir_all(&dir);
}
