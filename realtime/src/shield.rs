//! Shielding cores for real-time threads: every other task and every movable
//! interrupt is kept off them for the run, and everything is put back
//! afterwards (what `cset shield` / `tuna isolate` do, without a reboot for
//! `isolcpus=`).
//!
//! Why: a SCHED_FIFO thread without RT throttling still loses its core to any
//! SCHED_OTHER task that becomes runnable there — kernel 6.18's fair deadline
//! server hands starved fair tasks up to 50 ms per second — and to device
//! interrupts routed to it. Measured on the 2-vCPU VM (BENCHMARKS.md): with
//! builds running, C_mp's tracking error in real time went from trips out of
//! range to 15 nm once the other tasks were kept off the RT core.
//!
//! # Two hierarchies
//!
//! * **cgroup v1 `cpuset`** (`/sys/fs/cgroup/cpuset`): a cpuset
//!   `nanotrack-system` is created below the root cpuset with every CPU but
//!   the shielded ones, and every task of the root cpuset is moved into it
//!   (per-CPU kernel threads refuse and stay: their work is tiny and bound to
//!   their CPU). Processes started later inherit the cpuset of their parent,
//!   so the real-time process has to be started in the root cpuset, which
//!   still has the shielded cores.
//! * **cgroup v2** (a unified hierarchy whose `cgroup.controllers` has
//!   `cpuset`): one child cgroup `nanotrack-rt<N>` per shielded core N with
//!   `cpuset.cpus = N` and `cpuset.cpus.partition = isolated` (kernel ≥ 5.15;
//!   `root` where `isolated` is refused): the kernel itself takes the CPU out
//!   of every other cgroup's effective CPUs and, for `isolated`, out of load
//!   balancing. The `cpuset` controller is enabled in the root's
//!   `cgroup.subtree_control` for the run if it was not. The real-time
//!   process is started in the partition. (Tested against a fake tree
//!   only: the project's VM has `cpuset` bound to the v1 hierarchy, and its
//!   v2 hierarchy at `/sys/fs/cgroup/unified` cannot get it; on a v2-only
//!   machine `tests/tests/tuning.rs` runs the real path.)
//!
//! Either way [`Raised::rt_cpuset`] is the directory whose `cgroup.procs` the
//! real-time process must be written to (`rt-tune hold` passes it to its
//! command as `NANOTRACK_RT_CPUSET`; `run.sh` writes rt-loop's pid there
//! before exec), and each IRQ's `smp_affinity_list` is set to the other
//! CPUs.
//!
//! # Records before changes
//!
//! Everything is driven by a [`ShieldRecord`] that the caller persists
//! (`realtime::records`) through the `save` callback **before** each change:
//! the hierarchy, the CPUs, the shielded cores, the cgroups made, and every
//! IRQ's affinity as it was before the first change. A holder killed by
//! SIGKILL therefore leaves a record from which the next start (or
//! `rt-tune restore`) puts everything back ([`set_cores`] with no core). A
//! `nanotrack-system` / `nanotrack-rt*` cgroup found without a record (an
//! rt-tune older than the records) is released by [`release_unrecorded`]
//! (its tasks moved back; the IRQs' old affinities are then unknown).
//!
//! Several holders may shield different cores at once ([`add_core`] widens
//! the shield, [`set_cores`] narrows it); the same core twice is refused by
//! the caller (`realtime::tune`) before anything here is called.

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::environment::parse_cpu_list;

/// cgroup v1 cpuset hierarchy, relative to the root of the file system.
pub const CPUSET_V1: &str = "sys/fs/cgroup/cpuset";
/// Where a cgroup v2 (unified) hierarchy is mounted: alone, or beside v1
/// ("hybrid").
pub const CGROUP_V2_MOUNTS: [&str; 2] = ["sys/fs/cgroup", "sys/fs/cgroup/unified"];
/// Marker of a cgroup v2 (unified) hierarchy at `/sys/fs/cgroup`.
pub const CGROUP_V2_CONTROLLERS: &str = "sys/fs/cgroup/cgroup.controllers";
/// Interrupt directory.
pub const PROC_IRQ: &str = "proc/irq";
/// Name of the v1 cpuset that holds everything but the real-time processes.
pub const SYSTEM_CPUSET: &str = "nanotrack-system";
/// Name prefix of the v2 partition of one shielded core (`nanotrack-rt1`).
pub const PARTITION_PREFIX: &str = "nanotrack-rt";

/// Why the shield could not be raised.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ShieldError {
    /// No cpuset hierarchy this code can use.
    #[error("no usable cpuset hierarchy: {detail}")]
    NoCpuset {
        /// What was found instead.
        detail: String,
    },
    /// The core is not one of the CPUs the shield works with.
    #[error("core {core} is not in the root cpuset's CPUs {cpus:?}")]
    NoSuchCore {
        /// Requested core.
        core: usize,
        /// The CPUs (root cpuset).
        cpus: Vec<usize>,
    },
    /// Shielding the core would leave no CPU for the rest of the system.
    #[error("shielding core {core} would leave no CPU for the system")]
    NothingLeft {
        /// Requested core.
        core: usize,
    },
    /// A cgroup or procfs file could not be read or written.
    #[error("{}: {detail}", .path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        detail: String,
    },
    /// The kernel refused the cpuset partition (cgroup v2).
    #[error("the kernel refused the cpuset partition {}: {detail}", .path.display())]
    Partition {
        /// The partition's cgroup.
        path: PathBuf,
        /// What `cpuset.cpus.partition` said.
        detail: String,
    },
    /// The record could not be saved: nothing was changed.
    #[error("cannot record the shield before raising it ({detail}): nothing changed")]
    Record {
        /// Why.
        detail: String,
    },
}

