//! The real process set at 20 kHz: rt-loop (track-peaks, core 1) and
//! plant-sim (realtime pace, servo on, core 0), started from the release
//! binaries exactly as `run.sh` starts them (without analyzer and supervisor),
//! measured for a duration and stopped with SIGTERM; their `--out`
//! histograms, deadline misses and CPU (`/proc/PID/stat`) become
//! `DIR/process_set.json`.

use crate::procstat::{cpu_ticks, percent};
use crate::stages::{ChildGuard, LoopSetup, check_stop, push_setup_args, stop_flag};
use crate::summary::{CpuUse, Dist, StageSummary};
use realtime::monotonic_ns;
use realtime::timing::read_hlog_by_tag;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

/// The histograms of the process set, as `(name in the summary, file, tag)`.
pub const SOURCES: [(&str, &str, &str); 8] = [
    ("reaction", "plant-sim-round_trip.hlog", "reaction"),
    ("round_trip", "plant-sim-round_trip.hlog", "round_trip"),
    ("tick_lateness", "plant-sim-period.hlog", "lateness"),
    ("plant_sim.period", "plant-sim-period.hlog", "period"),
    ("rt_loop.period", "rt-loop-period.hlog", "period"),
    ("rt_loop.transport", "rt-loop-transport.hlog", "transport"),
    ("rt_loop.compute", "rt-loop-compute.hlog", "compute"),
    (
        "rt_loop.sample_to_command",
        "rt-loop-sample_to_command.hlog",
        "sample_to_command",
    ),
];

