//! Helpers of the process-level tests: the rt-loop and plant-sim binaries (built here with
//! `cargo build` if they are missing), a process set per test on its own instance, children
//! that are killed when the guard drops (also when an assertion fails).

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use supervisor::{ProcessState, Supervisor};

/// Tests that run a real process set take this lock: each set spins two processes and the
/// machine may have only two cores.
pub static REAL_SET: Mutex<()> = Mutex::new(());

/// Serialises the process-level tests of this binary (a failed test does not block the rest).
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    REAL_SET.lock().unwrap_or_else(|e| e.into_inner())
}

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("supervisor/ lives in the workspace")
        .to_path_buf()
}

/// `target/<profile>` of this test executable (`target/<profile>/deps/<test>`).
pub fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("the test executable lives in target/<profile>/deps")
        .to_path_buf()
}

/// The rt-loop and plant-sim binaries of this test's profile. Runs
/// `cargo build -p rt-loop -p plant-sim` (same profile, same target directory) once per test
/// binary: it builds them if they are missing, and rebuilds binaries older than their sources
/// (a stale pair may speak another contract); when they are up to date it is a no-op.
pub fn binaries() -> (PathBuf, PathBuf) {
    static BUILT: Mutex<bool> = Mutex::new(false);
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    let dir = profile_dir();
    let (rt, io) = (dir.join("rt-loop"), dir.join("plant-sim"));
    if *built {
        return (rt, io);
    }
    let profile = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("debug")
        .to_owned();
    let target_dir = dir.parent().expect("target dir").to_path_buf();
    let mut cmd = Command::new(option_env!("CARGO").unwrap_or("cargo"));
    cmd.args(["build", "-p", "rt-loop", "-p", "plant-sim"]);
    match profile.as_str() {
        "debug" => {}
        "release" => {
            cmd.arg("--release");
        }
        other => {
            cmd.args(["--profile", other]);
        }
    }
    eprintln!(
        "cargo build -p rt-loop -p plant-sim ({profile}) into {}{}",
        target_dir.display(),
        if rt.exists() && io.exists() {
            ""
        } else {
            " (missing)"
        }
    );
    let status = cmd
        .current_dir(workspace())
        .env("CARGO_TARGET_DIR", &target_dir)
        .status()
        .expect("running cargo build");
    assert!(
        status.success(),
        "cargo build -p rt-loop -p plant-sim failed: {status}"
    );
    assert!(
        rt.exists() && io.exists(),
        "cargo build succeeded but {} / {} are missing",
        rt.display(),
        io.display()
    );
    *built = true;
    (rt, io)
}

/// The supervisor binary under test.
pub fn supervisor_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_supervisor"))
}

/// An instance name no other test or run uses.
pub fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "sv{tag}{}x{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A child process, SIGKILLed and reaped on drop.
#[derive(Debug)]
pub struct Proc {
    /// For messages.
    pub name: String,
    /// Its stderr log.
    pub log: PathBuf,
    child: Option<Child>,
}

impl Proc {
    /// Spawns `bin` with `args` in the workspace root, stdout discarded, stderr to `log`.
    pub fn spawn(name: &str, bin: &Path, args: &[&str], log: PathBuf) -> Self {
        let stderr = std::fs::File::create(&log).expect("log file");
        let child = Command::new(bin)
            .args(args)
            .current_dir(workspace())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {}: {e}", bin.display()));
        Self {
            name: name.to_owned(),
            log,
            child: Some(child),
        }
    }

    /// The pid.
    pub fn pid(&self) -> i32 {
        self.child.as_ref().map_or(0, |c| c.id() as i32)
    }

    /// SIGKILL now (not reaped: see [`Proc::reap`]).
    pub fn kill(&mut self) {
        if let Some(c) = self.child.as_mut() {
            c.kill().expect("kill");
        }
    }

    /// SIGTERM, wait up to `timeout`, then SIGKILL; reaped either way.
    pub fn terminate(&mut self, timeout: Duration) {
        let Some(mut c) = self.child.take() else {
            return;
        };
        // SAFETY: kill(2) on our own, not yet reaped child; no memory is involved.
        unsafe {
            libc::kill(c.id() as i32, libc::SIGTERM);
        }
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(_)) = c.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = c.kill();
        let _ = c.wait();
    }

    /// Waits for the killed child.
    pub fn reap(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.wait();
        }
    }

    /// The stderr log so far (the last 4 kB).
    pub fn stderr(&self) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let start = text.len().saturating_sub(4096);
        let start = (start..text.len())
            .find(|&i| text.is_char_boundary(i))
            .unwrap_or(text.len());
        text[start..].to_owned()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// rt-loop and plant-sim (real time, SCHED_OTHER) on a fresh instance.