/// One IRQ's affinity before the first change.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SavedIrq {
    /// Its `smp_affinity_list`.
    pub path: PathBuf,
    /// Its content before the shield.
    pub affinity: String,
}

/// A cgroup-v2 partition of one shielded core.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Partition {
    /// The core.
    pub core: usize,
    /// The cgroup.
    pub path: PathBuf,
    /// `isolated` or `root` once accepted; `pending` while being made.
    pub mode: String,
}

/// Which hierarchy the shield lives in, and what it made there.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "cgroup", rename_all = "snake_case")]
pub enum Hierarchy {
    /// cgroup v1: every other task moved into `system`, below `cpuset`.
    V1 {
        /// The root cpuset (where the RT processes start).
        cpuset: PathBuf,
        /// The cpuset everything else is moved into.
        system: PathBuf,
    },
    /// cgroup v2: one partition per shielded core below `root`.
    V2 {
        /// The v2 root cgroup.
        root: PathBuf,
        /// Whether the shield enabled `cpuset` in `root`'s
        /// `cgroup.subtree_control` (and disables it again at the end).
        enabled_cpuset: bool,
        /// The partitions made.
        partitions: Vec<Partition>,
    },
}

/// Everything the shield changed and how to put it back; saved by the
/// caller before each change.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShieldRecord {
    /// The hierarchy and what was made in it.
    pub hierarchy: Hierarchy,
    /// The CPUs the shield works with (the root cpuset's at the first raise).
    pub cpus: Vec<usize>,
    /// The shielded cores.
    pub cores: Vec<usize>,
    /// Every IRQ's affinity before the first change.
    pub irqs: Vec<SavedIrq>,
}

impl ShieldRecord {
    /// The CPUs left to everything else.
    pub fn others(&self) -> Vec<usize> {
        self.cpus
            .iter()
            .copied()
            .filter(|c| !self.cores.contains(c))
            .collect()
    }

    /// Where the RT process of `core` must be started.
    pub fn rt_cpuset(&self, core: usize) -> Option<PathBuf> {
        match &self.hierarchy {
            Hierarchy::V1 { cpuset, .. } => Some(cpuset.clone()),
            Hierarchy::V2 { partitions, .. } => partitions
                .iter()
                .find(|p| p.core == core)
                .map(|p| p.path.clone()),
        }
    }

    /// `"cgroup v1"` / `"cgroup v2"`.
    pub fn kind(&self) -> &'static str {
        match self.hierarchy {
            Hierarchy::V1 { .. } => "cgroup v1",
            Hierarchy::V2 { .. } => "cgroup v2",
        }
    }
}

/// Saves the record (`None`: the shield is down) before a change; an error
/// stops the change.
pub type Save<'a> = &'a mut dyn FnMut(Option<&ShieldRecord>) -> Result<(), String>;

/// What [`add_core`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Raised {
    /// Write the RT process's pid to `cgroup.procs` here.
    pub rt_cpuset: PathBuf,
    /// One line on what was done.
    pub summary: String,
}

/// What [`set_cores`] or [`release_unrecorded`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Released {
    /// Tasks moved back.
    pub tasks_returned: usize,
    /// IRQ affinities written back.
    pub irqs_restored: usize,
    /// Cores no longer shielded.
    pub cores_released: Vec<usize>,
    /// Problems (each names the file), empty when all went back.
    pub problems: Vec<String>,
}

