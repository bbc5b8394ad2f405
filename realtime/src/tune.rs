//! Standard tuning for a run, restored when the guard is dropped.
//!
//! [`TuneGuard::apply`] (root `/`) or [`TuneGuard::apply_at`] (a fake root for tests):
//! * writes `-1` to `proc/sys/kernel/sched_rt_runtime_us` (no RT throttling, so a
//!   SCHED_FIFO spin is not stopped for 50 ms every second), remembering the old
//!   value and writing it back on restore;
//! * opens `dev/cpu_dma_latency`, writes a native-endian `0i32` and keeps the fd
//!   open for the run: the kernel keeps the PM-QoS request while the fd is open and
//!   drops it when it is closed, so closing *is* the restore (it also happens if the
//!   process is killed).
//!
//! * with [`TuneOptions::shield_core`], keeps every other task and movable IRQ
//!   off that core for the run ([`crate::shield::CpuShield`]); the RT process
//!   must then be started in [`TuneGuard::rt_cpuset`].
//!
//! Restoring the RT runtime needs the process to get to run its restore: a guard
//! dropped by unwinding, normal exit, or `rt-tune hold` catching SIGINT/SIGTERM/
//! SIGHUP all restore; SIGKILL does not (restore by hand with
//! `echo 950000 > /proc/sys/kernel/sched_rt_runtime_us`). Nested guards restore
//! correctly only in LIFO order.

use crate::environment::{paths, read_cpu_dma_latency};
use crate::setup::StepOutcome;
use crate::shield::CpuShield;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which tuning to apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TuneOptions {
    /// Write -1 to `sched_rt_runtime_us` for the run.
    pub unthrottle_rt: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 for the run.
    pub hold_cpu_dma_latency: bool,
    /// Shield this core for the RT thread (everything else moved off it).
    pub shield_core: Option<usize>,
}

impl Default for TuneOptions {
    fn default() -> Self {
        Self {
            unthrottle_rt: true,
            hold_cpu_dma_latency: true,
            shield_core: None,
        }
    }
}

const STEP_RT: &str = "rt-throttling";
const STEP_DMA: &str = "cpu-dma-latency";
const STEP_SHIELD: &str = "shield-core";

/// Applied tuning; restores it on [`TuneGuard::restore`] or drop.
#[derive(Debug)]
pub struct TuneGuard {
    root: PathBuf,
    saved_rt_runtime: Option<i64>,
    dma: Option<File>,
    shield: Option<CpuShield>,
    steps: Vec<StepOutcome>,
    restored: bool,
}

fn write_int(path: &Path, v: i64) -> std::io::Result<()> {
    let mut f = OpenOptions::new().write(true).truncate(true).open(path)?;
    f.write_all(format!("{v}\n").as_bytes())
}

impl TuneGuard {
    /// Applies the tuning to the real system.
    pub fn apply(opts: &TuneOptions) -> Self {
        Self::apply_at(Path::new("/"), opts)
    }

    /// Applies the tuning below `root` (a fake tree in tests). Never panics; each
    /// step's outcome is in [`TuneGuard::steps`].
    pub fn apply_at(root: &Path, opts: &TuneOptions) -> Self {
        let mut g = TuneGuard {
            root: root.to_path_buf(),
            saved_rt_runtime: None,
            dma: None,
            shield: None,
            steps: Vec::new(),
            restored: false,
        };
        let rt = if opts.unthrottle_rt {
            g.unthrottle()
        } else {
            StepOutcome::skipped(STEP_RT, "not requested")
        };
        g.steps.push(rt);
        let dma = if opts.hold_cpu_dma_latency {
            g.hold_dma()
        } else {
            StepOutcome::skipped(STEP_DMA, "not requested")
        };
        g.steps.push(dma);
        let shield = match opts.shield_core {
            Some(core) => match CpuShield::apply_at(root, core) {
                Ok(shield) => {
                    let outcome = StepOutcome::applied(STEP_SHIELD, shield.summary());
                    g.shield = Some(shield);
                    outcome
                }
                Err(e) => StepOutcome::refused(STEP_SHIELD, e.to_string()),
            },
            None => StepOutcome::skipped(STEP_SHIELD, "not requested"),
        };
        g.steps.push(shield);
        g
    }

