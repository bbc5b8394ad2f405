//! Wait strategies and an absolute-deadline pacer for periodic loops.
//!
//! Nothing in this module allocates, locks or makes a syscall other than
//! `clock_gettime` (vDSO) and, for [`WaitStrategy::SleepSpin`],
//! `clock_nanosleep(TIMER_ABSTIME)`.
//!
//! # Why absolute deadlines
//! Deadline `k` is `first + k * period`. A loop that sleeps "for a period" after
//! doing its work drifts by its run time plus every wake-up latency; a loop on
//! absolute deadlines keeps the exact long-run rate and each tick's lateness is
//! independent of the previous ones.
//!
//! # Why sleep-spin
//! Sleeping until the deadline hands the wake-up to the timer interrupt plus the
//! scheduler (plus, in a VM, the host scheduling the vCPU back in): on the project
//! VM that is 1–5 ms at p99.9. Spinning on the clock reacts within the clock read
//! but burns the core. `SleepSpin` sleeps until `deadline - spin_margin_ns` and
//! spins the rest: the margin is the budget for the sleep's wake-up latency.

use crate::clock::{monotonic_ns, sleep_until_ns};
use core::hint::spin_loop;

/// How to wait for an absolute `CLOCK_MONOTONIC` deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WaitStrategy {
    /// Busy-loop on the clock (`core::hint::spin_loop()` between reads).
    Spin,
    /// `clock_nanosleep(TIMER_ABSTIME)` until `deadline - spin_margin_ns`, then spin.
    SleepSpin {
        /// Time before the deadline at which the sleep ends and the spin starts.
        spin_margin_ns: u64,
    },
}

impl WaitStrategy {
    /// Time at which a wait for `deadline_ns` should stop sleeping (`None`: never sleep).
    #[inline]
    fn sleep_target(self, deadline_ns: u64) -> Option<u64> {
        match self {
            WaitStrategy::Spin => None,
            WaitStrategy::SleepSpin { spin_margin_ns } => {
                Some(deadline_ns.saturating_sub(spin_margin_ns))
            }
        }
    }
}

impl core::fmt::Display for WaitStrategy {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WaitStrategy::Spin => write!(f, "spin"),
            WaitStrategy::SleepSpin { spin_margin_ns } => {
                write!(f, "sleep-spin (margin {} µs)", *spin_margin_ns as f64 / 1e3)
            }
        }
    }
}

/// Busy-waits until `deadline_ns`; returns the first clock reading `>= deadline_ns`.
#[inline]
fn spin_to(deadline_ns: u64) -> u64 {
    loop {
        let now = monotonic_ns();
        if now >= deadline_ns {
            return now;
        }
        spin_loop();
    }
}

/// Waits until the absolute `CLOCK_MONOTONIC` time `deadline_ns` using `strategy`.
///
/// Returns the wake-up time (the clock reading that ended the wait, `>= deadline_ns`),
/// so the caller need not read the clock again. Returns at once if the deadline
/// has passed.
#[inline]
pub fn wait_until(deadline_ns: u64, strategy: WaitStrategy) -> u64 {
    if let Some(sleep_to) = strategy.sleep_target(deadline_ns)
        && sleep_to > monotonic_ns()
    {
        sleep_until_ns(sleep_to);
    }
    spin_to(deadline_ns)
}

/// Polls `poll` in a busy loop until it returns `Some` or `deadline_ns` passes.
///
/// `poll` is called at least once, and once more after the deadline has been
/// observed, so an event that arrives just at the deadline is not lost. Returns
/// `None` if the deadline passed without an event.
#[inline]
pub fn spin_until<T>(deadline_ns: u64, mut poll: impl FnMut() -> Option<T>) -> Option<T> {
    loop {
        if let Some(v) = poll() {
            return Some(v);
        }
        if monotonic_ns() >= deadline_ns {
            return poll();
        }
        spin_loop();
    }
}

/// Waits for an event expected at `expected_ns`, giving up at `deadline_ns`.
///
/// With [`WaitStrategy::SleepSpin`] the thread first sleeps until
/// `expected_ns - spin_margin_ns` (if that is still in the future) without polling,
/// then behaves like [`spin_until`]; with [`WaitStrategy::Spin`] it polls from the
/// start. An event that arrives earlier than `expected_ns - margin` is seen only
/// when the sleep ends: pick the margin to cover the earliest plausible arrival.
#[inline]
pub fn poll_until<T>(
    expected_ns: u64,
    deadline_ns: u64,
    strategy: WaitStrategy,
    poll: impl FnMut() -> Option<T>,
) -> Option<T> {
    if let Some(sleep_to) = strategy.sleep_target(expected_ns.min(deadline_ns))
        && sleep_to > monotonic_ns()
    {
        sleep_until_ns(sleep_to);
    }
    spin_until(deadline_ns, poll)
}

