//! Standard tuning for a run, shared between holders, recorded before it is
//! changed and restored by the last holder, or after a holder was killed.
//!
//! [`TuneGuard::apply`] (root `/`) or [`TuneGuard::apply_at`] (a fake root for tests):
//! * writes `-1` to `proc/sys/kernel/sched_rt_runtime_us` (no RT throttling, so a
//!   SCHED_FIFO spin is not stopped for 50 ms every second);
//! * opens `dev/cpu_dma_latency`, writes a native-endian `0i32` and keeps the fd
//!   open for the run: the kernel keeps the PM-QoS request while the fd is open and
//!   drops it when it is closed, so closing *is* the restore (it also happens if the
//!   process is killed), and several holders' requests simply add up;
//! * with [`TuneOptions::shield_core`], keeps every other task and movable IRQ
//!   off that core for the run ([`crate::shield`]); the RT process must then be
//!   started in [`TuneGuard::rt_cpuset`].
//!
//! # Holders, records, restore
//!
//! Every guard is a *holder* with an instance name (one holder per
//! instance) registered in the records of [`crate::records`] (`/run/nanotrack`)
//! before anything is changed; the machine-level record keeps the original
//! `sched_rt_runtime_us` and the shield's undo information, also written
//! before each change. So:
//! * the first holder that changes a setting records its original value;
//!   later holders share it; only when no live holder needs it any more is
//!   it written back (the last holder to end restores the baseline);
//! * a core shielded for one holder is refused to another
//!   ([`Conflict`]: two SCHED_FIFO spinners on one core starve each other);
//!   different cores can be shielded side by side;
//! * every apply, release and [`restore_at`] first removes the records of
//!   dead holders (pid gone, a zombie, or reused: [`crate::records::alive`])
//!   and puts back what only they needed: a holder killed by SIGKILL is
//!   restored by the next start or by `rt-tune restore`, never taken for the
//!   baseline. `rt-tune hold` also starts a guardian that does this the
//!   moment the holder dies.
//!
//! Without a usable records directory nothing but `cpu_dma_latency` is
//! changed (each step refused with the reason).

use crate::environment::{paths, read_cpu_dma_latency};
use crate::records::{self, Holder, MachineRecord, Records};
use crate::setup::StepOutcome;
use crate::shield::{self, ShieldRecord};
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Which tuning to apply, for whom.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TuneOptions {
    /// Write -1 to `sched_rt_runtime_us` for the run.
    pub unthrottle_rt: bool,
    /// Hold `/dev/cpu_dma_latency` at 0 for the run.
    pub hold_cpu_dma_latency: bool,
    /// Shield this core for the RT thread (everything else moved off it).
    pub shield_core: Option<usize>,
    /// The holder's instance name (`None`: `pid<PID>`).
    pub instance: Option<String>,
    /// The pid of a guardian that restores if this holder is killed.
    pub guardian_pid: Option<u32>,
}

impl Default for TuneOptions {
    fn default() -> Self {
        Self {
            unthrottle_rt: true,
            hold_cpu_dma_latency: true,
            shield_core: None,
            instance: None,
            guardian_pid: None,
        }
    }
}

/// Why a holder is refused outright (nothing changed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{reason}")]
pub struct Conflict {
    /// Why, naming the other holder.
    pub reason: String,
}

const STEP_RT: &str = "rt-throttling";
const STEP_DMA: &str = "cpu-dma-latency";
const STEP_SHIELD: &str = "shield-core";
const STEP_RECOVER: &str = "recover";
const STEP_RESTORE_RT: &str = "restore-rt";
const STEP_RESTORE_DMA: &str = "restore-dma";
const STEP_RESTORE_SHIELD: &str = "restore-shield";

