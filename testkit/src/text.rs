//! Numbers read from logs and from `/proc`.

/// Resident set size of a process (`VmRSS` of `/proc/PID/status`), KiB.
pub fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// The number after the last `key` in `text` (e.g. `"deadline misses 12"`).
pub fn number_after(text: &str, key: &str) -> Option<u64> {
    let at = text.rfind(key)?;
    text[at + key.len()..]
        .trim_start()
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
}