/// One tick of a [`Pacer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// The absolute deadline that was waited for.
    pub deadline_ns: u64,
    /// Clock reading at wake-up (`>= deadline_ns`).
    pub woke_ns: u64,
    /// `woke_ns - deadline_ns`.
    pub lateness_ns: u64,
    /// Deadlines after this one that had already passed at wake-up and were
    /// skipped (0 when on time; non-zero means an overrun of more than a period).
    pub missed_periods: u64,
}

/// Paces a loop on absolute deadlines `first + k * period` (never drifting).
///
/// `wait_next` waits for the next deadline, then advances it by one period. If
/// the wake-up is so late that later deadlines have already passed, those are
/// skipped (and counted in [`Tick::missed_periods`]) so the loop resumes on the
/// original grid instead of running a burst of back-to-back iterations.
#[derive(Debug, Clone)]
pub struct Pacer {
    period_ns: u64,
    next_deadline_ns: u64,
    strategy: WaitStrategy,
    ticks: u64,
    missed_total: u64,
}

impl Pacer {
    /// A pacer whose first deadline is one period from now.
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn new(period_ns: u64, strategy: WaitStrategy) -> Self {
        Self::starting_at(monotonic_ns() + period_ns, period_ns, strategy)
    }

    /// A pacer whose first deadline is `first_deadline_ns` (e.g. aligned with a peer
    /// process' grid).
    ///
    /// # Panics
    /// If `period_ns` is 0.
    pub fn starting_at(first_deadline_ns: u64, period_ns: u64, strategy: WaitStrategy) -> Self {
        assert!(period_ns > 0, "Pacer period must be > 0");
        Self {
            period_ns,
            next_deadline_ns: first_deadline_ns,
            strategy,
            ticks: 0,
            missed_total: 0,
        }
    }

    /// Waits for the next deadline and advances the schedule.
    #[inline]
    pub fn wait_next(&mut self) -> Tick {
        let deadline_ns = self.next_deadline_ns;
        let woke_ns = wait_until(deadline_ns, self.strategy);
        let (next, missed_periods) = advance(deadline_ns, woke_ns, self.period_ns);
        self.next_deadline_ns = next;
        self.ticks += 1;
        self.missed_total += missed_periods;
        Tick {
            deadline_ns,
            woke_ns,
            lateness_ns: woke_ns - deadline_ns,
            missed_periods,
        }
    }

    /// Moves the next deadline to the first grid deadline at or after
    /// `earliest_ns` and returns how many grid deadlines that skipped (0 when
    /// the next deadline is that late already). The grid's phase is kept.
    ///
    /// Why: a tick that woke late leaves less than a period before the next
    /// grid deadline, at worst a few ns. The I/O process publishes a sample
    /// at each tick and reads the answer to it at the next one, so a late
    /// tick followed at once by the next one gives the controller no time to
    /// answer: the sample is counted as unanswered (and after a sensor
    /// timeout request, driven at 0 A) although the controller was on time.
    /// The I/O loop defers the next deadline to leave the controller a
    /// minimum answer window after each published sample.
    pub fn defer_next_to(&mut self, earliest_ns: u64) -> u64 {
        if self.next_deadline_ns >= earliest_ns {
            return 0;
        }
        let behind = earliest_ns - self.next_deadline_ns;
        let skipped = behind.div_ceil(self.period_ns);
        self.next_deadline_ns = self
            .next_deadline_ns
            .saturating_add(skipped.saturating_mul(self.period_ns));
        self.missed_total += skipped;
        skipped
    }

    /// Period in ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }
    /// The deadline the next `wait_next` waits for.
    pub fn next_deadline_ns(&self) -> u64 {
        self.next_deadline_ns
    }
    /// The wait strategy.
    pub fn strategy(&self) -> WaitStrategy {
        self.strategy
    }
    /// Changes the wait strategy from the next tick on.
    pub fn set_strategy(&mut self, strategy: WaitStrategy) {
        self.strategy = strategy;
    }
    /// Number of `wait_next` calls so far.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }
    /// Total deadlines skipped because of overruns.
    pub fn missed_total(&self) -> u64 {
        self.missed_total
    }
}

