//! CPU time of a process from `/proc/PID/stat` (utime + stime, clock ticks).

/// `comm`, user + system clock ticks of `pid` (`None`: gone or unreadable).
pub fn cpu_ticks(pid: u32) -> Option<(String, u64)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_stat(&text)
}

/// Like [`cpu_ticks`] for one thread of this process (`/proc/self/task/TID/stat`).
pub fn thread_cpu_ticks(tid: u32) -> Option<(String, u64)> {
    let text = std::fs::read_to_string(format!("/proc/self/task/{tid}/stat")).ok()?;
    parse_stat(&text)
}

/// Parses a `/proc/PID/stat` line: `comm` (between the first '(' and the
/// last ')', it may contain spaces) and utime + stime (fields 14 and 15).
pub fn parse_stat(line: &str) -> Option<(String, u64)> {
    let open = line.find('(')?;
    let close = line.rfind(')')?;
    let comm = line.get(open + 1..close)?.to_string();
    // After ')' come field 3 (state) onwards; utime is field 14.
    let rest: Vec<&str> = line.get(close + 1..)?.split_whitespace().collect();
    let utime: u64 = rest.get(14 - 3)?.parse().ok()?;
    let stime: u64 = rest.get(15 - 3)?.parse().ok()?;
    Some((comm, utime + stime))
}

/// Clock ticks per second (`sysconf(_SC_CLK_TCK)`, 100 on Linux).
pub fn ticks_per_second() -> f64 {
    match rustix::param::clock_ticks_per_second() {
        0 => 100.0,
        t => t as f64,
    }
}

/// CPU use of `pid` between two readings: percent of one core.
pub fn percent(ticks_before: u64, ticks_after: u64, wall_s: f64) -> f64 {
    if wall_s <= 0.0 {
        return 0.0;
    }
    100.0 * ticks_after.saturating_sub(ticks_before) as f64 / ticks_per_second() / wall_s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_comm_with_spaces_and_times() {
        let line = "4242 (rt loop) R 1 2 3 4 5 6 7 8 9 10 250 30 0 0 20 0 3 0 100 0 0";
        assert_eq!(parse_stat(line), Some(("rt loop".to_string(), 280)));
        assert_eq!(parse_stat("garbage"), None);
    }

    #[test]
    fn own_process_is_readable() {
        let (comm, _) = cpu_ticks(std::process::id()).expect("/proc/self");
        assert!(!comm.is_empty());
    }
}