/// Runs the set for `seconds`. `bin` holds `rt-loop` and `plant-sim`;
/// both read the settings file `config`.
pub fn run(
    bin: &Path,
    config: &Path,
    io: &LoopSetup,
    controller: &LoopSetup,
    seconds: f64,
    dir: &Path,
) -> Result<StageSummary, String> {
    let out = dir.join("process_set");
    std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    let instance = format!("lbench{}", std::process::id());
    let log = |name: &str| -> Result<Stdio, String> {
        let p = out.join(name);
        File::create(&p)
            .map(Stdio::from)
            .map_err(|e| format!("{}: {e}", p.display()))
    };
    let mut rt = Command::new(bin.join("rt-loop"));
    rt.arg("--config")
        .arg(config)
        .args(["--instance", &instance, "--mode", "track-peaks", "--out"])
        .arg(&out);
    push_setup_args(&mut rt, controller);
    rt.stdin(Stdio::null()).stderr(log("rt-loop.log")?);
    let mut rt = ChildGuard::spawn(rt, "rt-loop")?;
    std::thread::sleep(Duration::from_millis(300));
    let mut io_cmd = Command::new(bin.join("plant-sim"));
    io_cmd
        .arg("--config")
        .arg(config)
        .args([
            "--instance",
            &instance,
            "--pace",
            "realtime",
            "--servo",
            "on",
            "--out",
        ])
        .arg(&out);
    push_setup_args(&mut io_cmd, io);
    io_cmd.stdin(Stdio::null()).stderr(log("plant-sim.log")?);
    let mut ps = ChildGuard::spawn(io_cmd, "plant-sim")?;
    // Start-up (mlockall, prefault, first samples) is not part of the CPU figure.
    std::thread::sleep(Duration::from_millis(500));
    if !ps.running() || !rt.running() {
        let _ = (
            ps.stop(Duration::from_secs(2)),
            rt.stop(Duration::from_secs(2)),
        );
        return Err(format!(
            "the process set did not start:\n{}\n{}",
            std::fs::read_to_string(out.join("plant-sim.log"))
                .unwrap_or_default()
                .trim(),
            std::fs::read_to_string(out.join("rt-loop.log"))
                .unwrap_or_default()
                .trim()
        ));
    }
    let pids = [("plant-sim", ps.pid()), ("rt-loop", rt.pid())];
    let before: Vec<_> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect();
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    while monotonic_ns() < end && !stop_flag().load(std::sync::atomic::Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let after: Vec<_> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect();
    let wall = (monotonic_ns() - t0) as f64 / 1e9;
    let ps_code = ps.stop(Duration::from_secs(5));
    let rt_code = rt.stop(Duration::from_secs(5));
    check_stop()?;
    let rt_log = std::fs::read_to_string(out.join("rt-loop.log")).unwrap_or_default();
    let ps_log = std::fs::read_to_string(out.join("plant-sim.log")).unwrap_or_default();
    if ps_code != Some(0) || rt_code != Some(0) {
        return Err(format!(
            "the process set did not stop cleanly (plant-sim {ps_code:?}, rt-loop {rt_code:?}):\n{}\n{}",
            ps_log.trim(),
            rt_log.trim()
        ));
    }
    let mut cpu = Vec::new();
    for (((name, pid), b), a) in pids.iter().zip(&before).zip(&after) {
        if let (Some((_, b)), Some((_, a))) = (b, a) {
            cpu.push(CpuUse {
                process: (*name).to_string(),
                pid: *pid,
                percent_of_core: percent(*b, *a, wall),
            });
        }
    }
    let mut histograms = BTreeMap::new();
    let mut hlogs: Vec<PathBuf> = Vec::new();
    for (name, file, tag) in SOURCES {
        let path = out.join(file);
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let tags = read_hlog_by_tag(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let (h, _) = tags
            .get(tag)
            .ok_or_else(|| format!("{}: no histogram tagged {tag}", path.display()))?;
        histograms.insert(name.to_string(), Dist::from_histogram(h));
        if !hlogs.contains(&path) {
            hlogs.push(path);
        }
    }
    let mut counters = BTreeMap::new();
    let table = std::fs::read_to_string(out.join("plant-sim-timing.txt")).unwrap_or_default();
    for (key, label, text) in [
        ("plant_sim_commands_missing", "missing", table.as_str()),
        ("plant_sim_tick_overruns", "deadline misses", table.as_str()),
        ("rt_loop_late_commands", "deadline misses", rt_log.as_str()),
        ("rt_loop_sensor_gaps", "sensor gaps", rt_log.as_str()),
        ("rt_loop_cycles", "stopped after", rt_log.as_str()),
    ] {
        let v = number_after(text, label)
            .ok_or_else(|| format!("no '{label}' count in the {key} output"))?;
        counters.insert(key.to_string(), v);
    }
    let summary = StageSummary {
        stage: "process_set".into(),
        setup: format!(
            "plant-sim {} (servo on); rt-loop track-peaks {}",
            io.describe(),
            controller.describe()
        ),
        seconds: wall,
        histograms,
        counters,
        cpu,
        hlogs,
        warnings: [
            crate::summary::refusals("plant-sim", &ps_log),
            crate::summary::refusals("rt-loop", &rt_log),
        ]
        .concat(),
    };
    summary.write(dir)?;
    Ok(summary)
}

/// The first integer after the first occurrence of `label` in `text`.
pub fn number_after(text: &str, label: &str) -> Option<u64> {
    let at = text.find(label)? + label.len();
    let digits: String = text[at..]
        .trim_start_matches(|c: char| !c.is_ascii_digit())
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::number_after;

    #[test]
    fn reads_counts_of_the_exit_lines() {
        let rt = "rt-loop: stopped after 199990 cycles; deadline misses 12, sensor gaps 3, telemetry drops 0";
        assert_eq!(number_after(rt, "stopped after"), Some(199_990));
        assert_eq!(number_after(rt, "deadline misses"), Some(12));
        assert_eq!(number_after(rt, "sensor gaps"), Some(3));
        let ps = "# commands received 5 applied 4 missing 1 late 0 refused 0; deadline misses 7\n";
        assert_eq!(number_after(ps, "missing"), Some(1));
        assert_eq!(number_after(ps, "deadline misses"), Some(7));
        assert_eq!(number_after(ps, "nothing"), None);
    }
}
