//! The process shell every nanotrack binary shares: one exit-status table
//! ([`Exit`]), the failure that carries its status ([`Fail`]), the
//! [`run`] wrapper that turns a failure into one line on stderr and the
//! process's exit status, settings loading ([`load_settings`]) and the
//! options several binaries repeat ([`ConfigArg`], [`InstanceArg`]).
//!
//! A binary's `main` is a thin shell on it:
//!
//! ```no_run
//! use app::{Exit, Fail};
//!
//! fn main() -> std::process::ExitCode {
//!     app::run("tool", || {
//!         let settings = app::load_settings("config/paper.toml".as_ref())?;
//!         if settings.sampling.fs_hz > 1e6 {
//!             return Err(Fail::bad_input("sampling.fs_hz: above 1 MHz"));
//!         }
//!         Ok(Exit::Ok)
//!     })
//! }
//! ```
//!
//! Features: `settings` ([`load_settings`], [`ConfigArg`]: control's
//! `Settings`) and `bus` ([`InstanceArg`], the status of a `BusError`);
//! both are on by default. `realtime`'s `rt-tune` uses neither, so that the
//! real-time plumbing does not link the bus or the control library.

#![forbid(unsafe_code)]
#![warn(missing_docs)]

use std::process::ExitCode;

#[cfg(feature = "bus")]
mod instance;
#[cfg(feature = "settings")]
mod settings;

#[cfg(feature = "bus")]
pub use instance::{InstanceArg, bus_exit, parse_instance, taken_by_peer};
#[cfg(feature = "settings")]
pub use settings::{ConfigArg, load_settings};

/// The exit status of every nanotrack binary: one meaning per value.
///
/// | status | meaning | given by |
/// |---|---|---|
/// | 0 | done: the job succeeded, or a clean stop (SIGINT, SIGTERM, SIGHUP, SIGQUIT, `--duration`) of a process that runs until stopped | every binary |
/// | 1 | failed: the job ran and the answer is no (a refused request or design, a figure out of tolerance, a failed conformance check or benchmark stage, an I/O process of another rate), or the process itself failed (a panic, a lockstep controller timeout, an output file not written, a signal handler not installed, the launcher gone) | every binary |
/// | 2 | bad input: command line, config (the message names the field), input file, instance name, contract version mismatch, output path, another process of the same role on the instance | every binary; run.sh also for `--out` held by another run and an I/O process that died at start |
/// | 3 | the machine: too little clean time to judge a tracking row, or the tuning / core held by another tuned run | `supervisor experiment`, `rt-tune hold`, run.sh |
/// | 4 | the bus failed: an iceoryx2 node, service or port could not be created or listed | rt-loop, I/O processes, supervisor, analyzer |
/// | 5 | not running: the process set (or rt-loop, or the live analyzer) is not running or does not answer | supervisor, analyzer `query`, run.sh |
/// | 6 | interrupted: a job with a result was stopped by a signal (the loop left safe) | `supervisor experiment`, run.sh |
/// | 127 | `rt-tune hold`: CMD could not be started | rt-tune |
/// | other | `rt-tune hold`: CMD's own status (128 + N when a signal N killed it) | rt-tune |
///
/// Before the unification a bus failure exited 2 in rt-loop, the I/O
/// processes and the analyzer and 4 in the supervisor (now 4 everywhere),
/// and "rt-loop not running" exited 3 in the supervisor's commands while
/// `supervisor experiment` and run.sh gave 3 to the machine and 5 to the set
/// not running (now 5 everywhere); README.md has the table per binary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Exit {
    /// 0: done.
    Ok,
    /// 1: failed or refused.
    Failed,
    /// 2: bad input.
    BadInput,
    /// 3: the machine (too little clean time, or a resource held by another run).
    Machine,
    /// 4: the bus failed.
    Bus,
    /// 5: the set (or the peer asked) is not running, or does not answer.
    NotRunning,
    /// 6: stopped by a signal before the job's result.
    Interrupted,
    /// 127: `rt-tune hold` could not start CMD.
    NotStarted,
    /// `rt-tune hold`: CMD's status, passed on (128 + N for a signal N).
    Passed(u8),
}

