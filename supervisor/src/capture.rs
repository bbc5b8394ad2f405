//! Reading stretches of telemetry as they stream: the measurement windows of the
//! experiment, and the recent readings `arm` judges a tripped loop by.
//!
//! Every stretch also runs the loop's stall tracker (`bus::stall`) over its samples, the same
//! code rt-loop runs on its RT thread, so a window knows which of its samples the plant was
//! not driven by a fresh answer at (the experiment's clean blocks are decided from them).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use bus::stall::{Stall, StallInput, StallTracker};
use bus::{BusSubscriber, SensorFlags, TelemetryBatch, TelemetryFlags, TelemetrySample};

/// Why a stretch could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct CaptureError(pub String);

/// A stretch of telemetry.
#[derive(Clone, Debug, Default)]
pub struct Record {
    /// First sample number.
    pub first_seq: u64,
    /// The sample numbers.
    pub seq: Vec<u64>,
    /// The samples carry `LOCKSTEP` (no sample clock).
    pub lockstep: bool,
    /// Measured distance y (µm).
    pub measurement: Vec<f64>,
    /// Excitation r (µm).
    pub excitation: Vec<f64>,
    /// Command (A).
    pub command: Vec<f64>,
    /// The flags of each sample and its command.
    pub flags: Vec<TelemetryFlags>,
    /// Samples lost inside the stretch (telemetry the reader did not get).
    pub lost: u64,
    /// The mode of the first sample, and the first sample (seq, mode) that
    /// ran in another one (a trip to the safe state, say).
    pub mode: u32,
    /// See [`Record::mode`].
    pub left_mode: Option<(u64, u32)>,
    /// Stalls of the loop that touched the stretch (`bus::stall`), in order.
    pub stalls: Vec<Stall>,
    /// Readings flagged out of range, or beyond the largest |y| the caller allows.
    pub out_of_range: u64,
}

impl Record {
    /// rms of y in nm: the tracking error (the setpoint is 0).
    pub fn rms_nm(&self) -> f64 {
        rms_nm(&self.measurement)
    }

    /// e = r − y.
    pub fn error(&self) -> Vec<f64> {
        self.excitation
            .iter()
            .zip(&self.measurement)
            .map(|(r, y)| r - y)
            .collect()
    }

    /// The largest |y| (µm).
    pub fn max_abs_um(&self) -> f64 {
        self.measurement.iter().fold(0.0, |m, y| m.max(y.abs()))
    }

    /// One past the last sample number of the stretch.
    pub fn end_seq(&self) -> u64 {
        self.first_seq + self.measurement.len() as u64 + self.lost
    }

    /// `next`, read after this one, appended: a gap between them counts as lost; a mode
    /// `next` changed to (or left for) is this record's `left_mode` if it had none.
    pub fn append(&mut self, next: Record) {
        if self.measurement.is_empty() && self.lost == 0 {
            *self = next;
            return;
        }
        self.lost += next.first_seq.saturating_sub(self.end_seq()) + next.lost;
        if self.left_mode.is_none() {
            self.left_mode = if next.mode != self.mode && !next.measurement.is_empty() {
                Some((next.first_seq, next.mode))
            } else {
                next.left_mode
            };
        }
        self.seq.extend(next.seq);
        self.measurement.extend(next.measurement);
        self.excitation.extend(next.excitation);
        self.command.extend(next.command);
        self.flags.extend(next.flags);
        self.stalls.extend(next.stalls);
        self.out_of_range += next.out_of_range;
    }
}

/// rms of `y` (µm) in nm.
pub fn rms_nm(y: &[f64]) -> f64 {
    let n = y.len().max(1) as f64;
    (y.iter().map(|y| y * y).sum::<f64>() / n).sqrt() * 1e3
}

