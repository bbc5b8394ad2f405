//! The side-by-side report: tables, ratios against the targets, `--json`,
//! and the HDR percentile plot.

use crate::summary::{Dist, StageSummary};
use plot::{Figure, Panel, Scale, Series, write_figure};
use realtime::timing::read_hlog_by_tag;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The six distributions of the `--json` report: `(key, stage, histogram, hlog file, tag)`.
pub const ENTRIES: [(&str, &str, &str, &str, &str); 6] = [
    (
        "rt_loop_period",
        "process_set",
        "reaction",
        "process_set/plant-sim-round_trip.hlog",
        "reaction",
    ),
    (
        "rt_loop_round_trip",
        "process_set",
        "round_trip",
        "process_set/plant-sim-round_trip.hlog",
        "round_trip",
    ),
    (
        "bare_pacing",
        "bare_pacing",
        "lateness",
        "bare_pacing.hlog",
        "lateness",
    ),
    (
        "cyclictest",
        "cyclictest",
        "latency",
        "cyclictest.hlog",
        "latency",
    ),
    (
        "iceoryx2_raw_round_trip",
        "iceoryx2_raw",
        "round_trip",
        "iceoryx2_raw.hlog",
        "round_trip",
    ),
    (
        "uds_round_trip",
        "uds",
        "round_trip",
        "uds.hlog",
        "round_trip",
    ),
];

/// The optional blocking Unix-socket stage (`ping-pong --transport uds-blocking`).
pub const UDS_BLOCKING: (&str, &str, &str, &str, &str) = (
    "uds_blocking_round_trip",
    "uds_blocking",
    "round_trip",
    "uds_blocking.hlog",
    "round_trip",
);

/// One ratio against its target.
#[derive(Debug, Clone, Serialize)]
pub struct Ratio {
    /// What over what.
    pub what: String,
    /// The value.
    pub value: f64,
    /// The target as text (`<= 1.2`, `>= 5`).
    pub target: String,
    /// Whether the target is met.
    pub met: bool,
}

/// The `--json` report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The six distributions (ns).
    #[serde(flatten)]
    pub entries: BTreeMap<String, Dist>,
    /// Deadline misses and unanswered samples of every stage.
    pub deadline_misses: BTreeMap<String, u64>,
    /// Ratios by key.
    pub ratios: BTreeMap<String, Ratio>,
    /// CPU per process and stage (% of one core).
    pub cpu_percent: BTreeMap<String, f64>,
    /// How each stage ran.
    pub setups: BTreeMap<String, String>,
    /// Refused real-time set-up steps by stage (empty: every stage ran as asked).
    pub warnings: BTreeMap<String, Vec<String>>,
}

fn ratio(num: u64, den: u64) -> f64 {
    if den == 0 {
        f64::INFINITY
    } else {
        num as f64 / den as f64
    }
}

