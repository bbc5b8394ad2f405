//! The start-up, run and shutdown of an I/O process around any [`IoBackend`]:
//! what `plant-sim`, `io-replay` and a hardware driver built from
//! `io-driver-template` share, so that each binary only builds its backend.
//!
//! [`IoArgs`] are the common command-line options (flatten them into the
//! binary's clap parser); [`run_io_process`] loads nothing itself: the caller
//! loads the settings ([`app::load_settings`]), builds its backend (a refused
//! file or device is an exit-2 [`Fail`] before anything is opened on the bus),
//! and hands both over. Then, in this order: bus and ports (a contract version
//! mismatch or a second I/O process of the instance is refused, exit 2; a bus
//! that fails otherwise, exit 4), the
//! loop with everything preallocated, the `--out` loggers, the real-time set-up
//! (pinning, policy, `mlockall`), the initial heartbeat, the loop
//! (`realtime` or `lockstep`), and the clean shutdown ([`IoLoop::shutdown`]:
//! 0 A, a last heartbeat with `SAFE_STATE`, files written). Exit statuses are
//! documented in [`EXIT_STATUS_HELP`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use app::{ConfigArg, Exit, Fail, InstanceArg};
use clap::ValueEnum;
use control::Settings;
use realtime::environment::{EnvReport, Plan};
use realtime::pacing::WaitStrategy;
use realtime::setup::{Policy, RtSetup};

use crate::backend::IoBackend;
use crate::record::Recorder;
use crate::report::set_program_name;
use crate::timing::{HlogLoggers, create_hlogs, table_path};
use crate::{IoConfig, IoLoop, IoPorts, RunEnd};

/// The exit statuses of every I/O process built on [`run_io_process`].
pub const EXIT_STATUS_HELP: &str = "\
EXIT STATUS
  0  the requested samples were published, or SIGINT/SIGTERM/SIGHUP/SIGQUIT (clean
     shutdown: 0 A, last heartbeat, files written, each complete under its own name);
     a second signal waits for the 0 A and the files; a third one, once the 0 A is
     driven, exits at once with 1.
     Started with NANOTRACK_PARENT_PID (run.sh), the process gets SIGTERM when
     that launcher dies, and does not start if it is gone already
  1  lockstep controller timeout, or writing an output file failed
  2  bad command line, config (the message names the field), input file or
     device, instance name, contract version mismatch, a second I/O process of the
     instance, or output path
  4  the bus failed (an iceoryx2 node, service or port could not be created)";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
/// How the sample clock runs.
pub enum Pace {
    /// One sample per period on absolute deadlines (the real-time sample clock).
    Realtime,
    /// Wait for each answer before the next sample: deterministic, as fast as possible.
    Lockstep,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
/// A switch.
pub enum OnOff {
    /// On.
    On,
    /// Off.
    Off,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
/// Scheduling policy of the loop thread.
pub enum Sched {
    /// SCHED_FIFO at --priority.
    Fifo,
    /// SCHED_OTHER (at the nice value it was started with).
    Other,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
/// How the loop waits between ticks.
pub enum Wait {
    /// Busy-poll the whole period (one core at 100 %, lowest lateness).
    Spin,
    /// Sleep until deadline - --spin-margin-us, then busy-poll.
    SleepSpin,
}

/// The command-line options every I/O process shares (`#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct IoArgs {
    // --config
    #[command(flatten)]
    pub config: ConfigArg,

    // --instance
    #[command(flatten)]
    pub instance: InstanceArg,

    /// Sample clock: real time at f_s, or lockstep with the controller (details in --help).
    #[arg(long, value_enum, default_value_t = Pace::Realtime)]
    pub pace: Pace,

    /// Stop after N samples.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    pub samples: Option<u64>,

    /// Stop after SECONDS of sample time (SECONDS x f_s samples; with --samples the smaller).
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,

    /// Robot servo until the first command is applied (then CommandFlags::SERVO_ON rules).
    #[arg(long, value_enum, default_value_t = OnOff::Off)]
    pub servo: OnOff,

    /// Pin the loop to this CPU core.
    #[arg(long, value_name = "N")]
    pub core: Option<usize>,

    /// Scheduling policy of the loop thread (a refused step warns and runs on).
    #[arg(long, value_enum, default_value_t = Sched::Other)]
    pub sched: Sched,

