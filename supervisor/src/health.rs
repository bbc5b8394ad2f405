//! Health: state changes of the processes between two [`SystemStatus`] snapshots, and what
//! the supervisor does about a death.

use bus::Role;

use crate::status::{ProcessState, ProcessStatus, SystemStatus};

/// A process changed state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HealthEvent {
    /// Which process.
    pub role: Role,
    /// State before (`None`: first observation).
    pub from: Option<ProcessState>,
    /// State now.
    pub to: ProcessState,
    /// Its pid (of the live or the dead process).
    pub pid: Option<i32>,
    /// The pid changed while it stayed up (restarted between two polls).
    pub restarted: bool,
}

fn up(s: ProcessState) -> bool {
    matches!(
        s,
        ProcessState::Running | ProcessState::Starting | ProcessState::Stalled
    )
}

impl HealthEvent {
    /// A process that was up is now dead or gone.
    pub fn is_death(&self) -> bool {
        self.from.is_some_and(up) && matches!(self.to, ProcessState::Dead | ProcessState::Absent)
    }

    /// What the supervisor does (or what happens by itself) about this event.
    pub fn action(&self) -> SafeAction {
        if !self.is_death() {
            return SafeAction::None;
        }
        match self.role {
            Role::Io => SafeAction::CommandOff,
            Role::RtLoop => SafeAction::IoForcesZero,
            _ => SafeAction::None,
        }
    }

    /// For the operator.
    pub fn describe(&self) -> String {
        let pid = self.pid.map_or(String::new(), |p| format!(" (pid {p})"));
        let what = match (self.from, self.to) {
            _ if self.restarted => "restarted".to_owned(),
            _ if self.is_death() => format!("{}: DIED", self.to.name()),
            (None, to) => format!("is {}", to.name()),
            (Some(from), to) => format!("{} → {}", from.name(), to.name()),
        };
        format!("{}{pid} {what}", self.role)
    }
}

/// The safe-state response to an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafeAction {
    /// Nothing to do.
    None,
    /// The I/O process died: command `off` to the rt-loop (it also trips to off by itself on
    /// its sensor timeout).
    CommandOff,
    /// The rt-loop died: no command can reach the loop; the I/O process forces 0 A by itself
    /// after `io.command_timeout_periods` periods without a command (SAFE_STATE).
    IoForcesZero,
}

/// Remembers the last state of each process and reports changes.
#[derive(Debug, Clone, Default)]
pub struct HealthMonitor {
    last: [Option<(ProcessState, Option<i32>)>; 3],
}

impl HealthMonitor {
    /// The changes since the previous call (all processes on the first call, except absent
    /// ones).
    pub fn update(&mut self, st: &SystemStatus) -> Vec<HealthEvent> {
        let mut events = Vec::new();
        let procs: [&ProcessStatus; 3] = [&st.rt_loop, &st.io_process, &st.analyzer];
        for (slot, p) in self.last.iter_mut().zip(procs) {
            let now = (p.state, p.pid());
            let restarted = slot.is_some_and(|(s, pid)| {
                up(s) && up(p.state) && pid.is_some() && p.pid().is_some() && pid != p.pid()
            });
            let changed = match *slot {
                None => p.state != ProcessState::Absent,
                Some((s, _)) => s != p.state,
            };
            if changed || restarted {
                events.push(HealthEvent {
                    role: p.role,
                    from: slot.map(|(s, _)| s),
                    to: p.state,
                    pid: p.pid().or(slot.and_then(|(_, pid)| pid)),
                    restarted,
                });
            }
            *slot = Some(now);
        }
        events
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::Liveness;

    fn status(rt: Option<Liveness>, io: Option<Liveness>) -> SystemStatus {
        // a fresh heartbeat (10 ms old) of the live process
        let p = |role, l: Option<Liveness>| {
            let hb = match l {
                Some(Liveness::Alive { pid: Some(pid) }) => Some((1_000_000_000, pid as u32)),
                _ => None,
            };
            ProcessStatus::new(role, l, false, hb, 1_010_000_000)
        };
        SystemStatus {
            instance: "x".into(),
            taken_ns: 1_010_000_000,
            rt: None,
            io: None,
            rt_loop: p(Role::RtLoop, rt),
            io_process: p(Role::Io, io),
            analyzer: p(Role::Analyzer, Some(Liveness::Absent)),
            mode_epoch: None,
            liveness_error: None,
        }
    }

    const A: Option<Liveness> = Some(Liveness::Alive { pid: Some(7) });
    const D: Option<Liveness> = Some(Liveness::Dead { pid: Some(7) });

    #[test]
    fn deaths_and_their_safe_actions() {
        let mut m = HealthMonitor::default();
        let first = m.update(&status(A, A));
        assert_eq!(first.len(), 2, "{first:?}");
        assert!(
            first
                .iter()
                .all(|e| !e.is_death() && e.action() == SafeAction::None)
        );
        assert!(m.update(&status(A, A)).is_empty());

        let e = m.update(&status(A, D));
        assert_eq!(e.len(), 1);
        assert_eq!(e[0].role, Role::Io);
        assert!(e[0].is_death());
        assert_eq!(e[0].action(), SafeAction::CommandOff);
        assert_eq!(e[0].pid, Some(7));
        assert!(e[0].describe().contains("DIED"), "{}", e[0].describe());

        let e = m.update(&status(D, D));
        assert_eq!(e[0].role, Role::RtLoop);
        assert_eq!(e[0].action(), SafeAction::IoForcesZero);
        // dead → absent (cleaned up) is no second death
        let e = m.update(&status(Some(Liveness::Absent), D));
        assert!(!e[0].is_death());
    }

    #[test]
    fn a_restart_between_two_polls_is_reported() {
        let mut m = HealthMonitor::default();
        m.update(&status(A, A));
        let e = m.update(&status(Some(Liveness::Alive { pid: Some(8) }), A));
        assert_eq!(e.len(), 1);
        assert!(e[0].restarted);
        assert!(e[0].describe().contains("restarted"));
    }
}