/// Reads telemetry as it streams.
#[derive(Debug)]
pub struct Capture {
    subscriber: BusSubscriber<TelemetryBatch>,
    period_ns: u64,
    /// Give up when no telemetry arrives for this long.
    pub silence_timeout: Duration,
    /// Samples lost over every stretch read so far.
    pub lost_total: u64,
    /// Give up when this is set (the experiment's stop signals).
    pub stop: Option<Arc<AtomicBool>>,
    /// Samples a stretch read past its end (the rest of its last batch), for the next one.
    carried: Vec<TelemetrySample>,
}

/// A stretch being read.
struct Stretch {
    record: Record,
    wanted: usize,
    expected: u64,
    stalls: StallTracker,
}

impl Stretch {
    fn new(from_seq: u64, samples: u64, period_ns: u64) -> Self {
        let wanted = samples as usize;
        let mut record = Record {
            first_seq: from_seq,
            ..Record::default()
        };
        record.measurement.reserve(wanted);
        record.excitation.reserve(wanted);
        record.command.reserve(wanted);
        record.flags.reserve(wanted);
        record.seq.reserve(wanted);
        Self {
            record,
            wanted,
            expected: from_seq,
            stalls: StallTracker::new(period_ns),
        }
    }

    fn full(&self) -> bool {
        self.record.measurement.len() >= self.wanted
    }

    /// Takes `s` into the stretch: skipped before its start, kept in `past_end` after it.
    fn take(&mut self, s: &TelemetrySample, past_end: &mut Vec<TelemetrySample>) {
        if s.seq < self.expected {
            return;
        }
        if self.full() {
            past_end.push(*s);
            return;
        }
        let record = &mut self.record;
        if s.seq > self.expected && !record.measurement.is_empty() {
            // Inside the record a gap is a loss of this reader, not of the loop: the stall
            // tracker starts again after it.
            record.lost += s.seq - self.expected;
            record.stalls.extend(self.stalls.restart());
        }
        if record.measurement.is_empty() {
            record.first_seq = s.seq;
            record.mode = s.mode;
            record.lockstep = s.flags.sensor().intersects(SensorFlags::LOCKSTEP);
        } else if s.mode != record.mode && record.left_mode.is_none() {
            record.left_mode = Some((s.seq, s.mode));
        }
        if s.flags.sensor().intersects(SensorFlags::OUT_OF_RANGE) || !s.measurement_um.is_finite() {
            record.out_of_range += 1;
        }
        record
            .stalls
            .extend(self.stalls.observe(&StallInput::from_telemetry(s)));
        record.seq.push(s.seq);
        record.measurement.push(s.measurement_um);
        record.excitation.push(s.excitation_um);
        record.command.push(s.command_a);
        record.flags.push(s.flags);
        self.expected = s.seq + 1;
    }

    fn finish(mut self) -> Record {
        self.record.stalls.extend(self.stalls.finish());
        self.record
    }
}

/// The overall deadline of [`Capture::record`]: twice the stretch's own
/// length in real time plus [`RECORD_DEADLINE_MARGIN`] (for the settling
/// before it starts and the stalls of a loaded machine). Without it a
/// trickle of telemetry that never brings the samples asked for (a
/// restarted rt-loop numbering from 1 again) would be waited for forever:
/// the silence timeout alone never fires while something arrives.
pub fn record_deadline(samples: u64, period_ns: u64) -> Duration {
    Duration::from_nanos(samples.saturating_mul(period_ns).saturating_mul(2))
        .saturating_add(RECORD_DEADLINE_MARGIN)
}

/// See [`record_deadline`].
pub const RECORD_DEADLINE_MARGIN: Duration = Duration::from_secs(30);

impl Capture {
    /// Subscribes through the supervisor's node; `period_ns` is the loop's sample period.
    pub fn new(sup: &crate::Supervisor, period_ns: u64) -> Result<Self, CaptureError> {
        let subscriber = sup
            .bus()
            .telemetry_subscriber()
            .map_err(|e| CaptureError(e.to_string()))?;
        Ok(Self {
            subscriber,
            period_ns,
            silence_timeout: Duration::from_secs(5),
            lost_total: 0,
            stop: None,
            carried: Vec::new(),
        })
    }