    /// SCHED_FIFO priority (with --sched fifo).
    #[arg(long, value_name = "P", default_value_t = 80,
          value_parser = clap::value_parser!(u8).range(1..=99))]
    pub priority: u8,

    /// How to wait between ticks (realtime pace).
    #[arg(long, value_enum, default_value_t = Wait::Spin)]
    pub wait: Wait,

    /// With --wait sleep-spin: wake this long before each deadline and busy-poll.
    #[arg(long, value_name = "US", default_value_t = 20)]
    pub spin_margin_us: u64,

    /// Lockstep: give up when a sample is not answered within SECONDS.
    #[arg(long, value_name = "SECONDS", default_value_t = 2.0)]
    pub lockstep_timeout: f64,

    /// Lockstep: wait this long for a controller to connect before sample 1.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    pub connect_timeout: f64,

    /// Write timing interval logs and the percentile table into DIR (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,

    /// Record every sample into FILE (.npy or .csv, layout in --help); needs --samples or --duration.
    #[arg(long, value_name = "FILE.npy")]
    pub record: Option<PathBuf>,

    /// No start-up banner, environment warnings, exit summary or table.
    #[arg(long)]
    pub quiet: bool,
}

/// An exit-2 failure (bad input).
pub fn bad_input(msg: impl Into<String>) -> Fail {
    Fail::bad_input(msg)
}

fn seconds_ns(name: &str, s: f64) -> Result<u64, Fail> {
    if !(s.is_finite() && s > 0.0) {
        return Err(bad_input(format!(
            "--{name} must be a positive number of seconds (got {s})"
        )));
    }
    Ok((s * 1e9) as u64)
}

/// Samples to run: the smaller of `--samples` and `--duration` × f_s.
pub fn sample_limit(cli: &IoArgs, settings: &Settings) -> Result<Option<u64>, Fail> {
    let from_duration = match cli.duration {
        Some(d) => {
            seconds_ns("duration", d)?;
            let n = (d * settings.sampling.fs_hz).round();
            if n < 1.0 {
                return Err(bad_input(format!(
                    "--duration {d} s is shorter than one sample period"
                )));
            }
            Some(n as u64)
        }
        None => None,
    };
    Ok(match (cli.samples, from_duration) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    })
}

/// SIGINT, SIGTERM, SIGHUP and SIGQUIT set `stop` (`realtime::signals`):
/// a hardware driver killed by a hang-up drives 0 A too. No signal cuts the
/// process before the shutdown has driven 0 A (a hardware driver's DAC would
/// keep its last current); after it, the second signal (run.sh's SIGTERM
/// after a Ctrl-C's SIGINT) still waits for the files, a third cuts.
fn register_signals() -> Result<realtime::signals::StopSignals, Fail> {
    realtime::signals::StopSignals::install(false)
        .map_err(|e| Fail::failed(format!("cannot install the signal handlers: {e}")))
}

/// What a binary tells [`run_io_process`] besides its options and backend.
#[derive(Debug, Clone)]
pub struct IoProcess {
    /// The program name in messages, reports and `--out` file names.
    pub program: &'static str,
    /// What the start-up banner says about the backend (e.g. `seed 1`, the trace).
    pub backend_summary: String,
    /// A limit of the backend on the samples to run (e.g. a trace that stops at
    /// its end); the run ends at the smallest of this, `--samples` and `--duration`.
    pub backend_sample_limit: Option<u64>,
}

struct Outputs {
    out_dir: Option<PathBuf>,
    loggers: Option<HlogLoggers>,
}

