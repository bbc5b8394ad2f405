//! Children of a test and their logs. A [`Proc`] signals only its own child, never a pid
//! it did not spawn, and kills and reaps it when it drops (also when an assertion fails).

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::bins::{bin, workspace};

/// A child process that is killed (SIGKILL) and reaped when dropped.
#[derive(Debug)]
pub struct Proc {
    /// What it is, for messages.
    pub name: String,
    /// Its stderr log (`<label>.stderr`; stdout goes to `<label>.stdout` beside it).
    pub log: PathBuf,
    child: Option<Child>,
    /// Its pid, also after it was reaped (never 0).
    pid: u32,
}

impl Proc {
    /// Spawns `bin(name)` with `args` in the workspace root, stderr to a
    /// file under `log_dir` (read it with [`read_log`]).
    pub fn spawn<S: AsRef<OsStr>>(name: &str, args: &[S], log_dir: &Path) -> Self {
        Self::spawn_as(name, name, args, log_dir)
    }

    /// As [`Proc::spawn`], logging to `<label>.stderr` and `<label>.stdout`
    /// (e.g. a restarted process gets its own log).
    pub fn spawn_as<S: AsRef<OsStr>>(label: &str, name: &str, args: &[S], log_dir: &Path) -> Self {
        Self::spawn_niced(label, name, args, log_dir, 0)
    }

    /// As [`Proc::spawn_as`], at nice level `nice` (run.sh starts the
    /// analyzer and the supervisor at nice 19 beside the two loops).
    pub fn spawn_niced<S: AsRef<OsStr>>(
        label: &str,
        name: &str,
        args: &[S],
        log_dir: &Path,
        nice: i32,
    ) -> Self {
        Self::spawn_in(label, name, args, log_dir, nice, None)
    }

    /// As [`Proc::spawn_niced`], started inside the cgroup-v1 cpuset
    /// `cpuset` when given (the one `rt-tune hold --shield-core` names in
    /// `NANOTRACK_RT_CPUSET`: the only one that still has the RT core), as
    /// run.sh starts rt-loop.
    pub fn spawn_in<S: AsRef<OsStr>>(
        label: &str,
        name: &str,
        args: &[S],
        log_dir: &Path,
        nice: i32,
        cpuset: Option<&Path>,
    ) -> Self {
        use std::os::unix::process::CommandExt as _;
        let mut command = Command::new(bin(name));
        command.args(args).current_dir(workspace());
        if nice != 0 {
            // SAFETY: nice(2) is async-signal-safe; the closure touches no
            // memory of the parent.
            unsafe {
                command.pre_exec(move || {
                    libc::nice(nice);
                    Ok(())
                });
            }
        }
        if let Some(cpuset) = cpuset {
            realtime::shield::join_cpuset_at_exec(&mut command, cpuset)
                .unwrap_or_else(|e| panic!("{label}: {e}"));
        }
        Self::spawn_command(label, command, log_dir)
    }

    /// Spawns a prepared command (stdin null, stdout and stderr to
    /// `<label>.stdout` / `<label>.stderr` under `log_dir`).
    pub fn spawn_command(label: &str, mut command: Command, log_dir: &Path) -> Self {
        let file = |ext: &str| {
            std::fs::File::create(log_dir.join(format!("{label}.{ext}"))).expect("log file")
        };
        command
            .stdin(Stdio::null())
            .stdout(file("stdout"))
            .stderr(file("stderr"));
        let child = command
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {label}: {e}"));
        Self {
            name: label.to_owned(),
            log: log_dir.join(format!("{label}.stderr")),
            pid: child.id(),
            child: Some(child),
        }
    }

    /// SIGKILL now, not reaped yet (a test that times what the others see of the death
    /// does not wait for it first): see [`Proc::reap`].
    pub fn kill(&mut self) {
        if let Some(c) = self.child.as_mut() {
            c.kill().expect("kill");
        }
    }

    /// Waits for the child once it has ended (after [`Proc::kill`]).
    pub fn reap(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.wait();
        }
    }

    /// SIGKILL now and reap: the process gets no chance to clean up.
    pub fn kill_now(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Whether it is still running.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// The pid (also once it has been reaped: then it may name another
    /// process; see [`crate::machine::descendants`], which refuses pids 0 and 1).
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends a signal, while the child is not reaped (so the pid is still its own).
    pub fn signal(&self, signal: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on our own child's pid; no memory is touched.
            unsafe {
                libc::kill(c.id() as i32, signal);
            }
        }
    }

    /// Waits for exit up to `timeout`; `None` if still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        let child = self.child.as_mut()?;
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                self.child = None;
                return Some(status);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// SIGTERM, then wait (SIGKILL after `timeout`).
    pub fn terminate(&mut self, timeout: Duration) -> Option<ExitStatus> {
        self.signal(libc::SIGTERM);
        let status = self.wait_timeout(timeout);
        if status.is_none() {
            self.signal(libc::SIGKILL);
            let _ = self.wait_timeout(Duration::from_secs(5));
        }
        status
    }

    /// Waits up to `within` for the child to exit: its exit code, `None` when it still runs
    /// (or a signal ended it).
    pub fn exit_code_within(&mut self, within: Duration) -> Option<i32> {
        self.wait_timeout(within).and_then(|s| s.code())
    }

    /// Waits up to `within` for the child to exit; prints its status and the last line of
    /// its stderr log, asserts that it exited with `code` (the failure names `what` and shows
    /// the log) and returns the log.
    pub fn assert_exits(&mut self, within: Duration, code: i32, what: &str) -> String {
        let status = self.wait_timeout(within);
        let log = self.stderr();
        let name = &self.name;
        println!(
            "{what}: {name} {status:?}: {}",
            log.trim().lines().last().unwrap_or("")
        );
        assert_eq!(
            status.and_then(|s| s.code()),
            Some(code),
            "{what}: {name} {status:?} within {within:?}, not exit {code}\n{log}"
        );
        log
    }

    /// The whole stderr log so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// The stderr log so far (the last 4 kB), for failure messages.
    pub fn stderr_tail(&self) -> String {
        let text = self.stderr();
        let start = text.len().saturating_sub(4096);
        let start = (start..text.len())
            .find(|&i| text.is_char_boundary(i))
            .unwrap_or(text.len());
        text[start..].to_owned()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill_now();
    }
}

/// Reads a child's stderr log.
pub fn read_log(log_dir: &Path, name: &str) -> String {
    std::fs::read_to_string(log_dir.join(format!("{name}.stderr"))).unwrap_or_default()
}

/// Reads a child's stdout log.
pub fn read_stdout(log_dir: &Path, name: &str) -> String {
    std::fs::read_to_string(log_dir.join(format!("{name}.stdout"))).unwrap_or_default()
}

/// Polls `f` every 5 ms until it is true or `timeout` passes.
pub fn wait_for(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    f()
}

/// Serialises the process-level tests of one test binary: each spins up to
/// two real-time processes and the machine may have only two cores (a failed
/// test does not block the others).
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `bin(name)` with `args` to completion in the workspace root:
/// (exit code, stdout, stderr); the code is -1 when a signal ended it.
pub fn run(name: &str, args: &[&str]) -> (i32, String, String) {
    let mut command = Command::new(bin(name));
    command.args(args).current_dir(workspace());
    run_command(command)
}

/// Runs a prepared command to completion, stdin null: (exit code, stdout, stderr); the
/// code is -1 when a signal ended it.
pub fn run_command(mut command: Command) -> (i32, String, String) {
    let out = command
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running {command:?}: {e}"));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