/// Applied tuning; restores it on [`TuneGuard::restore`] or drop.
#[derive(Debug)]
pub struct TuneGuard {
    root: PathBuf,
    instance: String,
    registered: bool,
    unthrottle_rt: bool,
    saved_rt_runtime: Option<i64>,
    dma: Option<File>,
    rt_cpuset: Option<PathBuf>,
    steps: Vec<StepOutcome>,
    restored: bool,
}

fn write_int(path: &Path, v: i64) -> std::io::Result<()> {
    let mut f = OpenOptions::new().write(true).truncate(true).open(path)?;
    f.write_all(format!("{v}\n").as_bytes())
}

fn cores_text(cores: &[usize]) -> String {
    let list: Vec<String> = cores.iter().map(usize::to_string).collect();
    match list.len() {
        1 => format!("core {}", list[0]),
        _ => format!("cores {}", list.join(", ")),
    }
}

/// Removes the records of dead holders and puts back what only they
/// needed; then releases a shield found without any record. Returns the
/// live holders.
fn recover(
    root: &Path,
    records: &Records,
    machine: &mut MachineRecord,
    steps: &mut Vec<StepOutcome>,
) -> Vec<Holder> {
    let mut live = Vec::new();
    for entry in records.holders() {
        match entry {
            Ok(h) if records::alive(h.pid, h.start_time) => live.push(h),
            Ok(h) => {
                let removed = records.remove_holder(&h.instance);
                steps.push(match removed {
                    Ok(()) => StepOutcome::applied(
                        STEP_RECOVER,
                        format!("holder {} is gone: its record removed", h.describe()),
                    ),
                    Err(e) => StepOutcome::refused(STEP_RECOVER, e),
                });
            }
            Err((path, why)) => {
                let _ = records.remove_file(&path);
                steps.push(StepOutcome::applied(
                    STEP_RECOVER,
                    format!("unreadable record {} ({why}) removed", path.display()),
                ));
            }
        }
    }
    reconcile(root, records, machine, &live, steps);
    if machine.shield.is_none()
        && let Some(r) = shield::release_unrecorded(root)
    {
        let detail = format!(
            "a shield without a record (an older rt-tune's, or made by hand) released: {} \
             tasks moved back; the IRQs' old affinities are not known: left as they are",
            r.tasks_returned
        );
        steps.push(if r.problems.is_empty() {
            StepOutcome::applied(STEP_RECOVER, detail)
        } else {
            StepOutcome::refused(STEP_RECOVER, format!("{detail}; {}", r.problems.join("; ")))
        });
    }
    live
}

/// Puts back whatever no live holder needs any more.
fn reconcile(
    root: &Path,
    records: &Records,
    machine: &mut MachineRecord,
    live: &[Holder],
    steps: &mut Vec<StepOutcome>,
) {
    if let Some(orig) = machine.rt_runtime_us
        && !live.iter().any(|h| h.unthrottle_rt)
    {
        let path = root.join(paths::RT_RUNTIME);
        steps.push(match write_int(&path, orig) {
            Ok(()) => {
                machine.rt_runtime_us = None;
                let saved = records.write_machine(machine);
                StepOutcome::applied(
                    STEP_RESTORE_RT,
                    format!(
                        "sched_rt_runtime_us -> {orig} (the value before the first holder){}",
                        saved.err().map_or(String::new(), |e| format!("; {e}"))
                    ),
                )
            }
            Err(e) => StepOutcome::refused(
                STEP_RESTORE_RT,
                format!(
                    "writing {orig} to {}: {e}; restore by hand: echo {orig} > {}",
                    path.display(),
                    path.display()
                ),
            ),
        });
    }
    let Some(rec) = &machine.shield else {
        return;
    };
    let wanted: Vec<usize> = live.iter().filter_map(|h| h.shield_core).collect();
    let keep: Vec<usize> = rec
        .cores
        .iter()
        .copied()
        .filter(|c| wanted.contains(c))
        .collect();
    if keep == rec.cores {
        return;
    }
    let kind = rec.kind();
    let rt = machine.rt_runtime_us;
    let mut save = |s: Option<&ShieldRecord>| {
        records.write_machine(&MachineRecord {
            version: records::VERSION,
            rt_runtime_us: rt,
            shield: s.cloned(),
        })
    };
    let released = shield::set_cores(&mut machine.shield, &keep, &mut save);
    let mut detail = format!(
        "{} released ({kind}): {} tasks moved back, {} IRQ affinities restored",
        cores_text(&released.cores_released),
        released.tasks_returned,
        released.irqs_restored
    );
    if !keep.is_empty() {
        detail.push_str(&format!("; {} stay shielded", cores_text(&keep)));
    }
    steps.push(if released.problems.is_empty() {
        StepOutcome::applied(STEP_RESTORE_SHIELD, detail)
    } else {
        StepOutcome::refused(
            STEP_RESTORE_SHIELD,
            format!("{detail}; {}", released.problems.join("; ")),
        )
    });
}

