//! rt-loop's HDR interval histograms on the bus (`nanotrack/<instance>/timing/rt-loop`):
//! the control thread publishes every interval the RT thread hands over, one
//! [`TimingHistogramInterval`] per histogram name, so that the analyzer's recordings and
//! flight recorder carry the distributions and not only the heartbeat's percentiles
//! (docs/recording.md). This runs on the control thread, never the RT thread: encoding
//! deflates and allocates (`realtime::timing::V2Encoder`), about 100 µs per histogram, four
//! histograms a second.

use bus::{BusPublisher, TimingHistogramInterval};
use realtime::timing::{IntervalSnapshot, TimingHistogram, V2Encoder};

/// What one interval of one histogram became.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filled {
    /// The encoding is in the message.
    Carried,
    /// The encoding did not fit the message's fixed array: the message says so
    /// (`bus::HISTOGRAM_TOO_LARGE`) and carries the counts, not the histogram.
    TooLarge {
        /// The encoding's length, bytes.
        encoded_len: usize,
    },
    /// The histogram could not be encoded, or its name does not fit: nothing to publish.
    Failed,
}

/// Fills `message` with one interval of the histogram `name`: the interval's number and
/// times, the counts, and the V2 deflate encoding when it fits. `message.too_large_total`
/// is kept from the previous interval of the same name (the caller keeps one message per
/// name) and counts up when this one does not fit.
pub fn fill_interval(
    message: &mut TimingHistogramInterval,
    encoder: &mut V2Encoder,
    interval_seq: u64,
    name: &str,
    histogram: &TimingHistogram,
    start_ns: u64,
    end_ns: u64,
) -> Filled {
    if message.set_name(name).is_err() {
        return Filled::Failed;
    }
    message.interval_seq = interval_seq;
    message.start_ns = start_ns;
    message.end_ns = end_ns;
    message.total_count = histogram.count();
    message.max_ns = if histogram.count() == 0 {
        0
    } else {
        histogram.histogram().max()
    };
    message.saturated = histogram.saturated();
    let Ok(encoded) = encoder.encode(histogram) else {
        return Filled::Failed;
    };
    if message.set_encoding(encoded) {
        Filled::Carried
    } else {
        Filled::TooLarge {
            encoded_len: encoded.len(),
        }
    }
}

/// The publisher of rt-loop's interval histograms, with what it reuses: the encoder and one
/// message per histogram name (8 KiB each, made once at start-up).
#[derive(Debug)]
pub struct HistogramPublisher {
    port: BusPublisher<TimingHistogramInterval>,
    encoder: V2Encoder,
    /// One per histogram name, in the order of the interval's set.
    messages: Vec<Box<TimingHistogramInterval>>,
    intervals: u64,
    published: u64,
}

impl HistogramPublisher {
    /// For histograms named like `names` (rt-loop's `TIMING_NAMES`).
    pub fn new(port: BusPublisher<TimingHistogramInterval>, names: usize) -> Self {
        Self {
            port,
            encoder: V2Encoder::new(),
            messages: (0..names).map(|_| Box::default()).collect(),
            intervals: 0,
            published: 0,
        }
    }

    /// Publishes every histogram of `snapshot` as one interval. A histogram too large for
    /// the message is published flagged and said on stderr (the first of each name); a
    /// failed publish (no subscriber's queue is ever full: overflow replaces the oldest)
    /// only goes uncounted.
    pub fn publish(&mut self, snapshot: &IntervalSnapshot) {
        self.intervals += 1;
        for (i, (name, histogram)) in snapshot.set.iter().enumerate() {
            let Some(message) = self.messages.get_mut(i) else {
                break;
            };
            let filled = fill_interval(
                message,
                &mut self.encoder,
                self.intervals,
                name,
                histogram,
                snapshot.start_ns,
                snapshot.end_ns,
            );
            if let Filled::TooLarge { encoded_len } = filled
                && message.too_large_total == 1
            {
                eprintln!(
                    "rt-loop: the {name} histogram of interval {} encodes to {encoded_len} bytes, \
                     beyond the {} a timing/rt-loop message carries: published without it \
                     (flagged; the hlog of --out keeps it)",
                    self.intervals,
                    bus::HISTOGRAM_ENCODED_CAPACITY
                );
            }
            if filled != Filled::Failed && self.port.publish(**message).is_ok() {
                self.published += 1;
            }
        }
    }

