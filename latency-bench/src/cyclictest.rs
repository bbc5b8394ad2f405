//! rt-tests' cyclictest at a 50 µs interval: the timer wake-up floor.
//!
//! Run as `cyclictest -q -m --default-system -t 1 -a CORE -i 50 -D SECONDS -h 20000`
//! with `--policy=other -p 0` or `--policy=fifo -p PRIO`: one thread,
//! `clock_nanosleep(TIMER_ABSTIME)`, memory locked, histogram output. The
//! histogram has 1 µs buckets (cyclictest's resolution); samples above its
//! range (20 ms) are in "Histogram Overflows" and are recorded here at the
//! reported maximum, an upper bound, so the tail is never understated.
//! `--default-system` keeps cyclictest from holding `cpu_dma_latency` at 0 by
//! itself: it runs under the same tuning as the other stages (`--tune`
//! applies it to all of them through `rt-tune hold`).

use crate::procstat::percent;
use crate::summary::{CpuUse, StageSummary, dists, write_hlog};
use realtime::monotonic_ns;
use realtime::setup::Policy;
use realtime::timing::TimingSet;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::SystemTime;

/// The histogram range passed to `-h` (µs).
pub const HISTOGRAM_US: u64 = 20_000;

/// cyclictest's histogram output, parsed.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CyclictestHistogram {
    /// `(latency µs, count)` of every non-empty bucket.
    pub buckets: Vec<(u64, u64)>,
    /// `# Max Latencies:` (µs).
    pub max_us: u64,
    /// `# Histogram Overflows:`.
    pub overflows: u64,
    /// `# Total:` (samples).
    pub total: u64,
}

/// Parses the `-h` output of one thread. Errors name the line that is wrong.
pub fn parse_histogram(text: &str) -> Result<CyclictestHistogram, String> {
    let mut h = CyclictestHistogram::default();
    let mut saw_max = false;
    let first_number = |rest: &str, line: &str| -> Result<u64, String> {
        rest.split_whitespace()
            .next()
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| format!("cyclictest output: cannot read {line:?}"))
    };
    for line in text.lines() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            h.max_us = first_number(rest, line)?;
            saw_max = true;
        } else if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            h.overflows = first_number(rest, line)?;
        } else if let Some(rest) = line.strip_prefix("# Total:") {
            h.total = first_number(rest, line)?;
        } else if line.starts_with('#') {
            continue;
        } else {
            let mut it = line.split_whitespace();
            let (Some(a), Some(b)) = (it.next(), it.next()) else {
                return Err(format!("cyclictest output: unexpected line {line:?}"));
            };
            let (Ok(us), Ok(n)) = (a.parse::<u64>(), b.parse::<u64>()) else {
                return Err(format!("cyclictest output: unexpected line {line:?}"));
            };
            if n > 0 {
                h.buckets.push((us, n));
            }
        }
    }
    if !saw_max {
        return Err("cyclictest output: no '# Max Latencies' line (was -h given?)".into());
    }
    Ok(h)
}

impl CyclictestHistogram {
    /// Records the buckets (µs → ns) and the overflows at the maximum.
    pub fn record_into(&self, set: &mut TimingSet, name: &str) {
        let Some(id) = set.id(name) else { return };
        let Some(h) = set.get_mut(id) else { return };
        for &(us, n) in &self.buckets {
            for _ in 0..n {
                h.record(us * 1000);
            }
        }
        for _ in 0..self.overflows {
            h.record(self.max_us * 1000);
        }
    }
}

