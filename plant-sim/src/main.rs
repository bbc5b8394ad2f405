//! `plant-sim`: the I/O process of nanotrack with the simulated plant.
//! CLI, start-up (everything is allocated here), exit codes; the loop is
//! `plant_sim::IoLoop`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::{Parser, ValueEnum};
use control::Settings;
use control::plant_sim::PlantSimulator;
use plant_sim::record::Recorder;
use plant_sim::timing::{HlogLoggers, create_hlogs, table_path};
use plant_sim::{IoConfig, IoLoop, IoPorts, RunEnd, SimBackend};
use realtime::environment::{EnvReport, Plan};
use realtime::pacing::WaitStrategy;
use realtime::setup::{Policy, RtSetup};

const AFTER_HELP: &str = "\
PACING
  realtime  One sample every T = 1/f_s (50 µs) on absolute deadlines. At tick k the
            command answering sample k-1 is applied if it has arrived; otherwise the
            last applied command is held (counted as missing, flag COMMAND_LATE).
            After io.command_timeout_periods periods without a valid command the
            current is forced to 0 A and samples carry SAFE_STATE until commands come
            back. Between ticks the command port is polled (--wait), so a command is
            picked up as soon as it arrives; with sleep-spin nothing is picked up while
            asleep, so the measured round trip is at least T - margin.
  lockstep  Publish sample k, busy-poll until the command answering k arrives, then
            step. Runs as fast as the controller answers; the result depends only on
            the seed and the commands, never on timing (bit-identical runs). Waits up
            to --connect-timeout for a controller to connect first; a sample left
            unanswered for --lockstep-timeout forces 0 A and exits with status 1.

COMMANDS
  Every command is validated before use: a non-finite current or |current_a| above
  actuator.current_limit_a is refused (counted, treated as missing, first one
  reported on stderr) and never applied. A command with command_flags::SAFE_STATE
  applies 0 A. The robot servo starts as --servo and then follows
  command_flags::SERVO_ON of the applied command. Stale commands (answering an older
  sample) are ignored and counted late. Of several answers to one sample the newest
  valid one is applied in realtime pace, the first one in lockstep.

SAMPLE FLAGS (sensor_flags)
  1 OUT_OF_RANGE  the plant is outside the sensor range (reading clamped)
  2 SAFE_STATE    0 A forced (command timeout, or requested by the command)
  4 SERVO_ON      robot servo on
  16 SIMULATED    always set by plant-sim
  32 COMMAND_LATE the answer to the previous sample was not there at the tick
  64 LOCKSTEP     --pace lockstep: no sample clock (the controller applies no
                  sensor timeout)

HEARTBEAT
  IoStatus on status/io every 2000 samples (10 Hz) with counters and p50/p99/p99.9/
  max of the sampling period, the round trip (sample time -> command received) and
  the latency (command published -> received), built in slices between ticks.

OUTPUT
  --out DIR      writes DIR/plant-sim-period.hlog (tags lateness = wake-up minus
                 deadline, period = interval between sample times),
                 DIR/plant-sim-round_trip.hlog (tags round_trip = command received
                 minus sample time, reaction = command published minus the grid
                 deadline of the oldest sample it is the first reaction to),
                 DIR/plant-sim-latency.hlog
                 (HdrHistogram interval logs, 1 s intervals, values in ns) and
                 DIR/plant-sim-timing.txt (p50, p90, p99, p99.9, p99.99, max).
  --record FILE  NPY v1.0 file, float64 ('<f8'), C order, shape (N, 5); columns:
                 seq, measured_um, applied_current_a, z_um (true position), flags
                 (sensor_flags bits). The buffer is allocated at start-up for
                 --samples (or --duration x f_s) rows, so one of them is required.

