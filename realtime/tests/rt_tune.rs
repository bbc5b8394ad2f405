//! `rt-tune` against a fake root tree (never the real /proc tunables; the
//! holders' liveness is read from the real /proc, as their pids are real).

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

/// A background job of a script starts with SIGINT ignored, and exec keeps that;
/// the holder forwards SIGINT, so its command must start with the default action
/// (a tuned `./run.sh --headless &` ran on after `kill -INT`: bash cannot trap a
/// signal ignored at its entry).
#[test]
fn a_forwarded_sigint_reaches_a_command_started_from_a_background_job() {
    use std::os::unix::process::CommandExt;
    let root = fake_root("sigint-ignored");
    let mut holder = Command::new(BIN);
    holder.args(["hold", "--quiet", "--root"]).arg(&root).args([
        "--",
        "sh",
        "-c",
        "trap 'exit 7' INT; while :; do sleep 0.05; done",
    ]);
    // SAFETY: signal is async-signal-safe; the hook runs in the forked child.
    unsafe {
        holder.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_IGN);
            Ok(())
        });
    }
    let mut child = holder.spawn().unwrap();
    let t0 = Instant::now();
    while rt_runtime(&root) != "-1" {
        assert!(t0.elapsed() < Duration::from_secs(10), "never applied");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(200));
    // SAFETY: kill has no memory-safety preconditions; the pid is our child.
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = child.kill();
            panic!("the command ignored the forwarded SIGINT");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(7), "the command's INT trap ran");
    assert_eq!(rt_runtime(&root), "950000");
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
    let _ = std::fs::remove_dir_all(empty);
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

// ---- records, lost holders, guardians, conflicts (issue 13) -----------------

fn fake_cpuset(root: &Path) {
    let cpuset = root.join(realtime::shield::CPUSET_V1);
    std::fs::create_dir_all(&cpuset).unwrap();
    std::fs::write(cpuset.join("cpuset.cpus"), "0-1\n").unwrap();
    std::fs::write(cpuset.join("cpuset.mems"), "0\n").unwrap();
    std::fs::write(cpuset.join("tasks"), "").unwrap();
}