/// Given the deadline just served and the wake-up time, returns the next deadline
/// on the grid that is still in the future (relative to `woke_ns`) and how many
/// grid deadlines were skipped on the way.
#[inline]
fn advance(deadline_ns: u64, woke_ns: u64, period_ns: u64) -> (u64, u64) {
    let next = deadline_ns + period_ns;
    if woke_ns < next {
        (next, 0)
    } else {
        let missed = (woke_ns - next) / period_ns + 1;
        (next + missed * period_ns, missed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deferring_keeps_the_grid_and_counts_what_it_skips() {
        let mut pacer = Pacer::starting_at(1_000, 100, WaitStrategy::Spin);
        // Already late enough: nothing moves.
        assert_eq!(pacer.defer_next_to(900), 0);
        assert_eq!(pacer.defer_next_to(1_000), 0);
        assert_eq!(pacer.next_deadline_ns(), 1_000);
        // 1 ns past the deadline: the next grid deadline, one skipped.
        assert_eq!(pacer.defer_next_to(1_001), 1);
        assert_eq!(pacer.next_deadline_ns(), 1_100);
        // Far ahead: lands on the grid at or after the bound.
        assert_eq!(pacer.defer_next_to(1_350), 3);
        assert_eq!(pacer.next_deadline_ns(), 1_400);
        assert_eq!(pacer.missed_total(), 4);
        // Exactly on a grid deadline: that one is kept.
        assert_eq!(pacer.defer_next_to(1_500), 1);
        assert_eq!(pacer.next_deadline_ns(), 1_500);
    }

    #[test]
    fn advance_on_time_and_overruns() {
        // On time or less than a period late: next grid point, nothing missed.
        assert_eq!(advance(1000, 1000, 100), (1100, 0));
        assert_eq!(advance(1000, 1099, 100), (1100, 0));
        // Exactly one period late: deadline 1100 has passed (woke == 1100), skip it.
        assert_eq!(advance(1000, 1100, 100), (1200, 1));
        assert_eq!(advance(1000, 1250, 100), (1300, 2));
        // Next deadline is always on the grid and after wake-up.
        for woke in 1000..2000 {
            let (n, m) = advance(1000, woke, 100);
            assert_eq!((n - 1000) % 100, 0);
            assert!(n > woke);
            assert_eq!(n, 1100 + m * 100);
        }
    }

    #[test]
    fn wait_until_spin_and_sleep_spin() {
        for s in [
            WaitStrategy::Spin,
            WaitStrategy::SleepSpin {
                spin_margin_ns: 200_000,
            },
        ] {
            let d = monotonic_ns() + 2_000_000;
            let woke = wait_until(d, s);
            assert!(woke >= d);
            assert!(monotonic_ns() >= d);
        }
        // Past deadline returns at once.
        let now = monotonic_ns();
        assert!(wait_until(now - 1, WaitStrategy::Spin) >= now);
    }

    #[test]
    fn pacer_keeps_grid_and_counts_missed() {
        let period = 1_000_000; // 1 ms
        let first = monotonic_ns() + period;
        let mut p = Pacer::starting_at(first, period, WaitStrategy::Spin);
        let t0 = p.wait_next();
        assert_eq!(t0.deadline_ns, first);
        assert_eq!(t0.lateness_ns, t0.woke_ns - t0.deadline_ns);
        // Overrun by ~3.5 periods.
        let busy_until = monotonic_ns() + 3 * period + period / 2;
        wait_until(busy_until, WaitStrategy::Spin);
        let t1 = p.wait_next();
        // The deadline served is the next grid point after t0's (late); later
        // passed ones are skipped. (t0 itself may have woken late on a loaded
        // machine: the grid point after it is then further on, by whole periods.)
        let t1_deadline = first + (1 + t0.missed_periods) * period;
        assert_eq!(t1.deadline_ns, t1_deadline, "{t0:?}");
        assert!(t1.missed_periods >= 2, "{t1:?}");
        assert_eq!(
            p.next_deadline_ns(),
            t1_deadline + (1 + t1.missed_periods) * period
        );
        assert!(p.next_deadline_ns() > t1.woke_ns);
        assert_eq!(p.missed_total(), t0.missed_periods + t1.missed_periods);
        let t2 = p.wait_next();
        assert_eq!((t2.deadline_ns - first) % period, 0);
        assert_eq!(p.ticks(), 3);
    }

    #[test]
    fn pacer_does_not_drift() {
        let period = 200_000;
        let mut p = Pacer::new(
            period,
            WaitStrategy::SleepSpin {
                spin_margin_ns: 50_000,
            },
        );
        let first = p.next_deadline_ns();
        let mut served = 0;
        for _ in 0..50 {
            let t = p.wait_next();
            served += 1 + t.missed_periods;
        }
        assert_eq!(p.next_deadline_ns(), first + served * period);
    }

    #[test]
    fn spin_until_returns_event_or_times_out() {
        let mut n = 0;
        let r = spin_until(monotonic_ns() + 1_000_000_000, || {
            n += 1;
            (n == 10).then_some(n)
        });
        assert_eq!(r, Some(10));

        let t0 = monotonic_ns();
        let r: Option<()> = spin_until(t0 + 1_000_000, || None);
        assert_eq!(r, None);
        assert!(monotonic_ns() - t0 >= 1_000_000);

        // Past deadline: still polls (twice) and returns a ready event.
        let r = spin_until(0, || Some(7));
        assert_eq!(r, Some(7));
    }

    #[test]
    fn poll_until_sleeps_before_expected() {
        let t0 = monotonic_ns();
        let expected = t0 + 3_000_000;
        let mut first_poll = None;
        let r = poll_until(
            expected,
            expected + 1_000_000,
            WaitStrategy::SleepSpin {
                spin_margin_ns: 500_000,
            },
            || {
                let now = monotonic_ns();
                first_poll.get_or_insert(now);
                (now >= expected).then_some(now)
            },
        );
        assert!(r.unwrap() >= expected);
        assert!(first_poll.unwrap() >= expected - 500_000);
    }
}