impl Exit {
    /// The numeric status.
    pub fn code(self) -> u8 {
        match self {
            Exit::Ok => 0,
            Exit::Failed => 1,
            Exit::BadInput => 2,
            Exit::Machine => 3,
            Exit::Bus => 4,
            Exit::NotRunning => 5,
            Exit::Interrupted => 6,
            Exit::NotStarted => 127,
            Exit::Passed(code) => code,
        }
    }

    /// What the status means, in a few words (the suffix of [`run`]'s message).
    pub fn meaning(self) -> &'static str {
        match self {
            Exit::Ok => "done",
            Exit::Failed => "failed",
            Exit::BadInput => "bad input",
            Exit::Machine => "the machine",
            Exit::Bus => "bus failure",
            Exit::NotRunning => "not running",
            Exit::Interrupted => "interrupted",
            Exit::NotStarted => "command not started",
            Exit::Passed(_) => "the command's status",
        }
    }
}

impl From<Exit> for ExitCode {
    fn from(exit: Exit) -> Self {
        ExitCode::from(exit.code())
    }
}

/// A failure that ends the process: what is wrong, and the [`Exit`] status.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct Fail {
    /// The exit status.
    pub exit: Exit,
    /// What is wrong (one line, without the program name).
    pub message: String,
}

impl Fail {
    /// A failure with this status.
    pub fn new(exit: Exit, message: impl Into<String>) -> Self {
        Fail {
            exit,
            message: message.into(),
        }
    }

    /// Status 1: failed or refused.
    pub fn failed(message: impl Into<String>) -> Self {
        Fail::new(Exit::Failed, message)
    }

    /// Status 2: bad input.
    pub fn bad_input(message: impl Into<String>) -> Self {
        Fail::new(Exit::BadInput, message)
    }

    /// Status 3: the machine.
    pub fn machine(message: impl Into<String>) -> Self {
        Fail::new(Exit::Machine, message)
    }

    /// Status 4: the bus failed.
    pub fn bus(message: impl Into<String>) -> Self {
        Fail::new(Exit::Bus, message)
    }

    /// Status 5: not running.
    pub fn not_running(message: impl Into<String>) -> Self {
        Fail::new(Exit::NotRunning, message)
    }

    /// The same failure with `context: ` before the message.
    pub fn context(self, context: impl std::fmt::Display) -> Self {
        Fail {
            exit: self.exit,
            message: format!("{context}: {}", self.message),
        }
    }

    /// The line [`run`] prints: `program: message (exit N: meaning)`.
    pub fn line(&self, program: &str) -> String {
        format!(
            "{program}: {} (exit {}: {})",
            self.message,
            self.exit.code(),
            self.exit.meaning()
        )
    }
}

/// Runs a binary's body: `Ok(status)` is the exit status (the body has said
/// what needs saying); `Err(fail)` is printed as one line on stderr,
/// `program: what is wrong (exit N: meaning)`, and exits with its status.
pub fn run(program: &str, body: impl FnOnce() -> Result<Exit, Fail>) -> ExitCode {
    match body() {
        Ok(exit) => exit.into(),
        Err(fail) => {
            eprintln!("{}", fail.line(program));
            fail.exit.into()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_status_has_one_value() {
        let all = [
            Exit::Ok,
            Exit::Failed,
            Exit::BadInput,
            Exit::Machine,
            Exit::Bus,
            Exit::NotRunning,
            Exit::Interrupted,
            Exit::NotStarted,
        ];
        let codes: Vec<u8> = all.iter().map(|e| e.code()).collect();
        assert_eq!(codes, [0, 1, 2, 3, 4, 5, 6, 127]);
        assert_eq!(Exit::Passed(143).code(), 143);
    }

    #[test]
    fn a_failure_is_one_line_naming_the_status() {
        let f = Fail::bad_input("--priority must be 1..=99 (got 0)");
        assert_eq!(
            f.line("rt-loop"),
            "rt-loop: --priority must be 1..=99 (got 0) (exit 2: bad input)"
        );
        assert_eq!(f.to_string(), "--priority must be 1..=99 (got 0)");
        let f = Fail::bus("cannot create port").context("rt-loop-rt");
        assert_eq!(f.exit, Exit::Bus);
        assert_eq!(f.message, "rt-loop-rt: cannot create port");
    }
}
