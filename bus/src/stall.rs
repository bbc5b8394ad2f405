//! What a stall of the loop is, and the tracker that finds stalls in the stream of samples.
//!
//! The loop is closed when the plant is driven, at every sample, by the controller's answer
//! to the sample before. A **stall** is a maximal run of consecutive samples at which it was
//! not: the I/O side held an older command (`COMMAND_LATE`) or drove 0 A (`SAFE_STATE`) while
//! the loop was running, the sample clock of a hardware I/O process stopped for two periods
//! or more (a gap in `sample_time_ns`: the process was descheduled while the plant coasted on
//! the last command), or samples were lost (a gap in `seq`). Its length runs from the first
//! such sample to the first sample driven again by a fresh answer.
//!
//! A simulator's sample clock (`SIMULATED`) is no such gap: its plant advances one step per
//! sample it publishes, so wall-clock time between two samples is no time for the simulated
//! mover. What a descheduled simulator does cost the loop shows in its flags all the same
//! (the controller's sensor timeout, then a held command or 0 A).
//!
//! The definition reads only what every sample carries (the I/O side's flags, the sample
//! times, the controller's own flags of the telemetry), so the same [`StallTracker`] runs on
//! rt-loop's RT thread over every sample the controller steps (it publishes each stall as a
//! [`LoopEvent`] and counts it in its status) and in the supervisor's experiment over the
//! telemetry of a measurement window (where it decides which blocks are clean): both find
//! the same stalls, sample for sample.
//!
//! Which side stalled shows in the flags: a controller that was descheduled leaves the I/O
//! side holding its last command (`IO_HELD`, and after `io.command_timeout_periods` 0 A:
//! `IO_ZERO_CURRENT`), and runs its difference equations over the queued samples when it
//! comes back (`caught_up`); an I/O process that was descheduled leaves a gap in the sample
//! clock (`CLOCK_GAP`). In lockstep there is no sample clock: no clock gaps, and the I/O side
//! waits for every answer, so a lockstep run has no stalls.
//!
//! No allocation, no system call: [`StallTracker::observe`] is a few compares per sample.

use crate::contract::{
    CommandFlags, EventKind, LoopEvent, SensorFlags, StallFlags, TelemetrySample,
};

/// What the tracker reads of one sample, in the order the controller ran over them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StallInput {
    /// The sample's `seq`.
    pub seq: u64,
    /// Its `sample_time_ns` (`CLOCK_MONOTONIC`).
    pub sample_time_ns: u64,
    /// What the I/O side did while sampling it.
    pub sensor_flags: SensorFlags,
    /// The flags of the controller's answer to it ([`CommandFlags::CAUGHT_UP`] when no
    /// answer was published).
    pub command_flags: CommandFlags,
    /// The loop ran a controller at this sample (mode other than `off`): while it is off the
    /// I/O side is at 0 A by design, which is no stall.
    pub running: bool,
}

impl StallInput {
    /// From a telemetry sample (flags split back into the sensor's and the command's).
    pub fn from_telemetry(sample: &TelemetrySample) -> Self {
        Self {
            seq: sample.seq,
            sample_time_ns: sample.time_ns,
            sensor_flags: sample.flags.sensor(),
            command_flags: sample.flags.command(),
            running: sample.mode != 0,
        }
    }
}

/// One stall, reported when it ends.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stall {
    /// The first sample not driven by a fresh answer (after a clock gap or lost samples: the
    /// first sample after the gap).
    pub first_seq: u64,
    /// The first sample driven again by a fresh answer (exclusive end).
    pub end_seq: u64,
    /// When the stall began (`CLOCK_MONOTONIC` ns): the first affected sample's time, or one
    /// period after the last sample before a gap.
    pub start_ns: u64,
    /// Its length (ns): from `start_ns` to the sample time of `end_seq`.
    pub duration_ns: u64,
    /// `duration_ns` in sample periods (rounded).
    pub periods: u64,
    /// Samples the controller ran over late, without publishing their command.
    pub caught_up: u64,
    /// What the stall was.
    pub flags: StallFlags,
}

impl Stall {
    /// The I/O side drove 0 A during it.
    pub fn io_zero_current(&self) -> bool {
        self.flags.intersects(StallFlags::IO_ZERO_CURRENT)
    }

