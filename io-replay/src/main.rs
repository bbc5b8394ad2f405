//! `io-replay`: an I/O process that replays a recorded disturbance or sensor
//! trace through the plant model (see the library doc). CLI and the trace;
//! start-up, loop and shutdown are `nanotrack_io::process::run_io_process`.

use app::{Exit, Fail};
use clap::{Parser, ValueEnum};
use control::plant_sim::PlantSimulator;
use io_replay::trace::{self, Trace};
use io_replay::{AtEnd, ReplayBackend};
use nanotrack_io::process::{EXIT_STATUS_HELP, IoArgs, IoProcess, bad_input, run_io_process};
use std::path::PathBuf;

const AFTER_HELP: &str = "\
REPLAY
  Sample k reads quantise(clamp(y_k + d[k])): y is the response of the identified
  plant (control's exact-ZOH plant of eq. (1)-(2), as in plant-sim, without its
  disturbance model) to the applied commands, d the trace, range and resolution
  those of [sensor]. The samples carry SIMULATED. Everything else (sample clock,
  command validation, hold, timeout -> 0 A, flags, heartbeat, lockstep, --record,
  --out) is the I/O contract of docs/io-driver.md, as in plant-sim.

TRACES
  --trace FILE            used while the robot servo is off, or always if
                          --trace-servo-on is not given
  --trace-servo-on FILE   used while the applied command carries SERVO_ON; both
                          traces advance together, one sample per tick
  Files: plant-sim --record (.npy, replays disturbance_um), analyzer record (.npy
  or .csv, replays measurement_um: record it with the loop off), a one-column
  .npy or .csv, or a .csv with a header (--column picks the column; default
  disturbance_um, else measurement_um, else the only one). Refused, exit 2: a
  missing or unreadable file, unknown columns, NaN or inf (the sample is named),
  a gap in seq, and a sample rate other than sampling.fs_hz (from time_s, else
  --trace-fs; a file without either is taken at the loop's rate).

  To replay plant-sim's disturbance (servo off and on, longer than the paper
  experiment's 95 s of samples; bench/io-replay.sh does all of this):
    plant-sim --instance rec-off --servo off --duration 110 --record off.npy
    plant-sim --instance rec-on  --servo on  --duration 110 --record on.npy
    ./run.sh --lockstep --io 'target/release/io-replay --trace off.npy
             --trace-servo-on on.npy'      (run.sh adds --pace lockstep)

";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum End {
    /// Start the trace again at its first sample.
    Loop,
    /// End the run (exit 0) after the shorter trace's last sample.
    Stop,
}

/// nanotrack I/O process replaying recorded vibration: the sample clock of the
/// 20 kHz loop, reading the plant model's response to the commands plus a
/// recorded disturbance or sensor trace.
#[derive(Debug, Parser)]
#[command(name = "io-replay", version, after_long_help = format!("{AFTER_HELP}{EXIT_STATUS_HELP}"))]
struct Cli {
    #[command(flatten)]
    io: IoArgs,

    /// The trace (servo off, or both servo states without --trace-servo-on).
    #[arg(long, value_name = "FILE")]
    trace: PathBuf,

    /// The trace while the robot servo is on.
    #[arg(long, value_name = "FILE")]
    trace_servo_on: Option<PathBuf>,

    /// The column to replay (default: disturbance_um, measurement_um or the only column).
    #[arg(long, value_name = "NAME")]
    column: Option<String>,

    /// The traces' sample rate when the files carry no time_s column (must be sampling.fs_hz).
    #[arg(long, value_name = "HZ")]
    trace_fs: Option<f64>,

    /// At the end of a trace: loop, or stop the run cleanly.
    #[arg(long, value_enum, default_value_t = End::Loop)]
    at_end: End,
}

fn load_trace(cli: &Cli, path: &std::path::Path, fs_hz: f64) -> Result<Trace, Fail> {
    let t = trace::load(path, cli.column.as_deref()).map_err(|e| bad_input(e.to_string()))?;
    trace::check_rate(&t, cli.trace_fs, fs_hz).map_err(|e| bad_input(e.to_string()))?;
    if t.recorded_in_closed_loop {
        eprintln!(
            "io-replay: warning: {} was recorded with the loop closed (command_a is not 0): \
             {} contains the loop's response, not only the disturbance",
            path.display(),
            t.column
        );
    }
    Ok(t)
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    let settings = app::load_settings(&cli.io.config.config)?;
    if let Some(fs) = cli.trace_fs
        && !(fs.is_finite() && fs > 0.0)
    {
        return Err(bad_input(format!(
            "--trace-fs must be a positive rate in Hz (got {fs})"
        )));
    }
    let fs = settings.sampling.fs_hz;
    let off = load_trace(&cli, &cli.trace, fs)?;
    let on = match &cli.trace_servo_on {
        Some(p) => Some(load_trace(&cli, p, fs)?),
        None => None,
    };
    let plant = PlantSimulator::new(&settings).map_err(|e| {
        bad_input(format!(
            "{}: cannot build the plant model: {e}",
            cli.io.config.config.display()
        ))
    })?;
    let describe = |t: &Trace| {
        format!(
            "{} ({}, {} samples = {:.1} s)",
            t.path.display(),
            t.column,
            t.values.len(),
            t.values.len() as f64 / fs
        )
    };
    let summary = match &on {
        Some(on) => format!(
            "trace servo off {}, servo on {}, at end {:?}",
            describe(&off),
            describe(on),
            cli.at_end
        ),
        None => format!("trace {}, at end {:?}", describe(&off), cli.at_end),
    };
    let backend = ReplayBackend::new(plant, off.values, on.map(|t| t.values))
        .map_err(|e| bad_input(e.to_string()))?;
    let at_end = match cli.at_end {
        End::Loop => AtEnd::Loop,
        End::Stop => AtEnd::Stop,
    };
    let process = IoProcess {
        program: "io-replay",
        backend_summary: summary,
        backend_sample_limit: (at_end == AtEnd::Stop).then(|| backend.samples_until_end()),
    };
    run_io_process(process, &cli.io, &settings, backend)
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    bus::iceoryx2::prelude::set_log_level(bus::iceoryx2::prelude::LogLevel::Error);
    app::run("io-replay", || run(cli))
}
