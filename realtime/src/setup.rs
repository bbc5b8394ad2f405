//! Start-up of a real-time thread.
//!
//! Each step is independent and reports an [`Outcome`] instead of panicking or
//! returning early: non-root users, containers and CI refuse some of them, and the
//! binaries must still run (with one clear warning per refused step), just with
//! more jitter. Call [`RtSetup::apply`] on the thread that will run the loop.
//!
//! Order of the steps: affinity (so everything after, including page faults,
//! happens on the target core), memory locking, stack prefault, and the scheduling
//! policy last (so the page-faulting start-up work does not run at RT priority).

use std::fmt;

/// Result of one start-up or tuning step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The step took effect; `detail` says what was done.
    Applied {
        /// What was done.
        detail: String,
    },
    /// The step was attempted and refused (permission, missing core, ...); the
    /// caller should warn once and carry on.
    Refused {
        /// Why, including the OS error where there was one.
        reason: String,
    },
    /// The step was not requested (or is a no-op here).
    Skipped {
        /// Why it was skipped.
        why: String,
    },
}

/// A named step and its outcome.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepOutcome {
    /// Short step name (e.g. `"affinity"`).
    pub step: &'static str,
    /// What happened.
    pub outcome: Outcome,
}

impl StepOutcome {
    /// Step that took effect.
    pub fn applied(step: &'static str, detail: impl Into<String>) -> Self {
        Self {
            step,
            outcome: Outcome::Applied {
                detail: detail.into(),
            },
        }
    }
    /// Step that was refused.
    pub fn refused(step: &'static str, reason: impl Into<String>) -> Self {
        Self {
            step,
            outcome: Outcome::Refused {
                reason: reason.into(),
            },
        }
    }
    /// Step that was not requested.
    pub fn skipped(step: &'static str, why: impl Into<String>) -> Self {
        Self {
            step,
            outcome: Outcome::Skipped { why: why.into() },
        }
    }
    /// `true` if the step was refused.
    pub fn is_refused(&self) -> bool {
        matches!(self.outcome, Outcome::Refused { .. })
    }
    /// `true` if the step took effect.
    pub fn is_applied(&self) -> bool {
        matches!(self.outcome, Outcome::Applied { .. })
    }
}

impl fmt::Display for StepOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.outcome {
            Outcome::Applied { detail } => write!(f, "{:<14} applied: {detail}", self.step),
            Outcome::Refused { reason } => write!(f, "{:<14} REFUSED: {reason}", self.step),
            Outcome::Skipped { why } => write!(f, "{:<14} skipped: {why}", self.step),
        }
    }
}

/// Scheduling policy for the RT thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// SCHED_FIFO at the given priority (1..=99).
    Fifo(u8),
    /// SCHED_OTHER (explicitly non-RT: e.g. for a spin loop on a kernel with RT
    /// throttling, or where FIFO is not wanted), at the nice value the thread
    /// has: a process started under `nice` keeps it.
    Other,
}

impl fmt::Display for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Policy::Fifo(p) => write!(f, "SCHED_FIFO {p}"),
            Policy::Other => write!(f, "SCHED_OTHER"),
        }
    }
}

/// What to do at RT thread start-up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtSetup {
    /// Core to pin the current thread to (`None`: leave affinity alone).
    pub core: Option<usize>,
    /// Scheduling policy.
    pub policy: Policy,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    pub lock_memory: bool,
    /// KiB of stack to touch below the caller's frame (0: skip).
    pub prefault_stack_kib: usize,
}

impl Default for RtSetup {
    /// No pinning, SCHED_OTHER, lock memory, prefault 256 KiB of stack.
    fn default() -> Self {
        Self {
            core: None,
            policy: Policy::Other,
            lock_memory: true,
            prefault_stack_kib: 256,
        }
    }
}

/// Outcomes of all steps of an [`RtSetup::apply`].
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RtReport {
    /// One outcome per step, in the order applied.
    pub steps: Vec<StepOutcome>,
}

impl RtReport {
    /// The refused steps.
    pub fn refused(&self) -> impl Iterator<Item = &StepOutcome> {
        self.steps.iter().filter(|s| s.is_refused())
    }
    /// One warning line per refused step (for the caller to print).
    pub fn warnings(&self) -> impl Iterator<Item = String> + '_ {
        self.refused()
            .map(|s| format!("warning: rt setup: {s} (running anyway, expect more jitter)"))
    }
    /// `true` if no step was refused.
    pub fn all_ok(&self) -> bool {
        self.refused().next().is_none()
    }
    /// The outcome of the step named `step`.
    pub fn step(&self, step: &str) -> Option<&StepOutcome> {
        self.steps.iter().find(|s| s.step == step)
    }
}