fn io_err(path: &Path, e: std::io::Error) -> ShieldError {
    ShieldError::Io {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

fn read(path: &Path) -> Result<String, ShieldError> {
    fs::read_to_string(path).map_err(|e| io_err(path, e))
}

/// One write(2) of `text` to a control file (cgroupfs and procfs act on each
/// write, as for `echo`; they ignore `O_APPEND` and `O_CREAT` on their own
/// files, which lets a plain directory stand in for them in tests).
fn write_control(path: &Path, text: &str) -> std::io::Result<()> {
    let mut f = OpenOptions::new().append(true).create(true).open(path)?;
    f.write_all(text.as_bytes())
}

/// Makes `command`'s child join the cgroup-v1 cpuset `cpuset` before it executes: the one
/// `rt-tune hold --shield-core` names in `NANOTRACK_RT_CPUSET`, the only one that still
/// has the RT core (else the child's pinning to that core is refused). `cgroup.procs` is
/// opened here; the child writes "0" (itself) to it between fork and exec, as run.sh's
/// subshell writes its own pid before it execs rt-loop.
pub fn join_cpuset_at_exec(
    command: &mut std::process::Command,
    cpuset: &Path,
) -> std::io::Result<()> {
    use std::os::fd::AsRawFd as _;
    use std::os::unix::process::CommandExt as _;
    let procs = cpuset.join("cgroup.procs");
    let file = OpenOptions::new()
        .write(true)
        .open(&procs)
        .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", procs.display())))?;
    // SAFETY: write(2) on an fd opened before the fork is async-signal-safe; the closure
    // allocates nothing. It owns the file, so the fd lives as long as the command.
    unsafe {
        command.pre_exec(move || {
            if libc::write(file.as_raw_fd(), b"0\n".as_ptr().cast(), 2) == 2 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    Ok(())
}

/// Formats CPUs as a kernel cpulist (`"0,2-3"`).
pub fn format_cpu_list(cpus: &[usize]) -> String {
    let mut out = String::new();
    let mut i = 0;
    while i < cpus.len() {
        let start = cpus[i];
        let mut end = start;
        while i + 1 < cpus.len() && cpus[i + 1] == end + 1 {
            i += 1;
            end = cpus[i];
        }
        if !out.is_empty() {
            out.push(',');
        }
        if end == start {
            out.push_str(&start.to_string());
        } else {
            out.push_str(&format!("{start}-{end}"));
        }
        i += 1;
    }
    out
}

/// Moves every id listed in `from/<file>` to `to/<file>` (`tasks` for v1
/// threads, `cgroup.procs` for v2 processes); returns (moved, refused).
/// Ids that exit meanwhile count as neither.
fn move_ids(from: &Path, to: &Path, file: &str) -> Result<(usize, usize), ShieldError> {
    let list = read(&from.join(file))?;
    let target = to.join(file);
    let (mut moved, mut refused) = (0, 0);
    for id in list.split_whitespace() {
        match write_control(&target, id) {
            Ok(()) => moved += 1,
            Err(e) if e.raw_os_error() == Some(rustix::io::Errno::SRCH.raw_os_error()) => {}
            Err(_) => refused += 1,
        }
    }
    Ok((moved, refused))
}

/// Moves back until nothing is left (tasks forked meanwhile), at most 5 passes.
fn drain(from: &Path, to: &Path, file: &str, out: &mut Released) {
    for _ in 0..5 {
        match move_ids(from, to, file) {
            Ok((0, _)) => break,
            Ok((n, _)) => out.tasks_returned += n,
            Err(e) => {
                out.problems.push(e.to_string());
                break;
            }
        }
    }
}

/// Every IRQ's current affinity (the ones whose file can be read).
fn read_irqs(root: &Path) -> Vec<SavedIrq> {
    let Ok(dir) = fs::read_dir(root.join(PROC_IRQ)) else {
        return Vec::new();
    };
    let mut irqs: Vec<SavedIrq> = dir
        .flatten()
        .filter_map(|entry| {
            let path = entry.path().join("smp_affinity_list");
            let affinity = fs::read_to_string(&path).ok()?.trim().to_string();
            Some(SavedIrq { path, affinity })
        })
        .collect();
    irqs.sort_by(|a, b| a.path.cmp(&b.path));
    irqs
}

/// Routes every saved IRQ that accepts it to `cpus` (some, like the
/// timer's, refuse: left as they are); returns how many took it.
fn route_irqs(irqs: &[SavedIrq], cpus: &[usize]) -> usize {
    let list = format_cpu_list(cpus);
    irqs.iter()
        .filter(|irq| write_control(&irq.path, &list).is_ok())
        .count()
}

/// Writes every IRQ's saved affinity back. A refused write is a problem only
/// when the IRQ does not already have its old affinity (the timer's refuses
/// every write and was never moved).
fn restore_irqs(irqs: &[SavedIrq], out: &mut Released) {
    for irq in irqs {
        match write_control(&irq.path, &irq.affinity) {
            Ok(()) => out.irqs_restored += 1,
            Err(e) => {
                let now = fs::read_to_string(&irq.path).unwrap_or_default();
                if now.trim() != irq.affinity {
                    out.problems.push(format!(
                        "{}: {e}; restore by hand: echo {} > {}",
                        irq.path.display(),
                        irq.affinity,
                        irq.path.display()
                    ));
                }
            }
        }
    }
}

/// The hierarchy a new shield goes into (v1 cpuset first, as the project's
/// machines have it; else a v2 hierarchy with the cpuset controller).
fn detect(root: &Path) -> Result<Hierarchy, ShieldError> {
    let v1 = root.join(CPUSET_V1);
    if v1.join("cpuset.cpus").is_file() {
        return Ok(Hierarchy::V1 {
            system: v1.join(SYSTEM_CPUSET),
            cpuset: v1,
        });
    }
    let mut seen = Vec::new();
    for mount in CGROUP_V2_MOUNTS {
        let dir = root.join(mount);
        let Ok(controllers) = fs::read_to_string(dir.join("cgroup.controllers")) else {
            continue;
        };
        if controllers.split_whitespace().any(|c| c == "cpuset") {
            return Ok(Hierarchy::V2 {
                root: dir,
                enabled_cpuset: false,
                partitions: Vec::new(),
            });
        }
        seen.push(format!(
            "{} has controllers [{}]",
            dir.display(),
            controllers.trim()
        ));
    }
    Err(ShieldError::NoCpuset {
        detail: if seen.is_empty() {
            format!("neither {} nor a cgroup-v2 hierarchy found", v1.display())
        } else {
            format!(
                "no cgroup-v1 cpuset at {} and the cgroup-v2 hierarchy has no cpuset \
                 controller ({}; it may be bound to a v1 hierarchy)",
                v1.display(),
                seen.join("; ")
            )
        },
    })
}

/// Whether `cpuset.cpus.partition` reads back as the `wanted` valid mode
/// (the kernel writes e.g. `isolated invalid (Cpu list in cpuset.cpus not
/// exclusive)` when it keeps the cgroup a member).
pub fn partition_accepted(read_back: &str, wanted: &str) -> Result<(), String> {
    let text = read_back.trim();
    let mut words = text.split_whitespace();
    if words.next() == Some(wanted) && words.next().is_none() {
        Ok(())
    } else {
        Err(format!("cpuset.cpus.partition reads {text:?}"))
    }
}

/// Adds `core` to the shield (raising it when `record` is `None`), saving
/// the record before each change. On error the shield is as it was before
/// the call (or down, if this call raised it) and the record saved so.
pub fn add_core(
    root: &Path,
    record: &mut Option<ShieldRecord>,
    core: usize,
    save: Save<'_>,
) -> Result<Raised, ShieldError> {
    let first = record.is_none();
    if first {
        let hierarchy = detect(root)?;
        let cpus_file = match &hierarchy {
            Hierarchy::V1 { cpuset, .. } => cpuset.join("cpuset.cpus"),
            Hierarchy::V2 { root, .. } => root.join("cpuset.cpus.effective"),
        };
        let cpus = parse_cpu_list(&read(&cpus_file)?).unwrap_or_default();
        *record = Some(ShieldRecord {
            hierarchy,
            cpus,
            cores: Vec::new(),
            irqs: read_irqs(root),
        });
    }
    let rec = record.as_mut().expect("set above");
    if !rec.cpus.contains(&core) {
        let cpus = rec.cpus.clone();
        if first {
            *record = None;
        }
        return Err(ShieldError::NoSuchCore { core, cpus });
    }
    if rec.others().iter().all(|&c| c == core) {
        if first {
            *record = None;
        }
        return Err(ShieldError::NothingLeft { core });
    }
    let result = match rec.hierarchy {
        Hierarchy::V1 { .. } => add_core_v1(record, core, first, save),
        Hierarchy::V2 { .. } => add_core_v2(record, core, first, save),
    };
    match &result {
        // Refused before any change.
        Err(ShieldError::Record { .. }) if first => *record = None,
        // Nothing of a failed first raise stays up.
        Err(_) if first => {
            let _ = set_cores(record, &[], save);
        }
        _ => {}
    }
    result
}

fn add_core_v1(
    record: &mut Option<ShieldRecord>,
    core: usize,
    first: bool,
    save: Save<'_>,
) -> Result<Raised, ShieldError> {
    let rec = record.as_mut().expect("a record");
    let Hierarchy::V1 { cpuset, system } = rec.hierarchy.clone() else {
        unreachable!("v1 record");
    };
    rec.cores.push(core);
    rec.cores.sort_unstable();
    let others = rec.others();
    let mems = read(&cpuset.join("cpuset.mems"))?;
    save(Some(rec)).map_err(|detail| ShieldError::Record { detail })?;
    let (mut moved, mut unmovable) = (0, 0);
    if first {
        fs::create_dir(&system).map_err(|e| io_err(&system, e))?;
        for (file, value) in [
            ("cpuset.cpus", format_cpu_list(&others)),
            ("cpuset.mems", mems.trim().to_string()),
        ] {
            let path = system.join(file);
            write_control(&path, &value).map_err(|e| io_err(&path, e))?;
        }
        (moved, unmovable) = move_ids(&cpuset, &system, "tasks")?;
    } else {
        let path = system.join("cpuset.cpus");
        write_control(&path, &format_cpu_list(&others)).map_err(|e| io_err(&path, e))?;
    }
    let irqs = route_irqs(&rec.irqs, &others);
    let summary = if first {
        format!(
            "core {core} shielded (cgroup v1): {moved} tasks and {irqs} IRQs moved to the other \
             cores ({unmovable} per-CPU kernel threads stay); start the RT process in {}",
            cpuset.display()
        )
    } else {
        format!(
            "core {core} shielded beside core(s) {} (cgroup v1): {} keeps every other task, \
             {irqs} IRQs on {}; start the RT process in {}",
            format_cpu_list(
                &rec.cores
                    .iter()
                    .copied()
                    .filter(|&c| c != core)
                    .collect::<Vec<_>>()
            ),
            system.display(),
            format_cpu_list(&others),
            cpuset.display()
        )
    };
    Ok(Raised {
        rt_cpuset: cpuset,
        summary,
    })
}

fn add_core_v2(
    record: &mut Option<ShieldRecord>,
    core: usize,
    first: bool,
    save: Save<'_>,
) -> Result<Raised, ShieldError> {
    let rec = record.as_mut().expect("a record");
    let Hierarchy::V2 { root, .. } = rec.hierarchy.clone() else {
        unreachable!("v2 record");
    };
    let path = root.join(format!("{PARTITION_PREFIX}{core}"));
    if first {
        let subtree = root.join("cgroup.subtree_control");
        let enabled = read(&subtree)?.split_whitespace().any(|c| c == "cpuset");
        if let Hierarchy::V2 { enabled_cpuset, .. } = &mut rec.hierarchy {
            *enabled_cpuset = !enabled;
        }
        save(Some(rec)).map_err(|detail| ShieldError::Record { detail })?;
        if !enabled {
            write_control(&subtree, "+cpuset").map_err(|e| io_err(&subtree, e))?;
        }
    }
    if let Hierarchy::V2 { partitions, .. } = &mut rec.hierarchy {
        partitions.push(Partition {
            core,
            path: path.clone(),
            mode: "pending".into(),
        });
    }
    rec.cores.push(core);
    rec.cores.sort_unstable();
    save(Some(rec)).map_err(|detail| ShieldError::Record { detail })?;
    let made = make_partition(&path, core);
    let mode = match made {
        Ok(mode) => mode,
        Err(e) => {
            // Take this core back out (the caller takes a first raise down).
            let mut released = Released::default();
            release_partition(&root, &path, &mut released);
            if let Hierarchy::V2 { partitions, .. } = &mut rec.hierarchy {
                partitions.retain(|p| p.core != core);
            }
            rec.cores.retain(|&c| c != core);
            let _ = save(Some(rec));
            return Err(e);
        }
    };
    if let Hierarchy::V2 { partitions, .. } = &mut rec.hierarchy
        && let Some(p) = partitions.iter_mut().find(|p| p.core == core)
    {
        p.mode = mode.clone();
    }
    save(Some(rec)).map_err(|detail| ShieldError::Record { detail })?;
    let others = rec.others();
    let irqs = route_irqs(&rec.irqs, &others);
    Ok(Raised {
        summary: format!(
            "core {core} shielded (cgroup v2): {mode} cpuset partition {} (the kernel keeps \
             every other cgroup's tasks off it), {irqs} IRQs moved to {}; start the RT process \
             in it",
            path.display(),
            format_cpu_list(&others)
        ),
        rt_cpuset: path,
    })
}

/// Makes the partition cgroup of `core`: `isolated`, else `root`.
fn make_partition(path: &Path, core: usize) -> Result<String, ShieldError> {
    if path.exists() {
        return Err(ShieldError::Io {
            path: path.to_path_buf(),
            detail: "exists already (released as unrecorded first: still there)".into(),
        });
    }
    fs::create_dir(path).map_err(|e| io_err(path, e))?;
    let cpus = path.join("cpuset.cpus");
    write_control(&cpus, &core.to_string()).map_err(|e| io_err(&cpus, e))?;
    let file = path.join("cpuset.cpus.partition");
    let mut said = Vec::new();
    for mode in ["isolated", "root"] {
        match write_control(&file, mode) {
            Ok(()) => {
                let back = fs::read_to_string(&file).unwrap_or_default();
                match partition_accepted(&back, mode) {
                    Ok(()) => return Ok(mode.to_string()),
                    Err(e) => said.push(format!("{mode}: {e}")),
                }
            }
            Err(e) => said.push(format!("{mode}: {e}")),
        }
    }
    Err(ShieldError::Partition {
        path: path.to_path_buf(),
        detail: said.join("; "),
    })
}

/// Moves the processes of a partition back to `root`, makes it a member
/// again and removes it.
fn release_partition(root: &Path, path: &Path, out: &mut Released) {
    if !path.exists() {
        return;
    }
    drain(path, root, "cgroup.procs", out);
    let _ = write_control(&path.join("cpuset.cpus.partition"), "member");
    if let Err(e) = fs::remove_dir(path) {
        out.problems.push(format!(
            "{}: {e}; remove it by hand once empty (rmdir)",
            path.display()
        ));
    }
}

/// Brings the shield to exactly `cores` (a subset of the shielded ones):
/// the others are released; with no core left the shield comes down, the
/// IRQs get their old affinities back and `record` becomes `None`. The
/// record is saved before each change; problems are reported, not fatal.
pub fn set_cores(record: &mut Option<ShieldRecord>, cores: &[usize], save: Save<'_>) -> Released {
    let mut out = Released::default();
    let Some(rec) = record.as_mut() else {
        return out;
    };
    let keep: Vec<usize> = rec
        .cores
        .iter()
        .copied()
        .filter(|c| cores.contains(c))
        .collect();
    out.cores_released = rec
        .cores
        .iter()
        .copied()
        .filter(|c| !keep.contains(c))
        .collect();
    if !keep.is_empty() {
        rec.cores = keep;
        if let Err(e) = save(Some(rec)) {
            out.problems.push(format!("saving the record: {e}"));
        }
        let others = rec.others();
        match rec.hierarchy.clone() {
            Hierarchy::V1 { system, .. } => {
                let path = system.join("cpuset.cpus");
                if let Err(e) = write_control(&path, &format_cpu_list(&others)) {
                    out.problems.push(format!("{}: {e}", path.display()));
                }
            }
            Hierarchy::V2 {
                root, partitions, ..
            } => {
                for p in partitions.iter().filter(|p| !rec.cores.contains(&p.core)) {
                    release_partition(&root, &p.path, &mut out);
                }
                if let Hierarchy::V2 { partitions, .. } = &mut rec.hierarchy {
                    partitions.retain(|p| rec.cores.contains(&p.core));
                }
                if let Err(e) = save(Some(rec)) {
                    out.problems.push(format!("saving the record: {e}"));
                }
            }
        }
        route_irqs(&rec.irqs, &others);
        return out;
    }
    match &rec.hierarchy {
        Hierarchy::V1 { cpuset, system } => {
            if system.exists() {
                drain(system, cpuset, "tasks", &mut out);
                if let Err(e) = fs::remove_dir(system) {
                    out.problems.push(format!(
                        "{}: {e}; remove it by hand once empty (rmdir)",
                        system.display()
                    ));
                }
            }
        }
        Hierarchy::V2 {
            root,
            enabled_cpuset,
            partitions,
        } => {
            for p in partitions {
                release_partition(root, &p.path, &mut out);
            }
            if *enabled_cpuset {
                let subtree = root.join("cgroup.subtree_control");
                if let Err(e) = write_control(&subtree, "-cpuset") {
                    out.problems.push(format!(
                        "{}: {e}; the cpuset controller stays enabled there",
                        subtree.display()
                    ));
                }
            }
        }
    }
    restore_irqs(&rec.irqs, &mut out);
    *record = None;
    if let Err(e) = save(None) {
        out.problems.push(format!("removing the record: {e}"));
    }
    out
}

/// Releases a shield found without a record: a v1 `nanotrack-system`
/// cpuset (its tasks back to the root cpuset) and v2 `nanotrack-rt*`
/// partitions (their processes back to the root cgroup). The IRQs' old
/// affinities are unknown and left as they are. `None` when there is none.
pub fn release_unrecorded(root: &Path) -> Option<Released> {
    let mut out = Released::default();
    let mut found = false;
    let v1 = root.join(CPUSET_V1);
    let system = v1.join(SYSTEM_CPUSET);
    if system.is_dir() {
        found = true;
        drain(&system, &v1, "tasks", &mut out);
        if let Err(e) = fs::remove_dir(&system) {
            out.problems.push(format!(
                "{}: {e}; remove it by hand once empty (rmdir)",
                system.display()
            ));
        }
    }
    for mount in CGROUP_V2_MOUNTS {
        let dir = root.join(mount);
        if !dir.join("cgroup.controllers").is_file() {
            continue;
        }
        let Ok(entries) = fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if let Some(core) = name.strip_prefix(PARTITION_PREFIX)
                && core.parse::<usize>().is_ok()
                && entry.path().is_dir()
            {
                found = true;
                release_partition(&dir, &entry.path(), &mut out);
                out.cores_released.push(core.parse().unwrap_or_default());
            }
        }
    }
    found.then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_format_like_the_kernel() {
        assert_eq!(format_cpu_list(&[0]), "0");
        assert_eq!(format_cpu_list(&[0, 1]), "0-1");
        assert_eq!(format_cpu_list(&[0, 2, 3, 5]), "0,2-3,5");
        assert_eq!(format_cpu_list(&[]), "");
        for list in ["0", "0-3", "0,2-3,5,7-9"] {
            assert_eq!(
                format_cpu_list(&parse_cpu_list(list).unwrap()),
                list,
                "round trip of {list}"
            );
        }
    }

    fn temp_root(tag: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!(
            "realtime-shield-{tag}-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        fs::create_dir_all(&root).unwrap();
        root
    }

    fn fake_v1(tag: &str, cpus: &str) -> PathBuf {
        let root = temp_root(tag);
        let cpuset = root.join(CPUSET_V1);
        fs::create_dir_all(&cpuset).unwrap();
        fs::write(cpuset.join("cpuset.cpus"), cpus).unwrap();
        fs::write(cpuset.join("cpuset.mems"), "0\n").unwrap();
        fs::write(cpuset.join("tasks"), "").unwrap();
        root
    }

    /// A cgroup-v2 root as the kernel shows it, `subtree` its
    /// `cgroup.subtree_control`.
    fn fake_v2(tag: &str, cpus: &str, subtree: &str) -> PathBuf {
        let root = temp_root(tag);
        let cg = root.join(CGROUP_V2_MOUNTS[0]);
        fs::create_dir_all(&cg).unwrap();
        fs::write(cg.join("cgroup.controllers"), "cpuset cpu io memory pids\n").unwrap();
        fs::write(cg.join("cgroup.subtree_control"), subtree).unwrap();
        fs::write(cg.join("cpuset.cpus.effective"), cpus).unwrap();
        fs::write(cg.join("cgroup.procs"), "").unwrap();
        root
    }

    fn irq(root: &Path, n: u32, affinity: &str) -> PathBuf {
        let dir = root.join(PROC_IRQ).join(n.to_string());
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("smp_affinity_list");
        fs::write(&path, affinity).unwrap();
        path
    }

    /// A save callback that keeps every saved state, in order.
    fn saver(
        log: &mut Vec<Option<ShieldRecord>>,
    ) -> impl FnMut(Option<&ShieldRecord>) -> Result<(), String> + '_ {
        move |r| {
            log.push(r.cloned());
            Ok(())
        }
    }

    #[test]
    fn refusals_name_the_reason_and_change_nothing() {
        let root = fake_v1("refuse", "0-1\n");
        let mut log = Vec::new();
        let mut rec = None;
        let err = add_core(&root, &mut rec, 4, &mut saver(&mut log)).unwrap_err();
        assert_eq!(
            err,
            ShieldError::NoSuchCore {
                core: 4,
                cpus: vec![0, 1]
            }
        );
        assert!(err.to_string().contains("core 4"), "{err}");
        fs::write(root.join(CPUSET_V1).join("cpuset.cpus"), "1\n").unwrap();
        assert_eq!(
            add_core(&root, &mut rec, 1, &mut saver(&mut log)).unwrap_err(),
            ShieldError::NothingLeft { core: 1 }
        );
        assert!(rec.is_none());
        assert!(log.is_empty(), "nothing saved, nothing changed: {log:?}");
        assert!(!root.join(CPUSET_V1).join(SYSTEM_CPUSET).exists());
        fs::remove_dir_all(&root).unwrap();

        // A hybrid system whose v2 hierarchy lacks the cpuset controller.
        let v2 = temp_root("v2-no-cpuset");
        fs::create_dir_all(v2.join(CGROUP_V2_MOUNTS[1])).unwrap();
        fs::write(
            v2.join(CGROUP_V2_MOUNTS[1]).join("cgroup.controllers"),
            "hugetlb\n",
        )
        .unwrap();
        let err = add_core(&v2, &mut rec, 1, &mut saver(&mut log)).unwrap_err();
        assert!(err.to_string().contains("no cpuset controller"), "{err}");
        fs::remove_dir_all(&v2).unwrap();
    }

    #[test]
    fn v1_the_system_cpuset_gets_every_other_cpu_and_the_irqs_follow() {
        let root = fake_v1("apply", "0-3\n");
        let cpuset = root.join(CPUSET_V1);
        fs::write(cpuset.join("tasks"), "100\n101\n").unwrap();
        let irq36 = irq(&root, 36, "0-3\n");

        let mut log = Vec::new();
        let mut rec = None;
        let raised = add_core(&root, &mut rec, 2, &mut saver(&mut log)).unwrap();
        let system = cpuset.join(SYSTEM_CPUSET);
        assert_eq!(raised.rt_cpuset, cpuset);
        // Saved before anything was made: the IRQ's old affinity is in it.
        let first = log[0].clone().unwrap();
        assert_eq!(first.cores, vec![2]);
        assert_eq!(first.irqs[0].affinity, "0-3");
        assert_eq!(
            fs::read_to_string(system.join("cpuset.cpus")).unwrap(),
            "0-1,3"
        );
        assert_eq!(fs::read_to_string(system.join("cpuset.mems")).unwrap(), "0");
        // Each task is one write to the new cpuset's `tasks`.
        assert_eq!(fs::read_to_string(system.join("tasks")).unwrap(), "100101");
        assert_eq!(fs::read_to_string(&irq36).unwrap(), "0-3\n0-1,3");
        assert!(
            raised.summary.contains("2 tasks and 1 IRQs"),
            "{}",
            raised.summary
        );

        // A second holder's core narrows the system cpuset; nothing is re-moved.
        let raised = add_core(&root, &mut rec, 0, &mut saver(&mut log)).unwrap();
        assert_eq!(raised.rt_cpuset, cpuset);
        assert_eq!(rec.as_ref().unwrap().cores, vec![0, 2]);
        assert_eq!(
            fs::read_to_string(system.join("cpuset.cpus")).unwrap(),
            "0-1,31,3"
        );
        assert_eq!(fs::read_to_string(system.join("tasks")).unwrap(), "100101");

        // Releasing core 0 widens it again.
        let r = set_cores(&mut rec, &[2], &mut saver(&mut log));
        assert_eq!(r.cores_released, vec![0]);
        assert!(
            fs::read_to_string(system.join("cpuset.cpus"))
                .unwrap()
                .ends_with("0-1,3")
        );

        fs::write(&irq36, "").unwrap();
        let released = set_cores(&mut rec, &[], &mut saver(&mut log));
        assert!(rec.is_none());
        assert_eq!(log.last(), Some(&None), "the record is dropped at the end");
        assert!(released.tasks_returned >= 2, "{released:?}");
        assert_eq!(released.irqs_restored, 1);
        assert_eq!(fs::read_to_string(&irq36).unwrap(), "0-3");
        // cgroupfs removes a cpuset whose control files are still there; a
        // plain directory cannot: the one problem reported names it.
        assert_eq!(released.problems.len(), 1, "{released:?}");
        assert!(released.problems[0].contains(SYSTEM_CPUSET));
        // Releasing twice does nothing.
        assert_eq!(
            set_cores(&mut rec, &[], &mut saver(&mut log)),
            Released::default()
        );
        fs::remove_dir_all(&root).unwrap();

        // A second core may not take the last CPU.
        let root = fake_v1("last", "0-1\n");
        let mut rec = None;
        add_core(&root, &mut rec, 1, &mut saver(&mut log)).unwrap();
        assert_eq!(
            add_core(&root, &mut rec, 0, &mut saver(&mut log)).unwrap_err(),
            ShieldError::NothingLeft { core: 0 }
        );
        assert_eq!(rec.as_ref().unwrap().cores, vec![1]);
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_failed_save_changes_nothing() {
        let root = fake_v1("nosave", "0-1\n");
        let irq36 = irq(&root, 36, "0-1\n");
        let mut rec = None;
        let mut refuse = |_: Option<&ShieldRecord>| Err("read-only".to_string());
        let err = add_core(&root, &mut rec, 1, &mut refuse).unwrap_err();
        assert!(matches!(err, ShieldError::Record { .. }), "{err}");
        assert!(rec.is_none());
        assert!(err.to_string().contains("nothing changed"), "{err}");
        assert!(!root.join(CPUSET_V1).join(SYSTEM_CPUSET).exists());
        assert_eq!(fs::read_to_string(&irq36).unwrap(), "0-1\n");
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn v2_a_partition_per_core_and_everything_back_at_the_end() {
        let root = fake_v2("v2", "0-3\n", "memory pids\n");
        let cg = root.join(CGROUP_V2_MOUNTS[0]);
        let irq36 = irq(&root, 36, "0-3\n");
        let mut log = Vec::new();
        let mut rec = None;
        let raised = add_core(&root, &mut rec, 3, &mut saver(&mut log)).unwrap();
        let part = cg.join("nanotrack-rt3");
        assert_eq!(raised.rt_cpuset, part);
        // cgroupfs makes this file with the cgroup.
        fs::write(part.join("cgroup.procs"), "").unwrap();
        assert!(
            raised.summary.contains("isolated cpuset partition"),
            "{}",
            raised.summary
        );
        // Recorded before the controller was enabled: it is disabled at the end.
        let first = log[0].clone().unwrap();
        assert_eq!(
            first.hierarchy,
            Hierarchy::V2 {
                root: cg.clone(),
                enabled_cpuset: true,
                partitions: Vec::new()
            }
        );
        assert_eq!(first.irqs[0].affinity, "0-3");
        assert_eq!(
            fs::read_to_string(cg.join("cgroup.subtree_control")).unwrap(),
            "memory pids\n+cpuset"
        );
        assert_eq!(fs::read_to_string(part.join("cpuset.cpus")).unwrap(), "3");
        assert_eq!(
            fs::read_to_string(part.join("cpuset.cpus.partition")).unwrap(),
            "isolated"
        );
        assert_eq!(fs::read_to_string(&irq36).unwrap(), "0-3\n0-2");
        assert_eq!(rec.as_ref().unwrap().rt_cpuset(3), Some(part.clone()));

        // A second core: its own partition; the IRQs leave both.
        let raised = add_core(&root, &mut rec, 1, &mut saver(&mut log)).unwrap();
        let part1 = cg.join("nanotrack-rt1");
        assert_eq!(raised.rt_cpuset, part1);
        assert!(fs::read_to_string(&irq36).unwrap().ends_with("0,2"));
        // The RT process of core 1 went in; releasing core 1 moves it back.
        fs::write(part1.join("cgroup.procs"), "4242\n").unwrap();
        let r = set_cores(&mut rec, &[3], &mut saver(&mut log));
        assert_eq!(r.cores_released, vec![1]);
        // (A plain file keeps what was moved out of it: every pass moves it again.)
        assert!(r.tasks_returned >= 1, "{r:?}");
        assert!(
            fs::read_to_string(cg.join("cgroup.procs"))
                .unwrap()
                .starts_with("4242")
        );
        assert!(
            fs::read_to_string(part1.join("cpuset.cpus.partition"))
                .unwrap()
                .ends_with("member")
        );
        let kept = rec.as_ref().unwrap();
        assert_eq!(kept.cores, vec![3]);
        assert!(
            matches!(&kept.hierarchy, Hierarchy::V2 { partitions, .. } if partitions.len() == 1)
        );

        fs::write(&irq36, "").unwrap();
        let r = set_cores(&mut rec, &[], &mut saver(&mut log));
        assert!(rec.is_none());
        assert_eq!(fs::read_to_string(&irq36).unwrap(), "0-3");
        assert!(
            fs::read_to_string(cg.join("cgroup.subtree_control"))
                .unwrap()
                .ends_with("-cpuset")
        );
        // A plain directory cannot be removed with files in it (cgroupfs
        // can): the one problem names it.
        assert_eq!(r.problems.len(), 1, "{r:?}");
        assert!(r.problems[0].contains("nanotrack-rt3"), "{r:?}");
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn v2_an_enabled_controller_stays_enabled_and_a_refused_partition_is_undone() {
        let root = fake_v2("v2-refused", "0-1\n", "cpuset memory\n");
        let cg = root.join(CGROUP_V2_MOUNTS[0]);
        let part = cg.join("nanotrack-rt1");
        let mut log = Vec::new();
        let mut rec = None;
        // Pre-made and left without a record: release_unrecorded takes it.
        fs::create_dir_all(&part).unwrap();
        fs::write(part.join("cgroup.procs"), "77\n").unwrap();
        let r = release_unrecorded(&root).expect("found");
        assert_eq!(r.cores_released, vec![1]);
        assert!(r.tasks_returned >= 1, "{r:?}");
        assert!(
            fs::read_to_string(part.join("cpuset.cpus.partition"))
                .unwrap()
                .ends_with("member")
        );
        // A partition that is still there (its rmdir failed) is not taken
        // over: the raise is refused and undone.
        let err = add_core(&root, &mut rec, 1, &mut saver(&mut log)).unwrap_err();
        assert!(matches!(err, ShieldError::Io { .. }), "{err}");
        assert!(rec.is_none(), "a failed first raise leaves no shield");
        assert_eq!(log.last(), Some(&None));
        assert_eq!(
            fs::read_to_string(cg.join("cgroup.subtree_control")).unwrap(),
            "cpuset memory\n",
            "the controller was already enabled: left alone"
        );
        fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn partition_read_backs_as_the_kernel_writes_them() {
        assert!(partition_accepted("isolated\n", "isolated").is_ok());
        assert!(partition_accepted("root\n", "root").is_ok());
        assert!(partition_accepted("member\n", "isolated").is_err());
        let e = partition_accepted(
            "isolated invalid (Cpu list in cpuset.cpus not exclusive)\n",
            "isolated",
        )
        .unwrap_err();
        assert!(e.contains("not exclusive"), "{e}");
        assert!(
            partition_accepted("root invalid (Parent is not a partition root)", "root").is_err()
        );
    }
}
