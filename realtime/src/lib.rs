//! Real-time plumbing for nanotrack's 20 kHz (50 µs period) loops.
//!
//! This crate is shared by every process of the set (rt-loop, the I/O processes, the supervisor, the analyzer) and the benchmarks. It contains no iceoryx2 and
//! no control mathematics: only what a periodic real-time thread on Linux needs to
//! start, keep time, measure itself and report on its environment.
//!
//! # Pieces and why they exist
//!
//! * [`setup`] — start-up of a real-time thread: pin to a core, SCHED_FIFO (or an
//!   explicit SCHED_OTHER), `mlockall`, prefault the stack (and optionally heap),
//!   and a 1 ns timer slack (SCHED_OTHER threads otherwise sleep up to 50 µs
//!   longer than asked: a whole period).
//!   Every step reports [`setup::Outcome::Applied`], `Refused { reason }` or
//!   `Skipped` instead of panicking, because the same binaries must run (with a
//!   warning) as non-root, in containers and in CI, where some steps are refused.
//!   Page faults and migrations cost tens of µs, i.e. a whole period, which is why
//!   memory is locked and the stack is touched *before* the loop starts.
//! * [`environment`] — reads the settings that decide the achievable jitter
//!   (RT throttling, `/dev/cpu_dma_latency`, isolated / `nohz_full` cores, the
//!   kernel preemption model, cpuidle driver, frequency governor, online CPUs, the
//!   kernel ≥ 6.12 fair deadline server) and warns about each one that costs
//!   jitter. All readers take a root directory so
//!   the logic is tested against a fake `/proc` + `/sys` tree.
//! * [`tune`] — a guard that applies the standard tuning for a run (unthrottled RT
//!   runtime, `cpu_dma_latency` = 0 held open, a shielded core: [`shield`]) and
//!   restores it on drop; every change is recorded before it is made
//!   ([`records`], `/run/nanotrack`) so that the tuning of a holder killed by
//!   SIGKILL is put back by the next one, and holders share what they may and
//!   are refused what they may not (the same shielded core); the `rt-tune`
//!   binary wraps it for shell scripts (`rt-tune hold -- CMD ...`,
//!   `rt-tune restore`).
//! * [`launcher`] — the processes a launcher starts die with it
//!   (`PR_SET_PDEATHSIG` through `NANOTRACK_PARENT_PID`).
//! * [`clock`] and [`pacing`] — `CLOCK_MONOTONIC` in ns (a vDSO call: the only
//!   "syscall" the RT path makes) and wait strategies for an absolute-deadline
//!   loop.
//!   - **Why absolute deadlines:** the loop computes deadline `k` as
//!     `start + k * period`, never `now + period`. Relative sleeps accumulate every
//!     wake-up latency and every iteration's run time into drift; absolute
//!     deadlines make the long-run rate exact and the lateness of each tick
//!     independent of the previous ones. When a tick is more than a period late the
//!     pacer skips the deadlines that have already passed (counting them) instead
//!     of running a burst of back-to-back iterations.
//!   - **Why sleep-spin:** on this VM, sleeping through the period gives 1–5 ms
//!     p99.9 lateness (an idle vCPU is descheduled by the host and the timer
//!     wake-up must wait for it to come back), while a pure spin stays within
//!     ~0.2 ms but burns a whole core. `SleepSpin { spin_margin_ns }` sleeps until
//!     `deadline - margin` with `clock_nanosleep(TIMER_ABSTIME)` and spins the
//!     rest, trading CPU for lateness with one knob; `Spin` is the margin =
//!     period extreme. With a SCHED_FIFO spin, RT throttling
//!     (`sched_rt_runtime_us` ≠ -1) stops the thread ~50 ms every second, so
//!     [`environment`] warns about it and [`tune`] can lift it for a run.
//! * [`timing`] — HDR histograms (1 ns .. 10 s, 3 significant digits) for loop
//!   timing. **Why no auto-resize:** a histogram that grows on an outlier
//!   allocates on the RT thread, exactly when things are already going wrong; with
//!   a fixed range `record` is an index computation and an add. Values above
//!   10 s are saturated into the top bucket and counted. Interval logs (`.hlog`,
//!   V2 deflate, readable by HdrHistogram's `HistogramLogProcessor` and hdr-plot)
//!   are written by a non-RT thread through a wait-free hand-off (see
//!   [`timing::interval_channel`]). `tests/hlog_java.rs` checks the files with
//!   the Java `HistogramLogProcessor` (Debian `libhdrhistogram-java`) when present.
//!
//! The RT-path functions ([`clock::monotonic_ns`], [`pacing::wait_until`],
//! [`pacing::Pacer::wait_next`], [`pacing::spin_until`], [`pacing::poll_until`],
//! [`timing::TimingHistogram::record`], [`timing::IntervalRecorder::record`] and
//! [`timing::IntervalRecorder::maybe_rotate`]) never allocate; `tests/alloc_free.rs`
//! checks this with the counting allocator of `testkit`.

pub mod clock;
pub mod environment;
pub mod launcher;
pub mod pacing;
pub mod records;
pub mod setup;
pub mod shield;
pub mod signals;
pub mod timing;
pub mod tune;

pub use clock::monotonic_ns;
pub use pacing::{Pacer, Tick, WaitStrategy, poll_until, spin_until, wait_until};
pub use setup::{Outcome, Policy, RtReport, RtSetup, StepOutcome};
pub use timing::{TimingHistogram, TimingId, TimingSet};