    /// Collects `samples` samples starting at `from_seq` (earlier ones are
    /// skipped). Gives up when no telemetry arrives for [`Capture::silence_timeout`] or,
    /// if given, at `deadline`.
    pub fn record_until(
        &mut self,
        from_seq: u64,
        samples: u64,
        deadline: Option<Instant>,
    ) -> Result<Record, CaptureError> {
        let mut stretch = Stretch::new(from_seq, samples, self.period_ns);
        // What the last stretch read past its end (the rest of its last batch) comes first:
        // consecutive stretches lose nothing between them.
        let carried = std::mem::take(&mut self.carried);
        for s in &carried {
            stretch.take(s, &mut self.carried);
        }
        let mut last_data = Instant::now();
        while !stretch.full() {
            if self
                .stop
                .as_ref()
                .is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed))
            {
                return Err(CaptureError(format!(
                    "stopped by a signal (have {} of {samples} samples from {from_seq})",
                    stretch.record.measurement.len()
                )));
            }
            let mut got = false;
            let carried = &mut self.carried;
            self.subscriber
                .drain(|batch| {
                    got = true;
                    for s in batch.valid() {
                        stretch.take(s, carried);
                    }
                })
                .map_err(|e| CaptureError(format!("{e:?}")))?;
            if got {
                last_data = Instant::now();
            } else if last_data.elapsed() > self.silence_timeout {
                return Err(CaptureError(format!(
                    "no telemetry for {:.0} s (have {} of {samples} samples from {from_seq}); is rt-loop running?",
                    self.silence_timeout.as_secs_f64(),
                    stretch.record.measurement.len()
                )));
            } else if deadline.is_some_and(|d| Instant::now() >= d) {
                return Err(CaptureError(format!(
                    "the telemetry did not bring {samples} samples from {from_seq} in time (have {})",
                    stretch.record.measurement.len()
                )));
            } else {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let record = stretch.finish();
        self.lost_total += record.lost;
        Ok(record)
    }

    /// [`Capture::record_until`] with the deadline of [`record_deadline`] from now.
    pub fn record(&mut self, from_seq: u64, samples: u64) -> Result<Record, CaptureError> {
        let deadline = Instant::now() + record_deadline(samples, self.period_ns);
        self.record_until(from_seq, samples, Some(deadline))
    }

    /// Like [`Capture::record`], taken again once if samples were lost.
    pub fn record_contiguous(
        &mut self,
        from_seq: u64,
        samples: u64,
    ) -> Result<Record, CaptureError> {
        let first = self.record(from_seq, samples)?;
        if first.lost == 0 {
            return Ok(first);
        }
        self.record(first.end_seq(), samples)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stretch(first: u64, n: u64, mode: u32) -> Record {
        Record {
            first_seq: first,
            seq: (first..first + n).collect(),
            measurement: vec![0.001; n as usize],
            excitation: vec![0.0; n as usize],
            command: vec![0.0; n as usize],
            flags: vec![TelemetryFlags::default(); n as usize],
            mode,
            ..Record::default()
        }
    }

    #[test]
    fn appended_stretches_count_the_gap_between_them_and_a_change_of_mode() {
        let mut whole = Record::default();
        whole.append(stretch(100, 10, 3));
        assert_eq!((whole.first_seq, whole.end_seq()), (100, 110));
        whole.append(stretch(110, 10, 3));
        assert_eq!((whole.lost, whole.left_mode), (0, None));
        whole.append(stretch(125, 5, 3));
        assert_eq!(whole.lost, 5, "samples 120..125 were not read");
        assert_eq!(whole.end_seq(), 130);
        whole.append(stretch(130, 5, 0));
        assert_eq!(
            whole.left_mode,
            Some((130, 0)),
            "the loop left mode 3 at 130"
        );
        assert_eq!(whole.measurement.len(), 30);
        assert_eq!(whole.seq.len(), 30);
    }
}
