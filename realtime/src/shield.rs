//! Shielding one core for the real-time thread: every other task and every
//! movable interrupt is moved to the remaining cores for the run, and moved
//! back afterwards (what `cset shield` / `tuna isolate` do, without a reboot
//! for `isolcpus=`).
//!
//! Why: a SCHED_FIFO thread without RT throttling still loses its core to any
//! SCHED_OTHER task that becomes runnable there — kernel 6.18's fair deadline
//! server hands starved fair tasks up to 50 ms per second — and to device
//! interrupts routed to it. Measured on the 2-vCPU VM (BENCHMARKS.md): with
//! builds running, C_mp's tracking error in real time went from trips out of
//! range to 15 nm once the other tasks were kept off the RT core.
//!
//! How (cgroup v1 `cpuset`, the hierarchy this machine class has): a cpuset
//! `nanotrack-system` is created below the root cpuset with every online CPU
//! but the shielded one, and every task of the root cpuset is moved into it
//! (per-CPU kernel threads refuse and stay: their work is tiny and bound to
//! their CPU). Processes started later inherit the cpuset of their parent,
//! so the real-time process has to be started in the root cpuset: its path is
//! [`CpuShield::rt_cpuset`] (`rt-tune hold` passes it to its command as
//! `NANOTRACK_RT_CPUSET`; `run.sh` writes rt-loop's pid there before exec).
//! Each IRQ's `smp_affinity_list` is set to the other CPUs and restored.
//! Release moves every task of `nanotrack-system` back (children created
//! during the run included) and removes it. A holder killed by SIGKILL
//! leaves the cpuset behind; the next [`CpuShield::apply`] releases a stale
//! one first.
//!
//! cgroup v2 (a `cpuset.cpus.partition = isolated` child) is not done: the
//! step is refused with that reason, and the run goes on unshielded.

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::environment::parse_cpu_list;

/// cgroup v1 cpuset hierarchy, relative to the root of the file system.
pub const CPUSET_V1: &str = "sys/fs/cgroup/cpuset";
/// Marker of a cgroup v2 (unified) hierarchy.
pub const CGROUP_V2_CONTROLLERS: &str = "sys/fs/cgroup/cgroup.controllers";
/// Interrupt directory.
pub const PROC_IRQ: &str = "proc/irq";
/// Name of the cpuset that holds everything but the real-time process.
pub const SYSTEM_CPUSET: &str = "nanotrack-system";

/// Why the shield could not be raised.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ShieldError {
    /// No cgroup-v1 cpuset hierarchy (v2 or none).
    NoCpusetV1 {
        /// What was found instead.
        detail: String,
    },
    /// The core is not one of the root cpuset's CPUs.
    NoSuchCore {
        /// Requested core.
        core: usize,
        /// The root cpuset's CPUs.
        cpus: Vec<usize>,
    },
    /// Shielding the core would leave no CPU for the rest of the system.
    NothingLeft {
        /// Requested core.
        core: usize,
    },
    /// A cpuset file could not be read or written.
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        detail: String,
    },
}

impl std::fmt::Display for ShieldError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::NoCpusetV1 { detail } => write!(f, "no cgroup-v1 cpuset hierarchy: {detail}"),
            Self::NoSuchCore { core, cpus } => {
                write!(f, "core {core} is not in the root cpuset's CPUs {cpus:?}")
            }
            Self::NothingLeft { core } => {
                write!(f, "shielding core {core} would leave no CPU for the system")
            }
            Self::Io { path, detail } => write!(f, "{}: {detail}", path.display()),
        }
    }
}

impl std::error::Error for ShieldError {}

/// A raised shield; [`CpuShield::release`] (or drop) lowers it.
#[derive(Debug)]
pub struct CpuShield {
    core: usize,
    root_cpuset: PathBuf,
    system_cpuset: PathBuf,
    /// IRQ affinity files and their saved contents.
    saved_irqs: Vec<(PathBuf, String)>,
    /// Tasks moved to the system cpuset / left (per-CPU kernel threads).
    moved: usize,
    unmovable: usize,
    irqs_moved: usize,
    released: bool,
}

/// What [`CpuShield::release`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Released {
    /// Tasks moved back to the root cpuset.
    pub tasks_returned: usize,
    /// IRQ affinities written back.
    pub irqs_restored: usize,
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

