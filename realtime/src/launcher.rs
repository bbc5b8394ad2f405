//! Dying with the launcher: a process started by `run.sh` must not outlive
//! it (a SCHED_FIFO rt-loop or a spinning I/O process left behind by a
//! SIGKILLed launcher keeps a core forever).
//!
//! The launcher puts its own pid in [`PARENT_PID_ENV`] for the processes it
//! starts; each nanotrack binary calls [`die_with_parent`] first thing,
//! which asks the kernel for SIGTERM when its parent dies
//! (`prctl(PR_SET_PDEATHSIG)`) and then checks that the parent is still the
//! launcher (the launcher may have died before the request was made: then
//! the process is reparented, and it must not start at all). SIGTERM is the
//! signal of a clean stop: the I/O process drives 0 A, rt-loop writes its
//! timing, and so on.
//!
//! A process started through an intermediate (e.g. `sh -c 'prep; driver'`,
//! where the shell stays) gets the signal when the intermediate dies, not
//! the launcher; [`ParentBinding::Indirect`] says so for a warning.
//! Only the process started with the variable acts on it; it does not
//! unset it (that would race with threads reading the environment), and
//! none of the binaries starts children of its own.

/// The launcher's pid, for the processes it starts.
pub const PARENT_PID_ENV: &str = "NANOTRACK_PARENT_PID";

/// What [`die_with_parent`] found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParentBinding {
    /// [`PARENT_PID_ENV`] is not set: nothing asked.
    NotAsked,
    /// SIGTERM when the launcher (the parent) dies.
    Bound {
        /// The launcher's pid.
        launcher: u32,
    },
    /// The parent is not the launcher, which still runs: SIGTERM when the
    /// parent (an intermediate) dies.
    Indirect {
        /// The launcher's pid.
        launcher: u32,
        /// The actual parent.
        parent: u32,
    },
    /// The launcher is gone already: the caller must exit without starting.
    LauncherGone {
        /// The launcher's pid.
        launcher: u32,
    },
    /// The variable is not a pid, or the request failed.
    Invalid(String),
}

impl ParentBinding {
    /// A line for stderr, for the cases that need one.
    pub fn message(&self) -> Option<String> {
        match self {
            Self::NotAsked | Self::Bound { .. } => None,
            Self::Indirect { launcher, parent } => Some(format!(
                "warning: started by pid {parent}, not directly by the launcher (pid \
                 {launcher}): this process ends when pid {parent} ends"
            )),
            Self::LauncherGone { launcher } => Some(format!(
                "the launcher (pid {launcher}) is gone already: not starting"
            )),
            Self::Invalid(why) => Some(format!("warning: {PARENT_PID_ENV}: {why}")),
        }
    }
}

/// Asks for SIGTERM at the parent's death when [`PARENT_PID_ENV`] is set
/// (see the module documentation). Call it before anything else in `main`.
pub fn die_with_parent() -> ParentBinding {
    let Ok(value) = std::env::var(PARENT_PID_ENV) else {
        return ParentBinding::NotAsked;
    };
    let Ok(launcher) = value.trim().parse::<u32>() else {
        return ParentBinding::Invalid(format!("{value:?} is not a pid"));
    };
    if let Err(e) =
        rustix::process::set_parent_process_death_signal(Some(rustix::process::Signal::TERM))
    {
        return ParentBinding::Invalid(format!(
            "prctl(PR_SET_PDEATHSIG): {}",
            std::io::Error::from(e)
        ));
    }
    // Checked after the request: a launcher that died before it is seen here.
    let parent = rustix::process::getppid().map_or(0, |p| p.as_raw_nonzero().get() as u32);
    if parent == launcher {
        return ParentBinding::Bound { launcher };
    }
    if crate::records::process_start(launcher).is_some_and(|(_, zombie)| !zombie) {
        ParentBinding::Indirect { launcher, parent }
    } else {
        ParentBinding::LauncherGone { launcher }
    }
}

/// [`die_with_parent`] for a binary's `main`: prints what needs saying
/// (prefixed with `program`) and returns `false` when the process must exit
/// at once (the launcher is gone).
pub fn die_with_parent_or_exit(program: &str) -> bool {
    let binding = die_with_parent();
    if let Some(m) = binding.message() {
        eprintln!("{program}: {m}");
    }
    !matches!(binding, ParentBinding::LauncherGone { .. })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Command;

    #[test]
    fn not_asked_without_the_variable() {
        // The test harness does not set it.
        if std::env::var(PARENT_PID_ENV).is_err() {
            assert_eq!(die_with_parent(), ParentBinding::NotAsked);
        }
    }

    #[test]
    fn a_dead_launcher_is_seen() {
        // A pid that cannot be alive: the launcher is gone, whoever the parent is.
        let out = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "launcher::tests::probe", "--nocapture"])
            .env(PARENT_PID_ENV, "999999999")
            .env("NANOTRACK_LAUNCHER_PROBE", "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("LauncherGone"), "{text}");
        // The real parent (this test process) as the launcher: bound.
        let out = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "launcher::tests::probe", "--nocapture"])
            .env(PARENT_PID_ENV, std::process::id().to_string())
            .env("NANOTRACK_LAUNCHER_PROBE", "1")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.contains("Bound"), "{text}");
    }

    /// Prints the binding when run by `a_dead_launcher_is_seen`.
    #[test]
    fn probe() {
        if std::env::var("NANOTRACK_LAUNCHER_PROBE").is_ok() {
            println!("binding: {:?}", die_with_parent());
        }
    }
}