/// What `holder` keeps changed (for "left alone" lines).
fn needs(h: &Holder) -> String {
    let mut what = Vec::new();
    if h.unthrottle_rt {
        what.push("RT throttling off".to_string());
    }
    if let Some(c) = h.shield_core {
        what.push(format!("core {c} shielded"));
    }
    if what.is_empty() {
        what.push("cpu_dma_latency only".into());
    }
    what.join(", ")
}

/// `rt-tune restore`: removes the records of dead holders and puts back
/// what only they needed (and a shield left without any record); what live
/// holders need is left alone and named. Idempotent: a second call finds
/// nothing to restore.
pub fn restore_at(root: &Path) -> Result<Vec<StepOutcome>, String> {
    let records = Records::lock(root)?;
    let mut machine = records.machine()?;
    let mut steps = Vec::new();
    let live = recover(root, &records, &mut machine, &mut steps);
    if steps.is_empty() {
        steps.push(StepOutcome::skipped(
            "restore",
            if live.is_empty() {
                "nothing to restore"
            } else {
                "nothing to restore for a holder that is gone"
            },
        ));
    }
    for h in &live {
        steps.push(StepOutcome::skipped(
            "restore",
            format!("left alone: {} holds {}", h.describe(), needs(h)),
        ));
    }
    Ok(steps)
}

impl TuneGuard {
    /// Applies the tuning to the real system.
    pub fn apply(opts: &TuneOptions) -> Result<Self, Conflict> {
        Self::apply_at(Path::new("/"), opts)
    }

