//! The command arbiter: which of the controller's commands drives the
//! actuator at each tick (steps 1 and 2 of a tick in [`crate::io_loop`]).
//!
//! Pure: no ports, no clock, no allocation. The I/O loop offers it every
//! command it receives ([`CommandArbiter::offer`]), asks it at each tick what
//! to apply ([`CommandArbiter::decide`]) and tells it when the sample is out
//! ([`CommandArbiter::published`]); it counts and reports from the outcomes.
//! Every rule of the contract that a hardware driver relies on (choose,
//! validate, hold, time out to 0 A) is here, unit-tested without a bus.

use bus::{ActuatorCommand, CommandFlags, SensorFlags};

/// The arbiter's parameters (from `io.command_timeout_periods` and
/// `actuator.current_limit_a` of the settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArbiterConfig {
    /// Consecutive ticks without a valid command before 0 A is forced.
    pub command_timeout_periods: u32,
    /// Commands with `|current_a|` above this (A) are refused.
    pub current_limit_a: f64,
    /// Robot servo until the first command is applied.
    pub initial_servo: bool,
}

/// Why a command was refused (and treated as missing).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// `current_a` is NaN or infinite.
    NonFinite,
    /// `|current_a|` is above the current limit.
    OverLimit,
    /// It answers a sample that was not published.
    Unpublished,
}

/// What became of one offered command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offered {
    /// The first valid answer to the last published sample: it will be applied.
    Accepted,
    /// A further valid answer to the same sample: it replaces the held one
    /// (realtime pace: the newest wins).
    Replaced,
    /// A further answer in lockstep, where the first one decides: ignored.
    Duplicate,
    /// It answers an older sample: stale, ignored.
    Late,
    /// Refused; treated as missing.
    Refused(Refusal),
    /// A `SAFE_STATE` command answering the sample not yet published: the
    /// controller's sensor timeout. It becomes the answer to that sample once
    /// it is out, unless a regular answer to it replaces it.
    EarlySafe,
}

/// State of the answer to the last published sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Answer {
    /// Nothing (valid or refused) has arrived yet.
    Waiting,
    /// A valid answer is held and will be applied at the next tick.
    Held(ActuatorCommand),
    /// Only refused answers arrived: the next tick treats it as missing.
    Refused,
}

/// What one tick applies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The current to drive (A): 0 in the safe state.
    pub current_a: f64,
    /// `answers_seq` of the command applied; 0 before the first one and while
    /// the timeout forces 0 A.
    pub command_seq: u64,
    /// The robot servo.
    pub servo: bool,
    /// The sample flags of this decision
    /// (`COMMAND_LATE`, `SAFE_STATE`, `SERVO_ON`).
    pub flags: SensorFlags,
    /// A valid answer to the previous sample was applied (else it was
    /// missing: held, or 0 A after the timeout). `false` at the first tick.
    pub answered: bool,
    /// The timeout forced 0 A from this tick.
    pub entered_safe: bool,
    /// Commands came back after this many ticks at 0 A.
    pub left_safe_after: Option<u64>,
}

/// The command last applied.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Applied {
    current_a: f64,
    command_seq: u64,
    servo: bool,
    safe_requested: bool,
}

/// See the module doc.
#[derive(Debug, Clone)]
pub struct CommandArbiter {
    cfg: ArbiterConfig,
    /// Of several valid answers to one sample the first is applied (lockstep),
    /// not the newest (realtime).
    first_answer_wins: bool,
    /// Last published sample (0: none yet).
    published: u64,
    answer: Answer,
    early_safe: Option<ActuatorCommand>,
    applied: Applied,
    missing_streak: u32,
    /// The tick from which the timeout forces 0 A, while it does.
    timed_out_since: Option<u64>,
}

impl CommandArbiter {
    /// An arbiter before the first sample, holding 0 A.
    pub fn new(cfg: ArbiterConfig) -> Self {
        Self {
            cfg,
            first_answer_wins: false,
            published: 0,
            answer: Answer::Waiting,
            early_safe: None,
            applied: Applied {
                current_a: 0.0,
                command_seq: 0,
                servo: cfg.initial_servo,
                safe_requested: false,
            },
            missing_streak: 0,
            timed_out_since: None,
        }
    }