impl fmt::Display for RtReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for s in &self.steps {
            writeln!(f, "{s}")?;
        }
        Ok(())
    }
}

impl RtSetup {
    /// Applies every step to the **current thread** (memory locking is
    /// process-wide). Never panics; see [`RtReport`].
    pub fn apply(&self) -> RtReport {
        let steps = vec![
            pin_current_thread(self.core),
            if self.lock_memory {
                lock_memory()
            } else {
                StepOutcome::skipped("lock-memory", "not requested")
            },
            prefault_stack(self.prefault_stack_kib),
            set_min_timer_slack(),
            set_policy(self.policy),
        ];
        RtReport { steps }
    }
}

/// Sets the current thread's timer slack to 1 ns (`prctl(PR_SET_TIMERSLACK)`).
///
/// SCHED_OTHER threads default to 50 µs of slack: the kernel may fire a
/// `clock_nanosleep` wake-up up to 50 µs late to batch timers, which alone is a
/// whole period of a 20 kHz loop (SCHED_FIFO threads get no slack). Always applied
/// by [`RtSetup::apply`]; it only affects this thread's sleeps.
pub fn set_min_timer_slack() -> StepOutcome {
    const STEP: &str = "timer-slack";
    match rustix::thread::set_current_timer_slack(core::num::NonZeroU64::new(1)) {
        Ok(()) => StepOutcome::applied(STEP, "1 ns (default 50 µs)"),
        Err(e) => StepOutcome::refused(
            STEP,
            format!("prctl(PR_SET_TIMERSLACK): {}", std::io::Error::from(e)),
        ),
    }
}

/// Current thread's timer slack in ns.
pub fn timer_slack_ns() -> Option<u64> {
    rustix::thread::current_timer_slack().ok()
}

/// Pins the current thread to `core` (core_affinity). `None` → skipped.
pub fn pin_current_thread(core: Option<usize>) -> StepOutcome {
    const STEP: &str = "affinity";
    let Some(core) = core else {
        return StepOutcome::skipped(STEP, "no core configured");
    };
    let Some(ids) = core_affinity::get_core_ids() else {
        return StepOutcome::refused(STEP, "cannot read the allowed CPU set");
    };
    if !ids.iter().any(|c| c.id == core) {
        let allowed: Vec<usize> = ids.iter().map(|c| c.id).collect();
        return StepOutcome::refused(
            STEP,
            format!("core {core} is not in this process' allowed CPU set {allowed:?}"),
        );
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        StepOutcome::applied(STEP, format!("pinned to core {core}"))
    } else {
        StepOutcome::refused(
            STEP,
            format!(
                "sched_setaffinity(core {core}) failed: {}",
                std::io::Error::last_os_error()
            ),
        )
    }
}

/// Keeps the current thread (and the threads it spawns from now on) off
/// `core`: its affinity becomes its allowed CPUs minus `core`. The non-RT
/// threads of a real-time process call this so that they never wake up on
/// the RT thread's core (a SCHED_OTHER wake-up there preempts a FIFO spinner
/// through the kernel's fair server). `None`, or no other CPU allowed → skipped.
pub fn keep_off_core(core: Option<usize>) -> StepOutcome {
    const STEP: &str = "keep-off-rt-core";
    let Some(core) = core else {
        return StepOutcome::skipped(STEP, "no RT core configured");
    };
    // core_affinity pins to one core; removing one from the allowed set is
    // sched_getaffinity / sched_setaffinity on the calling thread (rustix).
    use rustix::thread::{CpuSet, sched_getaffinity, sched_setaffinity};
    let mut set = match sched_getaffinity(None) {
        Ok(s) => s,
        Err(e) => {
            return StepOutcome::refused(
                STEP,
                format!("sched_getaffinity: {}", std::io::Error::from(e)),
            );
        }
    };
    if core >= CpuSet::MAX_CPU || !set.is_set(core) {
        return StepOutcome::skipped(STEP, format!("core {core} not allowed anyway"));
    }
    set.unset(core);
    if set.count() == 0 {
        return StepOutcome::skipped(STEP, format!("core {core} is the only CPU allowed"));
    }
    if let Err(e) = sched_setaffinity(None, &set) {
        return StepOutcome::refused(
            STEP,
            format!("sched_setaffinity: {}", std::io::Error::from(e)),
        );
    }
    StepOutcome::applied(STEP, format!("off core {core}"))
}

