//! `latency-bench`: the stages of `bench/latency.sh` (see the crate docs).
//!
//! Exit status (`app::Exit`): 0 done; 1 a stage failed (its message on
//! stderr); 2 bad command line.

use app::{Exit, Fail};
use clap::{Parser, Subcommand, ValueEnum};
use latency_bench::stages::{LoopSetup, run_pacing, run_ping, run_pong};
use latency_bench::transport::Transport;
use latency_bench::{cyclictest, process_set, report};
use realtime::pacing::WaitStrategy;
use realtime::setup::Policy;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Sched {
    /// SCHED_OTHER (at the nice value it was started with).
    Other,
    /// SCHED_FIFO at --priority.
    Fifo,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Wait {
    /// Busy-poll the whole period.
    Spin,
    /// Sleep until --spin-margin-us before the deadline, then busy-poll.
    SleepSpin,
}

/// Class and wait strategy of one loop.
#[derive(Debug, Clone, clap::Args)]
struct Loop {
    /// Core of the loop (the I/O side's core for pacing and cyclictest).
    #[arg(long)]
    core: Option<usize>,
    /// Scheduling class.
    #[arg(long, value_enum, default_value = "other")]
    sched: Sched,
    /// SCHED_FIFO priority.
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(1..=99))]
    priority: u8,
    /// Wait strategy.
    #[arg(long, value_enum, default_value = "spin")]
    wait: Wait,
    /// Spin margin of sleep-spin (µs).
    #[arg(long, default_value_t = 20)]
    spin_margin_us: u64,
}