    /// Whether it touches the samples `[from, to)` or the `settle` samples before them (a
    /// stall's transient decays over the closed loop's settling time after its end).
    pub fn touches(&self, from: u64, to: u64, settle: u64) -> bool {
        self.first_seq < to && self.end_seq.saturating_add(settle) > from
    }

    /// As a [`LoopEvent`] of the `mode` that ran.
    pub fn to_event(&self, event_seq: u64, mode: u32) -> LoopEvent {
        LoopEvent {
            event_seq,
            kind: EventKind::Stall.into(),
            mode,
            first_seq: self.first_seq,
            periods: self.periods,
            duration_ns: self.duration_ns,
            caught_up: self.caught_up,
            time_ns: self.start_ns,
            detail: self.flags.bits(),
            _reserved: 0,
        }
    }
}

/// Finds stalls in the stream of samples (module doc).
#[derive(Clone, Copy, Debug)]
pub struct StallTracker {
    period_ns: u64,
    open: Option<Stall>,
    /// `(seq, sample_time_ns)` of the last sample seen.
    last: Option<(u64, u64)>,
    /// Caught-up samples seen just before a stall opens (the sample whose answer did not go
    /// out is the one before the first affected sample).
    pending_caught_up: u64,
}

impl StallTracker {
    /// A tracker for sample period `period_ns`.
    pub const fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            open: None,
            last: None,
            pending_caught_up: 0,
        }
    }

    /// The sample period (ns).
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// A stall is open (the last sample was not driven by a fresh answer).
    pub fn in_stall(&self) -> bool {
        self.open.is_some()
    }

    /// The next sample; returns the stall that this sample ends, if any.
    #[inline]
    pub fn observe(&mut self, s: &StallInput) -> Option<Stall> {
        let lockstep = s.sensor_flags.intersects(SensorFlags::LOCKSTEP);
        // Wall-clock gaps stop a real plant's loop, not a simulated one's.
        let wall_clock = !lockstep && !s.sensor_flags.intersects(SensorFlags::SIMULATED);
        let mut flags = StallFlags::empty();
        let mut start_ns = s.sample_time_ns;
        if let Some((last_seq, last_ns)) = self.last {
            if s.seq > last_seq.saturating_add(1) {
                flags |= StallFlags::SAMPLES_LOST;
                start_ns = last_ns.saturating_add(self.period_ns);
            }
            if wall_clock && s.sample_time_ns >= last_ns.saturating_add(2 * self.period_ns) {
                flags |= StallFlags::CLOCK_GAP;
                start_ns = last_ns.saturating_add(self.period_ns);
            }
        }
        if s.running && !lockstep {
            if s.sensor_flags.intersects(SensorFlags::SAFE_STATE) {
                flags |= StallFlags::IO_ZERO_CURRENT;
            }
            if s.sensor_flags.intersects(SensorFlags::COMMAND_LATE) {
                flags |= StallFlags::IO_HELD;
            }
        }
        let caught_up = u64::from(s.command_flags.intersects(CommandFlags::CAUGHT_UP));
        self.last = Some((s.seq, s.sample_time_ns));
        if !flags.is_empty() {
            match &mut self.open {
                Some(open) => {
                    open.flags |= flags;
                    open.caught_up = open.caught_up.saturating_add(caught_up);
                }
                None => {
                    self.open = Some(Stall {
                        first_seq: s.seq,
                        start_ns,
                        caught_up: self.pending_caught_up + caught_up,
                        flags,
                        ..Stall::default()
                    });
                }
            }
            self.pending_caught_up = 0;
            return None;
        }
        let ended = self.close(s.seq, s.sample_time_ns);
        self.pending_caught_up = if caught_up == 1 {
            self.pending_caught_up + 1
        } else {
            0
        };
        ended
    }

    /// Ends the record: an open stall is closed at the last sample seen (for a stall still
    /// running at the end of a measurement window).
    pub fn finish(&mut self) -> Option<Stall> {
        let (seq, time) = self.last?;
        let stall = self.close(seq.saturating_add(1), time.saturating_add(self.period_ns));
        self.last = None;
        self.pending_caught_up = 0;
        stall
    }

    /// Forgets the stream (a new I/O process began its numbering again, or a reader lost
    /// samples it cannot account for); an open stall is closed as by [`Self::finish`].
    pub fn restart(&mut self) -> Option<Stall> {
        self.finish()
    }

    fn close(&mut self, end_seq: u64, end_ns: u64) -> Option<Stall> {
        let mut stall = self.open.take()?;
        stall.end_seq = end_seq;
        stall.duration_ns = end_ns.saturating_sub(stall.start_ns);
        stall.periods =
            stall.duration_ns.saturating_add(self.period_ns / 2) / self.period_ns.max(1);
        Some(stall)
    }
}

