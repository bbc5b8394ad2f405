//! `CLOCK_MONOTONIC` in nanoseconds and absolute sleeps on it.
//!
//! `clock_gettime(CLOCK_MONOTONIC)` is served by the vDSO on Linux/x86-64 (no
//! kernel entry), which makes it the one "syscall" the RT path may make. Both
//! calls go through rustix (its own vDSO lookup, done once, then a plain call;
//! `examples/clock_cost.rs` times it against glibc's). Neither function here
//! allocates.

use rustix::thread::{ClockId as SleepClock, clock_nanosleep_absolute};
use rustix::time::{ClockId, Timespec, clock_gettime};

/// Nanoseconds per second.
pub const NS_PER_SEC: u64 = 1_000_000_000;

/// Current `CLOCK_MONOTONIC` time in nanoseconds.
///
/// Monotonic, unaffected by wall-clock steps, starts at an arbitrary point (boot).
#[inline]
pub fn monotonic_ns() -> u64 {
    // CLOCK_MONOTONIC is always supported on Linux: the call cannot fail.
    let ts = clock_gettime(ClockId::Monotonic);
    (ts.tv_sec as u64)
        .wrapping_mul(NS_PER_SEC)
        .wrapping_add(ts.tv_nsec as u64)
}

/// Converts a nanosecond count into a `timespec`.
#[inline]
pub fn ns_to_timespec(ns: u64) -> Timespec {
    Timespec {
        tv_sec: (ns / NS_PER_SEC) as _,
        tv_nsec: (ns % NS_PER_SEC) as _,
    }
}

/// Sleeps until the absolute `CLOCK_MONOTONIC` time `deadline_ns` with
/// `clock_nanosleep(TIMER_ABSTIME)`, resuming after signal interruptions.
///
/// Returns immediately if the deadline has passed. Being absolute, an
/// interrupted-and-restarted sleep still ends at the same instant (no drift).
#[inline]
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = ns_to_timespec(deadline_ns);
    while let Err(rustix::io::Errno::INTR) = clock_nanosleep_absolute(SleepClock::Monotonic, &ts) {}
}

/// A source of `CLOCK_MONOTONIC`-like time (ns), passed into the real-time
/// task so that the task reads time only through it: [`MonotonicClock`] in
/// the processes, a [`ManualClock`] in tests that step time sample by sample
/// (the task's timeouts then act at exact, repeatable instants instead of
/// whenever the test thread happens to be descheduled).
pub trait Clock {
    /// The current time in nanoseconds; never decreasing.
    fn now_ns(&self) -> u64;
}

/// The host's `CLOCK_MONOTONIC` ([`monotonic_ns`]).
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    #[inline]
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// A clock that stands still until it is set: shared handles (clones) see
/// the same time, so a test keeps one and the task under test the other.
#[derive(Clone, Debug, Default)]
pub struct ManualClock(std::sync::Arc<std::sync::atomic::AtomicU64>);

impl ManualClock {
    /// A clock reading `start_ns`.
    pub fn starting_at(start_ns: u64) -> Self {
        Self(std::sync::Arc::new(std::sync::atomic::AtomicU64::new(
            start_ns,
        )))
    }

    /// Sets the time (ns).
    pub fn set(&self, now_ns: u64) {
        self.0.store(now_ns, std::sync::atomic::Ordering::Relaxed);
    }

    /// Moves the time on by `step_ns`.
    pub fn advance(&self, step_ns: u64) {
        self.0
            .fetch_add(step_ns, std::sync::atomic::Ordering::Relaxed);
    }
}

impl Clock for ManualClock {
    #[inline]
    fn now_ns(&self) -> u64 {
        self.0.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_is_non_decreasing_and_advances() {
        let a = monotonic_ns();
        let mut last = a;
        for _ in 0..10_000 {
            let t = monotonic_ns();
            assert!(t >= last);
            last = t;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
        assert!(monotonic_ns() - a >= 2_000_000);
    }

    #[test]
    fn timespec_conversion() {
        let ts = ns_to_timespec(3 * NS_PER_SEC + 42);
        assert_eq!(ts.tv_sec, 3);
        assert_eq!(ts.tv_nsec, 42);
    }

    #[test]
    fn sleep_until_reaches_deadline_and_past_deadline_returns() {
        let d = monotonic_ns() + 1_000_000;
        sleep_until_ns(d);
        assert!(monotonic_ns() >= d);
        let t0 = monotonic_ns();
        sleep_until_ns(t0.saturating_sub(NS_PER_SEC));
        assert!(monotonic_ns() - t0 < 50_000_000);
    }
}
