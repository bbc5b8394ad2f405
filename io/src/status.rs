//! The `IoStatus` heartbeat, built in small slices between ticks.
//!
//! Percentiles of an HDR histogram are a scan of its counts, and a reset is a
//! memset of them. To keep every slice well below a sample period, the status
//! histograms use 2 significant digits (1 % resolution; 1 ns .. 10 s is ~3.6 k
//! buckets, 28 KiB), and the work is cut into slices of one histogram each:
//!
//! 1. at the status edge (every `status_every` samples) the active histograms
//!    are swapped with the idle ones (moving three `Histogram` headers, no
//!    copy) and the counters are copied into the message;
//! 2. one slice per histogram computes p50 / p99 / p99.9 / max and resets it;
//! 3. one slice publishes the message.
//!
//! [`crate::IoLoop`] runs a slice only when enough time is left before the next
//! deadline, so the heartbeat never delays a sample. The whole-run statistics at
//! full resolution are in [`crate::timing`].

use bus::{IoStatus, TimingStats};
use hdrhistogram::Histogram;

/// Significant digits of the status histograms.
pub const STATUS_SIGNIFICANT_FIGURES: u8 = 2;
/// Highest value of the status histograms (ns); larger values saturate.
pub const STATUS_HIGHEST_NS: u64 = 10_000_000_000;

/// Which timing quantity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusQuantity {
    /// Interval between consecutive sample times.
    Period = 0,
    /// Sample time → command received.
    RoundTrip = 1,
    /// Command published → received.
    Latency = 2,
}

const QUANTITIES: usize = 3;

fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, STATUS_HIGHEST_NS, STATUS_SIGNIFICANT_FIGURES)
        .expect("constant bounds are valid")
}

/// p50 / p99 / p99.9 / max of `h` (all 0 when empty). No allocation.
pub fn timing_stats(h: &Histogram<u64>) -> TimingStats {
    if h.is_empty() {
        return TimingStats::default();
    }
    TimingStats {
        p50_ns: h.value_at_quantile(0.5),
        p99_ns: h.value_at_quantile(0.99),
        p999_ns: h.value_at_quantile(0.999),
        max_ns: h.max(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Idle,
    Compute(usize),
    Publish,
}

/// Double-buffered status histograms and the message being built.
#[derive(Debug)]
pub struct StatusWork {
    active: [Histogram<u64>; QUANTITIES],
    idle: [Histogram<u64>; QUANTITIES],
    phase: Phase,
    message: IoStatus,
    deferred_edges: u64,
}

impl Default for StatusWork {
    fn default() -> Self {
        Self::new()
    }
}

impl StatusWork {
    /// Allocates the histograms (start-up only).
    pub fn new() -> Self {
        Self {
            active: [new_histogram(), new_histogram(), new_histogram()],
            idle: [new_histogram(), new_histogram(), new_histogram()],
            phase: Phase::Idle,
            message: IoStatus::default(),
            deferred_edges: 0,
        }
    }

    /// Records a value (ns) of the current status interval. No allocation.
    #[inline]
    pub fn record(&mut self, q: StatusQuantity, value_ns: u64) {
        self.active[q as usize].saturating_record(value_ns.min(STATUS_HIGHEST_NS));
    }

    /// Writes every counter page (call at start-up when `mlockall` was refused).
    pub fn prefault(&mut self) {
        self.active.iter_mut().for_each(Histogram::reset);
        self.idle.iter_mut().for_each(Histogram::reset);
    }

    /// Starts a heartbeat whose counters are `counters` (the message's
    /// `published_ns` and timing fields are filled by the slices). If the
    /// previous heartbeat is still being built, this edge is skipped and the
    /// interval runs on until the next one. Returns whether it started.
    pub fn begin(&mut self, counters: IoStatus) -> bool {
        if self.phase != Phase::Idle {
            self.deferred_edges += 1;
            return false;
        }
        core::mem::swap(&mut self.active, &mut self.idle);
        self.message = counters;
        self.phase = Phase::Compute(0);
        true
    }

    /// Whether a slice is pending.
    #[inline]
    pub fn pending(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// Runs the next slice. Returns the finished message when this slice was
    /// the publishing one (the caller stamps `published_ns` and publishes).
    pub fn step(&mut self) -> Option<IoStatus> {
        match self.phase {
            Phase::Idle => None,
            Phase::Compute(i) => {
                let stats = timing_stats(&self.idle[i]);
                self.idle[i].reset();
                match i {
                    0 => self.message.period = stats,
                    1 => self.message.round_trip = stats,
                    _ => self.message.latency = stats,
                }
                self.phase = if i + 1 < QUANTITIES {
                    Phase::Compute(i + 1)
                } else {
                    Phase::Publish
                };
                None
            }
            Phase::Publish => {
                self.phase = Phase::Idle;
                Some(self.message)
            }
        }
    }

    /// Runs every pending slice; returns the message if one was finished.
    pub fn finish(&mut self) -> Option<IoStatus> {
        while self.pending() {
            if let Some(m) = self.step() {
                return Some(m);
            }
        }
        None
    }

    /// Status edges skipped because the previous heartbeat was still in progress.
    pub fn deferred_edges(&self) -> u64 {
        self.deferred_edges
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slices_build_one_message_per_edge() {
        let mut w = StatusWork::new();
        for v in 1..=1000u64 {
            w.record(StatusQuantity::Period, 50_000 + v);
            w.record(StatusQuantity::RoundTrip, 10_000);
        }
        assert!(w.begin(IoStatus {
            status_seq: 7,
            ..Default::default()
        }));
        // Recording goes to the fresh interval meanwhile.
        w.record(StatusQuantity::Latency, 123);
        assert!(!w.begin(IoStatus::default()), "still building");
        assert_eq!(w.deferred_edges(), 1);
        let mut steps = 0;
        let msg = loop {
            steps += 1;
            if let Some(m) = w.step() {
                break m;
            }
        };
        assert_eq!(steps, 4);
        assert_eq!(msg.status_seq, 7);
        // 2 significant digits: within 1 % (HDR reports the bucket's highest value).
        assert!((50_400..=51_000).contains(&msg.period.p50_ns), "{msg:?}");
        assert!(msg.period.max_ns >= 51_000 && msg.period.max_ns < 51_600);
        assert!((10_000..=10_100).contains(&msg.round_trip.p50_ns));
        assert_eq!(msg.latency, TimingStats::default());
        assert!(!w.pending());
        // The next interval holds the latency value only.
        assert!(w.begin(IoStatus::default()));
        let msg = w.finish().unwrap();
        assert_eq!(msg.period, TimingStats::default());
        assert!((122..=124).contains(&msg.latency.max_ns));
    }
}