/// Builds the report from the stage summaries in `dir`.
pub fn build(dir: &Path) -> Result<(Report, Vec<StageSummary>), String> {
    let mut stages = BTreeMap::new();
    for stage in [
        "process_set",
        "bare_pacing",
        "cyclictest",
        "iceoryx2_raw",
        "uds",
    ] {
        stages.insert(stage, StageSummary::read(dir, stage)?);
    }
    let blocking = StageSummary::path(dir, UDS_BLOCKING.1).exists();
    if blocking {
        stages.insert(UDS_BLOCKING.1, StageSummary::read(dir, UDS_BLOCKING.1)?);
    }
    let mut entries = BTreeMap::new();
    let optional = blocking.then_some(UDS_BLOCKING);
    for (key, stage, hist, _, _) in ENTRIES.into_iter().chain(optional) {
        let d = stages[stage]
            .histograms
            .get(hist)
            .ok_or_else(|| format!("{stage}.json has no histogram {hist}"))?;
        entries.insert(key.to_string(), *d);
    }
    let e = |k: &str| entries[k];
    let (per, bare, cyc) = (e("rt_loop_period"), e("bare_pacing"), e("cyclictest"));
    let (rt, iox, uds) = (
        e("rt_loop_round_trip"),
        e("iceoryx2_raw_round_trip"),
        e("uds_round_trip"),
    );
    let mut ratios = BTreeMap::new();
    let mut add = |key: &str, what: &str, value: f64, max: Option<f64>, min: Option<f64>| {
        let (target, met) = match (max, min) {
            (Some(m), _) => (format!("<= {m}"), value <= m),
            (_, Some(m)) => (format!(">= {m}"), value >= m),
            _ => ("report".to_string(), true),
        };
        ratios.insert(
            key.to_string(),
            Ratio {
                what: what.to_string(),
                value,
                target,
                met,
            },
        );
    };
    add(
        "period_p99_over_bare_pacing",
        "rt-loop period lateness p99 / bare pacing loop p99",
        ratio(per.p99_ns, bare.p99_ns),
        Some(1.2),
        None,
    );
    add(
        "period_p999_over_bare_pacing",
        "rt-loop period lateness p99.9 / bare pacing loop p99.9",
        ratio(per.p999_ns, bare.p999_ns),
        Some(1.2),
        None,
    );
    add(
        "period_p99_over_cyclictest",
        "rt-loop period lateness p99 / cyclictest p99",
        ratio(per.p99_ns, cyc.p99_ns),
        None,
        None,
    );
    add(
        "period_p999_over_cyclictest",
        "rt-loop period lateness p99.9 / cyclictest p99.9",
        ratio(per.p999_ns, cyc.p999_ns),
        None,
        None,
    );
    add(
        "round_trip_p50_over_iceoryx2_raw",
        "round trip p50 / raw iceoryx2 ping-pong p50",
        ratio(rt.p50_ns, iox.p50_ns),
        Some(1.2),
        None,
    );
    add(
        "uds_p50_over_ours",
        "Unix-socket round trip p50 / ours",
        ratio(uds.p50_ns, rt.p50_ns),
        None,
        Some(5.0),
    );
    if let Some(b) = entries.get(UDS_BLOCKING.0) {
        add(
            "uds_blocking_p50_over_ours",
            "Unix-socket (pong waits in poll) round trip p50 / ours",
            ratio(b.p50_ns, rt.p50_ns),
            None,
            Some(5.0),
        );
    }
    let mut deadline_misses = BTreeMap::new();
    for (stage, s) in &stages {
        for (k, v) in &s.counters {
            if matches!(k.as_str(), "ticks" | "total" | "rt_loop_cycles") {
                continue;
            }
            deadline_misses.insert(format!("{stage}.{k}"), *v);
        }
    }
    let mut cpu_percent = BTreeMap::new();
    let mut setups = BTreeMap::new();
    let mut warnings = BTreeMap::new();
    for (stage, s) in &stages {
        if !s.warnings.is_empty() {
            warnings.insert(stage.to_string(), s.warnings.clone());
        }
        for c in &s.cpu {
            cpu_percent.insert(format!("{stage}.{}", c.process), c.percent_of_core);
        }
        setups.insert(stage.to_string(), s.setup.clone());
    }
    Ok((
        Report {
            entries,
            deadline_misses,
            ratios,
            cpu_percent,
            setups,
            warnings,
        },
        stages.into_values().collect(),
    ))
}

/// The text report.
pub fn text(report: &Report, stages: &[StageSummary]) -> String {
    let mut s = String::new();
    let us = |ns: u64| ns as f64 / 1e3;
    let _ = writeln!(s, "== stages");
    for st in stages {
        let _ = writeln!(s, "{:<13} {:.1} s  {}", st.stage, st.seconds, st.setup);
    }
    let _ = writeln!(
        s,
        "\n== distributions (µs)\n{:<40} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "stage.histogram", "p50", "p90", "p99", "p99.9", "p99.99", "max", "samples"
    );
    for st in stages {
        for (name, d) in &st.histograms {
            let _ = writeln!(
                s,
                "{:<40} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.1} {:>10}",
                format!("{}.{name}", st.stage),
                us(d.p50_ns),
                us(d.p90_ns),
                us(d.p99_ns),
                us(d.p999_ns),
                us(d.p9999_ns),
                us(d.max_ns),
                d.samples
            );
        }
    }
    let _ = writeln!(s, "\n== deadline misses and unanswered samples");
    for (k, v) in &report.deadline_misses {
        let _ = writeln!(s, "{k:<48} {v}");
    }
    let _ = writeln!(s, "\n== CPU (% of one core)");
    for (k, v) in &report.cpu_percent {
        let _ = writeln!(s, "{k:<48} {v:.1}");
    }
    if !report.warnings.is_empty() {
        let _ = writeln!(
            s,
            "\n== WARNING: refused real-time set-up (these stages did not run as asked)"
        );
        for (stage, ws) in &report.warnings {
            for w in ws {
                let _ = writeln!(s, "{stage}: {w}");
            }
        }
    }
    let _ = writeln!(s, "\n== ratios");
    for r in report.ratios.values() {
        let _ = writeln!(
            s,
            "{:<58} {:>7.2}   target {:<7} {}",
            r.what,
            r.value,
            r.target,
            if r.target == "report" {
                ""
            } else if r.met {
                "met"
            } else {
                "MISSED"
            }
        );
    }
    s
}

