//! What a stage leaves behind: `NAME.json` and `NAME.hlog`.

use realtime::timing::{HlogWriter, Percentiles, TimingSet};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// Percentiles of one distribution in the form of the `--json` report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Dist {
    /// Median (ns).
    pub p50_ns: u64,
    /// 90th percentile (ns).
    pub p90_ns: u64,
    /// 99th percentile (ns).
    pub p99_ns: u64,
    /// 99.9th percentile (ns).
    pub p999_ns: u64,
    /// 99.99th percentile (ns).
    pub p9999_ns: u64,
    /// Maximum (ns).
    pub max_ns: u64,
    /// Number of values.
    pub samples: u64,
}

impl Dist {
    /// From a percentile summary of `realtime::timing`.
    pub fn from_percentiles(p: &Percentiles) -> Self {
        Self {
            p50_ns: p.p50_ns,
            p90_ns: p.p90_ns,
            p99_ns: p.p99_ns,
            p999_ns: p.p99_9_ns,
            p9999_ns: p.p99_99_ns,
            max_ns: p.max_ns,
            samples: p.count,
        }
    }

    /// From an HdrHistogram.
    pub fn from_histogram(h: &hdrhistogram::Histogram<u64>) -> Self {
        Self::from_percentiles(&Percentiles::from_histogram("", h, 0))
    }
}

/// CPU use of one process over a stage: (user + system time) / wall time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CpuUse {
    /// Process name (`comm`).
    pub process: String,
    /// Process id.
    pub pid: u32,
    /// Percent of one core.
    pub percent_of_core: f64,
}

/// The result file of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageSummary {
    /// Stage name (`bare_pacing`, `iceoryx2_raw`, `uds`, `cyclictest`, `process_set`).
    pub stage: String,
    /// How it ran (class, core, wait strategy, transport).
    pub setup: String,
    /// Wall-clock seconds measured.
    pub seconds: f64,
    /// Distributions by histogram name (ns).
    pub histograms: BTreeMap<String, Dist>,
    /// Counters by name (missed deadlines, unanswered samples, ...).
    pub counters: BTreeMap<String, u64>,
    /// CPU per process.
    pub cpu: Vec<CpuUse>,
    /// The HdrHistogram log(s) holding the histograms.
    pub hlogs: Vec<PathBuf>,
    /// Real-time set-up steps that were refused (pinning, class, mlockall),
    /// of this process and its children: a stage that ran unpinned or in the
    /// wrong class measured something else, and the report says so.
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// The lines of `text` that report a refused real-time set-up step.
pub fn refusals(who: &str, text: &str) -> Vec<String> {
    text.lines()
        .filter(|l| l.contains("REFUSED"))
        .map(|l| format!("{who}: {}", l.trim()))
        .collect()
}

impl StageSummary {
    /// Path of `DIR/STAGE.json`.
    pub fn path(dir: &Path, stage: &str) -> PathBuf {
        dir.join(format!("{stage}.json"))
    }

    /// Writes `DIR/STAGE.json`.
    pub fn write(&self, dir: &Path) -> Result<PathBuf, String> {
        let path = Self::path(dir, &self.stage);
        let text = serde_json::to_string_pretty(self).map_err(|e| e.to_string())?;
        std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(path)
    }

    /// Reads `DIR/STAGE.json`.
    pub fn read(dir: &Path, stage: &str) -> Result<Self, String> {
        let path = Self::path(dir, stage);
        let text =
            std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// Writes a whole-run [`TimingSet`] as one-interval HdrHistogram log `path`
/// (every histogram tagged with its name, values in ns).
pub fn write_hlog(
    path: &Path,
    set: &TimingSet,
    start_ns: u64,
    end_ns: u64,
    start_wall: SystemTime,
    comment: &str,
) -> Result<(), String> {
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut w = HlogWriter::new(
        std::io::BufWriter::new(file),
        start_ns,
        start_wall,
        Some(comment),
    )
    .map_err(|e| format!("{}: {e}", path.display()))?;
    w.write_set(set, start_ns, end_ns)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    w.into_inner()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}

/// The distributions of every histogram of `set`.
pub fn dists(set: &TimingSet) -> BTreeMap<String, Dist> {
    set.iter()
        .map(|(name, h)| {
            (
                name.to_string(),
                Dist::from_percentiles(&h.percentiles(name)),
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn refusals_are_the_refused_lines() {
        let log = "rt-loop: instance x started\nrt-loop: warning: rt setup: affinity       REFUSED: core 1 is not in this process' allowed CPU set [0]\n";
        let r = super::refusals("rt-loop", log);
        assert_eq!(r.len(), 1);
        assert!(
            r[0].starts_with("rt-loop: ") && r[0].contains("core 1"),
            "{r:?}"
        );
        assert!(super::refusals("x", "all fine\n").is_empty());
    }
}