    /// Applies the tuning below `root` (a fake tree in tests), records
    /// below `root` too. A refused step is in [`TuneGuard::steps`] (the run
    /// goes on); another holder of the same instance or the same shielded
    /// core is a [`Conflict`] and nothing is changed.
    pub fn apply_at(root: &Path, opts: &TuneOptions) -> Result<Self, Conflict> {
        let instance = opts
            .instance
            .clone()
            .unwrap_or_else(|| format!("pid{}", std::process::id()));
        let mut g = TuneGuard {
            root: root.to_path_buf(),
            instance: instance.clone(),
            registered: false,
            unthrottle_rt: opts.unthrottle_rt,
            saved_rt_runtime: None,
            dma: None,
            rt_cpuset: None,
            steps: Vec::new(),
            restored: false,
        };
        if !records::valid_instance(&instance) {
            return Err(Conflict {
                reason: format!(
                    "invalid instance name {instance:?} (1-64 of A-Z a-z 0-9 _ - ., not starting with .)"
                ),
            });
        }
        let recorded = opts.unthrottle_rt || opts.shield_core.is_some();
        // The record comes first: without it nothing but the fd-held
        // cpu_dma_latency may change.
        let mut unrecorded: Option<String> = None;
        let mut state: Option<(Records, MachineRecord)> = None;
        if recorded {
            match Records::lock(root) {
                Ok(records) => match records.machine() {
                    Ok(machine) => state = Some((records, machine)),
                    Err(e) => {
                        unrecorded = Some(format!(
                            "the machine record is unreadable ({e}): nothing changed on its \
                             basis; fix or remove it, then `rt-tune restore`"
                        ))
                    }
                },
                Err(e) => {
                    unrecorded = Some(format!(
                        "cannot keep the tuning record in {} ({e}): not changed, since a \
                         killed holder could not be restored",
                        Records::dir_at(root).display()
                    ))
                }
            }
        }
        if let Some((records, machine)) = &mut state {
            let live = recover(root, records, machine, &mut g.steps);
            if let Some(h) = live.iter().find(|h| h.instance == instance) {
                return Err(Conflict {
                    reason: format!(
                        "instance {instance} is already tuned by {} (rt-tune hold); use \
                         another --instance",
                        h.describe()
                    ),
                });
            }
            if let Some(core) = opts.shield_core
                && let Some(h) = live.iter().find(|h| h.shield_core == Some(core))
            {
                return Err(Conflict {
                    reason: format!(
                        "core {core} is already shielded for {}: two SCHED_FIFO spinners on \
                         one core starve each other; wait for it to end, or shield another core",
                        h.describe()
                    ),
                });
            }
            let holder = Holder {
                version: records::VERSION,
                instance: instance.clone(),
                pid: std::process::id(),
                start_time: records::own_start_time(),
                guardian_pid: opts.guardian_pid,
                unthrottle_rt: opts.unthrottle_rt,
                shield_core: opts.shield_core,
            };
            match records.write_holder(&holder) {
                Ok(()) => g.registered = true,
                Err(e) => {
                    unrecorded = Some(format!("cannot write the holder record ({e}): not changed"))
                }
            }
        }

        let rt = match (&mut state, opts.unthrottle_rt, &unrecorded) {
            (_, false, _) => StepOutcome::skipped(STEP_RT, "not requested"),
            (Some((records, machine)), true, None) => g.unthrottle(records, machine),
            (_, true, why) => {
                StepOutcome::refused(STEP_RT, why.clone().unwrap_or_else(|| "no record".into()))
            }
        };
        g.steps.push(rt);
        let dma = if opts.hold_cpu_dma_latency {
            g.hold_dma()
        } else {
            StepOutcome::skipped(STEP_DMA, "not requested")
        };
        g.steps.push(dma);
        let shield = match (&mut state, opts.shield_core, &unrecorded) {
            (_, None, _) => StepOutcome::skipped(STEP_SHIELD, "not requested"),
            (Some((records, machine)), Some(core), None) => {
                let rt = machine.rt_runtime_us;
                let mut save = |s: Option<&ShieldRecord>| {
                    records.write_machine(&MachineRecord {
                        version: records::VERSION,
                        rt_runtime_us: rt,
                        shield: s.cloned(),
                    })
                };
                match shield::add_core(root, &mut machine.shield, core, &mut save) {
                    Ok(raised) => {
                        g.rt_cpuset = Some(raised.rt_cpuset);
                        StepOutcome::applied(STEP_SHIELD, raised.summary)
                    }
                    Err(e) => StepOutcome::refused(STEP_SHIELD, e.to_string()),
                }
            }
            (_, Some(_), why) => StepOutcome::refused(
                STEP_SHIELD,
                why.clone().unwrap_or_else(|| "no record".into()),
            ),
        };
        g.steps.push(shield);
        Ok(g)
    }

    /// Where the RT process must be started (its pid written to
    /// `cgroup.procs`) while a core is shielded; `None` without a shield.
    pub fn rt_cpuset(&self) -> Option<&Path> {
        self.rt_cpuset.as_deref()
    }

    /// The holder's instance name.
    pub fn instance(&self) -> &str {
        &self.instance
    }