/// Percentile curve of an HdrHistogram: `(1 / (1 - q), value µs)` from q = 0
/// to the last value, the usual HDR percentile plot axis.
fn percentile_curve(h: &hdrhistogram::Histogram<u64>) -> Vec<(f64, f64)> {
    if h.is_empty() {
        return Vec::new();
    }
    let top = (h.len() as f64).log10();
    let steps = 300;
    (0..=steps)
        .map(|i| {
            let x = top * i as f64 / steps as f64;
            let q = 1.0 - 10f64.powf(-x);
            (10f64.powf(x), h.value_at_quantile(q) as f64 / 1e3)
        })
        .collect()
}

/// Writes `DIR/latency-percentiles.{svg,png}`: the period-like lateness
/// distributions and the round trips.
pub fn plot(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let mut lateness = Panel::new(
        "Lateness against the schedule",
        "1 / (1 − percentile)   (10 = p90, 100 = p99, 1k = p99.9)",
        "Lateness (µs)",
    );
    let mut round_trip = Panel::new(
        "Round trip (sample time → command received)",
        "1 / (1 − percentile)   (10 = p90, 100 = p99, 1k = p99.9)",
        "Round trip (µs)",
    );
    for panel in [&mut lateness, &mut round_trip] {
        panel.x_scale = Scale::Log;
        panel.y_scale = Scale::Log;
    }
    let extra = [(
        "plant-sim tick",
        "process_set/plant-sim-period.hlog",
        "lateness",
    )];
    let optional = dir.join(UDS_BLOCKING.3).exists().then_some((
        UDS_BLOCKING.0,
        UDS_BLOCKING.3,
        UDS_BLOCKING.4,
    ));
    let all = ENTRIES
        .iter()
        .map(|(k, _, _, f, t)| (*k, *f, *t))
        .chain(extra)
        .chain(optional);
    for (key, file, tag) in all {
        let path = dir.join(file);
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let tags = read_hlog_by_tag(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let Some((h, _)) = tags.get(tag) else {
            return Err(format!("{}: no histogram tagged {tag}", path.display()));
        };
        let series = Series::new(key, percentile_curve(h));
        if key.contains("round_trip") {
            round_trip.series.push(series);
        } else {
            lateness.series.push(series);
        }
    }
    let figure = Figure::new(
        "nanotrack latency benchmark (bench/latency.sh)",
        vec![lateness, round_trip],
        1,
    );
    write_figure(&figure, dir, "latency-percentiles").map_err(|e| e.to_string())
}

/// The plot of `bench/rate-scan.sh` (issue 19): the I/O process's tick lateness
/// p50/p99/p99.9 and the bare pacing loop's against the rate (kHz), medians over the
/// rounds, from the scan's JSON (`tools/rate_scan_report.py`); written as
/// `DIR/STEM.svg` and `.png`.
pub fn rate_plot(json: &Path, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, String> {
    let text = std::fs::read_to_string(json).map_err(|e| format!("{}: {e}", json.display()))?;
    let scan: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", json.display()))?;
    let rates = scan["rates"]
        .as_array()
        .filter(|r| !r.is_empty())
        .ok_or_else(|| format!("{}: no rates", json.display()))?;
    let median = |row: &serde_json::Value, key: &str| row[key]["median"].as_f64();
    let mut lateness = Panel::new(
        "Lateness against the schedule, by rate (medians over the rounds)",
        "Sample rate (kHz)",
        "Lateness (µs)",
    );
    lateness.y_scale = Scale::Log;
    for (who, prefix) in [
        ("I/O process tick", "tick_lateness"),
        ("bare pacing loop", "bare_lateness"),
    ] {
        for (label, suffix) in [("p50", "p50_us"), ("p99", "p99_us"), ("p99.9", "p999_us")] {
            let key = format!("{prefix}_{suffix}");
            let points: Vec<(f64, f64)> = rates
                .iter()
                .filter_map(|row| {
                    Some((row["rate_hz"].as_f64()? / 1e3, median(row, &key)?.max(0.01)))
                })
                .collect();
            let series =
                Series::new(format!("{who} {label}"), points).with_points(plot::PointShape::Circle);
            lateness.series.push(if prefix == "bare_lateness" {
                series.with_dashes()
            } else {
                series
            });
        }
    }
    let figure = Figure::new(
        "nanotrack: how fast the loop can go (bench/rate-scan.sh)",
        vec![lateness],
        1,
    );
    write_figure(&figure, dir, stem).map_err(|e| e.to_string())
}
