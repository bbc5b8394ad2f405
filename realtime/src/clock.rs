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