    /// Lockstep (`true`): the first answer to a sample decides, valid or not,
    /// so that no timing can change the result. Realtime (`false`): the
    /// newest valid answer wins.
    pub fn set_first_answer_wins(&mut self, first_answer_wins: bool) {
        self.first_answer_wins = first_answer_wins;
    }

    /// Validates a command's current: a `SAFE_STATE` command is 0 A whatever
    /// `current_a` says; otherwise it must be finite and within the limit.
    pub fn check(&self, command: &ActuatorCommand) -> Result<(), Refusal> {
        if command.flags.intersects(CommandFlags::SAFE_STATE) {
            Ok(())
        } else if !command.current_a.is_finite() {
            Err(Refusal::NonFinite)
        } else if command.current_a.abs() > self.cfg.current_limit_a {
            Err(Refusal::OverLimit)
        } else {
            Ok(())
        }
    }

    /// Takes one received command (docs/io-driver.md, tick step 1).
    pub fn offer(&mut self, command: &ActuatorCommand) -> Offered {
        let last = self.published;
        if last > 0
            && command.answers_seq == last + 1
            && command.flags.intersects(CommandFlags::SAFE_STATE)
        {
            self.early_safe = Some(*command);
            Offered::EarlySafe
        } else if last == 0 || command.answers_seq > last {
            Offered::Refused(Refusal::Unpublished)
        } else if command.answers_seq < last {
            Offered::Late
        } else if self.first_answer_wins && self.answer != Answer::Waiting {
            Offered::Duplicate
        } else if let Err(why) = self.check(command) {
            if self.answer == Answer::Waiting {
                self.answer = Answer::Refused;
            }
            Offered::Refused(why)
        } else if matches!(self.answer, Answer::Held(_)) {
            self.answer = Answer::Held(*command);
            Offered::Replaced
        } else {
            self.answer = Answer::Held(*command);
            Offered::Accepted
        }
    }

    /// The state of the answer to the last published sample.
    pub fn answer(&self) -> Answer {
        self.answer
    }

    /// Decides what tick `seq` (= last published + 1) applies (step 2): the
    /// answer to `seq − 1` if one is held, else the last command is held,
    /// and after `command_timeout_periods` such ticks 0 A is forced until a
    /// valid answer comes.
    pub fn decide(&mut self, seq: u64) -> Decision {
        let answer = core::mem::replace(&mut self.answer, Answer::Waiting);
        let mut flags = SensorFlags::empty();
        let (mut answered, mut entered_safe, mut left_safe_after) = (false, false, None);
        if seq > 1 {
            if let Answer::Held(command) = answer {
                self.missing_streak = 0;
                left_safe_after = self.timed_out_since.take().map(|since| seq - since);
                let safe_requested = command.flags.intersects(CommandFlags::SAFE_STATE);
                self.applied = Applied {
                    current_a: if safe_requested {
                        0.0
                    } else {
                        command.current_a
                    },
                    command_seq: command.answers_seq,
                    servo: command.flags.intersects(CommandFlags::SERVO_ON),
                    safe_requested,
                };
                answered = true;
            } else {
                self.missing_streak = self.missing_streak.saturating_add(1);
                flags |= SensorFlags::COMMAND_LATE;
                if self.timed_out_since.is_none()
                    && self.missing_streak >= self.cfg.command_timeout_periods
                {
                    self.timed_out_since = Some(seq);
                    entered_safe = true;
                }
            }
        }
        let timed_out = self.timed_out_since.is_some();
        let (current_a, command_seq) = if timed_out {
            (0.0, 0)
        } else {
            (self.applied.current_a, self.applied.command_seq)
        };
        if self.applied.servo {
            flags |= SensorFlags::SERVO_ON;
        }
        if timed_out || self.applied.safe_requested {
            flags |= SensorFlags::SAFE_STATE;
        }
        Decision {
            current_a,
            command_seq,
            servo: self.applied.servo,
            flags,
            answered,
            entered_safe,
            left_safe_after,
        }
    }

