//! `plant-sim`: the I/O process of nanotrack with the simulated plant.
//! CLI and the simulator; start-up, loop and shutdown are
//! `nanotrack_io::process::run_io_process` (shared with every I/O process).

use app::{Exit, Fail};
use clap::Parser;
use control::plant_sim::PlantSimulator;
use nanotrack_io::process::{EXIT_STATUS_HELP, IoArgs, IoProcess, bad_input, run_io_process};
use plant_sim::SimBackend;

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
  reported on stderr) and never applied. A command with CommandFlags::SAFE_STATE
  applies 0 A. The robot servo starts as --servo and then follows
  CommandFlags::SERVO_ON of the applied command. Stale commands (answering an older
  sample) are ignored and counted late. Of several answers to one sample the newest
  valid one is applied in realtime pace, the first one in lockstep.

SAMPLE FLAGS (bus::SensorFlags)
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
                 DIR/plant-sim-latency.hlog (tags latency = command received
                 minus published, publish = sample published minus sample time)
                 (HdrHistogram interval logs, 1 s intervals, values in ns) and
                 DIR/plant-sim-timing.txt (p50, p90, p99, p99.9, p99.99, max).
  --record FILE  FILE.npy: NPY v1.0, float64 ('<f8'), C order, shape (N, 6); or
                 FILE.csv with a header line naming the columns; columns:
                 seq, measured_um, applied_current_a, z_um (true position), flags
                 (bus::SensorFlags bits), disturbance_um (the output disturbance at the
                 sensor: what it reads at 0 A with the plant at rest, vibration plus
                 sensor noise, before range and quantisation; io-replay plays it
                 back). The buffer is allocated at start-up for --samples (or
                 --duration x f_s) rows, so one of them is required.
";

/// nanotrack I/O process with the simulated plant: the sample clock of the
/// 20 kHz loop. Publishes sensor samples, applies the controller's commands,
/// reports on status/io. A hardware I/O driver implements the same contract
/// (docs/io-driver.md).
#[derive(Debug, Parser)]
#[command(name = "plant-sim", version, after_long_help = format!("{AFTER_HELP}{EXIT_STATUS_HELP}"))]
struct Cli {
    #[command(flatten)]
    io: IoArgs,

    /// Disturbance seed (overrides disturbance.seed of the config).
    #[arg(long, value_name = "N")]
    seed: Option<u64>,
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    let mut settings = app::load_settings(&cli.io.config.config)?;
    if let Some(seed) = cli.seed {
        settings.disturbance.seed = seed;
    }
    let sim = PlantSimulator::new(&settings).map_err(|e| {
        bad_input(format!(
            "{}: cannot build the plant simulator: {e}",
            cli.io.config.config.display()
        ))
    })?;
    let process = IoProcess {
        program: "plant-sim",
        backend_summary: format!("seed {}", settings.disturbance.seed),
        backend_sample_limit: None,
    };
    run_io_process(process, &cli.io, &settings, SimBackend::new(sim))
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    // iceoryx2 warns at start-up that no config file was loaded (defaults are used).
    bus::iceoryx2::prelude::set_log_level(bus::iceoryx2::prelude::LogLevel::Error);
    app::run("plant-sim", || run(cli))
}
