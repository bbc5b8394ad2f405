//! The real process set at 20 kHz: rt-loop (track-peaks, core 1) and
//! plant-sim (realtime pace, servo on, core 0), started from the release
//! binaries exactly as `run.sh` starts them (without analyzer and supervisor),
//! measured for a duration and stopped with SIGTERM; their `--out`
//! histograms, deadline misses and CPU (`/proc/PID/stat`) become
//! `DIR/process_set.json`. With observers (`bench/cpu-bill.sh`) the two that
//! watch a set on a bench run beside it as `run.sh --interactive` starts them:
//! the analyzer's live view (its terminal view, defaults, in a pseudo-terminal
//! from `script(1)`) and `supervisor watch`, both at nice 19; their CPU is
//! measured over the same window.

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
pub const SOURCES: [(&str, &str, &str); 10] = [
    ("reaction", "plant-sim-round_trip.hlog", "reaction"),
    ("round_trip", "plant-sim-round_trip.hlog", "round_trip"),
    ("plant_sim.publish", "plant-sim-latency.hlog", "publish"),
    ("plant_sim.latency", "plant-sim-latency.hlog", "latency"),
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

/// Runs the set for `seconds`. `bin` holds `rt-loop` and `plant-sim` (and, with
/// `observers`, `analyzer` and `supervisor`); all read the settings file `config`.
pub fn run(
    bin: &Path,
    config: &Path,
    io: &LoopSetup,
    controller: &LoopSetup,
    seconds: f64,
    observers: bool,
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
    // Under `rt-tune hold --shield-core` only this cpuset still has the RT core: rt-loop
    // starts in it, as run.sh starts it (else its pinning to the core is refused).
    if let Some(cpuset) = std::env::var_os("NANOTRACK_RT_CPUSET") {
        realtime::shield::join_cpuset_at_exec(&mut rt, Path::new(&cpuset))
            .map_err(|e| format!("rt-loop's cpuset: {e}"))?;
    }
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
    let mut watching = Vec::new();
    if observers {
        watching = start_observers(bin, config, &instance, &out)?;
        // Their start-up (the analyzer's first spectra, the terminal set-up) is not
        // part of the CPU figure either.
        std::thread::sleep(Duration::from_millis(1500));
        for (name, guard, pid) in &mut watching {
            if !guard.running() || *pid == 0 {
                return Err(format!(
                    "{name} did not start beside the set: see {}",
                    out.join(format!("{name}.log")).display()
                ));
            }
        }
    }
    let mut pids = vec![("plant-sim", ps.pid()), ("rt-loop", rt.pid())];
    pids.extend(watching.iter().map(|(name, _, pid)| (*name, *pid)));
    let before: Vec<_> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect();
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    // Half-second naps: this process shares the I/O process's core, and a nap of 20 ms
    // woke it 50 times a second there, a quarter of the preemptions of plant-sim's sample
    // clock in the measured window that the bare loop's stage does not have
    // (BENCHMARKS.md, "What preempts the sample clock"). A stop signal waits at most 0.5 s.
    loop {
        let now = monotonic_ns();
        if now >= end || stop_flag().load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        std::thread::sleep(Duration::from_nanos((end - now).min(500_000_000)));
    }
    let after: Vec<_> = pids.iter().map(|(_, p)| cpu_ticks(*p)).collect();
    let wall = (monotonic_ns() - t0) as f64 / 1e9;
    for (_, guard, pid) in &mut watching {
        // The analyzer under script(1) first: script does not pass SIGTERM on.
        if *pid != guard.pid()
            && let Some(pid) = rustix::process::Pid::from_raw(*pid as i32)
        {
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
            // script reaps the analyzer and exits with it.
            let t0 = std::time::Instant::now();
            while guard.running() && t0.elapsed() < Duration::from_secs(3) {
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        let _ = guard.stop(Duration::from_secs(3));
    }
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
            "plant-sim {} (servo on); rt-loop track-peaks {}{}",
            io.describe(),
            controller.describe(),
            if observers {
                "; analyzer live (terminal view) and supervisor watch at nice 19"
            } else {
                ""
            }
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

/// Starts the analyzer's live view in a pseudo-terminal (120 x 40) and `supervisor
/// watch` on `instance`, as `(name, guard, pid of the program itself)`.
fn start_observers(
    bin: &Path,
    config: &Path,
    instance: &str,
    out: &Path,
) -> Result<Vec<(&'static str, ChildGuard, u32)>, String> {
    let log = |name: &str| -> Result<Stdio, String> {
        let p = out.join(format!("{name}.log"));
        File::create(&p)
            .map(Stdio::from)
            .map_err(|e| format!("{}: {e}", p.display()))
    };
    let quote = |p: &Path| format!("'{}'", p.display().to_string().replace('\'', r"'\''"));
    // script(1) gives the view a terminal; the shell sizes it and becomes the analyzer.
    let view = format!(
        "stty cols 120 rows 40; exec nice -n 19 {} live --instance {instance} --config {}",
        quote(&bin.join("analyzer")),
        quote(config)
    );
    let mut analyzer = Command::new("script");
    analyzer
        .args(["-qefc", &view, "/dev/null"])
        .env("TERM", "xterm-256color")
        .stdin(Stdio::piped())
        .stdout(log("analyzer-terminal")?)
        .stderr(log("analyzer")?);
    let analyzer = ChildGuard::spawn(analyzer, "analyzer (script)")?;
    let mut watch = Command::new("nice");
    watch
        .args(["-n", "19"])
        .arg(bin.join("supervisor"))
        .args(["--instance", instance, "watch"])
        .stdin(Stdio::null())
        .stdout(log("supervisor")?)
        .stderr(Stdio::null());
    let watch = ChildGuard::spawn(watch, "supervisor watch")?;
    let watch_pid = watch.pid();
    // The analyzer is script's child once the shell has exec'd it.
    let mut analyzer_pid = 0;
    for _ in 0..100 {
        analyzer_pid = child_named(analyzer.pid(), "analyzer").unwrap_or(0);
        if analyzer_pid != 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(vec![
        ("analyzer", analyzer, analyzer_pid),
        ("supervisor", watch, watch_pid),
    ])
}

/// A child of `parent` whose `comm` is `name`.
fn child_named(parent: u32, name: &str) -> Option<u32> {
    std::fs::read_dir("/proc")
        .ok()?
        .flatten()
        .find_map(|entry| {
            let pid: u32 = entry.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(entry.path().join("stat")).ok()?;
            let close = stat.rfind(')')?;
            let comm = stat.get(stat.find('(')? + 1..close)?;
            let ppid: u32 = stat
                .get(close + 1..)?
                .split_whitespace()
                .nth(1)?
                .parse()
                .ok()?;
            (ppid == parent && comm == name).then_some(pid)
        })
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