impl Loop {
    fn setup(&self) -> LoopSetup {
        LoopSetup {
            core: self.core,
            policy: match self.sched {
                Sched::Other => Policy::Other,
                Sched::Fifo => Policy::Fifo(self.priority),
            },
            wait: match self.wait {
                Wait::Spin => WaitStrategy::Spin,
                Wait::SleepSpin => WaitStrategy::SleepSpin {
                    spin_margin_ns: self.spin_margin_us * 1000,
                },
            },
        }
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "latency-bench",
    about = "nanotrack latency and jitter stages (driven by bench/latency.sh)",
    after_help = "EXIT STATUS\n  0 done\n  1 a stage failed (the reason on stderr)\n  2 bad command line"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// The bare pacing loop: the pacer at 50 µs, no IPC, no controller.
    Pacing {
        /// Seconds to run.
        #[arg(long, default_value_t = 10.0, value_parser = parse_duration)]
        duration: f64,
        /// The period (µs): the loop's 50 by default, another rate's for bench/rate-scan.sh.
        #[arg(long, value_name = "US", default_value_t = 50.0)]
        period_us: f64,
        /// Result directory.
        #[arg(long)]
        out: PathBuf,
        /// Keep this core busy while the loop runs (a spinning thread), as the process
        /// set's controller keeps the RT core: the like-with-like reference of the I/O
        /// process's tick. On this class of VM a second busy vCPU costs the first one
        /// (BENCHMARKS.md, "The bare loop beside a busy RT core").
        #[arg(long)]
        busy_core: Option<usize>,
        /// Scheduling class of the busy core's thread (rt-loop's).
        #[arg(long, value_enum, default_value = "other")]
        busy_sched: Sched,
        #[command(flatten)]
        lp: Loop,
    },
    /// Ping-pong with the loop's payloads; this process pings at 20 kHz, a
    /// child process (`pong`) answers.
    PingPong {
        /// Transport.
        #[arg(long, value_enum)]
        transport: Transport,
        /// Seconds to run.
        #[arg(long, default_value_t = 10.0, value_parser = parse_duration)]
        duration: f64,
        /// Result directory.
        #[arg(long)]
        out: PathBuf,
        /// Core of the pong (the controller's core).
        #[arg(long)]
        pong_core: Option<usize>,
        /// Scheduling class of the pong.
        #[arg(long, value_enum, default_value = "other")]
        pong_sched: Sched,
        #[command(flatten)]
        lp: Loop,
    },
    /// The answering side of `ping-pong` (started by it).
    Pong {
        /// Transport.
        #[arg(long, value_enum)]
        transport: Transport,
        /// Service prefix (iceoryx2) or socket path (uds).
        #[arg(long)]
        endpoint: String,
        #[command(flatten)]
        lp: Loop,
    },
    /// cyclictest at 50 µs on one core.
    Cyclictest {
        /// Seconds to run (whole seconds).
        #[arg(long, default_value_t = 10.0, value_parser = parse_duration)]
        duration: f64,
        /// Result directory.
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        lp: Loop,
    },
    /// The real process set (plant-sim on --core, rt-loop on --rt-core).
    ProcessSet {
        /// Directory of the release binaries.
        #[arg(long, default_value = "target/release")]
        bin: PathBuf,
        /// Settings file of rt-loop and plant-sim.
        #[arg(long, default_value = "config/paper.toml")]
        config: PathBuf,
        /// Seconds to run.
        #[arg(long, default_value_t = 10.0, value_parser = parse_duration)]
        duration: f64,
        /// Result directory.
        #[arg(long)]
        out: PathBuf,
        /// rt-loop's core.
        #[arg(long)]
        rt_core: Option<usize>,
        /// rt-loop's scheduling class.
        #[arg(long, value_enum, default_value = "other")]
        rt_sched: Sched,
        /// Also run the analyzer's live view (in a pseudo-terminal) and `supervisor
        /// watch` beside the set, and measure their CPU (bench/cpu-bill.sh).
        #[arg(long)]
        observers: bool,
        #[command(flatten)]
        lp: Loop,
    },
    /// The plot of bench/rate-scan.sh: lateness percentiles against the rate.
    RatePlot {
        /// The scan's JSON (tools/rate_scan_report.py).
        #[arg(long)]
        input: PathBuf,
        /// Output path without extension (.svg and .png are written).
        #[arg(long)]
        out: PathBuf,
    },
    /// The side-by-side report of the stages in DIR.
    Report {
        /// Result directory of the stages.
        #[arg(long)]
        dir: PathBuf,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Skip the percentile plot.
        #[arg(long)]
        no_plot: bool,
    },
}

fn with_class(lp: &Loop, core: Option<usize>, sched: Sched) -> LoopSetup {
    let mut other = lp.clone();
    other.core = core;
    other.sched = sched;
    other.setup()
}

fn parse_duration(s: &str) -> Result<f64, String> {
    let d: f64 = s.parse().map_err(|e| format!("{s:?}: {e}"))?;
    if d.is_finite() && d > 0.0 && d <= 3600.0 {
        Ok(d)
    } else {
        Err(format!("0 < SECONDS <= 3600, not {s}"))
    }
}

fn run(cli: Cli) -> Result<(), String> {
    let ensure = |dir: &PathBuf| {
        std::fs::create_dir_all(dir).map_err(|e| format!("--out {}: {e}", dir.display()))
    };
    match cli.command {
        Cmd::Pacing {
            duration,
            period_us,
            out,
            busy_core,
            busy_sched,
            lp,
        } => {
            ensure(&out)?;
            if !(period_us.is_finite() && (1.0..=1e6).contains(&period_us)) {
                return Err(format!("--period-us {period_us}: must be 1 to 1000000"));
            }
            let period_ns = (period_us * 1e3).round() as u64;
            let busy = busy_core.map(|core| with_class(&lp, Some(core), busy_sched));
            let s = run_pacing(&lp.setup(), busy.as_ref(), duration, period_ns, &out)?;
            eprintln!("bare_pacing: {}", s.setup);
        }
        Cmd::PingPong {
            transport,
            duration,
            out,
            pong_core,
            pong_sched,
            lp,
        } => {
            ensure(&out)?;
            let pong = with_class(&lp, pong_core, pong_sched);
            let s = run_ping(transport, &lp.setup(), &pong, duration, &out)?;
            eprintln!("{}: {}", s.stage, s.setup);
        }
        Cmd::Pong {
            transport,
            endpoint,
            lp,
        } => {
            run_pong(transport, &endpoint, &lp.setup())?;
        }
        Cmd::Cyclictest { duration, out, lp } => {
            ensure(&out)?;
            let s = cyclictest::run(lp.core.unwrap_or(0), lp.setup().policy, duration, &out)?;
            eprintln!("cyclictest: {}", s.setup);
        }
        Cmd::ProcessSet {
            bin,
            config,
            duration,
            out,
            rt_core,
            rt_sched,
            observers,
            lp,
        } => {
            ensure(&out)?;
            let controller = with_class(&lp, rt_core, rt_sched);
            let s = process_set::run(
                &bin,
                &config,
                &lp.setup(),
                &controller,
                duration,
                observers,
                &out,
            )?;
            eprintln!("process_set: {}", s.setup);
        }
        Cmd::RatePlot { input, out } => {
            let dir = out
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new("."));
            let stem = out
                .file_name()
                .and_then(|s| s.to_str())
                .ok_or_else(|| format!("--out {}: no file name", out.display()))?;
            for p in report::rate_plot(&input, dir, stem)? {
                println!("plot: {}", p.display());
            }
        }
        Cmd::Report { dir, json, no_plot } => {
            let (r, stages) = report::build(&dir)?;
            print!("{}", report::text(&r, &stages));
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&r).map_err(|e| e.to_string())?;
                std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
                println!("json: {}", path.display());
            }
            if !no_plot {
                for p in report::plot(&dir)? {
                    println!("plot: {}", p.display());
                }
            }
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Cmd::Pacing {
        busy_core: Some(busy),
        lp,
        ..
    } = &cli.command
        && lp.core == Some(*busy)
    {
        // A bad command line (exit 2, as clap's own refusals).
        <Cli as clap::CommandFactory>::command()
            .error(
                clap::error::ErrorKind::ArgumentConflict,
                format!("--busy-core {busy}: the loop's own core (--core); the busy core is the other one"),
            )
            .exit();
    }
    bus::iceoryx2::prelude::set_log_level(bus::iceoryx2::prelude::LogLevel::Error);
    app::run("latency-bench", || {
        latency_bench::stages::install_stop_handler().map_err(Fail::failed)?;
        run(cli).map_err(Fail::failed)?;
        Ok(Exit::Ok)
    })
}
