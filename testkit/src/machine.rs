//! Processes by identity (`/proc`), run.sh, the machine lock, and the machine's real-time
//! tuning as a test can see it (issue 13).

use std::path::Path;
use std::process::Command;

use crate::bins::{bin_dir, workspace};
use crate::process::Proc;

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

/// The processes `run.sh --headless` starts, by command name, as a test finds them below
/// its launcher.
pub const HEADLESS_SET: [&str; 3] = ["rt-loop", "plant-sim", "analyzer"];

/// Whether, within 60 s, every process of [`HEADLESS_SET`] runs below `launcher` and
/// rt-loop reports itself running on `instance` (`supervisor status` exits 0).
pub fn headless_set_came_up(launcher: u32, instance: &str) -> bool {
    crate::wait_for(std::time::Duration::from_secs(60), || {
        let below = descendants(launcher);
        HEADLESS_SET
            .iter()
            .all(|name| below.iter().any(|p| p.comm == *name))
            && crate::status_json(instance).0 == 0
    })
}

/// SIGKILLs whatever of `procs` still runs (a failed test leaves nothing spinning) and
/// returns what had to be killed.
pub fn kill_leftovers(procs: &[ProcInfo]) -> Vec<ProcInfo> {
    let left: Vec<ProcInfo> = procs.iter().filter(|p| !has_ended(p)).cloned().collect();
    for p in &left {
        signal_proc(p, libc::SIGKILL);
    }
    left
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

/// [`run_sh`] of one set: `./run.sh OPTIONS --instance INSTANCE --out OUT`.
pub fn run_sh_on(
    label: &str,
    options: &[&str],
    instance: &str,
    out: &Path,
    log_dir: &Path,
) -> Proc {
    let out = out.to_str().expect("utf-8 path");
    let args: Vec<&str> = options
        .iter()
        .copied()
        .chain(["--instance", instance, "--out", out])
        .collect();
    run_sh(label, &args, log_dir)
}

/// `./run.sh --lockstep --no-tune OPTIONS` on a fresh instance and directory, which must
/// exit 0 within `timeout`: the scratch (the run's results are in `scratch.path("out")`)
/// and the table it printed. A failure shows the table and run.sh's log.
pub fn run_sh_lockstep(
    tag: &str,
    options: &[&str],
    timeout: std::time::Duration,
) -> (crate::Scratch, String) {
    let scratch = crate::Scratch::new(tag);
    let args: Vec<&str> = ["--lockstep", "--no-tune"]
        .into_iter()
        .chain(options.iter().copied())
        .collect();
    let mut run = run_sh_on(
        "run.sh",
        &args,
        &scratch.instance,
        &scratch.path("out"),
        &scratch.dir,
    );
    let status = run.wait_timeout(timeout);
    let table = std::fs::read_to_string(scratch.path("run.sh.stdout")).unwrap_or_default();
    let log = crate::read_log(&scratch.dir, "run.sh");
    assert!(
        status.is_some_and(|s| s.success()),
        "run.sh {args:?}: {status:?}\n{table}\n{log}"
    );
    (scratch, table)
}

/// A JSON file a run wrote.
pub fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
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