fn record(root: &Path, instance: &str) -> Option<serde_json::Value> {
    let path = root.join(format!("run/nanotrack/tune-{instance}.json"));
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// `rt-tune hold --root ROOT --instance INSTANCE [EXTRA] -- sleep 30`, once
/// it is applied and recorded (each test waits for or kills it).
#[allow(clippy::zombie_processes)]
fn holder(root: &Path, instance: &str, extra: &[&str]) -> (std::process::Child, serde_json::Value) {
    let child = Command::new(BIN)
        .args(["hold", "--quiet", "--root"])
        .arg(root)
        .args(["--instance", instance])
        .args(extra)
        .args(["--", "sleep", "30"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        if rt_runtime(root) == "-1"
            && let Some(r) = record(root, instance)
        {
            // The command runs once the tuning is applied.
            std::thread::sleep(Duration::from_millis(50));
            return (child, r);
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "never applied");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn kill(pid: u64) {
    assert!(pid > 1, "refusing to signal pid {pid}");
    // SAFETY: kill(2) on a pid of a process this test started.
    unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
}

/// The pid of `sleep` below `parent`.
fn sleep_below(parent: u32) -> Option<u32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let ppid: u32 = stat[stat.rfind(')')? + 1..]
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()?;
        (ppid == parent && stat.contains("(sleep)")).then_some(pid)
    })
}

/// SIGKILL of the holder, its guardian and its command: nothing restores.
fn lose(child: &mut std::process::Child, rec: &serde_json::Value) {
    if let Some(g) = rec["guardian_pid"].as_u64() {
        kill(g);
    }
    let sleep = sleep_below(child.id());
    child.kill().unwrap();
    child.wait().unwrap();
    if let Some(s) = sleep {
        kill(u64::from(s));
    }
    std::thread::sleep(Duration::from_millis(100));
}

#[test]
fn a_lost_holder_is_restored_by_the_next_hold_not_taken_for_its_baseline() {
    let root = fake_root("lost");
    let (mut a, rec) = holder(&root, "a", &[]);
    assert_eq!(rec["pid"].as_u64(), Some(u64::from(a.id())));
    assert!(rec["guardian_pid"].as_u64().is_some(), "{rec}");
    lose(&mut a, &rec);
    assert_eq!(rt_runtime(&root), "-1", "what a lost holder leaves");

    let file = root.join(paths::RT_RUNTIME);
    let out = Command::new(BIN)
        .args(["hold", "--root"])
        .arg(&root)
        .args(["--instance", "b", "--", "cat"])
        .arg(&file)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    assert_eq!(String::from_utf8_lossy(&out.stdout), "-1\n", "{stderr}");
    assert!(
        stderr.contains("instance a") && stderr.contains("gone"),
        "{stderr}"
    );
    assert!(
        stderr.contains("sched_rt_runtime_us 950000 -> -1"),
        "{stderr}"
    );
    assert_eq!(rt_runtime(&root), "950000", "{stderr}");
    assert!(record(&root, "a").is_none() && record(&root, "b").is_none());
    assert!(!root.join("run/nanotrack/machine.json").exists());
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn restore_puts_back_what_a_lost_holder_left_and_is_idempotent() {
    let root = fake_root("restore");
    let (mut a, rec) = holder(&root, "lost-one", &[]);
    lose(&mut a, &rec);
    let restore = || {
        let out = Command::new(BIN)
            .args(["restore", "--root"])
            .arg(&root)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, text) = restore();
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("instance lost-one"), "{text}");
    assert!(text.contains("sched_rt_runtime_us -> 950000"), "{text}");
    assert_eq!(rt_runtime(&root), "950000");
    let (code, again) = restore();
    assert_eq!(code, Some(0), "{again}");
    assert!(again.contains("nothing to restore"), "{again}");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn the_guardian_restores_a_killed_holder_and_the_command_gets_sigterm() {
    let root = fake_root("guardian");
    let (mut a, _) = holder(&root, "a", &[]);
    let sleep = sleep_below(a.id()).expect("the command runs");
    a.kill().unwrap(); // rt-tune alone
    a.wait().unwrap();
    let t0 = Instant::now();
    while rt_runtime(&root) != "950000" || Path::new(&format!("/proc/{sleep}")).exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "5 s after rt-tune was SIGKILLed: sched_rt_runtime_us {}, command alive {}",
            rt_runtime(&root),
            Path::new(&format!("/proc/{sleep}")).exists()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(record(&root, "a").is_none());
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn holders_share_rt_throttling_and_a_shielded_core_or_instance_is_refused() {
    let root = fake_root("share");
    fake_cpuset(&root);
    let (mut a, _) = holder(&root, "a", &["--shield-core", "1"]);
    let cpuset = root.join(realtime::shield::CPUSET_V1);
    assert!(cpuset.join("nanotrack-system").is_dir());
    let hold = |args: &[&str]| {
        let out = Command::new(BIN)
            .args(["hold", "--root"])
            .arg(&root)
            .args(args)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, text) = hold(&["--instance", "b", "--shield-core", "1", "--", "true"]);
    assert_eq!(code, Some(3), "{text}");
    assert!(
        text.contains("core 1 is already shielded for instance a"),
        "{text}"
    );
    let (code, text) = hold(&["--instance", "a", "--", "true"]);
    assert_eq!(code, Some(3), "{text}");
    assert!(text.contains("already tuned"), "{text}");
    // No shield: it shares RT throttling and leaves it to the last holder.
    let (code, text) = hold(&["--instance", "c", "--", "true"]);
    assert_eq!(code, Some(0), "{text}");
    assert!(text.contains("another holder"), "{text}");
    assert_eq!(rt_runtime(&root), "-1");
    assert!(record(&root, "a").is_some());
    // SAFETY: kill(2) on our child.
    unsafe { libc::kill(a.id() as libc::pid_t, libc::SIGTERM) };
    a.wait().unwrap();
    assert_eq!(rt_runtime(&root), "950000");
    std::fs::remove_dir_all(root).unwrap();
}

#[test]
fn help_after_a_command_is_the_usage_and_after_the_separator_is_the_commands() {
    for command in ["report", "hold", "restore"] {
        let out = Command::new(BIN)
            .args([command, "--help"])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(0), "rt-tune {command} --help");
        assert!(stdout.contains("rt-tune restore [--root DIR]"), "{stdout}");
    }
    // After `--` it is CMD's: hold runs CMD with it and changes nothing else.
    let root = fake_root("helpcmd");
    let out = Command::new(BIN)
        .arg("hold")
        .arg("--root")
        .arg(&root)
        .args([
            "--quiet",
            "--",
            "sh",
            "-c",
            "echo \"cmd got $1\"",
            "sh",
            "--help",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0));
    assert_eq!(String::from_utf8_lossy(&out.stdout), "cmd got --help\n");
    assert_eq!(rt_runtime(&root), "950000");
    std::fs::remove_dir_all(root).unwrap();
}