/// Moves every task listed in `from/tasks` to `to/tasks`; returns (moved,
/// refused). Tasks that exit meanwhile count as neither.
fn move_tasks(from: &Path, to: &Path) -> Result<(usize, usize), ShieldError> {
    let list = read(&from.join("tasks"))?;
    let target = to.join("tasks");
    let (mut moved, mut refused) = (0, 0);
    for tid in list.split_whitespace() {
        match write_control(&target, tid) {
            Ok(()) => moved += 1,
            Err(e) if e.raw_os_error() == Some(libc::ESRCH) => {}
            Err(_) => refused += 1,
        }
    }
    Ok((moved, refused))
}

impl CpuShield {
    /// Raises the shield on the real system.
    pub fn apply(core: usize) -> Result<Self, ShieldError> {
        Self::apply_at(Path::new("/"), core)
    }

    /// Raises the shield below `root` (a fake tree in tests). On error nothing
    /// is left changed.
    pub fn apply_at(root: &Path, core: usize) -> Result<Self, ShieldError> {
        let root_cpuset = root.join(CPUSET_V1);
        if !root_cpuset.join("cpuset.cpus").is_file() {
            let detail = if root.join(CGROUP_V2_CONTROLLERS).is_file() {
                "this is a cgroup-v2 system (isolated cpuset partitions are not implemented; \
                 use isolcpus= on the kernel command line)"
                    .to_string()
            } else {
                format!("{} not found", root_cpuset.display())
            };
            return Err(ShieldError::NoCpusetV1 { detail });
        }
        let cpus = parse_cpu_list(&read(&root_cpuset.join("cpuset.cpus"))?).unwrap_or_default();
        if !cpus.contains(&core) {
            return Err(ShieldError::NoSuchCore { core, cpus });
        }
        let others: Vec<usize> = cpus.iter().copied().filter(|&c| c != core).collect();
        if others.is_empty() {
            return Err(ShieldError::NothingLeft { core });
        }
        let mems = read(&root_cpuset.join("cpuset.mems"))?;
        let system_cpuset = root_cpuset.join(SYSTEM_CPUSET);
        if system_cpuset.exists() {
            // Left by a holder that was killed: give its tasks back first.
            let _ = move_tasks(&system_cpuset, &root_cpuset);
            let _ = fs::remove_dir(&system_cpuset);
        }
        if let Err(e) = fs::create_dir(&system_cpuset) {
            return Err(io_err(&system_cpuset, e));
        }
        let mut shield = Self {
            core,
            root_cpuset,
            system_cpuset,
            saved_irqs: Vec::new(),
            moved: 0,
            unmovable: 0,
            irqs_moved: 0,
            released: false,
        };
        let others_list = format_cpu_list(&others);
        let configure = [
            ("cpuset.cpus", others_list.as_str()),
            ("cpuset.mems", mems.trim()),
        ];
        for (file, value) in configure {
            let path = shield.system_cpuset.join(file);
            if let Err(e) = write_control(&path, value) {
                let err = io_err(&path, e);
                shield.release();
                return Err(err);
            }
        }
        match move_tasks(&shield.root_cpuset, &shield.system_cpuset) {
            Ok((moved, refused)) => {
                shield.moved = moved;
                shield.unmovable = refused;
            }
            Err(e) => {
                shield.release();
                return Err(e);
            }
        }
        shield.move_irqs(root, &others_list);
        Ok(shield)
    }

    /// Routes every IRQ that accepts it to the other CPUs, saving the old
    /// affinity (some, like the timer's, refuse: left as they are).
    fn move_irqs(&mut self, root: &Path, others_list: &str) {
        let Ok(dir) = fs::read_dir(root.join(PROC_IRQ)) else {
            return;
        };
        for entry in dir.flatten() {
            let path = entry.path().join("smp_affinity_list");
            let Ok(old) = fs::read_to_string(&path) else {
                continue;
            };
            if write_control(&path, others_list).is_ok() {
                self.saved_irqs.push((path, old.trim().to_string()));
                self.irqs_moved += 1;
            }
        }
    }

    /// The shielded core.
    pub fn core(&self) -> usize {
        self.core
    }

    /// The cpuset the real-time process must be started in (write its pid to
    /// `cgroup.procs` there): the root cpuset, which still has the shielded core.
    pub fn rt_cpuset(&self) -> &Path {
        &self.root_cpuset
    }

    /// One line on what was done.
    pub fn summary(&self) -> String {
        format!(
            "core {} shielded: {} tasks and {} IRQs moved to the other cores ({} per-CPU \
             kernel threads stay); start the RT process in {}",
            self.core,
            self.moved,
            self.irqs_moved,
            self.unmovable,
            self.root_cpuset.display()
        )
    }

