//! Helpers of the supervisor's process-level tests: the real rt-loop and plant-sim (the
//! release binaries `./test.sh` builds first, located by `testkit`), a process set per test
//! on its own instance, a long-running supervisor whose output a test reads line by line.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use supervisor::{ProcessState, Supervisor};
use testkit::{Proc, unique_instance};

/// The supervisor binary under test.
pub fn supervisor_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_supervisor"))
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
        let instance = unique_instance(tag);
        let dir = testkit::temp_dir(tag);
        let config = testkit::workspace().join("config/paper.toml");
        let config = config.to_str().expect("utf-8 path");
        let rt = Proc::spawn(
            "rt-loop",
            &testkit::set::rt_loop_args(&instance, &["--config", config]),
            &dir,
        );
        let io = Proc::spawn(
            "plant-sim",
            &testkit::set::plant_sim_args(&instance, &["--config", config]),
            &dir,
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
                    && s.io_process.state == ProcessState::Running
            },
            Duration::from_secs(60),
        ) {
            panic!(
                "the process set did not come up:\n{}\nrt-loop stderr:\n{}\nplant-sim stderr:\n{}",
                st.report(),
                set.rt.stderr_tail(),
                set.io.stderr_tail()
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
            self.rt.stderr_tail(),
            self.io.stderr_tail()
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
    let mut command = Command::new(supervisor_bin());
    command.args(args);
    testkit::process::run_command(command)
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