/// Sets the scheduling policy of the current thread: SCHED_FIFO through the
/// thread-priority crate; SCHED_OTHER with `pthread_setschedparam` alone,
/// which leaves the nice value as it is (thread-priority also sets a nice
/// value for normal policies: nice 0, which as root undid a `nice -n 19`).
pub fn set_policy(policy: Policy) -> StepOutcome {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    const STEP: &str = "scheduling";
    let (prio, sched) = match policy {
        Policy::Fifo(p) => {
            if !(1..=99).contains(&p) {
                return StepOutcome::refused(
                    STEP,
                    format!("SCHED_FIFO priority {p} out of range 1..=99"),
                );
            }
            (
                p,
                ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
            )
        }
        Policy::Other => return set_other(),
    };
    let value = match ThreadPriorityValue::try_from(prio) {
        Ok(v) => v,
        Err(e) => return StepOutcome::refused(STEP, e),
    };
    match set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        sched,
    ) {
        Ok(()) => StepOutcome::applied(STEP, format!("{policy}")),
        Err(e) => {
            let hint = match e {
                thread_priority::Error::OS(code) if code == libc::EPERM => {
                    " (needs root / CAP_SYS_NICE or an RLIMIT_RTPRIO allowance)"
                }
                _ => "",
            };
            StepOutcome::refused(STEP, format!("{policy}: {}{hint}", describe_tp_error(&e)))
        }
    }
}

/// The calling thread at another nice value until this guard drops, then at
/// the one it had: for a short burst of work (the autotuning search) that a
/// process started at nice 19 beside a spinning loop would otherwise stretch
/// over many seconds. The CPU the burst takes from the other tasks of the core
/// is the same at either nice value; only when it is taken changes.
#[derive(Debug)]
pub struct NiceForScope {
    before: i32,
    applied: bool,
}

impl NiceForScope {
    /// Asks for `nice` (lowering a nice value needs CAP_SYS_NICE); where it is
    /// refused the thread keeps its own and [`NiceForScope::applied`] says so.
    pub fn new(nice: i32) -> Self {
        // PRIO_PROCESS with who = 0 is the calling thread on Linux.
        let before = rustix::process::getpriority_process(None).unwrap_or(0);
        let applied = before == nice || rustix::process::setpriority_process(None, nice).is_ok();
        Self { before, applied }
    }

    /// Whether the thread runs at the asked nice value.
    pub fn applied(&self) -> bool {
        self.applied
    }

    /// The nice value the thread had before.
    pub fn before(&self) -> i32 {
        self.before
    }
}

impl Drop for NiceForScope {
    fn drop(&mut self) {
        if self.applied {
            let _ = rustix::process::setpriority_process(None, self.before);
        }
    }
}

/// SCHED_OTHER (static priority 0) for the current thread; its nice value
/// is not touched.
fn set_other() -> StepOutcome {
    const STEP: &str = "scheduling";
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pthread_self names the calling thread; `param` is a valid local.
    let rc =
        unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_OTHER, &param) };
    if rc == 0 {
        // PRIO_PROCESS with who = 0 is the calling thread on Linux.
        let nice = rustix::process::getpriority_process(None).unwrap_or(0);
        StepOutcome::applied(STEP, format!("{} (nice {nice}, as started)", Policy::Other))
    } else {
        StepOutcome::refused(
            STEP,
            format!(
                "{}: {}",
                Policy::Other,
                std::io::Error::from_raw_os_error(rc)
            ),
        )
    }
}