    /// Intervals handed to [`Self::publish`].
    pub fn intervals(&self) -> u64 {
        self.intervals
    }

    /// Messages published.
    pub fn published(&self) -> u64 {
        self.published
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use realtime::timing::decode_v2;

    /// Every (value, count) of a histogram's non-empty buckets.
    fn buckets(h: &hdrhistogram::Histogram<u64>) -> Vec<(u64, u64)> {
        h.iter_recorded()
            .map(|v| (v.value_iterated_to(), v.count_at_value()))
            .collect()
    }

    #[test]
    fn an_interval_decodes_from_its_message_to_the_same_counts() {
        let mut h = TimingHistogram::new();
        for k in 0..20_000u64 {
            h.record(1_500 + (k * 104_729) % 9_000); // a compute time of 1.5-10.5 µs
        }
        h.record(400_000); // one stall's worth
        let mut message = TimingHistogramInterval::default();
        let mut encoder = V2Encoder::new();
        let filled = fill_interval(&mut message, &mut encoder, 7, "compute", &h, 10, 20);
        assert_eq!(filled, Filled::Carried);
        assert_eq!(message.name(), "compute");
        assert_eq!(
            (message.interval_seq, message.start_ns, message.end_ns),
            (7, 10, 20)
        );
        assert_eq!(message.total_count, 20_001);
        let back = decode_v2(message.encoding().expect("carried")).unwrap();
        assert_eq!(back.len(), message.total_count);
        assert_eq!(back.max(), message.max_ns);
        assert_eq!(buckets(&back), buckets(h.histogram()));
        println!(
            "{} buckets of compute: {} bytes of the {} a message carries",
            buckets(&back).len(),
            message.encoded_len,
            bus::HISTOGRAM_ENCODED_CAPACITY
        );
    }

    #[test]
    fn an_encoding_beyond_the_message_is_flagged_and_counted_not_cut() {
        // 200 000 values (a lockstep second) spread over 1 ns .. 8 s with irregular
        // counts: thousands of buckets whose counts deflate poorly.
        let mut h = TimingHistogram::new();
        let mut x = 0x2545_f491_4f6c_dd1du64;
        for _ in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let exponent = (x >> 58) as u32 % 33; // 2^0 .. 2^32 ns
            h.record((x & ((1u64 << exponent) | ((1u64 << exponent) - 1))).max(1));
        }
        let mut message = TimingHistogramInterval::default();
        let mut encoder = V2Encoder::new();
        let filled = fill_interval(&mut message, &mut encoder, 1, "period", &h, 0, 1);
        let Filled::TooLarge { encoded_len } = filled else {
            panic!("{filled:?}: {} bytes", message.encoded_len);
        };
        println!("spread histogram: {encoded_len} bytes");
        assert!(encoded_len > bus::HISTOGRAM_ENCODED_CAPACITY);
        assert_eq!(message.flags, bus::HISTOGRAM_TOO_LARGE);
        assert_eq!(message.encoding(), None);
        assert_eq!((message.total_count, message.too_large_total), (200_000, 1));
        // The next interval of the name fits again: carried, the count kept.
        let mut small = TimingHistogram::new();
        small.record(50_000);
        assert_eq!(
            fill_interval(&mut message, &mut encoder, 2, "period", &small, 1, 2),
            Filled::Carried
        );
        assert_eq!((message.flags, message.too_large_total), (0, 1));
        assert_eq!(decode_v2(message.encoding().unwrap()).unwrap().len(), 1);
    }

    #[test]
    fn a_name_beyond_the_message_is_not_published() {
        let mut message = TimingHistogramInterval::default();
        let name = "n".repeat(bus::HISTOGRAM_NAME_LEN + 1);
        let filled = fill_interval(
            &mut message,
            &mut V2Encoder::new(),
            1,
            &name,
            &TimingHistogram::new(),
            0,
            1,
        );
        assert_eq!(filled, Filled::Failed);
    }
}