    /// Sample `seq` is out: a safe request made for it (only ever for the
    /// next sample) is its answer until a regular one arrives, which
    /// replaces it (the newest valid wins).
    pub fn published(&mut self, seq: u64) {
        self.published = seq;
        if let Some(early) = self.early_safe.take() {
            debug_assert_eq!(early.answers_seq, seq);
            self.answer = Answer::Held(early);
        }
    }

    /// Whether the command timeout currently forces 0 A.
    pub fn in_safe_state(&self) -> bool {
        self.timed_out_since.is_some()
    }

    /// The shutdown: whatever was applied, the actuator is at 0 A.
    pub fn drive_zero(&mut self) {
        self.applied.current_a = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMIT_A: f64 = 1.0;

    fn arbiter() -> CommandArbiter {
        CommandArbiter::new(ArbiterConfig {
            command_timeout_periods: 4,
            current_limit_a: LIMIT_A,
            initial_servo: true,
        })
    }

    fn answer(seq: u64, current_a: f64) -> ActuatorCommand {
        ActuatorCommand {
            answers_seq: seq,
            current_a,
            flags: CommandFlags::SERVO_ON,
            ..ActuatorCommand::default()
        }
    }

    /// One tick without the sample port: decide, then "publish".
    fn tick(a: &mut CommandArbiter, seq: u64) -> Decision {
        let d = a.decide(seq);
        a.published(seq);
        d
    }

    #[test]
    fn the_answer_to_the_previous_sample_is_applied_at_the_next_tick() {
        let mut a = arbiter();
        let first = tick(&mut a, 1);
        assert_eq!((first.current_a, first.command_seq), (0.0, 0));
        assert!(!first.answered);
        assert_eq!(first.flags, SensorFlags::SERVO_ON);
        assert_eq!(a.offer(&answer(1, 0.25)), Offered::Accepted);
        let second = tick(&mut a, 2);
        assert_eq!((second.current_a, second.command_seq), (0.25, 1));
        assert!(second.answered);
        assert!(!second.flags.intersects(SensorFlags::COMMAND_LATE));
    }

    #[test]
    fn bad_commands_are_refused_and_count_as_missing() {
        let mut a = arbiter();
        tick(&mut a, 1);
        assert_eq!(a.offer(&answer(1, 0.5)), Offered::Accepted);
        tick(&mut a, 2);
        for (command, why) in [
            (answer(2, f64::NAN), Refusal::NonFinite),
            (answer(2, f64::INFINITY), Refusal::NonFinite),
            (answer(2, LIMIT_A * 1.001), Refusal::OverLimit),
            (answer(2, -LIMIT_A * 1.001), Refusal::OverLimit),
            (answer(9, 0.1), Refusal::Unpublished),
        ] {
            assert_eq!(a.offer(&command), Offered::Refused(why), "{command:?}");
        }
        assert_eq!(a.answer(), Answer::Refused);
        // held, flagged late: the refused current never reaches the actuator
        let d = tick(&mut a, 3);
        assert_eq!((d.current_a, d.command_seq), (0.5, 1));
        assert!(d.flags.intersects(SensorFlags::COMMAND_LATE));
        // a SAFE_STATE command is 0 A whatever its current says
        let mut safe = answer(3, f64::NAN);
        safe.flags |= CommandFlags::SAFE_STATE;
        assert_eq!(a.offer(&safe), Offered::Accepted);
        let d = tick(&mut a, 4);
        assert_eq!(d.current_a, 0.0);
        assert!(d.flags.intersects(SensorFlags::SAFE_STATE));
    }

    #[test]
    fn stale_answers_are_late_and_the_newest_valid_answer_wins_in_realtime() {
        let mut a = arbiter();
        tick(&mut a, 1);
        tick(&mut a, 2);
        assert_eq!(a.offer(&answer(1, 0.3)), Offered::Late);
        assert_eq!(a.offer(&answer(2, 0.1)), Offered::Accepted);
        assert_eq!(a.offer(&answer(2, 0.2)), Offered::Replaced);
        assert_eq!(tick(&mut a, 3).current_a, 0.2);
    }

    #[test]
    fn in_lockstep_the_first_answer_decides_even_a_refused_one() {
        let mut a = arbiter();
        a.set_first_answer_wins(true);
        tick(&mut a, 1);
        assert_eq!(a.offer(&answer(1, 0.1)), Offered::Accepted);
        assert_eq!(a.offer(&answer(1, 0.2)), Offered::Duplicate);
        assert_eq!(tick(&mut a, 2).current_a, 0.1);
        assert_eq!(
            a.offer(&answer(2, f64::NAN)),
            Offered::Refused(Refusal::NonFinite)
        );
        assert_eq!(a.offer(&answer(2, 0.3)), Offered::Duplicate);
        let d = tick(&mut a, 3);
        assert_eq!(d.current_a, 0.1, "held");
        assert!(!d.answered);
    }

    #[test]
    fn after_the_timeout_zero_is_forced_until_commands_come_back() {
        let mut a = arbiter();
        tick(&mut a, 1);
        assert_eq!(a.offer(&answer(1, 0.4)), Offered::Accepted);
        tick(&mut a, 2);
        // three ticks without an answer: held, late
        for seq in 3..=5 {
            let d = tick(&mut a, seq);
            assert_eq!(d.current_a, 0.4, "tick {seq}");
            assert!(!d.entered_safe && !a.in_safe_state());
            assert!(!d.flags.intersects(SensorFlags::SAFE_STATE));
        }
        // the fourth: 0 A, SAFE_STATE, no command applied
        let d = tick(&mut a, 6);
        assert!(d.entered_safe && a.in_safe_state());
        assert_eq!((d.current_a, d.command_seq), (0.0, 0));
        assert!(d.flags.intersects(SensorFlags::SAFE_STATE));
        let d = tick(&mut a, 7);
        assert!(!d.entered_safe, "entered once");
        assert_eq!(d.current_a, 0.0);
        // an answer to the last sample brings it back
        assert_eq!(a.offer(&answer(7, -0.2)), Offered::Accepted);
        let d = tick(&mut a, 8);
        assert_eq!(d.left_safe_after, Some(2));
        assert_eq!((d.current_a, d.command_seq), (-0.2, 7));
        assert!(!d.flags.intersects(SensorFlags::SAFE_STATE));
        assert!(!a.in_safe_state());
    }

    #[test]
    fn the_controllers_sensor_timeout_is_the_answer_to_the_next_sample() {
        let mut a = arbiter();
        tick(&mut a, 1);
        assert_eq!(a.offer(&answer(1, 0.4)), Offered::Accepted);
        tick(&mut a, 2);
        let mut safe = answer(3, 0.0);
        safe.flags |= CommandFlags::SAFE_STATE;
        assert_eq!(a.offer(&safe), Offered::EarlySafe);
        // sample 3 goes out still with the held answer to 2 missing ...
        let d = tick(&mut a, 3);
        assert_eq!(d.current_a, 0.4);
        // ... and the early request is the answer to 3 from then on
        assert!(matches!(a.answer(), Answer::Held(c) if c.answers_seq == 3));
        let d = tick(&mut a, 4);
        assert_eq!(d.current_a, 0.0);
        assert!(d.flags.intersects(SensorFlags::SAFE_STATE));
        // unless the regular answer to 3 arrives and replaces it
        let mut b = arbiter();
        tick(&mut b, 1);
        tick(&mut b, 2);
        assert_eq!(b.offer(&safe), Offered::EarlySafe);
        tick(&mut b, 3);
        assert_eq!(b.offer(&answer(3, 0.7)), Offered::Replaced);
        assert_eq!(tick(&mut b, 4).current_a, 0.7);
    }
}