fn describe_tp_error(e: &thread_priority::Error) -> String {
    match e {
        thread_priority::Error::OS(code) => std::io::Error::from_raw_os_error(*code).to_string(),
        other => format!("{other:?}"),
    }
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no page of the process can be paged out,
/// and future mappings are populated when they are made (not on first touch).
pub fn lock_memory() -> StepOutcome {
    const STEP: &str = "lock-memory";
    use rustix::io::Errno;
    use rustix::mm::{MlockAllFlags, mlockall};
    match mlockall(MlockAllFlags::CURRENT | MlockAllFlags::FUTURE) {
        Ok(()) => StepOutcome::applied(STEP, "mlockall(MCL_CURRENT|MCL_FUTURE)"),
        Err(e) => {
            let hint = match e {
                Errno::PERM => " (needs root / CAP_IPC_LOCK)",
                Errno::NOMEM => " (RLIMIT_MEMLOCK too small: raise `ulimit -l`)",
                _ => "",
            };
            let err = std::io::Error::from(e);
            StepOutcome::refused(STEP, format!("mlockall failed: {err}{hint}"))
        }
    }
}

/// Page size in bytes (from the auxiliary vector).
pub fn page_size() -> usize {
    rustix::param::page_size()
}

/// Bytes of stack available below the current frame of the current thread, if
/// known (via `pthread_getattr_np`).
pub fn stack_remaining() -> Option<usize> {
    let marker = 0u8;
    let sp = std::hint::black_box(&marker) as *const u8 as usize;
    // SAFETY: `attr` is initialised by pthread_getattr_np before use and destroyed
    // afterwards; pthread_attr_getstack writes to the two valid out-pointers.
    let (lo, size) = unsafe {
        let mut attr: libc::pthread_attr_t = core::mem::zeroed();
        if libc::pthread_getattr_np(libc::pthread_self(), &mut attr) != 0 {
            return None;
        }
        let mut addr: *mut libc::c_void = core::ptr::null_mut();
        let mut size: libc::size_t = 0;
        let rc = libc::pthread_attr_getstack(&attr, &mut addr, &mut size);
        libc::pthread_attr_destroy(&mut attr);
        if rc != 0 {
            return None;
        }
        (addr as usize, size)
    };
    if sp < lo || sp > lo + size {
        return None;
    }
    Some(sp - lo)
}

const STACK_CHUNK: usize = 16 * 1024;
/// Stack kept untouched below the prefaulted region (guard-page distance).
const STACK_SAFETY: usize = 64 * 1024;

/// Touches one byte per page of `kib` KiB of stack below the caller's frame, so
/// the loop never takes a stack page fault. Clamped to the stack actually left
/// (minus a 64 KiB safety gap); a clamp is reported as `Refused` with what was done.
pub fn prefault_stack(kib: usize) -> StepOutcome {
    const STEP: &str = "prefault-stack";
    if kib == 0 {
        return StepOutcome::skipped(STEP, "0 KiB requested");
    }
    let wanted = kib * 1024;
    let (bytes, clamped) = match stack_remaining() {
        Some(rem) if rem < wanted + STACK_SAFETY => (rem.saturating_sub(STACK_SAFETY), true),
        _ => (wanted, false),
    };
    let chunks = bytes.div_ceil(STACK_CHUNK);
    if chunks > 0 {
        touch_stack(chunks, page_size());
    }
    let done_kib = chunks * STACK_CHUNK / 1024;
    if clamped {
        StepOutcome::refused(
            STEP,
            format!(
                "requested {kib} KiB but the thread stack is too small; prefaulted {done_kib} KiB"
            ),
        )
    } else {
        StepOutcome::applied(STEP, format!("touched {done_kib} KiB of stack"))
    }
}

/// Recursive: each frame holds a 16 KiB buffer, writes one byte per page and keeps
/// the buffer alive across the recursive call (no tail call, no elision).
#[inline(never)]
fn touch_stack(chunks: usize, page: usize) {
    let mut buf = [0u8; STACK_CHUNK];
    for i in (0..STACK_CHUNK).step_by(page.max(1)) {
        buf[i] = 1;
    }
    std::hint::black_box(&mut buf);
    if chunks > 1 {
        touch_stack(chunks - 1, page);
    }
    std::hint::black_box(&buf);
}

/// Touches (reads and writes back) one element per page of an already allocated
/// slice, so its pages are resident before the loop. Only needed where
/// `mlockall(MCL_CURRENT)` (which faults in all mapped pages) was refused.
pub fn prefault_heap<T: Copy>(buf: &mut [T]) -> StepOutcome {
    const STEP: &str = "prefault-heap";
    let size = core::mem::size_of::<T>();
    if buf.is_empty() || size == 0 {
        return StepOutcome::skipped(STEP, "empty buffer");
    }
    let stride = (page_size() / size).max(1);
    let mut i = 0;
    while i < buf.len() {
        buf[i] = std::hint::black_box(buf[i]);
        i += stride;
    }
    let last = buf.len() - 1;
    buf[last] = std::hint::black_box(buf[last]);
    StepOutcome::applied(
        STEP,
        format!("touched {} KiB", core::mem::size_of_val(buf) / 1024),
    )
}

/// Writes `T::default()` into one element per page of a `Vec`'s spare capacity
/// (without changing its length), so later pushes hit resident pages.
pub fn prefault_spare_capacity<T: Copy + Default>(v: &mut Vec<T>) -> StepOutcome {
    const STEP: &str = "prefault-heap";
    let size = core::mem::size_of::<T>();
    let spare = v.spare_capacity_mut();
    if spare.is_empty() || size == 0 {
        return StepOutcome::skipped(STEP, "no spare capacity");
    }
    let stride = (page_size() / size).max(1);
    let n = spare.len();
    let mut i = 0;
    while i < n {
        spare[i].write(T::default());
        i += stride;
    }
    spare[n - 1].write(T::default());
    std::hint::black_box(&mut *v);
    StepOutcome::applied(
        STEP,
        format!("touched {} KiB of spare capacity", n * size / 1024),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_one_line_per_step() {
        let r = RtReport {
            steps: vec![
                StepOutcome::applied("affinity", "pinned to core 1"),
                StepOutcome::refused("scheduling", "EPERM"),
                StepOutcome::skipped("lock-memory", "not requested"),
            ],
        };
        let s = r.to_string();
        assert_eq!(s.lines().count(), 3);
        assert!(s.contains("REFUSED: EPERM"));
        assert_eq!(r.warnings().count(), 1);
        assert!(!r.all_ok());
        assert!(r.step("affinity").unwrap().is_applied());
    }

    #[test]
    fn apply_in_thread_never_panics_and_reports_every_step() {
        // Runs on a scratch thread so the test runner's threads keep their policy.
        let report = std::thread::spawn(|| {
            RtSetup {
                core: Some(0),
                policy: Policy::Other,
                lock_memory: false,
                prefault_stack_kib: 128,
            }
            .apply()
        })
        .join()
        .unwrap();
        assert_eq!(report.steps.len(), 5);
        assert!(report.step("timer-slack").unwrap().is_applied());
        assert!(matches!(
            report.step("lock-memory").unwrap().outcome,
            Outcome::Skipped { .. }
        ));
        assert!(report.step("prefault-stack").unwrap().is_applied());
        // SCHED_OTHER at the thread's own nice value is allowed for everyone.
        assert!(report.step("scheduling").unwrap().is_applied(), "{report}");
    }

    #[test]
    fn timer_slack_is_minimal_after_setup() {
        let slack = std::thread::spawn(|| {
            assert_eq!(timer_slack_ns(), Some(50_000));
            assert!(set_min_timer_slack().is_applied());
            timer_slack_ns()
        })
        .join()
        .unwrap();
        assert_eq!(slack, Some(1));
    }

    #[test]
    fn nice_for_scope_puts_the_nice_value_back() {
        let (before, inside, raised, after) = std::thread::spawn(|| {
            let get = || rustix::process::getpriority_process(None).unwrap();
            let before = get();
            let target = (before + 3).min(19);
            let guard = NiceForScope::new(target);
            let inside = get();
            let raised = guard.applied();
            drop(guard);
            (before, inside, raised, get())
        })
        .join()
        .unwrap();
        // Raising a nice value is allowed for everyone; lowering it back needs
        // CAP_SYS_NICE (root here and in CI).
        assert!(raised);
        assert_eq!(inside, (before + 3).min(19));
        if rustix::process::geteuid().is_root() {
            assert_eq!(after, before);
        }
    }

    #[test]
    fn other_policy_keeps_the_nice_value() {
        let (nice, after_fifo) = std::thread::spawn(|| {
            // SAFETY: setpriority/getpriority on the calling thread (who = 0);
            // raising the nice value is allowed for every user.
            let nice = || unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
            let start = nice();
            unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, start + 5) };
            let s = set_policy(Policy::Other);
            assert!(s.is_applied(), "{s}");
            let kept = nice() - start;
            // From SCHED_FIFO (where permitted) back to SCHED_OTHER: same.
            let after_fifo = set_policy(Policy::Fifo(10)).is_applied().then(|| {
                assert!(set_policy(Policy::Other).is_applied());
                // SAFETY: sched_getscheduler on the calling thread.
                assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
                nice() - start
            });
            (kept, after_fifo)
        })
        .join()
        .unwrap();
        assert_eq!(nice, 5, "SCHED_OTHER must not reset the nice value");
        assert!(after_fifo.is_none_or(|n| n == 5), "{after_fifo:?}");
    }

    #[test]
    fn fifo_out_of_range_and_missing_core_are_refused() {
        assert!(set_policy(Policy::Fifo(0)).is_refused());
        assert!(set_policy(Policy::Fifo(100)).is_refused());
        assert!(pin_current_thread(Some(100_000)).is_refused());
        assert!(matches!(
            pin_current_thread(None).outcome,
            Outcome::Skipped { .. }
        ));
    }

    /// Whether this thread may take SCHED_FIFO `prio`, from its privileges:
    /// CAP_SYS_NICE in the effective set (root has it) or an RLIMIT_RTPRIO
    /// allowance of at least `prio`, and, with RT group scheduling (cgroup
    /// v1 `cpu`), an RT budget in the thread's cpu cgroup. `Err` names a
    /// privilege that cannot be read.
    fn fifo_allowed(prio: u64) -> Result<bool, String> {
        let status =
            std::fs::read_to_string("/proc/thread-self/status").map_err(|e| e.to_string())?;
        let cap_eff = status
            .lines()
            .find_map(|l| l.strip_prefix("CapEff:"))
            .and_then(|v| u64::from_str_radix(v.trim(), 16).ok())
            .ok_or("no CapEff in /proc/thread-self/status")?;
        const CAP_SYS_NICE: u32 = 23;
        let mut limit = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit writes the struct it is given.
        if unsafe { libc::getrlimit(libc::RLIMIT_RTPRIO, &mut limit) } != 0 {
            return Err(std::io::Error::last_os_error().to_string());
        }
        let privileged = cap_eff & (1 << CAP_SYS_NICE) != 0 || limit.rlim_cur >= prio;
        // RT group scheduling: a non-root cpu cgroup without RT runtime
        // refuses SCHED_FIFO even to root
        let cgroup = std::fs::read_to_string("/proc/thread-self/cgroup").unwrap_or_default();
        let cpu_path = cgroup.lines().find_map(|l| {
            let mut parts = l.splitn(3, ':');
            let (_, controllers, path) = (parts.next()?, parts.next()?, parts.next()?);
            controllers
                .split(',')
                .any(|c| c == "cpu")
                .then(|| path.to_owned())
        });
        let no_rt_budget = cpu_path.is_some_and(|p| {
            p != "/"
                && std::fs::read_to_string(format!("/sys/fs/cgroup/cpu{p}/cpu.rt_runtime_us"))
                    .is_ok_and(|v| v.trim() == "0")
        });
        Ok(privileged && !no_rt_budget)
    }

    #[test]
    fn fifo_is_applied_exactly_when_the_privileges_allow_it() {
        let allowed = fifo_allowed(10).expect("the thread's privileges");
        let (s, policy, priority) = std::thread::spawn(|| {
            let s = set_policy(Policy::Fifo(10));
            let mut param = libc::sched_param { sched_priority: -1 };
            // SAFETY: both read the calling thread's scheduling.
            let policy = unsafe { libc::sched_getscheduler(0) };
            assert_eq!(unsafe { libc::sched_getparam(0, &mut param) }, 0);
            (s, policy, param.sched_priority)
        })
        .join()
        .unwrap();
        println!("SCHED_FIFO allowed by the privileges: {allowed}; {s}");
        if allowed {
            assert!(s.is_applied(), "{s}");
            assert_eq!((policy, priority), (libc::SCHED_FIFO, 10), "{s}");
        } else {
            assert!(s.is_refused(), "{s}");
            assert!(s.to_string().contains("CAP_SYS_NICE"), "{s}");
            assert_ne!(policy, libc::SCHED_FIFO, "{s}");
        }
    }

    #[test]
    fn stack_prefault_clamps_on_small_stack() {
        let s = std::thread::Builder::new()
            .stack_size(256 * 1024)
            .spawn(|| prefault_stack(4096))
            .unwrap()
            .join()
            .unwrap();
        assert!(s.is_refused(), "{s}");
        assert!(stack_remaining().is_some());
    }

    #[test]
    fn heap_prefault() {
        let mut v = vec![0u64; 100_000];
        assert!(prefault_heap(&mut v).is_applied());
        let mut w: Vec<u32> = Vec::with_capacity(50_000);
        assert!(prefault_spare_capacity(&mut w).is_applied());
        assert!(w.is_empty());
        let mut e: Vec<u8> = Vec::new();
        assert!(!prefault_heap(&mut e).is_applied());
    }
}