    fn unthrottle(&mut self, records: &Records, machine: &mut MachineRecord) -> StepOutcome {
        let path = self.root.join(paths::RT_RUNTIME);
        let current = match fs::read_to_string(&path) {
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
        if current == -1 {
            return match machine.rt_runtime_us {
                Some(orig) => {
                    self.saved_rt_runtime = Some(orig);
                    StepOutcome::skipped(
                        STEP_RT,
                        format!(
                            "sched_rt_runtime_us already -1 for another holder ({orig} is \
                             written back when the last one ends)"
                        ),
                    )
                }
                None => StepOutcome::skipped(
                    STEP_RT,
                    "sched_rt_runtime_us already -1, with no record of nanotrack changing it: \
                     left as found (if a killed rt-tune older than the records left it: echo \
                     950000 > /proc/sys/kernel/sched_rt_runtime_us)",
                ),
            };
        }
        let first = machine.rt_runtime_us.is_none();
        if first {
            machine.rt_runtime_us = Some(current);
            if let Err(e) = records.write_machine(machine) {
                machine.rt_runtime_us = None;
                return StepOutcome::refused(
                    STEP_RT,
                    format!("cannot record sched_rt_runtime_us ({e}): not changed"),
                );
            }
        }
        let orig = machine.rt_runtime_us.unwrap_or(current);
        match write_int(&path, -1) {
            Ok(()) => {
                self.saved_rt_runtime = Some(orig);
                StepOutcome::applied(
                    STEP_RT,
                    format!(
                        "sched_rt_runtime_us {current} -> -1 ({orig} recorded in {})",
                        records.dir().join("machine.json").display()
                    ),
                )
            }
            Err(e) => {
                if first {
                    machine.rt_runtime_us = None;
                    let _ = records.write_machine(machine);
                }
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

    /// Outcomes of the apply steps (after the `recover` steps of dead
    /// holders, if any).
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

    /// The original `sched_rt_runtime_us` (recorded by this or an earlier
    /// holder) that the last holder writes back, if nanotrack changed it.
    pub fn saved_rt_runtime(&self) -> Option<i64> {
        self.saved_rt_runtime
    }

    /// Ends this holder now and reports each restore step.
    pub fn restore(mut self) -> Vec<StepOutcome> {
        self.restore_inner()
    }

    fn restore_inner(&mut self) -> Vec<StepOutcome> {
        if self.restored {
            return Vec::new();
        }
        self.restored = true;
        let mut out = Vec::new();
        if self.registered {
            match Records::lock(&self.root) {
                Ok(records) => {
                    if let Err(e) = records.remove_holder(&self.instance) {
                        out.push(StepOutcome::refused("restore", e));
                    }
                    match records.machine() {
                        Ok(mut machine) => {
                            let live = recover(&self.root, &records, &mut machine, &mut out);
                            if self.unthrottle_rt
                                && machine.rt_runtime_us.is_some()
                                && !out.iter().any(|s| s.step == STEP_RESTORE_RT)
                            {
                                let by: Vec<String> = live
                                    .iter()
                                    .filter(|h| h.unthrottle_rt)
                                    .map(Holder::describe)
                                    .collect();
                                out.push(StepOutcome::skipped(
                                    STEP_RESTORE_RT,
                                    format!("kept: RT throttling still off for {}", by.join(", ")),
                                ));
                            }
                            if !out.iter().any(|s| s.step == STEP_RESTORE_RT) {
                                out.push(StepOutcome::skipped(STEP_RESTORE_RT, "nothing changed"));
                            }
                            if !out.iter().any(|s| s.step == STEP_RESTORE_SHIELD) {
                                out.push(StepOutcome::skipped(STEP_RESTORE_SHIELD, "not shielded"));
                            }
                        }
                        Err(e) => out.push(StepOutcome::refused(
                            "restore",
                            format!("{e}; fix or remove it, then `rt-tune restore`"),
                        )),
                    }
                }
                Err(e) => out.push(StepOutcome::refused(
                    "restore",
                    format!("{e}; restore later with `rt-tune restore`"),
                )),
            }
        } else {
            out.push(StepOutcome::skipped(STEP_RESTORE_RT, "nothing changed"));
            out.push(StepOutcome::skipped(STEP_RESTORE_SHIELD, "not shielded"));
        }
        match self.dma.take() {
            Some(f) => {
                drop(f);
                out.push(StepOutcome::applied(
                    STEP_RESTORE_DMA,
                    "closed cpu_dma_latency (request released)",
                ));
            }
            None => out.push(StepOutcome::skipped(STEP_RESTORE_DMA, "not held")),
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

    fn fake_cpuset(root: &Path) {
        let cpuset = root.join(shield::CPUSET_V1);
        fs::create_dir_all(&cpuset).unwrap();
        fs::write(cpuset.join("cpuset.cpus"), "0-3\n").unwrap();
        fs::write(cpuset.join("cpuset.mems"), "0\n").unwrap();
        fs::write(cpuset.join("tasks"), "").unwrap();
    }

    fn rt_runtime(root: &Path) -> String {
        fs::read_to_string(root.join(paths::RT_RUNTIME))
            .unwrap()
            .trim()
            .to_string()
    }

    fn opts(instance: &str, shield_core: Option<usize>) -> TuneOptions {
        TuneOptions {
            instance: Some(instance.into()),
            shield_core,
            ..TuneOptions::default()
        }
    }

    fn machine(root: &Path) -> MachineRecord {
        Records::lock(root).unwrap().machine().unwrap()
    }

    #[test]
    fn apply_and_restore_on_drop() {
        let root = fake_root("drop");
        {
            let g = TuneGuard::apply_at(&root, &TuneOptions::default()).unwrap();
            assert!(
                g.steps()[..2].iter().all(|s| s.is_applied()),
                "{:?}",
                g.steps()
            );
            assert!(g.rt_cpuset().is_none());
            assert_eq!(rt_runtime(&root), "-1");
            assert_eq!(g.saved_rt_runtime(), Some(950_000));
            // Recorded before it was changed.
            assert_eq!(machine(&root).rt_runtime_us, Some(950_000));
            assert!(g.holds_cpu_dma_latency());
            assert_eq!(
                read_cpu_dma_latency(&root),
                crate::environment::Reading::Value(0)
            );
            assert_eq!(g.warnings().count(), 0);
        }
        assert_eq!(rt_runtime(&root), "950000");
        assert!(machine(&root).is_empty());
        assert!(Records::lock(&root).unwrap().holders().is_empty());
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn explicit_restore_reports_and_is_idempotent() {
        let root = fake_root("explicit");
        let g = TuneGuard::apply_at(&root, &TuneOptions::default()).unwrap();
        let r = g.restore();
        assert_eq!(r.len(), 3, "{r:?}");
        assert!(r[0].is_applied() && r[2].is_applied(), "{r:?}");
        assert_eq!(rt_runtime(&root), "950000");
        let again = restore_at(&root).unwrap();
        assert_eq!(again.len(), 1);
        assert!(again[0].to_string().contains("nothing to restore"));
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn already_unthrottled_is_skipped_and_left_alone() {
        let root = fake_root("already");
        write_fake(&root, paths::RT_RUNTIME, b"-1\n").unwrap();
        let g = TuneGuard::apply_at(&root, &TuneOptions::default()).unwrap();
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
        let g = TuneGuard::apply_at(&root, &TuneOptions::default()).unwrap();
        assert!(g.steps()[..2].iter().all(|s| s.is_refused()));
        assert_eq!(g.warnings().count(), 2);
        let r = g.restore();
        assert!(r.iter().all(|s| !s.is_refused()), "{r:?}");
        let _ = fs::remove_dir_all(root);
    }

    #[test]
    fn an_unusable_record_directory_changes_nothing_but_the_dma_request() {
        let root = fake_root("norecords");
        // A file where the directory would be.
        write_fake(&root, "run/nanotrack", b"").unwrap();
        let g = TuneGuard::apply_at(&root, &TuneOptions::default()).unwrap();
        let s = g.steps()[0].to_string();
        assert!(g.steps()[0].is_refused(), "{s}");
        assert!(s.contains("cannot keep the tuning record"), "{s}");
        assert_eq!(rt_runtime(&root), "950000");
        assert!(g.steps()[1].is_applied());
        drop(g);
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn options_skip_steps() {
        let root = fake_root("opts");
        let g = TuneGuard::apply_at(
            &root,
            &TuneOptions {
                unthrottle_rt: false,
                hold_cpu_dma_latency: false,
                ..TuneOptions::default()
            },
        )
        .unwrap();
        assert!(
            g.steps()
                .iter()
                .all(|s| matches!(s.outcome, crate::setup::Outcome::Skipped { .. }))
        );
        assert_eq!(rt_runtime(&root), "950000");
        drop(g);
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn the_last_holder_restores_and_a_second_holder_of_a_core_is_refused() {
        let root = fake_root("holders");
        fake_cpuset(&root);
        let a = TuneGuard::apply_at(&root, &opts("a", Some(1))).unwrap();
        assert!(a.steps()[2].is_applied(), "{:?}", a.steps());
        let conflict = TuneGuard::apply_at(&root, &opts("b", Some(1))).unwrap_err();
        assert!(conflict.reason.contains("core 1"), "{conflict}");
        assert!(conflict.reason.contains("instance a"), "{conflict}");
        let same = TuneGuard::apply_at(&root, &opts("a", None)).unwrap_err();
        assert!(same.reason.contains("already tuned"), "{same}");
        // Another core is fine; it shares RT throttling.
        let b = TuneGuard::apply_at(&root, &opts("b", Some(2))).unwrap();
        assert!(b.steps()[2].is_applied(), "{:?}", b.steps());
        assert!(b.steps()[0].to_string().contains("another holder"));
        assert_eq!(
            machine(&root).shield.unwrap().cores,
            vec![1, 2],
            "both cores shielded"
        );
        drop(a);
        assert_eq!(rt_runtime(&root), "-1", "b still needs it");
        assert_eq!(machine(&root).shield.unwrap().cores, vec![2]);
        let r = b.restore();
        assert!(
            r.iter().any(|s| s.to_string().contains("-> 950000")),
            "{r:?}"
        );
        assert_eq!(rt_runtime(&root), "950000");
        assert!(machine(&root).is_empty());
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn a_lost_holder_is_restored_by_the_next_apply_not_taken_for_the_baseline() {
        let root = fake_root("lost");
        fake_cpuset(&root);
        let a = TuneGuard::apply_at(&root, &opts("a", Some(1))).unwrap();
        // SIGKILL: no restore runs. Make its record a dead process's.
        std::mem::forget(a);
        let records = Records::lock(&root).unwrap();
        let mut h = records.holders().remove(0).unwrap();
        h.start_time += 1;
        records.write_holder(&h).unwrap();
        drop(records);
        assert_eq!(rt_runtime(&root), "-1");

        let b = TuneGuard::apply_at(&root, &opts("b", Some(1))).unwrap();
        let text: Vec<String> = b.steps().iter().map(ToString::to_string).collect();
        assert!(
            text[0].contains("instance a") && text[0].contains("gone"),
            "{text:?}"
        );
        assert!(text.iter().any(|t| t.contains("-> 950000")), "{text:?}");
        assert!(
            text.iter().any(|t| t.contains("core 1 released")),
            "{text:?}"
        );
        assert_eq!(machine(&root).rt_runtime_us, Some(950_000), "{text:?}");
        drop(b);
        assert_eq!(rt_runtime(&root), "950000");
        fs::remove_dir_all(root).unwrap();
    }
}
