//! Proves that the RT-path functions do not allocate, with the counting allocator of
//! `testkit` as this test binary's global allocator (its own tests are there).

use realtime::pacing::{Pacer, WaitStrategy, poll_until, spin_until, wait_until};
use realtime::timing::{Rotation, TimingHistogram, TimingSet, interval_channel};
use realtime::{clock, monotonic_ns};
use testkit::alloc::{CountingAllocator, count_allocations, start_counting, stop_counting};

#[global_allocator]
static A: CountingAllocator = CountingAllocator::new();

const N: u64 = 100_000;

#[test]
fn clock_does_not_allocate() {
    let (sum, s) = count_allocations(|| {
        let mut acc = 0u64;
        for _ in 0..N {
            acc = acc.wrapping_add(monotonic_ns());
        }
        acc
    });
    assert!(sum > 0);
    assert_eq!(s, Default::default(), "{s:?}");
}

#[test]
fn pacing_does_not_allocate() {
    let spin = WaitStrategy::Spin;
    let sleep_spin = WaitStrategy::SleepSpin { spin_margin_ns: 1 };
    // 1 ns period: every tick is immediately due (overrun path exercised too).
    let mut p = Pacer::new(1, spin);
    let mut q = Pacer::new(1, sleep_spin);
    let (missed, s) = count_allocations(|| {
        let mut missed = 0;
        for i in 0..N {
            missed += p.wait_next().missed_periods;
            if i % 10 == 0 {
                missed += q.wait_next().missed_periods;
            }
            let now = monotonic_ns();
            wait_until(now, spin);
            wait_until(now, sleep_spin);
            let _ = spin_until(now, || None::<u32>);
            let _ = spin_until(now + 1_000_000, || Some(i));
            let _ = poll_until(now, now, sleep_spin, || Some(i));
        }
        // A few real sleeps (deadline in the future).
        for _ in 0..100 {
            clock::sleep_until_ns(monotonic_ns() + 10_000);
            wait_until(
                monotonic_ns() + 20_000,
                WaitStrategy::SleepSpin {
                    spin_margin_ns: 5_000,
                },
            );
        }
        missed
    });
    assert!(missed > 0);
    assert_eq!(s, Default::default(), "{s:?}");
}

#[test]
fn histogram_record_does_not_allocate() {
    let mut h = TimingHistogram::new();
    let mut set = TimingSet::from_names(&["a", "b"]).unwrap();
    let (a, b) = (set.id("a").unwrap(), set.id("b").unwrap());
    let (_, s) = count_allocations(|| {
        for i in 0..N {
            h.record(i * 997);
            h.record(u64::MAX - i); // saturating path
            set.record(a, i);
            set.record(b, i * 1_000_000);
        }
        set.reset();
        h.reset();
    });
    assert_eq!(s, Default::default(), "{s:?}");
}

#[test]
fn interval_recorder_does_not_allocate() {
    let template = TimingSet::from_names(&["lat"]).unwrap();
    let id = template.id("lat").unwrap();
    let (mut rec, mut col) = interval_channel(&template, 1_000, 0);
    let mut rotated = 0;
    let mut s_total = testkit::alloc::AllocStats::default();
    for i in 0..N {
        start_counting();
        rec.record(id, i);
        if rec.maybe_rotate(i * 100) == Rotation::Rotated {
            rotated += 1;
        }
        let s = stop_counting();
        s_total.allocations += s.allocations;
        s_total.deallocations += s.deallocations;
        // Logger side (uncounted): hand the spare back now and then.
        if i % 7 == 0
            && let Some(snap) = col.try_recv()
        {
            col.recycle(snap);
        }
    }
    assert!(rotated > 1000, "{rotated}");
    assert_eq!(s_total.allocations, 0);
    assert_eq!(s_total.deallocations, 0);
}