/// Running totals of stalls (count, total and longest length, how many at 0 A).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StallSummary {
    /// Stalls.
    pub count: u64,
    /// Their total length (ns).
    pub total_ns: u64,
    /// The longest (ns).
    pub max_ns: u64,
    /// Those during which the I/O side drove 0 A.
    pub io_zero: u64,
}

impl StallSummary {
    /// Adds one.
    pub fn add(&mut self, stall: &Stall) {
        self.count += 1;
        self.total_ns = self.total_ns.saturating_add(stall.duration_ns);
        self.max_ns = self.max_ns.max(stall.duration_ns);
        self.io_zero += u64::from(stall.io_zero_current());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::contract::TelemetryFlags;

    const T: u64 = 50_000;

    fn sample(seq: u64, sensor: SensorFlags, command: CommandFlags) -> StallInput {
        StallInput {
            seq,
            sample_time_ns: 1_000_000_000 + seq * T,
            sensor_flags: sensor,
            command_flags: command,
            running: true,
        }
    }

    fn run(samples: &[StallInput]) -> Vec<Stall> {
        let mut tracker = StallTracker::new(T);
        let mut stalls: Vec<Stall> = samples.iter().filter_map(|s| tracker.observe(s)).collect();
        stalls.extend(tracker.finish());
        stalls
    }

    #[test]
    fn a_loop_that_keeps_up_has_no_stall() {
        let samples: Vec<_> = (1..=1000)
            .map(|k| sample(k, SensorFlags::empty(), CommandFlags::empty()))
            .collect();
        assert!(run(&samples).is_empty());
    }

    /// The controller was descheduled for samples 10..=19: it caught up over them when it came
    /// back at 20; the I/O side held its last command from 11 and drove 0 A from 15 (its
    /// 4-period timeout) to 20; the answer to 20 drives 21.
    #[test]
    fn a_controller_stall_is_found_with_its_length_catch_up_and_0_a() {
        let mut samples = Vec::new();
        for k in 1..=30u64 {
            let command = if (10..20).contains(&k) {
                CommandFlags::CAUGHT_UP | CommandFlags::DEADLINE_MISSED
            } else {
                CommandFlags::empty()
            };
            let sensor = match k {
                11..=14 => SensorFlags::COMMAND_LATE,
                15..=20 => SensorFlags::COMMAND_LATE | SensorFlags::SAFE_STATE,
                _ => SensorFlags::empty(),
            };
            samples.push(sample(k, sensor, command));
        }
        let stalls = run(&samples);
        assert_eq!(stalls.len(), 1, "{stalls:?}");
        let s = stalls[0];
        assert_eq!((s.first_seq, s.end_seq), (11, 21));
        assert_eq!(s.periods, 10);
        assert_eq!(s.duration_ns, 10 * T);
        assert_eq!(s.caught_up, 10);
        assert!(s.io_zero_current());
        assert_eq!(
            s.flags,
            StallFlags::IO_HELD | StallFlags::IO_ZERO_CURRENT,
            "no clock gap, nothing lost"
        );
    }

    /// The I/O process was descheduled for 2 ms after sample 10: the next sample comes 40
    /// periods later, answered on time.
    #[test]
    fn a_clock_gap_is_a_stall_of_the_gap_length() {
        let mut tracker = StallTracker::new(T);
        let mut stalls = Vec::new();
        for k in 1..=20u64 {
            let mut s = sample(k, SensorFlags::empty(), CommandFlags::empty());
            if k > 10 {
                s.sample_time_ns += 39 * T;
            }
            stalls.extend(tracker.observe(&s));
        }
        assert_eq!(stalls.len(), 1, "{stalls:?}");
        let s = stalls[0];
        assert_eq!((s.first_seq, s.end_seq), (11, 12));
        assert_eq!(s.flags, StallFlags::CLOCK_GAP);
        // From one period after sample 10 to sample 12: the 39 periods of the gap plus the
        // period of sample 11.
        assert_eq!(s.duration_ns, 40 * T);
        assert_eq!(s.periods, 40);
        assert!(!s.io_zero_current());
    }

    /// The same gap in a simulator's sample clock: the simulated plant did not advance in
    /// it, so it is no stall.
    #[test]
    fn a_simulators_clock_gap_is_no_stall() {
        let mut tracker = StallTracker::new(T);
        for k in 1..=20u64 {
            let mut s = sample(k, SensorFlags::SIMULATED, CommandFlags::empty());
            if k > 10 {
                s.sample_time_ns += 39 * T;
            }
            assert_eq!(tracker.observe(&s), None);
        }
        assert_eq!(tracker.finish(), None);
    }

    #[test]
    fn jitter_below_two_periods_is_no_stall_and_lockstep_has_none() {
        let mut tracker = StallTracker::new(T);
        for k in 1..=100u64 {
            let mut s = sample(k, SensorFlags::empty(), CommandFlags::empty());
            s.sample_time_ns += (k % 3) * (T * 9 / 10);
            assert_eq!(tracker.observe(&s), None);
        }
        // Lockstep: arbitrary time between samples, no stall.
        let mut tracker = StallTracker::new(T);
        for k in 1..=100u64 {
            let mut s = sample(k, SensorFlags::LOCKSTEP, CommandFlags::empty());
            s.sample_time_ns = 1_000 + k * k * T;
            assert_eq!(tracker.observe(&s), None);
        }
        assert_eq!(tracker.finish(), None);
    }

    #[test]
    fn the_safe_state_of_a_loop_that_is_off_is_no_stall() {
        let samples: Vec<_> = (1..=100)
            .map(|k| StallInput {
                running: false,
                ..sample(k, SensorFlags::SAFE_STATE, CommandFlags::SAFE_STATE)
            })
            .collect();
        assert!(run(&samples).is_empty());
    }

    #[test]
    fn lost_samples_and_a_stall_at_the_end_of_the_record() {
        let mut samples: Vec<_> = (1..=10)
            .map(|k| sample(k, SensorFlags::empty(), CommandFlags::empty()))
            .collect();
        samples.extend((15..=20).map(|k| sample(k, SensorFlags::empty(), CommandFlags::empty())));
        samples
            .extend((21..=25).map(|k| sample(k, SensorFlags::COMMAND_LATE, CommandFlags::empty())));
        let stalls = run(&samples);
        assert_eq!(stalls.len(), 2, "{stalls:?}");
        assert_eq!((stalls[0].first_seq, stalls[0].end_seq), (15, 16));
        assert_eq!(
            stalls[0].flags,
            StallFlags::SAMPLES_LOST | StallFlags::CLOCK_GAP
        );
        assert_eq!(stalls[0].periods, 5);
        // Still open at the end: closed one period after the last sample.
        assert_eq!((stalls[1].first_seq, stalls[1].end_seq), (21, 26));
        assert_eq!(stalls[1].periods, 5);
    }

    #[test]
    fn the_same_stalls_from_telemetry() {
        let mut tracker = StallTracker::new(T);
        let mut from_telemetry = StallTracker::new(T);
        let mut a = Vec::new();
        let mut b = Vec::new();
        for k in 1..=40u64 {
            let sensor = if (5..9).contains(&k) {
                SensorFlags::COMMAND_LATE
            } else {
                SensorFlags::empty()
            };
            let command = if (4..8).contains(&k) {
                CommandFlags::CAUGHT_UP | CommandFlags::DEADLINE_MISSED
            } else {
                CommandFlags::empty()
            };
            let input = sample(k, sensor, command);
            a.extend(tracker.observe(&input));
            let t = TelemetrySample {
                seq: k,
                time_ns: input.sample_time_ns,
                mode: 3,
                flags: TelemetryFlags::combine(sensor, command),
                ..TelemetrySample::default()
            };
            b.extend(from_telemetry.observe(&StallInput::from_telemetry(&t)));
        }
        assert_eq!(a, b);
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].caught_up, 4);
    }

    #[test]
    fn touches_covers_the_settling_time_after_the_stall() {
        let s = Stall {
            first_seq: 100,
            end_seq: 110,
            ..Stall::default()
        };
        assert!(s.touches(0, 101, 0));
        assert!(!s.touches(0, 100, 0));
        assert!(!s.touches(110, 200, 0));
        assert!(s.touches(110, 200, 1));
        assert!(s.touches(300, 400, 191));
        assert!(!s.touches(300, 400, 190));
    }
}
