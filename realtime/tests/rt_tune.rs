//! `rt-tune` against a fake root tree (never the real /proc).

use realtime::environment::{DMA_LATENCY_DEFAULT_US, paths, write_fake};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_rt-tune");

fn fake_root(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "rt-tune-it-{tag}-{}-{}",
        std::process::id(),
        realtime::monotonic_ns()
    ));
    write_fake(&d, paths::RT_RUNTIME, b"950000\n").unwrap();
    write_fake(&d, paths::RT_PERIOD, b"1000000\n").unwrap();
    write_fake(
        &d,
        paths::CPU_DMA_LATENCY,
        &DMA_LATENCY_DEFAULT_US.to_ne_bytes(),
    )
    .unwrap();
    write_fake(&d, paths::ONLINE, b"0-1\n").unwrap();
    write_fake(&d, paths::PROC_VERSION, b"Linux #1 SMP PREEMPT_DYNAMIC\n").unwrap();
    d
}

fn rt_runtime(root: &Path) -> String {
    std::fs::read_to_string(root.join(paths::RT_RUNTIME))
        .unwrap()
        .trim()
        .to_string()
}

#[test]
fn hold_applies_runs_and_restores_with_exit_status() {
    let root = fake_root("hold");
    let file = root.join(paths::RT_RUNTIME);
    let out = Command::new(BIN)
        .arg("hold")
        .arg("--root")
        .arg(&root)
        .arg("--")
        .arg("sh")
        .arg("-c")
        .arg(format!("cat {}; exit 7", file.display()))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(7), "{stdout}\n{stderr}");
    assert_eq!(stdout, "-1\n");
    assert!(
        stderr.contains("sched_rt_runtime_us 950000 -> -1"),
        "{stderr}"
    );
    assert_eq!(rt_runtime(&root), "950000");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn child_starts_with_empty_signal_mask() {
    let root = fake_root("mask");
    // grep (unlike sh) does not reset its signal mask itself.
    let out = Command::new(BIN)
        .args(["hold", "--quiet", "--root"])
        .arg(&root)
        .args(["--", "grep", "SigBlk", "/proc/self/status"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(stdout.trim(), "SigBlk:\t0000000000000000");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn hold_restores_on_sigterm_and_forwards_it() {
    let root = fake_root("sigterm");
    let mut child = Command::new(BIN)
        .args(["hold", "--quiet", "--root"])
        .arg(&root)
        .args(["--", "sleep", "30"])
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while rt_runtime(&root) != "-1" {
        assert!(t0.elapsed() < Duration::from_secs(10), "never applied");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: kill has no memory-safety preconditions; the pid is our child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    let st = child.wait().unwrap();
    assert!(t0.elapsed() < Duration::from_secs(10));
    assert_eq!(st.code(), Some(128 + libc::SIGTERM));
    assert_eq!(rt_runtime(&root), "950000");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn hold_missing_command_and_refused_steps() {
    let empty = std::env::temp_dir().join(format!("rt-tune-it-empty-{}", std::process::id()));
    let out = Command::new(BIN)
        .args(["hold", "--root"])
        .arg(&empty)
        .args(["--", "true"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert_eq!(stderr.matches("warning").count(), 2, "{stderr}");

    let root = fake_root("nocmd");
    let out = Command::new(BIN)
        .args(["hold", "--root"])
        .arg(&root)
        .args(["--", "/nonexistent/command"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(127));
    assert_eq!(rt_runtime(&root), "950000");
    let out = Command::new(BIN).args(["hold"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn report_prints_environment_and_warnings() {
    let root = fake_root("report");
    let out = Command::new(BIN)
        .args(["report", "--fifo-spin", "--core", "1", "--root"])
        .arg(&root)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(stdout.contains("sched_rt_runtime_us : 950000"), "{stdout}");
    assert!(stdout.contains("warning: RT throttling active"), "{stdout}");
    std::fs::remove_dir_all(root).unwrap();
}
