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

/// The stages run in every round of an interleaved run (`bench/latency.sh --rounds`):
/// the process set, the bare pacing loop and the raw iceoryx2 ping-pong, one after the
/// other, so the host's noise falls on all three alike.
pub const ROUND_STAGES: [&str; 3] = ["process_set", "bare_pacing", "iceoryx2_raw"];

/// The stages run once, after the rounds (references only).
pub const REFERENCE_STAGES: [&str; 2] = ["cyclictest", "uds"];

/// The floor of a ratio's denominator (ns): a bare loop's lateness of 0.1 µs is a
/// clock read, not a budget a 1.2× target can be held to.
pub const DENOMINATOR_FLOOR_NS: u64 = 1_000;

/// The optional reference stages (`bench/latency.sh` runs both): the blocking socket
/// and stock iceoryx2 with the bus's limits.
pub const OPTIONAL: [(&str, &str, &str, &str, &str); 2] = [
    UDS_BLOCKING,
    (
        "iceoryx2_bus_qos_round_trip",
        "iceoryx2_bus_qos",
        "round_trip",
        "iceoryx2_bus_qos.hlog",
        "round_trip",
    ),
];

/// One value measured in every round: its median and range.
#[derive(Debug, Clone, Serialize)]
pub struct Spread {
    /// Median over the rounds.
    pub median: f64,
    /// Smallest.
    pub min: f64,
    /// Largest.
    pub max: f64,
    /// Each round's value, in order.
    pub rounds: Vec<f64>,
}

impl Spread {
    /// Of `values` (at least one).
    pub fn of(values: Vec<f64>) -> Self {
        let mut sorted = values.clone();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len();
        let median = if n == 0 {
            f64::NAN
        } else if n % 2 == 1 {
            sorted[n / 2]
        } else {
            0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
        };
        Self {
            median,
            min: sorted.first().copied().unwrap_or(f64::NAN),
            max: sorted.last().copied().unwrap_or(f64::NAN),
            rounds: values,
        }
    }
}

/// One ratio against its target: the median over the rounds is judged.
#[derive(Debug, Clone, Serialize)]
pub struct Ratio {
    /// What over what.
    pub what: String,
    /// The median over the rounds.
    pub value: f64,
    /// Its range over the rounds.
    pub min: f64,
    /// See `min`.
    pub max: f64,
    /// Each round's ratio.
    pub rounds: Vec<f64>,
    /// The target as text (`<= 1.2`, `>= 5`).
    pub target: String,
    /// Whether the target is met.
    pub met: bool,
}

/// The `--json` report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// The six distributions (ns); of a stage run in every round, each percentile is
    /// the median over the rounds.
    #[serde(flatten)]
    pub entries: BTreeMap<String, Dist>,
    /// Interleaved rounds of [`ROUND_STAGES`].
    pub rounds: usize,
    /// Deadline misses and unanswered samples of every stage (`rN.` before a round's).
    pub deadline_misses: BTreeMap<String, u64>,
    /// Ratios by key.
    pub ratios: BTreeMap<String, Ratio>,
    /// The round trip taken apart (µs, medians over the rounds of each hop's p50 and
    /// p99): `io_publish` (plant-sim: sample time → sample published), `transport`
    /// (→ rt-loop received it), `compute` (→ rt-loop publishes the command),
    /// `command_hop` (→ plant-sim received it), their sum, the measured round trip,
    /// and the raw iceoryx2 ping-pong's round trip beside it.
    pub round_trip_profile: BTreeMap<String, Spread>,
    /// CPU per process and stage (% of one core; medians over the rounds).
    pub cpu_percent: BTreeMap<String, f64>,
    /// How each stage ran.
    pub setups: BTreeMap<String, String>,
    /// Refused real-time set-up steps by stage (empty: every stage ran as asked).
    pub warnings: BTreeMap<String, Vec<String>>,
}

/// `num / den`, the denominator held at [`DENOMINATOR_FLOOR_NS`] at least.
fn ratio(num: u64, den: u64) -> f64 {
    num as f64 / den.max(DENOMINATOR_FLOOR_NS) as f64
}