    /// Where the RT process must be started (its pid written to
    /// `cgroup.procs`) while a core is shielded; `None` without a shield.
    pub fn rt_cpuset(&self) -> Option<&Path> {
        self.shield.as_ref().map(CpuShield::rt_cpuset)
    }

    fn unthrottle(&mut self) -> StepOutcome {
        let path = self.root.join(paths::RT_RUNTIME);
        let old = match fs::read_to_string(&path) {
            Ok(s) => match crate::environment::parse_int(&s) {
                Some(v) => v,
                None => {
                    return StepOutcome::refused(
                        STEP_RT,
                        format!("cannot parse {} ({:?})", path.display(), s.trim()),
                    );
                }
            },
            Err(e) => {
                return StepOutcome::refused(STEP_RT, format!("{}: {e}", path.display()));
            }
        };
        if old == -1 {
            return StepOutcome::skipped(STEP_RT, "sched_rt_runtime_us already -1");
        }
        match write_int(&path, -1) {
            Ok(()) => {
                self.saved_rt_runtime = Some(old);
                StepOutcome::applied(STEP_RT, format!("sched_rt_runtime_us {old} -> -1"))
            }
            Err(e) => {
                StepOutcome::refused(STEP_RT, format!("writing -1 to {}: {e}", path.display()))
            }
        }
    }

    fn hold_dma(&mut self) -> StepOutcome {
        let path = self.root.join(paths::CPU_DMA_LATENCY);
        let mut f = match OpenOptions::new().write(true).open(&path) {
            Ok(f) => f,
            Err(e) => return StepOutcome::refused(STEP_DMA, format!("{}: {e}", path.display())),
        };
        if let Err(e) = f.write_all(&0i32.to_ne_bytes()) {
            return StepOutcome::refused(STEP_DMA, format!("writing 0 to {}: {e}", path.display()));
        }
        self.dma = Some(f);
        let now = read_cpu_dma_latency(&self.root);
        StepOutcome::applied(STEP_DMA, format!("holding 0 µs (target now reads {now})"))
    }

    /// Outcomes of the apply steps.
    pub fn steps(&self) -> &[StepOutcome] {
        &self.steps
    }

    /// One warning per refused apply step.
    pub fn warnings(&self) -> impl Iterator<Item = String> + '_ {
        self.steps
            .iter()
            .filter(|s| s.is_refused())
            .map(|s| format!("warning: rt tune: {s} (running untuned)"))
    }

    /// `true` while the `cpu_dma_latency` fd is held.
    pub fn holds_cpu_dma_latency(&self) -> bool {
        self.dma.is_some()
    }

    /// The `sched_rt_runtime_us` value that restore will write back, if changed.
    pub fn saved_rt_runtime(&self) -> Option<i64> {
        self.saved_rt_runtime
    }

    /// Restores now and reports each restore step.
    pub fn restore(mut self) -> Vec<StepOutcome> {
        self.restore_inner()
    }

    fn restore_inner(&mut self) -> Vec<StepOutcome> {
        if self.restored {
            return Vec::new();
        }
        self.restored = true;
        let mut out = Vec::new();
        match self.saved_rt_runtime.take() {
            Some(old) => {
                let path = self.root.join(paths::RT_RUNTIME);
                out.push(match write_int(&path, old) {
                    Ok(()) => {
                        StepOutcome::applied("restore-rt", format!("sched_rt_runtime_us -> {old}"))
                    }
                    Err(e) => StepOutcome::refused(
                        "restore-rt",
                        format!(
                            "writing {old} to {}: {e}; restore by hand: echo {old} > {}",
                            path.display(),
                            path.display()
                        ),
                    ),
                });
            }
            None => out.push(StepOutcome::skipped("restore-rt", "nothing changed")),
        }
        match self.dma.take() {
            Some(f) => {
                drop(f);
                out.push(StepOutcome::applied(
                    "restore-dma",
                    "closed cpu_dma_latency (request released)",
                ));
            }
            None => out.push(StepOutcome::skipped("restore-dma", "not held")),
        }
        match self.shield.take() {
            Some(mut shield) => {
                let released = shield.release();
                let detail = format!(
                    "core {}: {} tasks back on every core, {} IRQ affinities restored",
                    shield.core(),
                    released.tasks_returned,
                    released.irqs_restored
                );
                out.push(if released.problems.is_empty() {
                    StepOutcome::applied("restore-shield", detail)
                } else {
                    StepOutcome::refused(
                        "restore-shield",
                        format!("{detail}; {}", released.problems.join("; ")),
                    )
                });
            }
            None => out.push(StepOutcome::skipped("restore-shield", "not shielded")),
        }
        out
    }
}

