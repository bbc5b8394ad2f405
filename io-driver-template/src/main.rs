//! `io-driver-template`: a hardware I/O driver's process, with the loopback
//! demo device. Copy the crate, replace [`LoopbackDaq`] with your card's
//! [`io_driver_template::Daq`], keep the rest: start-up, loop, safety duties
//! and shutdown are `nanotrack_io::process::run_io_process`.

use app::{Exit, Fail};
use clap::{Parser, ValueEnum};
use io_driver_template::{DaqBackend, LoopbackDaq, Scaling};
use nanotrack_io::process::{EXIT_STATUS_HELP, IoArgs, IoProcess, bad_input, run_io_process};

const AFTER_HELP: &str = "\
DRIVER
  The I/O contract (docs/io-driver.md) is implemented by nanotrack_io::IoLoop: sample
  clock, command validation, hold, timeout -> 0 A and SAFE_STATE, 0 A at shutdown,
  heartbeat. This binary adds a Daq: write_dac (current amplifier), read_adc
  (distance sensor), read_current_monitor (applied current), scaled with
  actuator.current_limit_a = DAC full scale and sensor.range_um = ADC full scale.
  --device loopback is a demo stage (5 µm/A, tau 2 ms, 100 Hz vibration of
  --loopback-vibration-um) so the template runs; samples carry SIMULATED.

";

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Device {
    /// The demo stage between DAC and ADC (no hardware needed).
    Loopback,
}

/// Template of a nanotrack hardware I/O driver (with a loopback demo device):
/// the sample clock of the 20 kHz loop, writing the actuator current to a DAC
/// and reading the distance sensor from an ADC.
#[derive(Debug, Parser)]
#[command(name = "io-driver-template", version, after_long_help = format!("{AFTER_HELP}{EXIT_STATUS_HELP}"))]
struct Cli {
    #[command(flatten)]
    io: IoArgs,

    /// The I/O card.
    #[arg(long, value_enum, default_value_t = Device::Loopback)]
    device: Device,

    /// Loopback: amplitude of the 100 Hz vibration at the stage's output (µm).
    #[arg(long, value_name = "UM", default_value_t = 0.05)]
    loopback_vibration_um: f64,
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    let settings = app::load_settings(&cli.io.config.config)?;
    if !(cli.loopback_vibration_um.is_finite() && cli.loopback_vibration_um >= 0.0) {
        return Err(bad_input(format!(
            "--loopback-vibration-um must be a finite amplitude >= 0 (got {})",
            cli.loopback_vibration_um
        )));
    }
    let scaling = Scaling::new(settings.actuator.current_limit_a, settings.sensor.range_um);
    let backend = match cli.device {
        Device::Loopback => DaqBackend::new(
            LoopbackDaq::new(
                scaling,
                settings.sample_period_s(),
                cli.loopback_vibration_um,
            ),
            scaling,
        ),
    };
    let process = IoProcess {
        program: "io-driver-template",
        backend_summary: format!(
            "device loopback ({} µm vibration), DAC ±{} A, ADC {} µm",
            cli.loopback_vibration_um, scaling.current_full_scale_a, scaling.range_um
        ),
        backend_sample_limit: None,
    };
    run_io_process(process, &cli.io, &settings, backend)
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    bus::iceoryx2::prelude::set_log_level(bus::iceoryx2::prelude::LogLevel::Error);
    app::run("io-driver-template", || run(cli))
}