/// Runs cyclictest for `seconds` on `core` with `policy` and writes
/// `DIR/cyclictest.{hlog,json,txt}` (histogram `latency`, ns).
pub fn run(core: usize, policy: Policy, seconds: f64, dir: &Path) -> Result<StageSummary, String> {
    let (pol, prio) = match policy {
        Policy::Other => ("other".to_string(), 0),
        Policy::Fifo(p) => ("fifo".to_string(), p),
    };
    let secs = seconds.ceil().max(1.0) as u64;
    let wall = SystemTime::now();
    let t0 = monotonic_ns();
    let child = Command::new("cyclictest")
        .args(["-q", "-m", "--default-system", "-t", "1", "-i", "50"])
        .arg(format!("-a{core}"))
        .arg(format!("--policy={pol}"))
        .arg(format!("-p{prio}"))
        .arg(format!("-D{secs}"))
        .arg(format!("-h{HISTOGRAM_US}"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            format!("cannot run cyclictest ({e}); install rt-tests (apt-get install rt-tests)")
        })?;
    let pid = child.id();
    let out = child
        .wait_with_output()
        .map_err(|e| format!("cyclictest: {e}"))?;
    let t1 = monotonic_ns();
    if !out.status.success() {
        return Err(format!(
            "cyclictest failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    std::fs::write(dir.join("cyclictest.txt"), &text)
        .map_err(|e| format!("{}: {e}", dir.join("cyclictest.txt").display()))?;
    let hist = parse_histogram(&text)?;
    let mut set = TimingSet::from_names(&["latency"]).map_err(|e| e.to_string())?;
    hist.record_into(&mut set, "latency");
    let setup = format!(
        "cyclictest -i 50 -t 1 -a {core} --policy={pol} -p {prio} -m --default-system, {secs} s, 1 µs buckets"
    );
    let hlog = dir.join("cyclictest.hlog");
    write_hlog(&hlog, &set, t0, t1, wall, &setup)?;
    let mut counters = BTreeMap::new();
    counters.insert("histogram_overflows".into(), hist.overflows);
    counters.insert("total".into(), hist.total);
    // cyclictest has exited: its CPU time is in our children's rusage.
    let cpu = children_cpu_s()
        .map(|s| CpuUse {
            process: "cyclictest".into(),
            pid,
            percent_of_core: percent(
                0,
                (s * crate::procstat::ticks_per_second()) as u64,
                secs as f64,
            ),
        })
        .into_iter()
        .collect();
    let summary = StageSummary {
        stage: "cyclictest".into(),
        setup,
        seconds: (t1 - t0) as f64 / 1e9,
        histograms: dists(&set),
        counters,
        cpu,
        hlogs: vec![hlog],
        warnings: Vec::new(),
    };
    summary.write(dir)?;
    Ok(summary)
}

/// User + system seconds of the reaped children of this process.
fn children_cpu_s() -> Option<f64> {
    // SAFETY: an all-zero rusage is valid; getrusage fills it.
    let ru = unsafe {
        let mut ru: libc::rusage = core::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) != 0 {
            return None;
        }
        ru
    };
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    Some(tv(ru.ru_utime) + tv(ru.ru_stime))
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "# /dev/cpu_dma_latency set to 0us\n\
        000000 000000\n000001 000150\n000002 000040\n000003 000000\n000057 000009\n\
        # Total: 000000200\n# Min Latencies: 00001\n# Avg Latencies: 00002\n\
        # Max Latencies: 25000\n# Histogram Overflows: 00001\n\
        # Histogram Overflow at cycle number:\n# Thread 0: 00123\n";

    #[test]
    fn parses_buckets_max_and_overflows() {
        let h = parse_histogram(SAMPLE).unwrap();
        assert_eq!(h.buckets, vec![(1, 150), (2, 40), (57, 9)]);
        assert_eq!((h.max_us, h.overflows, h.total), (25_000, 1, 200));
        let mut set = TimingSet::from_names(&["latency"]).unwrap();
        h.record_into(&mut set, "latency");
        let p = set.by_name("latency").unwrap().percentiles("latency");
        assert_eq!(p.count, 200);
        assert_eq!(p.p50_ns, 1000);
        // The overflow is recorded at the maximum (an upper bound).
        assert!(p.max_ns >= 25_000_000 && p.max_ns < 25_100_000, "{p:?}");
    }

    #[test]
    fn refuses_output_without_histogram() {
        let e = parse_histogram("T: 0 ( 1) P: 0 I:50 C: 10 Min: 1 Act: 2 Avg: 2 Max: 9\n");
        assert!(e.is_err());
        let e = parse_histogram("# Max Latencies: 00009\nabc def\n").unwrap_err();
        assert!(e.contains("abc def"), "{e}");
    }
}