/// The round directories of an interleaved run (`DIR/round-1`, `DIR/round-2`, …, in
/// order); `DIR` itself where the stages were written flat (one round).
pub fn round_dirs(dir: &Path) -> Vec<PathBuf> {
    let mut rounds: Vec<(u32, PathBuf)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name();
            let k = name.to_str()?.strip_prefix("round-")?.parse().ok()?;
            e.path().is_dir().then(|| (k, e.path()))
        })
        .collect();
    rounds.sort();
    if rounds.is_empty() {
        vec![dir.to_path_buf()]
    } else {
        rounds.into_iter().map(|(_, p)| p).collect()
    }
}

/// Elementwise median of `dists` (a stage's distribution over the rounds).
fn median_dist(dists: &[Dist]) -> Dist {
    let m =
        |f: fn(&Dist) -> u64| Spread::of(dists.iter().map(|d| f(d) as f64).collect()).median as u64;
    Dist {
        p50_ns: m(|d| d.p50_ns),
        p90_ns: m(|d| d.p90_ns),
        p99_ns: m(|d| d.p99_ns),
        p999_ns: m(|d| d.p999_ns),
        p9999_ns: m(|d| d.p9999_ns),
        max_ns: m(|d| d.max_ns),
        samples: m(|d| d.samples),
    }
}

