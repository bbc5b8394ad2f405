//! Helpers for the process-level tests: locate the built binaries, give
//! every test its own iceoryx2 instance, and make sure no child outlives
//! its test (a guard kills it on drop, also when an assertion fails).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lives in the workspace")
        .to_path_buf()
}

/// A workspace binary of the same profile as this test
/// (`target/<profile>/<name>`). `./test.sh` builds them before the tests.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (./test.sh does: cargo build --workspace --release --bins)",
        path.display()
    );
    path
}

/// An instance name no other test (or run) uses.
pub fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{tag}{}x{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fresh temporary directory for one test.
pub fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(unique_instance(tag));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A child process that is killed (SIGKILL) and reaped when dropped.
#[derive(Debug)]
pub struct Proc {
    /// What it is, for messages.
    pub name: String,
    child: Option<Child>,
    /// Its pid, also after it was reaped (never 0).
    pid: u32,
}

impl Proc {
    /// Spawns `bin(name)` with `args` in the workspace root, stderr to a
    /// file under `log_dir` (read it with [`read_log`]).
    pub fn spawn(name: &str, args: &[&str], log_dir: &Path) -> Self {
        Self::spawn_as(name, name, args, log_dir)
    }

    /// As [`Proc::spawn`], logging to `<label>.stderr` and `<label>.stdout`
    /// (e.g. a restarted process gets its own log).
    pub fn spawn_as(label: &str, name: &str, args: &[&str], log_dir: &Path) -> Self {
        Self::spawn_niced(label, name, args, log_dir, 0)
    }

    /// As [`Proc::spawn_as`], at nice level `nice` (run.sh starts the
    /// analyzer and the supervisor at nice 19 beside the two loops).
    pub fn spawn_niced(label: &str, name: &str, args: &[&str], log_dir: &Path, nice: i32) -> Self {
        Self::spawn_in(label, name, args, log_dir, nice, None)
    }

    /// As [`Proc::spawn_niced`], started inside the cgroup-v1 cpuset
    /// `cpuset` when given (the one `rt-tune hold --shield-core` names in
    /// `NANOTRACK_RT_CPUSET`: the only one that still has the RT core), as
    /// run.sh starts rt-loop.
    pub fn spawn_in(
        label: &str,
        name: &str,
        args: &[&str],
        log_dir: &Path,
        nice: i32,
        cpuset: Option<&Path>,
    ) -> Self {
        use std::os::fd::AsRawFd as _;
        use std::os::unix::process::CommandExt as _;
        // Opened here, written by the child before exec ("0" = the writer itself).
        let cpuset_procs = cpuset.map(|c| {
            std::fs::OpenOptions::new()
                .write(true)
                .open(c.join("cgroup.procs"))
                .unwrap_or_else(|e| panic!("{}/cgroup.procs: {e}", c.display()))
        });
        let file = |ext: &str| {
            std::fs::File::create(log_dir.join(format!("{label}.{ext}"))).expect("log file")
        };
        let mut command = Command::new(bin(name));
        command
            .args(args)
            .current_dir(workspace())
            .stdin(Stdio::null())
            .stdout(file("stdout"))
            .stderr(file("stderr"));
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
        if let Some(procs) = &cpuset_procs {
            let fd = procs.as_raw_fd();
            // SAFETY: write(2) on an fd opened before the fork is
            // async-signal-safe; the closure allocates nothing.
            unsafe {
                command.pre_exec(move || {
                    if libc::write(fd, b"0\n".as_ptr().cast(), 2) == 2 {
                        Ok(())
                    } else {
                        Err(std::io::Error::last_os_error())
                    }
                });
            }
        }
        let child = command
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Self {
            name: label.to_owned(),
            pid: child.id(),
            child: Some(child),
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
    /// process; see [`descendants`], which refuses pids 0 and 1).
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends a signal.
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
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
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

/// A 2-D float64 NPY array (C order): `(rows, columns, data)`.
pub fn read_npy_f64(path: &Path) -> (usize, usize, Vec<f64>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{} is not NPY", path.display());
    let (header_len, offset) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[offset..offset + header_len]).expect("ascii header");
    assert!(header.contains("'descr': '<f8'"), "{header}");
    assert!(header.contains("'fortran_order': False"), "{header}");
    let shape = &header[header.find("'shape': (").expect("shape") + 10..];
    let shape = &shape[..shape.find(')').expect("shape end")];
    let dims: Vec<usize> = shape
        .split(',')
        .filter_map(|d| d.trim().parse().ok())
        .collect();
    let (rows, cols) = match dims.as_slice() {
        [r] => (*r, 1),
        [r, c] => (*r, *c),
        other => panic!("unexpected shape {other:?}"),
    };
    let data: Vec<f64> = bytes[offset + header_len..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    assert_eq!(data.len(), rows * cols, "{}", path.display());
    (rows, cols, data)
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
    let out = Command::new(bin(name))
        .args(args)
        .current_dir(workspace())
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running {name}: {e}"));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `supervisor --instance INSTANCE status --json`, parsed (`Null` if it did
/// not print one JSON object), and its exit code.
pub fn status_json(instance: &str) -> (i32, serde_json::Value) {
    let (code, out, _) = run("supervisor", &["--instance", instance, "status", "--json"]);
    (
        code,
        serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null),
    )
}

/// What is left of `instance` in shared memory: the iceoryx2 services named
/// `nanotrack/<instance>/...` and the nodes of the instance (alive or dead),
/// as names. iceoryx2 hashes the file names in `/dev/shm` and
/// `/tmp/iceoryx2`, so the instance is found through iceoryx2's own listing
/// of the static service configs and the node directories those files hold.
pub fn leftovers(instance: &str) -> Vec<String> {
    use bus::iceoryx2::node::{NodeState, NodeView};
    use bus::iceoryx2::prelude::*;
    let prefix = format!("nanotrack/{instance}/");
    let config = bus::iceoryx2::config::Config::global_config();
    let mut found = Vec::new();
    // a listing that fails would report nothing left: it must not pass
    bus::service::RtIpc::list(config, |s| {
        let name = s.static_details.name().as_str();
        if name.starts_with(&prefix) {
            found.push(format!("service {name}"));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 services failed: {e:?}"));
    Node::<bus::service::RtIpc>::list(config, |state| {
        let (details, what) = match &state {
            NodeState::Alive(v) => (v.details().clone(), "alive"),
            NodeState::Dead(v) => (v.details().clone(), "dead"),
            _ => (None, ""),
        };
        if let Some(d) = details
            && d.name().as_str().starts_with(&prefix)
        {
            found.push(format!("{what} node {}", d.name().as_str()));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 nodes failed: {e:?}"));
    found
}

/// Removes what killed processes of `instance` left (iceoryx2 dead-node
/// cleanup, as `supervisor cleanup` does) and returns what is still there
/// afterwards; a test asserts that this is empty once its children are gone.
pub fn clean_up_instance(instance: &str) -> Vec<String> {
    if let Ok(tool) = bus::Bus::open(instance, bus::Role::Tool) {
        let _ = tool.cleanup_dead_nodes();
    }
    leftovers(instance)
}

/// Resident set size of a process (`VmRSS` of `/proc/PID/status`), KiB.
pub fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// The number after the last `key` in `text` (e.g. `"deadline misses 12"`).
pub fn number_after(text: &str, key: &str) -> Option<u64> {
    let at = text.rfind(key)?;
    text[at + key.len()..]
        .trim_start()
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
}

/// Cleans up an instance when dropped (declare it before the children so
/// that it drops after them): a failing test that SIGKILLs its children
/// still leaves no dead node or service behind.
#[derive(Debug)]
pub struct CleanOnDrop(pub String);

impl Drop for CleanOnDrop {
    fn drop(&mut self) {
        let _ = clean_up_instance(&self.0);
    }
}

// ---- processes by identity, run.sh, the machine lock (issue 13) ---------------

/// One process as `/proc/PID/stat` shows it; `start` (clock ticks since
/// boot) tells a reused pid from the process that had it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcInfo {
    /// The pid.
    pub pid: u32,
    /// The parent pid.
    pub ppid: u32,
    /// The state letter (`R`, `S`, `Z`, ...).
    pub state: char,
    /// The start time (clock ticks since boot).
    pub start: u64,
    /// The command name (`comm`, at most 15 bytes).
    pub comm: String,
}

/// Reads `/proc/PID/stat`; `None` when the process is gone.
pub fn proc_info(pid: u32) -> Option<ProcInfo> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let open = text.find('(')?;
    let close = text.rfind(')')?;
    let comm = text[open + 1..close].to_string();
    let rest: Vec<&str> = text[close + 1..].split_whitespace().collect();
    // After the comm: state (3), ppid (4), ..., starttime (22).
    Some(ProcInfo {
        pid,
        state: rest.first()?.chars().next()?,
        ppid: rest.get(1)?.parse().ok()?,
        start: rest.get(19)?.parse().ok()?,
        comm,
    })
}

/// Every process now running (zombies included).
pub fn all_processes() -> Vec<ProcInfo> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter_map(proc_info)
        .collect()
}

/// Every descendant of `pid` (children, their children, ...), living or
/// zombie. Empty for pid 0 and 1: their descendants are the whole machine,
/// which no test may signal.
pub fn descendants(pid: u32) -> Vec<ProcInfo> {
    if pid <= 1 {
        return Vec::new();
    }
    let all = all_processes();
    let mut out: Vec<ProcInfo> = Vec::new();
    let mut parents = vec![pid];
    while let Some(p) = parents.pop() {
        for c in all.iter().filter(|c| c.ppid == p) {
            if !out.iter().any(|o| o.pid == c.pid) {
                parents.push(c.pid);
                out.push(c.clone());
            }
        }
    }
    out
}

/// Whether the process `p` names has ended (gone, a zombie, or its pid reused).
pub fn has_ended(p: &ProcInfo) -> bool {
    match proc_info(p.pid) {
        None => true,
        Some(now) => now.start != p.start || matches!(now.state, 'Z' | 'X'),
    }
}

/// Sends `signal` to the process `p` names, if it still runs (same start
/// time); never to pid 0 or 1 (`kill(0, ..)` is the caller's whole group).
pub fn signal_proc(p: &ProcInfo, signal: i32) {
    assert!(p.pid > 1, "refusing to signal pid {}", p.pid);
    if !has_ended(p) {
        // SAFETY: kill(2) on a pid > 1 that still has the start time we saw.
        unsafe { libc::kill(p.pid as i32, signal) };
    }
}

/// The nice value of every thread of `pid`: (thread name, nice).
pub fn thread_nices(pid: u32) -> Vec<(String, i32)> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| {
            let text = std::fs::read_to_string(e.path().join("stat")).ok()?;
            let close = text.rfind(')')?;
            let comm = text[text.find('(')? + 1..close].to_string();
            // After the comm: nice is field 19 (index 16 of the rest).
            let nice = text[close + 1..].split_whitespace().nth(16)?.parse().ok()?;
            Some((comm, nice))
        })
        .collect()
}

/// `true` when the tests run as root (the machine-tuning tests need it).
pub fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// The machine-wide lock every run that changes the machine's real-time
/// tuning takes (`flock /tmp/nanotrack-machine.lock CMD` from a shell):
/// held until dropped.
#[derive(Debug)]
pub struct MachineLock(#[allow(dead_code)] std::fs::File);

/// Where the machine lock lives.
pub const MACHINE_LOCK: &str = "/tmp/nanotrack-machine.lock";

/// Takes [`MACHINE_LOCK`] (waits for another holder to finish).
pub fn machine_lock() -> MachineLock {
    use std::os::fd::AsRawFd as _;
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(MACHINE_LOCK)
        .unwrap_or_else(|e| panic!("{MACHINE_LOCK}: {e}"));
    // SAFETY: flock on an fd we own; blocks until the lock is ours.
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX) };
    assert_eq!(
        rc,
        0,
        "flock {MACHINE_LOCK}: {}",
        std::io::Error::last_os_error()
    );
    MachineLock(f)
}

/// The directory of the release binaries (run.sh takes it as
/// `NANOTRACK_BIN_DIR` and then does not build).
pub fn bin_dir() -> PathBuf {
    bin("rt-tune")
        .parent()
        .expect("binaries live in a directory")
        .to_path_buf()
}

impl Proc {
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
            pid: child.id(),
            child: Some(child),
        }
    }
}

/// `./run.sh ARGS` from the workspace root with the release binaries of
/// this test (`NANOTRACK_BIN_DIR`, no build), logging as `label`.
pub fn run_sh(label: &str, args: &[&str], log_dir: &Path) -> Proc {
    let mut command = Command::new(workspace().join("run.sh"));
    command
        .args(args)
        .current_dir(workspace())
        .env("NANOTRACK_BIN_DIR", bin_dir());
    Proc::spawn_command(label, command, log_dir)
}

/// What of the machine's real-time tuning a test can see and must leave as
/// it found it: RT throttling, the nanotrack cpusets, every IRQ's affinity,
/// the tuning records.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TuningSnapshot {
    /// `sched_rt_runtime_us`.
    pub rt_runtime: String,
    /// Directories named `nanotrack*` in the v1 cpuset hierarchy and the
    /// cgroup-v2 root.
    pub cpusets: Vec<String>,
    /// `(irq, smp_affinity_list)` of every IRQ.
    pub irqs: Vec<(String, String)>,
    /// Records in `/run/nanotrack` (the lock file aside).
    pub records: Vec<String>,
    /// Whether `cpuset` is in the cgroup-v2 root's `cgroup.subtree_control`
    /// (`"cpuset"` or empty).
    pub subtree_control: String,
}

/// Reads the [`TuningSnapshot`] of this machine.
pub fn tuning_snapshot() -> TuningSnapshot {
    let names = |dir: &str, prefix: &str| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(prefix))
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    };
    let mut cpusets: Vec<String> = names("/sys/fs/cgroup/cpuset", "nanotrack")
        .into_iter()
        .map(|n| format!("cpuset/{n}"))
        .collect();
    cpusets.extend(
        names("/sys/fs/cgroup", "nanotrack")
            .into_iter()
            .map(|n| format!("cgroup2/{n}")),
    );
    let mut irqs: Vec<(String, String)> = std::fs::read_dir("/proc/irq")
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let a = std::fs::read_to_string(e.path().join("smp_affinity_list")).ok()?;
                    Some((
                        e.file_name().to_string_lossy().into_owned(),
                        a.trim().to_string(),
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    irqs.sort();
    let records = names("/run/nanotrack", "")
        .into_iter()
        .filter(|n| n != "lock")
        .collect();
    TuningSnapshot {
        rt_runtime: std::fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us")
            .unwrap_or_default()
            .trim()
            .to_string(),
        cpusets,
        irqs,
        records,
        subtree_control: std::fs::read_to_string("/sys/fs/cgroup/cgroup.subtree_control")
            .ok()
            .filter(|c| c.split_whitespace().any(|c| c == "cpuset"))
            .map(|_| "cpuset".to_string())
            .unwrap_or_default(),
    }
}
