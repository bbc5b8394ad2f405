//! The contract's messages as the records every recording and every remote view
//! writes (feature `bus`): a telemetry sample as a [`SampleRecord`], a loop event as an
//! [`EventRecord`] (the JSON of [`crate::mcap::EVENT_JSON_SCHEMA`]), rt-loop's
//! heartbeat as a timing snapshot (the JSON of [`crate::mcap::TIMING_JSON_SCHEMA`]), an
//! interval of its HDR histograms as a [`HistogramRecord`].
//! The analyzer's MCAP files and flight recorder and the Zenoh bridge write the same.

use crate::mcap::{EventRecord, HISTOGRAM_ENCODING, HistogramRecord, SampleRecord};
use base64::Engine as _;
use bus::{
    EventKind, LoopEvent, Mode, RtLoopStatus, TelemetrySample, TimingHistogramInterval,
    TimingStats, TripReason,
};
use serde_json::json;

/// One telemetry sample as an MCAP record (`recording_flags`: the NPY's flag bits).
pub fn sample_record(s: &TelemetrySample, recording_flags: u32) -> SampleRecord {
    SampleRecord {
        seq: s.seq,
        time_ns: s.time_ns,
        measurement_um: s.measurement_um,
        command_a: s.command_a,
        excitation_um: s.excitation_um,
        mode: s.mode,
        flags: s.flags.bits(),
        recording_flags,
    }
}

/// An event of the loop as recorded.
pub fn event_record(e: &LoopEvent) -> EventRecord {
    let kind = match EventKind::try_from(e.kind) {
        Ok(EventKind::Stall) => "stall",
        Ok(EventKind::Trip) => "trip",
        Ok(EventKind::ModeChange) => "mode_change",
        Ok(EventKind::PeaksReplaced) => "peaks_replaced",
        Err(_) => "unknown",
    };
    let trip = EventKind::try_from(e.kind) == Ok(EventKind::Trip);
    EventRecord {
        kind: kind.into(),
        event_seq: e.event_seq,
        mode: Mode::name_of(e.mode),
        first_seq: e.first_seq,
        time_ns: e.time_ns,
        periods: e.periods,
        duration_ns: e.duration_ns,
        caught_up: e.caught_up,
        detail: e.detail,
        reason: trip.then(|| {
            TripReason::try_from(e.detail).map_or_else(
                |_| format!("unknown ({})", e.detail),
                |r| r.as_str().to_owned(),
            )
        }),
        excited: EventKind::try_from(e.kind) == Ok(EventKind::ModeChange)
            && e.detail & bus::MODE_CHANGE_EXCITED != 0,
    }
}

fn percentiles(t: &TimingStats) -> serde_json::Value {
    json!({"p50_ns": t.p50_ns, "p99_ns": t.p99_ns, "p999_ns": t.p999_ns, "max_ns": t.max_ns})
}

/// rt-loop's heartbeat as a timing snapshot (the JSON of
/// [`crate::mcap::TIMING_JSON_SCHEMA`]): the percentiles of its HDR interval histograms
/// over the status interval and its counters.
pub fn timing_snapshot(s: &RtLoopStatus) -> serde_json::Value {
    json!({
        "status_seq": s.status_seq,
        "published_ns": s.published_ns,
        "cycles": s.cycles,
        "last_seq": s.last_seq,
        "deadline_misses": s.deadline_misses,
        "stalls": s.stalls,
        "caught_up": s.caught_up,
        "sensor_losses": s.sensor_losses,
        "mode": Mode::name_of(s.mode),
        "period": percentiles(&s.period),
        "transport": percentiles(&s.latency),
        "compute": percentiles(&s.compute),
        "sample_to_command": percentiles(&s.round_trip),
    })
}

/// One interval of rt-loop's HDR histograms as recorded: the counts, and the V2 deflate
/// encoding in base64, as an hlog line carries it (`None` when it did not fit the bus
/// message).
pub fn histogram_record(h: &TimingHistogramInterval) -> HistogramRecord {
    let too_large = h.flags & bus::HISTOGRAM_TOO_LARGE != 0;
    HistogramRecord {
        name: h.name().to_owned(),
        interval_seq: h.interval_seq,
        start_ns: h.start_ns,
        end_ns: h.end_ns,
        total_count: h.total_count,
        max_ns: h.max_ns,
        saturated: h.saturated,
        encoding: HISTOGRAM_ENCODING.to_owned(),
        histogram: h
            .encoding()
            .map(|bytes| base64::engine::general_purpose::STANDARD.encode(bytes)),
        encoded_bytes: u64::from(h.encoded_len),
        too_large,
        too_large_total: h.too_large_total,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_histogram_interval_is_recorded_with_its_encoding_in_base64_or_flagged() {
        let mut h = TimingHistogramInterval {
            interval_seq: 3,
            start_ns: 10,
            end_ns: 20,
            total_count: 5,
            max_ns: 70,
            ..TimingHistogramInterval::default()
        };
        h.set_name("period").unwrap();
        assert!(h.set_encoding(&[0x1c, 0x84, 0x93, 0x14, 0xff]));
        let r = histogram_record(&h);
        assert_eq!(
            (r.name.as_str(), r.interval_seq, r.start_ns, r.end_ns),
            ("period", 3, 10, 20)
        );
        assert_eq!(r.histogram.as_deref(), Some("HISTFP8="));
        assert_eq!((r.encoded_bytes, r.too_large), (5, false));
        assert!(!h.set_encoding(&vec![0; bus::HISTOGRAM_ENCODED_CAPACITY + 1]));
        let r = histogram_record(&h);
        assert_eq!(
            (r.histogram, r.too_large, r.too_large_total),
            (None, true, 1)
        );
        assert_eq!(
            r.encoded_bytes as usize,
            bus::HISTOGRAM_ENCODED_CAPACITY + 1
        );
    }
}