EXIT STATUS
  0  the requested samples were published, or SIGINT/SIGTERM (clean shutdown:
     0 A, last heartbeat, files written); a second signal exits at once with 1
  1  lockstep controller timeout, or writing an output file failed
  2  bad command line, config (the message names the field), bus (invalid
     instance name, contract version mismatch, a second I/O process) or output path";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Pace {
    /// One sample per period on absolute deadlines (the real-time sample clock).
    Realtime,
    /// Wait for each answer before the next sample: deterministic, as fast as possible.
    Lockstep,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum OnOff {
    On,
    Off,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Sched {
    /// SCHED_FIFO at --priority.
    Fifo,
    /// SCHED_OTHER (nice 0).
    Other,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Wait {
    /// Busy-poll the whole period (one core at 100 %, lowest lateness).
    Spin,
    /// Sleep until deadline - --spin-margin-us, then busy-poll.
    SleepSpin,
}

/// nanotrack I/O process with the simulated plant: the sample clock of the
/// 20 kHz loop. Publishes sensor samples, applies the controller's commands,
/// reports on status/io. A hardware I/O driver implements the same contract.
#[derive(Debug, Parser)]
#[command(name = "plant-sim", version, after_long_help = AFTER_HELP)]
struct Cli {
    /// Settings file (TOML; every key required).
    #[arg(long, value_name = "PATH", default_value = "config/paper.toml")]
    config: PathBuf,

    /// Bus instance name (1-32 characters [A-Za-z0-9_-], starting with a letter or digit).
    #[arg(long, value_name = "NAME", default_value = bus::DEFAULT_INSTANCE)]
    instance: String,

    /// Sample clock: real time at f_s, or lockstep with the controller (details in --help).
    #[arg(long, value_enum, default_value_t = Pace::Realtime)]
    pace: Pace,

    /// Stop after N samples.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    samples: Option<u64>,

    /// Stop after SECONDS of sample time (SECONDS x f_s samples; with --samples the smaller).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,

    /// Disturbance seed (overrides disturbance.seed of the config).
    #[arg(long, value_name = "N")]
    seed: Option<u64>,

    /// Robot servo until the first command is applied (then command_flags::SERVO_ON rules).
    #[arg(long, value_enum, default_value_t = OnOff::Off)]
    servo: OnOff,

    /// Pin the loop to this CPU core.
    #[arg(long, value_name = "N")]
    core: Option<usize>,

    /// Scheduling policy of the loop thread (a refused step warns and runs on).
    #[arg(long, value_enum, default_value_t = Sched::Other)]
    sched: Sched,

    /// SCHED_FIFO priority (with --sched fifo).
    #[arg(long, value_name = "P", default_value_t = 80,
          value_parser = clap::value_parser!(u8).range(1..=99))]
    priority: u8,

    /// How to wait between ticks (realtime pace).
    #[arg(long, value_enum, default_value_t = Wait::Spin)]
    wait: Wait,

    /// With --wait sleep-spin: wake this long before each deadline and busy-poll.
    #[arg(long, value_name = "US", default_value_t = 20)]
    spin_margin_us: u64,

    /// Lockstep: give up when a sample is not answered within SECONDS.
    #[arg(long, value_name = "SECONDS", default_value_t = 2.0)]
    lockstep_timeout: f64,

    /// Lockstep: wait this long for a controller to connect before sample 1.
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    connect_timeout: f64,

    /// Write timing interval logs and the percentile table into DIR (created if needed).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,

    /// Record every sample into FILE (NPY, layout in --help); needs --samples or --duration.
    #[arg(long, value_name = "FILE.npy")]
    record: Option<PathBuf>,

    /// No start-up banner, environment warnings, exit summary or table.
    #[arg(long)]
    quiet: bool,
}

/// A start-up failure: message and exit status.
struct Fail(u8, String);

fn bad_input(msg: impl Into<String>) -> Fail {
    Fail(2, msg.into())
}

fn seconds_ns(name: &str, s: f64) -> Result<u64, Fail> {
    if !(s.is_finite() && s > 0.0) {
        return Err(bad_input(format!(
            "--{name} must be a positive number of seconds (got {s})"
        )));
    }
    Ok((s * 1e9) as u64)
}

fn load_settings(cli: &Cli) -> Result<Settings, Fail> {
    let path = &cli.config;
    let text = std::fs::read_to_string(path)
        .map_err(|e| bad_input(format!("cannot read config {}: {e}", path.display())))?;
    let mut settings = Settings::from_toml_str(&text)
        .map_err(|e| bad_input(format!("{}: {e}", path.display())))?;
    if let Some(seed) = cli.seed {
        settings.disturbance.seed = seed;
    }
    Ok(settings)
}

/// Samples to run: the smaller of --samples and --duration × f_s.
fn sample_limit(cli: &Cli, settings: &Settings) -> Result<Option<u64>, Fail> {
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

fn register_signals(stop: &Arc<AtomicBool>) -> Result<(), Fail> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    for sig in [SIGINT, SIGTERM] {
        // A second signal while shutting down exits at once (status 1).
        signal_hook::flag::register_conditional_shutdown(sig, 1, Arc::clone(stop))
            .and_then(|_| signal_hook::flag::register(sig, Arc::clone(stop)))
            .map_err(|e| Fail(1, format!("cannot install the signal handlers: {e}")))?;
    }
    Ok(())
}

struct Outputs {
    out_dir: Option<PathBuf>,
    loggers: Option<HlogLoggers>,
}