/// Builds the report from the stage summaries in `dir`: [`ROUND_STAGES`] from each of
/// [`round_dirs`], [`REFERENCE_STAGES`] (and the optional blocking socket) from `dir`.
/// Returns the stages with their labels (`r2 process_set`, `cyclictest`).
pub fn build(dir: &Path) -> Result<(Report, Vec<(String, StageSummary)>), String> {
    let rounds = round_dirs(dir);
    let flat = rounds.len() == 1 && rounds[0] == dir;
    let mut per_round: Vec<BTreeMap<&str, StageSummary>> = Vec::new();
    let mut labelled = Vec::new();
    for (k, round) in rounds.iter().enumerate() {
        let mut stages = BTreeMap::new();
        for stage in ROUND_STAGES {
            let s = StageSummary::read(round, stage)?;
            let label = if flat {
                stage.to_string()
            } else {
                format!("r{} {stage}", k + 1)
            };
            labelled.push((label, s.clone()));
            stages.insert(stage, s);
        }
        per_round.push(stages);
    }
    let mut references = BTreeMap::new();
    for stage in REFERENCE_STAGES {
        references.insert(stage, StageSummary::read(dir, stage)?);
    }
    for (_, stage, ..) in OPTIONAL {
        if StageSummary::path(dir, stage).exists() {
            references.insert(stage, StageSummary::read(dir, stage)?);
        }
    }
    labelled.extend(references.iter().map(|(k, s)| (k.to_string(), s.clone())));
    let hist = |s: &StageSummary, stage: &str, h: &str| -> Result<Dist, String> {
        s.histograms
            .get(h)
            .copied()
            .ok_or_else(|| format!("{stage}.json has no histogram {h}"))
    };
    // Each round's distribution of (stage, histogram).
    let each = |stage: &str, h: &str| -> Result<Vec<Dist>, String> {
        per_round
            .iter()
            .map(|r| hist(&r[stage], stage, h))
            .collect()
    };
    let mut entries = BTreeMap::new();
    let optional = OPTIONAL
        .into_iter()
        .filter(|entry| references.contains_key(entry.1));
    for (key, stage, h, _, _) in ENTRIES.into_iter().chain(optional) {
        let d = match references.get(stage) {
            Some(s) => hist(s, stage, h)?,
            None => median_dist(&each(stage, h)?),
        };
        entries.insert(key.to_string(), d);
    }
    let mut ratios = BTreeMap::new();
    let mut add = |key: &str, what: &str, values: Vec<f64>, max: Option<f64>, min: Option<f64>| {
        let spread = Spread::of(values);
        let value = spread.median;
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
                min: spread.min,
                max: spread.max,
                rounds: spread.rounds,
                target,
                met,
            },
        );
    };
    let per = |f: &dyn Fn(&Dist) -> u64, stage: &str, h: &str| -> Result<Vec<u64>, String> {
        Ok(each(stage, h)?.iter().map(f).collect())
    };
    let over = |a: Vec<u64>, b: Vec<u64>| -> Vec<f64> {
        a.into_iter().zip(b).map(|(a, b)| ratio(a, b)).collect()
    };
    let p50 = |d: &Dist| d.p50_ns;
    let p99 = |d: &Dist| d.p99_ns;
    let p999 = |d: &Dist| d.p999_ns;
    // Like with like, round by round: the set's round trip against the raw ping-pong's
    // (both: command received minus the tick's wake-up, on the ping's clock); the I/O
    // process's tick lateness against the bare loop's (both: wake-up minus deadline).
    // The reaction holds the tick's lateness, both hops and the controller's compute: it
    // is reported beside the bare loop's lateness, not held to 1.2x of it.
    // (key, what, percentile, numerator, denominator, at most)
    type Within<'a> = (
        &'a str,
        &'a str,
        &'a dyn Fn(&Dist) -> u64,
        [&'a str; 2],
        [&'a str; 2],
        Option<f64>,
    );
    let within: [Within<'_>; 6] = [
        (
            "round_trip_p50_over_iceoryx2_raw",
            "round trip p50 / raw iceoryx2 ping-pong p50",
            &p50,
            ["process_set", "round_trip"],
            ["iceoryx2_raw", "round_trip"],
            Some(1.2),
        ),
        (
            "round_trip_p99_over_iceoryx2_raw",
            "round trip p99 / raw iceoryx2 ping-pong p99",
            &p99,
            ["process_set", "round_trip"],
            ["iceoryx2_raw", "round_trip"],
            Some(1.2),
        ),
        (
            "io_tick_p99_over_bare_pacing",
            "I/O process tick lateness p99 / bare pacing loop p99",
            &p99,
            ["process_set", "tick_lateness"],
            ["bare_pacing", "lateness"],
            Some(1.2),
        ),
        (
            "io_tick_p999_over_bare_pacing",
            "I/O process tick lateness p99.9 / bare pacing loop p99.9",
            &p999,
            ["process_set", "tick_lateness"],
            ["bare_pacing", "lateness"],
            None,
        ),
        (
            "period_p99_over_bare_pacing",
            "rt-loop reaction p99 / bare pacing loop lateness p99",
            &p99,
            ["process_set", "reaction"],
            ["bare_pacing", "lateness"],
            None,
        ),
        (
            "period_p999_over_bare_pacing",
            "rt-loop reaction p99.9 / bare pacing loop lateness p99.9",
            &p999,
            ["process_set", "reaction"],
            ["bare_pacing", "lateness"],
            None,
        ),
    ];
    for (key, what, f, [ns, nh], [ds, dh], max) in within {
        add(key, what, over(per(f, ns, nh)?, per(f, ds, dh)?), max, None);
    }
    let cyc = hist(&references["cyclictest"], "cyclictest", "latency")?;
    let against = |values: Vec<u64>, den: u64| -> Vec<f64> {
        values.into_iter().map(|v| ratio(v, den)).collect()
    };
    add(
        "period_p99_over_cyclictest",
        "rt-loop reaction p99 / cyclictest p99",
        against(per(&p99, "process_set", "reaction")?, cyc.p99_ns),
        None,
        None,
    );
    add(
        "period_p999_over_cyclictest",
        "rt-loop reaction p99.9 / cyclictest p99.9",
        against(per(&p999, "process_set", "reaction")?, cyc.p999_ns),
        None,
        None,
    );
    let ours = per(&p50, "process_set", "round_trip")?;
    let uds = hist(&references["uds"], "uds", "round_trip")?;
    add(
        "uds_p50_over_ours",
        "Unix-socket round trip p50 / ours",
        ours.iter()
            .map(|&o| uds.p50_ns as f64 / o.max(1) as f64)
            .collect(),
        None,
        Some(5.0),
    );
    if let Some(b) = entries.get(UDS_BLOCKING.0).copied() {
        add(
            "uds_blocking_p50_over_ours",
            "Unix-socket (pong waits in poll) round trip p50 / ours",
            ours.iter()
                .map(|&o| b.p50_ns as f64 / o.max(1) as f64)
                .collect(),
            None,
            Some(5.0),
        );
    }
    let mut round_trip_profile = BTreeMap::new();
    let us = |v: Vec<u64>| -> Vec<f64> { v.into_iter().map(|ns| ns as f64 / 1e3).collect() };
    for (name, f) in [("p50", &p50 as &dyn Fn(&Dist) -> u64), ("p99", &p99)] {
        let hops = [
            ("io_publish", "process_set", "plant_sim.publish"),
            ("transport", "process_set", "rt_loop.transport"),
            ("compute", "process_set", "rt_loop.compute"),
            ("command_hop", "process_set", "plant_sim.latency"),
        ];
        let mut sum = vec![0u64; per_round.len()];
        for (hop, stage, h) in hops {
            // A set from before the hops were recorded has no profile.
            let Ok(values) = per(f, stage, h) else {
                sum.clear();
                break;
            };
            for (s, v) in sum.iter_mut().zip(&values) {
                *s += v;
            }
            round_trip_profile.insert(format!("{hop}_{name}_us"), Spread::of(us(values)));
        }
        if !sum.is_empty() {
            round_trip_profile.insert(format!("sum_of_hops_{name}_us"), Spread::of(us(sum)));
        }
        round_trip_profile.insert(
            format!("round_trip_{name}_us"),
            Spread::of(us(per(f, "process_set", "round_trip")?)),
        );
        round_trip_profile.insert(
            format!("iceoryx2_raw_round_trip_{name}_us"),
            Spread::of(us(per(f, "iceoryx2_raw", "round_trip")?)),
        );
    }
    let mut deadline_misses = BTreeMap::new();
    let mut cpu_rounds: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut setups = BTreeMap::new();
    let mut warnings = BTreeMap::new();
    for (label, s) in &labelled {
        let key = label.replace(' ', ".");
        for (k, v) in &s.counters {
            if matches!(k.as_str(), "ticks" | "total" | "rt_loop_cycles") {
                continue;
            }
            deadline_misses.insert(format!("{key}.{k}"), *v);
        }
        if !s.warnings.is_empty() {
            warnings.insert(key.clone(), s.warnings.clone());
        }
        for c in &s.cpu {
            cpu_rounds
                .entry(format!("{}.{}", s.stage, c.process))
                .or_default()
                .push(c.percent_of_core);
        }
        setups
            .entry(s.stage.clone())
            .or_insert_with(|| s.setup.clone());
    }
    let cpu_percent = cpu_rounds
        .into_iter()
        .map(|(k, v)| (k, Spread::of(v).median))
        .collect();
    Ok((
        Report {
            entries,
            rounds: per_round.len(),
            deadline_misses,
            ratios,
            round_trip_profile,
            cpu_percent,
            setups,
            warnings,
        },
        labelled,
    ))
}