#[derive(Debug)]
pub struct RealSet {
    /// The instance.
    pub instance: String,
    /// rt-loop.
    pub rt: Proc,
    /// plant-sim.
    pub io: Proc,
    dir: PathBuf,
}

impl RealSet {
    /// Starts both and waits (up to 60 s) until a supervisor sees both running.
    pub fn start(tag: &str) -> Self {
        let (rt_bin, io_bin) = binaries();
        let instance = unique_instance(tag);
        let dir = std::env::temp_dir().join(format!("supervisor-test-{instance}"));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let config = workspace().join("config/paper.toml");
        let config = config.to_str().expect("utf-8 path");
        // sleep-spin: the two loops do not take both cores of a small machine entirely
        let rt = Proc::spawn(
            "rt-loop",
            &rt_bin,
            &[
                "--config",
                config,
                "--instance",
                &instance,
                "--sched",
                "other",
                "--wait",
                "sleep-spin",
                "--no-mlock",
            ],
            dir.join("rt-loop.stderr"),
        );
        let io = Proc::spawn(
            "plant-sim",
            &io_bin,
            &[
                "--config",
                config,
                "--instance",
                &instance,
                "--pace",
                "realtime",
                "--sched",
                "other",
                "--wait",
                "sleep-spin",
            ],
            dir.join("plant-sim.stderr"),
        );
        let set = RealSet {
            instance,
            rt,
            io,
            dir,
        };
        let mut sup = set.supervisor();
        if let Err(st) = sup.wait_for(
            |s| {
                s.rt_loop.state == ProcessState::Running
                    && s.plant_sim.state == ProcessState::Running
            },
            Duration::from_secs(60),
        ) {
            panic!(
                "the process set did not come up:\n{}\nrt-loop stderr:\n{}\nplant-sim stderr:\n{}",
                st.report(),
                set.rt.stderr(),
                set.io.stderr()
            );
        }
        set
    }

    /// A supervisor connected to the set.
    pub fn supervisor(&self) -> Supervisor {
        Supervisor::connect(&self.instance).expect("connect")
    }

    /// Both logs, for failure messages.
    pub fn logs(&self) -> String {
        format!(
            "rt-loop stderr:\n{}\nplant-sim stderr:\n{}",
            self.rt.stderr(),
            self.io.stderr()
        )
    }
}

impl Drop for RealSet {
    fn drop(&mut self) {
        // a clean stop where possible (the processes remove their shared memory), SIGKILL
        // after 5 s; then the dead nodes of the instance (killed on purpose by a test) are
        // cleaned up by opening it once more
        self.rt.terminate(Duration::from_secs(5));
        self.io.terminate(Duration::from_secs(5));
        let _ = bus::Bus::open(&self.instance, bus::Role::Tool);
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// Runs the supervisor binary to completion: (exit code, stdout, stderr).
pub fn run_supervisor(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(supervisor_bin())
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("running supervisor");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A long-running supervisor (e.g. `watch`) whose stdout lines arrive, time-stamped, on a
/// channel; killed on drop.
pub struct Watcher {
    /// The child.
    pub proc: Child,
    /// (arrival time, line).
    pub lines: Receiver<(Instant, String)>,
    /// Everything received so far.
    pub seen: Vec<String>,
}

impl Watcher {
    /// Spawns the supervisor with `args`.
    pub fn spawn(args: &[&str]) -> Self {
        let mut proc = Command::new(supervisor_bin())
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("spawning supervisor");
        let stdout = proc.stdout.take().expect("piped stdout");
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send((Instant::now(), line)).is_err() {
                    break;
                }
            }
        });
        Self {
            proc,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// Waits up to `timeout` for a line containing every one of `needles`; returns its
    /// arrival time.
    pub fn expect(&mut self, needles: &[&str], timeout: Duration) -> Instant {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok((t, line)) => {
                    let hit = needles.iter().all(|n| line.contains(n));
                    self.seen.push(line);
                    if hit {
                        return t;
                    }
                }
                Err(_) => panic!(
                    "no line with {needles:?} within {timeout:?}; watch printed:\n{}",
                    self.seen.join("\n")
                ),
            }
        }
    }
}

impl Watcher {
    /// Ctrl-C equivalent (SIGINT); waits up to 5 s for the exit status (SIGKILL after that).
    pub fn interrupt(&mut self) -> Option<i32> {
        // SAFETY: kill(2) on our own, not yet reaped child; no memory is involved.
        unsafe {
            libc::kill(self.proc.id() as i32, libc::SIGINT);
        }
        let end = Instant::now() + Duration::from_secs(5);
        while Instant::now() < end {
            if let Ok(Some(status)) = self.proc.try_wait() {
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.proc.kill();
        let _ = self.proc.wait();
        None
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        if let Ok(None) = self.proc.try_wait() {
            let _ = self.interrupt();
        }
    }
}