impl Drop for TuneGuard {
    fn drop(&mut self) {
        for s in self.restore_inner() {
            if s.is_refused() {
                eprintln!("warning: rt tune: {s}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environment::{DMA_LATENCY_DEFAULT_US, write_fake};

    fn fake_root(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "realtime-tune-{tag}-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        fs::create_dir_all(&d).unwrap();
        write_fake(&d, paths::RT_RUNTIME, b"950000\n").unwrap();
        write_fake(
            &d,
            paths::CPU_DMA_LATENCY,
            &DMA_LATENCY_DEFAULT_US.to_ne_bytes(),
        )
        .unwrap();
        d
    }

    fn rt_runtime(root: &Path) -> String {
        fs::read_to_string(root.join(paths::RT_RUNTIME))
            .unwrap()
            .trim()
            .to_string()
    }

    #[test]
    fn apply_and_restore_on_drop() {
        let root = fake_root("drop");
        {
            let g = TuneGuard::apply_at(&root, &TuneOptions::default());
            assert!(
                g.steps()[..2].iter().all(|s| s.is_applied()),
                "{:?}",
                g.steps()
            );
            assert!(g.rt_cpuset().is_none());
            assert_eq!(rt_runtime(&root), "-1");
            assert_eq!(g.saved_rt_runtime(), Some(950_000));
            assert!(g.holds_cpu_dma_latency());
            assert_eq!(
                read_cpu_dma_latency(&root),
                crate::environment::Reading::Value(0)
            );
            assert_eq!(g.warnings().count(), 0);
        }
        assert_eq!(rt_runtime(&root), "950000");
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn explicit_restore_reports_and_is_idempotent() {
        let root = fake_root("explicit");
        let g = TuneGuard::apply_at(&root, &TuneOptions::default());
        let r = g.restore();
        assert_eq!(r.len(), 3);
        assert!(r[..2].iter().all(|s| s.is_applied()), "{r:?}");
        assert_eq!(rt_runtime(&root), "950000");
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn already_unthrottled_is_skipped_and_left_alone() {
        let root = fake_root("already");
        write_fake(&root, paths::RT_RUNTIME, b"-1\n").unwrap();
        let g = TuneGuard::apply_at(&root, &TuneOptions::default());
        assert!(matches!(
            g.steps()[0].outcome,
            crate::setup::Outcome::Skipped { .. }
        ));
        drop(g);
        assert_eq!(rt_runtime(&root), "-1");
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn missing_files_are_refused_not_panicking() {
        let root = std::env::temp_dir().join(format!(
            "realtime-tune-missing-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        let g = TuneGuard::apply_at(&root, &TuneOptions::default());
        assert!(g.steps()[..2].iter().all(|s| s.is_refused()));
        assert_eq!(g.warnings().count(), 2);
        let r = g.restore();
        assert!(r.iter().all(|s| !s.is_refused()));
    }

    #[test]
    fn options_skip_steps() {
        let root = fake_root("opts");
        let g = TuneGuard::apply_at(
            &root,
            &TuneOptions {
                unthrottle_rt: false,
                hold_cpu_dma_latency: false,
                shield_core: None,
            },
        );
        assert!(
            g.steps()
                .iter()
                .all(|s| matches!(s.outcome, crate::setup::Outcome::Skipped { .. }))
        );
        assert_eq!(rt_runtime(&root), "950000");
        drop(g);
        fs::remove_dir_all(root).unwrap();
    }
}