/// The text report.
pub fn text(report: &Report, stages: &[(String, StageSummary)]) -> String {
    let mut s = String::new();
    let us = |ns: u64| ns as f64 / 1e3;
    let _ = writeln!(
        s,
        "== stages ({} interleaved round(s) of {})",
        report.rounds,
        ROUND_STAGES.join(", ")
    );
    for (label, st) in stages {
        let _ = writeln!(s, "{label:<16} {:.1} s  {}", st.seconds, st.setup);
    }
    let _ = writeln!(
        s,
        "\n== distributions (µs)\n{:<40} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "stage.histogram", "p50", "p90", "p99", "p99.9", "p99.99", "max", "samples"
    );
    for (label, st) in stages {
        for (name, d) in &st.histograms {
            let _ = writeln!(
                s,
                "{:<40} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.1} {:>10}",
                format!("{label}.{name}"),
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
    let _ = writeln!(
        s,
        "\n== the round trip taken apart (µs; median over the rounds [range])"
    );
    for (k, v) in &report.round_trip_profile {
        let _ = writeln!(
            s,
            "{k:<40} {:>8.2}  [{:.2} .. {:.2}]",
            v.median, v.min, v.max
        );
    }
    let _ = writeln!(s, "\n== CPU (% of one core; median over the rounds)");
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
    let _ = writeln!(
        s,
        "\n== ratios (median over the rounds [range]; denominators floored at {} µs)",
        DENOMINATOR_FLOOR_NS / 1000
    );
    for r in report.ratios.values() {
        let _ = writeln!(
            s,
            "{:<58} {:>7.2} [{:.2} .. {:.2}]   target {:<7} {}",
            r.what,
            r.value,
            r.min,
            r.max,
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
    let optional = OPTIONAL
        .into_iter()
        .filter(|entry| dir.join(entry.3).exists())
        .map(|(key, _, _, file, tag)| (key, file, tag));
    let all = ENTRIES
        .iter()
        .map(|(k, _, _, f, t)| (*k, *f, *t))
        .chain(extra)
        .chain(optional);
    let rounds = round_dirs(dir);
    for (key, file, tag) in all {
        // A stage of the rounds: its histograms of every round together.
        let reference = REFERENCE_STAGES
            .iter()
            .chain(OPTIONAL.iter().map(|entry| &entry.1))
            .any(|stage| file.starts_with(stage));
        let dirs = if reference {
            vec![dir.to_path_buf()]
        } else {
            rounds.clone()
        };
        let mut merged: Option<hdrhistogram::Histogram<u64>> = None;
        for d in &dirs {
            let path = d.join(file);
            let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
            let tags = read_hlog_by_tag(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
            let Some((h, _)) = tags.get(tag) else {
                return Err(format!("{}: no histogram tagged {tag}", path.display()));
            };
            match &mut merged {
                Some(m) => m.add(h).map_err(|e| format!("{}: {e:?}", path.display()))?,
                None => {
                    let mut first = h.clone();
                    first.auto(true);
                    merged = Some(first);
                }
            }
        }
        let Some(h) = merged else { continue };
        let series = Series::new(key, percentile_curve(&h));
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
/// p50/p99/p99.9, rt-loop's (a sample's reception minus its publication: rt-loop reacts,
/// it is not paced) and the bare pacing loop's against the rate (kHz), medians over the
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
    // Room right of the last rate, where the legend stands.
    let highest_khz = rates
        .iter()
        .filter_map(|row| row["rate_hz"].as_f64())
        .fold(0.0, f64::max)
        / 1e3;
    lateness.x_range = Some((0.0, 1.6 * highest_khz));
    // Colour says the percentile, the marker says whose: nine series stay apart.
    for (who, prefix, shape) in [
        (
            "I/O process tick",
            "tick_lateness",
            plot::PointShape::Circle,
        ),
        (
            "rt-loop (reception − publication)",
            "rt_loop_lateness",
            plot::PointShape::Square,
        ),
        (
            "bare pacing loop",
            "bare_lateness",
            plot::PointShape::OpenCircle,
        ),
    ] {
        for (label, suffix, color) in [
            ("p50", "p50_us", (0x1b, 0x9e, 0x77)),
            ("p99", "p99_us", (0xd9, 0x5f, 0x02)),
            ("p99.9", "p999_us", (0xc0, 0x1c, 0x28)),
        ] {
            let key = format!("{prefix}_{suffix}");
            let points: Vec<(f64, f64)> = rates
                .iter()
                .filter_map(|row| {
                    Some((row["rate_hz"].as_f64()? / 1e3, median(row, &key)?.max(0.01)))
                })
                .collect();
            lateness.series.push(
                Series::new(format!("{who} {label}"), points)
                    .with_points(shape)
                    .with_color(color),
            );
        }
    }
    let figure = Figure::new(
        "nanotrack: how fast the loop can go (bench/rate-scan.sh)",
        vec![lateness],
        1,
    );
    write_figure(&figure, dir, stem).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dist(p50_us: f64, p99_us: f64) -> Dist {
        let ns = |us: f64| (us * 1e3) as u64;
        Dist {
            p50_ns: ns(p50_us),
            p90_ns: ns(p50_us),
            p99_ns: ns(p99_us),
            p999_ns: ns(p99_us),
            p9999_ns: ns(p99_us),
            max_ns: ns(p99_us),
            samples: 1000,
        }
    }

    fn stage(dir: &Path, name: &str, histograms: &[(&str, Dist)]) {
        std::fs::create_dir_all(dir).unwrap();
        StageSummary {
            stage: name.into(),
            setup: "test".into(),
            seconds: 1.0,
            histograms: histograms
                .iter()
                .map(|(k, d)| ((*k).to_string(), *d))
                .collect(),
            counters: BTreeMap::new(),
            cpu: Vec::new(),
            hlogs: Vec::new(),
            warnings: Vec::new(),
        }
        .write(dir)
        .unwrap();
    }

    /// Three rounds whose round trips move with the host's noise (3, 6, 4 µs, the raw
    /// ping-pong 2.5, 5, 4 µs beside them): each ratio is taken within its round and the
    /// median judged; a bare loop's 0.2 µs is floored at 1 µs.
    #[test]
    fn ratios_are_taken_within_each_round_and_the_median_judged() {
        let dir = std::env::temp_dir().join(format!("lb-rounds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let set = [3.0, 6.0, 4.0];
        let raw = [2.5, 5.0, 4.0];
        for (k, (&set, &raw)) in set.iter().zip(&raw).enumerate() {
            let round = dir.join(format!("round-{}", k + 1));
            stage(
                &round,
                "process_set",
                &[
                    ("round_trip", dist(set, 2.0 * set)),
                    ("reaction", dist(set, 2.0 * set)),
                    ("tick_lateness", dist(0.1, 1.5)),
                    ("plant_sim.publish", dist(0.3, 0.5)),
                    ("rt_loop.transport", dist(0.6, 1.0)),
                    ("rt_loop.compute", dist(0.4, 0.5)),
                    ("plant_sim.latency", dist(set - 1.3, 2.0 * set)),
                ],
            );
            stage(&round, "bare_pacing", &[("lateness", dist(0.05, 0.2))]);
            stage(
                &round,
                "iceoryx2_raw",
                &[("round_trip", dist(raw, 2.0 * raw))],
            );
        }
        stage(&dir, "cyclictest", &[("latency", dist(2.0, 5.0))]);
        stage(&dir, "uds", &[("round_trip", dist(20.0, 40.0))]);
        let (report, stages) = build(&dir).unwrap();
        assert_eq!(report.rounds, 3);
        assert_eq!(stages.len(), 3 * 3 + 2);
        assert_eq!(stages[0].0, "r1 process_set");
        let r = &report.ratios["round_trip_p50_over_iceoryx2_raw"];
        assert_eq!(r.rounds, [1.2, 1.2, 1.0]);
        assert_eq!((r.value, r.min, r.max), (1.2, 1.0, 1.2));
        assert!(r.met);
        // Ratios of the medians would be 4 / 4 = 1.0: the rounds are not mixed.
        let tick = &report.ratios["io_tick_p99_over_bare_pacing"];
        assert!((tick.value - 1.5).abs() < 1e-12, "{tick:?}");
        assert!(!tick.met);
        assert_eq!(report.entries["rt_loop_round_trip"].p50_ns, 4_000);
        let sum = &report.round_trip_profile["sum_of_hops_p50_us"];
        assert_eq!(sum.rounds, [3.0, 6.0, 4.0]);
        let uds = &report.ratios["uds_p50_over_ours"];
        assert_eq!(uds.value, 5.0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