/// Runs an I/O process: bus, loop, real-time set-up, run, shutdown (module doc).
/// Returns the exit status; `Err` is a start-up failure (print it, exit with it).
pub fn run_io_process<B: IoBackend>(
    process: IoProcess,
    cli: &IoArgs,
    settings: &Settings,
    backend: B,
) -> Result<Exit, Fail> {
    let start_ns = realtime::monotonic_ns();
    set_program_name(process.program);
    let program = process.program;
    // Started by a launcher (run.sh): die with it (SIGTERM: the clean stop).
    let binding = realtime::launcher::die_with_parent();
    if let realtime::launcher::ParentBinding::LauncherGone { .. } = binding {
        return Err(Fail::failed(binding.message().unwrap_or_default()));
    }
    if let Some(m) = binding.message() {
        eprintln!("{program}: {m}");
    }
    let signals = register_signals()?;
    let stop: Arc<AtomicBool> = Arc::clone(signals.flag());

    // ---- settings and command line ------------------------------------------------------
    let max_samples = match (sample_limit(cli, settings)?, process.backend_sample_limit) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    };
    let answer_timeout_ns = seconds_ns("lockstep-timeout", cli.lockstep_timeout)?;
    let connect_timeout_ns = seconds_ns("connect-timeout", cli.connect_timeout)?;
    let strategy = match cli.wait {
        Wait::Spin => WaitStrategy::Spin,
        Wait::SleepSpin => WaitStrategy::SleepSpin {
            spin_margin_ns: cli.spin_margin_us.saturating_mul(1000),
        },
    };
    let recorder = match (&cli.record, max_samples) {
        (None, _) => None,
        (Some(path), None) => {
            return Err(bad_input(format!(
                "--record {} needs --samples or --duration (the buffer is allocated at start-up)",
                path.display()
            )));
        }
        (Some(_), Some(n)) => {
            Some(Recorder::with_capacity(n).map_err(|e| bad_input(e.to_string()))?)
        }
    };
    if let Some(path) = &cli.record {
        // refused at start-up, not after the run
        recfile::Format::from_path(path).map_err(|e| bad_input(format!("--record {e}")))?;
    }
    if let Some(path) = &cli.record
        && let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        return Err(bad_input(format!(
            "--record {}: directory {} does not exist",
            path.display(),
            dir.display()
        )));
    }

    // ---- bus and loop -------------------------------------------------------------------
    let instance = cli.instance.instance.as_str();
    let bus = bus::Bus::open(instance, bus::Role::Io)?;
    let ports = IoPorts::open(&bus)
        .map_err(|e| app::taken_by_peer(&bus, bus::Role::Io, "an I/O process", e))?;
    ports.warm_up()?;
    let cfg = IoConfig {
        start_ns,
        ..IoConfig::from_settings(settings, cli.servo == OnOff::On)
    };
    let mut io = IoLoop::new(backend, ports, cfg);
    if let Some(r) = recorder {
        io.set_recorder(r);
    }

    // ---- outputs (logger threads start before the RT set-up: they inherit nothing) ------
    let mut outputs = Outputs {
        out_dir: None,
        loggers: None,
    };
    if let Some(dir) = &cli.out {
        std::fs::create_dir_all(dir)
            .map_err(|e| bad_input(format!("--out {}: {e}", dir.display())))?;
        let comment = format!(
            "[{program} instance {}, pace {:?}, wait {:?}, {}]",
            instance, cli.pace, cli.wait, process.backend_summary
        );
        let (recorders, loggers) = create_hlogs(dir, &comment, Duration::from_secs(1))
            .map_err(|e| bad_input(format!("--out {}: {e}", dir.display())))?;
        io.set_hlogs(recorders);
        outputs.out_dir = Some(dir.clone());
        outputs.loggers = Some(loggers);
    }

    // ---- real-time set-up ---------------------------------------------------------------
    let policy = match cli.sched {
        Sched::Fifo => Policy::Fifo(cli.priority),
        Sched::Other => Policy::Other,
    };
    let rt = RtSetup {
        core: cli.core,
        policy,
        lock_memory: true,
        prefault_stack_kib: 256,
    }
    .apply();
    for w in rt.warnings() {
        eprintln!("{program}: {w}");
    }
    if !rt.step("lock-memory").is_some_and(|s| s.is_applied()) {
        io.prefault();
    }
    if !cli.quiet {
        let plan = Plan {
            fifo_spin: cli.sched == Sched::Fifo,
            sleeps: cli.pace == Pace::Realtime && cli.wait == Wait::SleepSpin,
            rt_core: cli.core,
        };
        for w in EnvReport::read().warnings(&plan) {
            eprintln!("{program}: warning: {w}");
        }
        eprintln!(
            "{program}: instance {}, pace {}, {} Hz, {}, servo {}, {}, {}, pid {}",
            instance,
            match cli.pace {
                Pace::Realtime => format!("realtime ({strategy})"),
                Pace::Lockstep => "lockstep".to_string(),
            },
            settings.sampling.fs_hz,
            process.backend_summary,
            if cli.servo == OnOff::On { "on" } else { "off" },
            policy,
            max_samples.map_or("until SIGINT/SIGTERM".to_string(), |n| format!(
                "{n} samples"
            )),
            std::process::id()
        );
    }
    io.publish_initial_status();

    // ---- the loop (no allocation from here to the shutdown) -----------------------------
    let end = match cli.pace {
        Pace::Realtime => io.run_realtime(strategy, max_samples, &stop),
        Pace::Lockstep => {
            if io.wait_for_controller(connect_timeout_ns, &stop) {
                io.run_lockstep(answer_timeout_ns, max_samples, &stop)
            } else if stop.load(std::sync::atomic::Ordering::Relaxed) {
                RunEnd::Signal
            } else {
                eprintln!(
                    "{program}: lockstep: no controller connected to instance {} within {} s",
                    instance, cli.connect_timeout
                );
                RunEnd::ControllerTimeout { seq: 0 }
            }
        }
    };

    // ---- shutdown -----------------------------------------------------------------------
    if let RunEnd::ControllerTimeout { seq } = end
        && seq > 0
    {
        eprintln!(
            "{program}: lockstep: no command answering sample {seq} within {} s: actuator \
             current forced to 0 A",
            cli.lockstep_timeout
        );
    }
    let last = io.shutdown();
    // 0 A is driven: from here a third signal may cut the file writing short.
    signals.allow_cut();
    let mut status = match end {
        RunEnd::Samples | RunEnd::Signal => Exit::Ok,
        RunEnd::ControllerTimeout { .. } => Exit::Failed,
    };
    if let Err(e) = write_outputs(program, cli, &io, outputs) {
        eprintln!("{program}: {e}");
        status = Exit::Failed;
    }
    if !cli.quiet {
        let c = io.counters();
        eprintln!(
            "{program}: {} after {} samples ({}): commands received {}, applied {}, missing {}, \
             late {}, duplicate {}, refused {}, early safe requests {}; safe-state entries {}; \
             deadline misses {}; heartbeats {}; actuator {} A",
            match end {
                RunEnd::Samples => "done",
                RunEnd::Signal => "stopped by signal",
                RunEnd::ControllerTimeout { .. } => "controller timeout",
            },
            io.seq(),
            c.samples_published,
            c.commands_received,
            c.commands_applied,
            c.commands_missing,
            c.commands_late,
            c.commands_duplicate,
            c.commands_refused,
            c.early_safe_requests,
            c.safe_state_entries,
            c.deadline_misses,
            c.status_published,
            last.actuator_current_a
        );
    }
    Ok(status)
}

