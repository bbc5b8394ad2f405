//! An outside witness of the time the host took from the RT core: read before and after a
//! measurement window, independently of what rt-loop itself saw.
//!
//! * `steal` of the RT core in `/proc/stat` (the 8th value of its `cpuN` line, in clock ticks
//!   of `sysconf(_SC_CLK_TCK)`, 10 ms on Linux): time the hypervisor ran something else while
//!   this vCPU had work. On bare metal it stays 0.
//! * The run delay of the RT thread in `/proc/<pid>/task/<tid>/schedstat` (its second value,
//!   ns): time the thread was runnable but waited for the CPU, i.e. what this kernel's own
//!   scheduler took from it (other tasks on the core, kernel threads).
//!
//! A stall that neither shows is inside the thread or the kernel (page faults, non-preemptible
//! sections); one that `steal` covers was the host's.

use std::path::Path;

/// Where the RT thread runs (from rt-loop's status).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtThread {
    /// rt-loop's pid.
    pub pid: u32,
    /// The RT thread's kernel thread id (0: unknown).
    pub tid: u32,
    /// The core it is pinned to (`None`: not pinned; then the core it last ran on).
    pub core: Option<usize>,
}

/// One reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Reading {
    /// The core read.
    pub core: Option<usize>,
    /// `steal` of that core (clock ticks).
    pub steal_ticks: Option<u64>,
    /// The RT thread's run delay (ns).
    pub run_delay_ns: Option<u64>,
}

/// What the host and the kernel took over a window.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Taken {
    /// Steal time of the RT core (ms), if it could be read.
    pub host_steal_ms: Option<f64>,
    /// Run delay of the RT thread (ms), if it could be read.
    pub run_delay_ms: Option<f64>,
}

fn clock_ticks_per_s() -> u64 {
    Some(rustix::param::clock_ticks_per_second())
        .filter(|t| *t > 0)
        .unwrap_or(100)
}

/// The `steal` value of `cpu<core>` in a `/proc/stat` text.
pub fn steal_of(stat: &str, core: usize) -> Option<u64> {
    let name = format!("cpu{core}");
    let line = stat
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name.as_str()))?;
    line.split_whitespace().nth(8)?.parse().ok()
}

/// The run delay (2nd value, ns) of a `schedstat` text.
pub fn run_delay_of(schedstat: &str) -> Option<u64> {
    schedstat.split_whitespace().nth(1)?.parse().ok()
}

/// The `processor` field (39th) of a `/proc/<pid>/task/<tid>/stat` text.
pub fn processor_of(stat: &str) -> Option<usize> {
    // The command name (2nd field) is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(36)?.parse().ok()
}

impl RtThread {
    /// Reads the witness now (each part `None` where /proc does not tell).
    pub fn read(&self) -> Reading {
        self.read_from(Path::new("/proc"))
    }

    /// [`RtThread::read`] from another procfs root (tests).
    pub fn read_from(&self, proc_root: &Path) -> Reading {
        let task = proc_root.join(format!("{}/task/{}", self.pid, self.tid));
        let core = self.core.or_else(|| {
            std::fs::read_to_string(task.join("stat"))
                .ok()
                .and_then(|s| processor_of(&s))
        });
        let steal_ticks = core.and_then(|c| {
            std::fs::read_to_string(proc_root.join("stat"))
                .ok()
                .and_then(|s| steal_of(&s, c))
        });
        let run_delay_ns = if self.tid == 0 {
            None
        } else {
            std::fs::read_to_string(task.join("schedstat"))
                .ok()
                .and_then(|s| run_delay_of(&s))
        };
        Reading {
            core,
            steal_ticks,
            run_delay_ns,
        }
    }
}

/// What was taken between two readings.
pub fn taken(before: &Reading, after: &Reading) -> Taken {
    let tick_ms = 1000.0 / clock_ticks_per_s() as f64;
    Taken {
        host_steal_ms: match (before.steal_ticks, after.steal_ticks) {
            (Some(a), Some(b)) if before.core == after.core => {
                Some(b.saturating_sub(a) as f64 * tick_ms)
            }
            _ => None,
        },
        run_delay_ms: match (before.run_delay_ns, after.run_delay_ns) {
            (Some(a), Some(b)) => Some(b.saturating_sub(a) as f64 * 1e-6),
            _ => None,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_proc_stat_schedstat_and_task_stat() {
        let stat = "cpu  72845 4 4063 21867 246 0 31 238 0 0\n\
                    cpu0 36168 4 1918 11339 99 0 12 117 0 0\n\
                    cpu1 36676 0 2144 10527 147 0 18 121 0 0\nintr 1 2 3\n";
        assert_eq!(steal_of(stat, 0), Some(117));
        assert_eq!(steal_of(stat, 1), Some(121));
        assert_eq!(steal_of(stat, 2), None);
        assert_eq!(run_delay_of("123456 789 10\n"), Some(789));
        let task = "4242 (rt loop (x)) R 1 4242 4242 0 -1 4194560 100 0 0 0 500 20 0 0 \
                    -81 0 3 0 1000 1000000 500 18446744073709551615 1 1 0 0 0 0 0 0 0 0 0 0 \
                    17 1 80 1 0 0 0";
        assert_eq!(processor_of(task), Some(1));
    }

    #[test]
    fn reads_a_fake_procfs_and_takes_the_difference() {
        let root = std::env::temp_dir().join(format!("nanotrack-witness-{}", std::process::id()));
        let task = root.join("42/task/43");
        std::fs::create_dir_all(&task).unwrap();
        let thread = RtThread {
            pid: 42,
            tid: 43,
            core: Some(1),
        };
        std::fs::write(root.join("stat"), "cpu1 1 2 3 4 5 6 7 100 0 0\n").unwrap();
        std::fs::write(task.join("schedstat"), "10 1000000 5\n").unwrap();
        let before = thread.read_from(&root);
        std::fs::write(root.join("stat"), "cpu1 1 2 3 4 5 6 7 103 0 0\n").unwrap();
        std::fs::write(task.join("schedstat"), "10 3500000 5\n").unwrap();
        let after = thread.read_from(&root);
        let t = taken(&before, &after);
        let tick_ms = 1000.0 / clock_ticks_per_s() as f64;
        assert_eq!(t.host_steal_ms, Some(3.0 * tick_ms));
        assert_eq!(t.run_delay_ms, Some(2.5));
        std::fs::remove_dir_all(&root).unwrap();
        // Nothing readable: no figures, no guesses.
        let gone = RtThread {
            pid: u32::MAX,
            tid: 1,
            core: None,
        };
        assert_eq!(taken(&gone.read(), &gone.read()), Taken::default());
    }
}