fn run(cli: Cli) -> Result<u8, Fail> {
    let start_ns = realtime::monotonic_ns();
    let stop = Arc::new(AtomicBool::new(false));
    register_signals(&stop)?;

    // ---- settings and command line ------------------------------------------------------
    let settings = load_settings(&cli)?;
    let max_samples = sample_limit(&cli, &settings)?;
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

    // ---- bus and simulator --------------------------------------------------------------
    let bus =
        bus::Bus::open(&cli.instance, bus::Role::PlantSim).map_err(|e| bad_input(e.to_string()))?;
    let ports = IoPorts::open(&bus).map_err(|e| {
        let me = std::process::id() as i32;
        let other = bus.peers().ok().and_then(|peers| {
            peers.into_iter().find(|p| {
                p.role == Some(bus::Role::PlantSim)
                    && p.state == bus::PeerState::Alive
                    && p.pid != Some(me)
            })
        });
        match other {
            Some(p) => bad_input(format!(
                "instance {} already has an I/O process (pid {}): {e}",
                cli.instance,
                p.pid.map_or("?".to_string(), |pid| pid.to_string())
            )),
            None => bad_input(e.to_string()),
        }
    })?;
    ports.warm_up().map_err(|e| bad_input(e.to_string()))?;
    let sim = PlantSimulator::new(&settings).map_err(|e| {
        bad_input(format!(
            "{}: cannot build the plant simulator: {e}",
            cli.config.display()
        ))
    })?;
    let cfg = IoConfig {
        start_ns,
        ..IoConfig::from_settings(&settings, cli.servo == OnOff::On)
    };
    let mut io = IoLoop::new(SimBackend::new(sim), ports, cfg);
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
            "[plant-sim instance {}, pace {:?}, wait {:?}, seed {}]",
            cli.instance, cli.pace, cli.wait, settings.disturbance.seed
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
        eprintln!("plant-sim: {w}");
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
            eprintln!("plant-sim: warning: {w}");
        }
        eprintln!(
            "plant-sim: instance {}, pace {}, {} Hz, seed {}, servo {}, {}, {}, pid {}",
            cli.instance,
            match cli.pace {
                Pace::Realtime => format!("realtime ({strategy})"),
                Pace::Lockstep => "lockstep".to_string(),
            },
            settings.sampling.fs_hz,
            settings.disturbance.seed,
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
                    "plant-sim: lockstep: no controller connected to instance {} within {} s",
                    cli.instance, cli.connect_timeout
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
            "plant-sim: lockstep: no command answering sample {seq} within {} s: actuator \
             current forced to 0 A",
            cli.lockstep_timeout
        );
    }
    let last = io.shutdown();
    let mut status = match end {
        RunEnd::Samples | RunEnd::Signal => 0,
        RunEnd::ControllerTimeout { .. } => 1,
    };
    if let Err(e) = write_outputs(&cli, &io, outputs) {
        eprintln!("plant-sim: {e}");
        status = 1;
    }
    if !cli.quiet {
        let c = io.counters();
        eprintln!(
            "plant-sim: {} after {} samples ({}): commands received {}, applied {}, missing {}, \
             late {}, duplicate {}, refused {}; safe-state entries {}; deadline misses {}; \
             heartbeats {}; actuator {} A",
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
            c.safe_state_entries,
            c.deadline_misses,
            c.status_published,
            last.actuator_current_a
        );
    }
    Ok(status)
}

fn write_outputs(cli: &Cli, io: &IoLoop<SimBackend>, outputs: Outputs) -> Result<(), String> {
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
            "# plant-sim timing, instance {}, {} samples; values in µs\n\
             # lateness = tick wake-up - deadline; period = interval between sample times;\n\
             # round_trip = command received - sample time; latency = command received - published;\n\
             # reaction = command published - grid deadline of the oldest sample it first reacts to\n\
             # commands received {} applied {} missing {} late {} refused {}; deadline misses {}\n{table}",
            cli.instance,
            io.seq(),
            c.commands_received,
            c.commands_applied,
            c.commands_missing,
            c.commands_late,
            c.commands_refused,
            c.deadline_misses,
        );
        let path = table_path(dir);
        if let Err(e) = std::fs::write(&path, text) {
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

fn write_record(path: &Path, rec: &Recorder) -> Result<(), String> {
    let f = std::fs::File::create(path).map_err(|e| format!("writing {}: {e}", path.display()))?;
    rec.write_npy(std::io::BufWriter::new(f))
        .map_err(|e| format!("writing {}: {e}", path.display()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // iceoryx2 warns at start-up that no config file was loaded (defaults are used).
    bus::iceoryx2::prelude::set_log_level(bus::iceoryx2::prelude::LogLevel::Error);
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(Fail(code, msg)) => {
            eprintln!("plant-sim: {msg}");
            ExitCode::from(code)
        }
    }
}