fn write_outputs<B: IoBackend>(
    program: &str,
    cli: &IoArgs,
    io: &IoLoop<B>,
    outputs: Outputs,
) -> Result<(), String> {
    let mut first_err: Option<String> = None;
    if let Some(loggers) = outputs.loggers
        && let Err(e) = loggers.join()
    {
        first_err.get_or_insert(e);
    }
    let table = io.timing().table();
    if let Some(dir) = &outputs.out_dir {
        let c = io.counters();
        let text = format!(
            "# {program} timing, instance {}, {} samples; values in µs\n\
             # lateness = tick wake-up - deadline; period = interval between sample times;\n\
             # round_trip = command received - sample time; latency = command received - published;\n\
             # reaction = command published - grid deadline of the oldest sample it first reacts to;\n\
             # publish = sample published - sample time\n\
             # commands received {} applied {} missing {} late {} refused {} early-safe {}; deadline misses {}\n{table}",
            cli.instance.instance,
            io.seq(),
            c.commands_received,
            c.commands_applied,
            c.commands_missing,
            c.commands_late,
            c.commands_refused,
            c.early_safe_requests,
            c.deadline_misses,
        );
        let path = table_path(dir);
        if let Err(e) = recfile::files::write_atomically(&path, text) {
            first_err.get_or_insert(format!("writing {}: {e}", path.display()));
        }
    }
    if !cli.quiet {
        eprint!("{table}");
    }
    if let (Some(path), Some(rec)) = (&cli.record, io.recorder()) {
        if let Err(e) = write_record(path, rec) {
            first_err.get_or_insert(e);
        }
        if rec.overflow() > 0 {
            first_err.get_or_insert(format!(
                "--record: {} samples did not fit the buffer",
                rec.overflow()
            ));
        }
    }
    match first_err {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// The record is written under a temporary name and renamed: a reader finds
/// the whole file or none.
fn write_record(path: &Path, rec: &Recorder) -> Result<(), String> {
    rec.write(path)
        .map(|_| ())
        .map_err(|e| format!("writing {e}"))
}