    /// Lowers the shield: every task back to the root cpuset (several passes,
    /// for tasks forked meanwhile), the cpuset removed, IRQs restored.
    pub fn release(&mut self) -> Released {
        let mut out = Released::default();
        if self.released {
            return out;
        }
        self.released = true;
        if self.system_cpuset.exists() {
            for _ in 0..5 {
                match move_tasks(&self.system_cpuset, &self.root_cpuset) {
                    Ok((0, _)) => break,
                    Ok((n, _)) => out.tasks_returned += n,
                    Err(e) => {
                        out.problems.push(e.to_string());
                        break;
                    }
                }
            }
            if let Err(e) = fs::remove_dir(&self.system_cpuset) {
                out.problems.push(format!(
                    "{}: {e}; remove it by hand once empty (rmdir)",
                    self.system_cpuset.display()
                ));
            }
        }
        for (path, old) in self.saved_irqs.drain(..) {
            match write_control(&path, &old) {
                Ok(()) => out.irqs_restored += 1,
                Err(e) => out.problems.push(format!("{}: {e}", path.display())),
            }
        }
        out
    }
}

impl Drop for CpuShield {
    fn drop(&mut self) {
        for p in self.release().problems {
            eprintln!("warning: cpu shield: {p}");
        }
    }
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

    fn fake_root(tag: &str, cpus: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!(
            "realtime-shield-{tag}-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        let cpuset = root.join(CPUSET_V1);
        fs::create_dir_all(&cpuset).unwrap();
        fs::write(cpuset.join("cpuset.cpus"), cpus).unwrap();
        fs::write(cpuset.join("cpuset.mems"), "0\n").unwrap();
        fs::write(cpuset.join("tasks"), "").unwrap();
        root
    }

    #[test]
    fn refusals_name_the_reason_and_change_nothing() {
        let root = fake_root("refuse", "0-1\n");
        let err = CpuShield::apply_at(&root, 4).unwrap_err();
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
            CpuShield::apply_at(&root, 1).unwrap_err(),
            ShieldError::NothingLeft { core: 1 }
        );
        assert!(!root.join(CPUSET_V1).join(SYSTEM_CPUSET).exists());
        fs::remove_dir_all(&root).unwrap();

        let v2 = fake_root("v2", "0-1");
        fs::remove_dir_all(v2.join(CPUSET_V1)).unwrap();
        fs::write(v2.join(CGROUP_V2_CONTROLLERS), "cpuset cpu\n").unwrap();
        let err = CpuShield::apply_at(&v2, 1).unwrap_err();
        assert!(err.to_string().contains("cgroup-v2"), "{err}");
        fs::remove_dir_all(&v2).unwrap();
    }

    #[test]
    fn the_system_cpuset_gets_every_other_cpu_and_the_irqs_follow() {
        let root = fake_root("apply", "0-3\n");
        let cpuset = root.join(CPUSET_V1);
        fs::write(cpuset.join("tasks"), "100\n101\n").unwrap();
        let irq = root.join(PROC_IRQ).join("36");
        fs::create_dir_all(&irq).unwrap();
        fs::write(irq.join("smp_affinity_list"), "0-3\n").unwrap();

        let mut shield = CpuShield::apply_at(&root, 2).unwrap();
        let system = cpuset.join(SYSTEM_CPUSET);
        assert_eq!(shield.core(), 2);
        assert_eq!(shield.rt_cpuset(), cpuset.as_path());
        assert_eq!(
            fs::read_to_string(system.join("cpuset.cpus")).unwrap(),
            "0-1,3"
        );
        assert_eq!(fs::read_to_string(system.join("cpuset.mems")).unwrap(), "0");
        // Each task is one write to the new cpuset's `tasks`.
        assert_eq!(fs::read_to_string(system.join("tasks")).unwrap(), "100101");
        assert_eq!(
            fs::read_to_string(irq.join("smp_affinity_list")).unwrap(),
            "0-3\n0-1,3"
        );
        assert!(
            shield.summary().contains("2 tasks and 1 IRQs"),
            "{}",
            shield.summary()
        );

        fs::write(irq.join("smp_affinity_list"), "").unwrap();
        let released = shield.release();
        assert!(released.tasks_returned >= 2, "{released:?}");
        assert_eq!(released.irqs_restored, 1);
        assert_eq!(
            fs::read_to_string(irq.join("smp_affinity_list")).unwrap(),
            "0-3"
        );
        // cgroupfs removes a cpuset whose control files are still there; a
        // plain directory cannot: the one problem reported names it.
        assert_eq!(released.problems.len(), 1, "{released:?}");
        assert!(released.problems[0].contains(SYSTEM_CPUSET));
        // Releasing twice does nothing.
        assert_eq!(shield.release(), Released::default());
        fs::remove_dir_all(&root).unwrap();
    }
}
