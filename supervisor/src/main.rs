//! `supervisor`: the operator console of nanotrack (a thin CLI over the `supervisor`
//! library; the exit statuses are `app::Exit`, listed in `--help`).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use app::{Exit, Fail, InstanceArg};
use bus::{ExcitationKind, Mode};
use clap::{Args, Parser, Subcommand, ValueEnum};
use supervisor::Request;
use supervisor::console::{self, EXIT_STATUS_HELP};

/// nanotrack supervisor: sends mode requests to the rt-loop through a guarded state
/// machine, shows the status and health of rt-loop, plant-sim and analyzer.
#[derive(Debug, Parser)]
#[command(name = "supervisor", version, after_long_help = EXIT_STATUS_HELP)]
struct Cli {
    #[command(flatten)]
    instance: InstanceArg,

    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Mode, currents, counters, timing and process health (exit 5 if rt-loop is not running).
    Status {
        /// One JSON object (mode, actuator_current_a, deadline_misses, telemetry_drops,
        /// processes.{rt_loop,io,analyzer}.{alive,pid,state,heartbeat_age_ms}, ...).
        #[arg(long)]
        json: bool,
    },
    /// Requests a mode; identify needs --excitation.
    Mode {
        /// Target mode.
        #[arg(value_enum)]
        mode: ModeArg,
        #[command(flatten)]
        excitation: ExcitationArgs,
        /// For track/track-peaks: how long to watch a loop in analyze/identify that this
        /// process has not yet seen settled for 1 s.
        #[arg(long, value_name = "MS", default_value_t = 1500,
              value_parser = clap::value_parser!(u64).range(0..=60_000))]
        settle_timeout_ms: u64,
    },
    /// Peak filters on (track → track-peaks) or off (track-peaks → track), or `auto`: find
    /// the disturbance's lines in 0.5 s of the tracking error under C_m (40-300 Hz), design
    /// peak filters for them by the paper's rule, gate the candidate (stable sampled loop,
    /// modulus margin ≥ peak_design.min_modulus_margin), print the lines, the filters and
    /// the predicted rms, and switch the design in (rt-loop proves it again; a refused
    /// design changes nothing). `auto` needs the loop tracking.
    ///
    /// `track`: as `auto`, then each filter goes in tracked (its frequency follows its
    /// line, estimated by a frequency-locked loop on the command) within a range rt-loop
    /// proves first (±25 %, narrowed to ±12, 6, 3 % where it refuses; never past halfway
    /// to a neighbour); with `--watch S` the filters are followed for S seconds and printed
    /// beside the spectrum's peaks. `supervisor status` shows them afterwards.
    Peaks {
        #[arg(value_enum)]
        state: PeaksArg,
        /// Config the set runs with (auto, track: the loop the design is made on).
        #[arg(long, default_value = "config/paper.toml")]
        config: std::path::PathBuf,
        /// track: follow the filters for this many seconds (of sample time) after the switch.
        #[arg(long, value_name = "S", default_value_t = 0.0)]
        watch: f64,
    },
    /// Robot servo on or off (simulation: a flag rt-loop passes to plant-sim).
    Servo {
        #[arg(value_enum)]
        state: OnOff,
    },
    /// Live status lines until Ctrl-C; reports deaths within ~20 ms and commands the safe
    /// state where it can.
    Watch {
        /// Milliseconds between status lines (health is polled every 20 ms regardless).
        #[arg(long, value_name = "MS", default_value_t = 500,
              value_parser = clap::value_parser!(u64).range(10..=3_600_000))]
        interval_ms: u64,
    },
    /// After a trip: once the reading is in range and the mover has settled, starts the
    /// loop again bumplessly (C_30 from 0 A, then the mode); refused with the reason while
    /// the trip's cause persists.
    Arm {
        /// The mode to start (default: the mode that tripped).
        #[arg(long, value_enum)]
        mode: Option<ModeArg>,
        /// How long to wait for the trip's cause to go before refusing (ms).
        #[arg(long, value_name = "MS", default_value_t = 5_000,
              value_parser = clap::value_parser!(u64).range(0..=600_000))]
        wait_ms: u64,
    },
    /// The paper's experiment on the running set: vibration analysis (C_30, servo off
    /// and on), tracking (C_m, C_mp), sensitivity at 100/150 Hz, closed-loop
    /// identification; prints paper against measured. Tracking rows are judged on the
    /// 100 ms blocks no stall touched (the whole-window figure beside them); a trip is
    /// re-armed and its phase repeated (at most twice). Exit 0: every figure within
    /// tolerance; 1: a judged figure out of tolerance, or a step failed (the controller or
    /// the software); 3: the machine gave the loop too little clean time to judge (under
    /// half the blocks clean); 5: the set is not running (or its telemetry stopped); 6:
    /// stopped by SIGINT, SIGTERM, SIGHUP or SIGQUIT. Every wait has a deadline, and
    /// every stop (error, deadline, signal) leaves the loop in analyze (C_30, excitation
    /// off), or off (0 A) where analyze is refused; a second signal waits for that.
    ///
    /// `experiment identify` runs only the identification with C_60 (issue 15): a
    /// log-spaced first pass, then passes dense around every mode the preliminary fit
    /// found (at most 60 s of sample time), P̂ with its uncertainty at every line, the
    /// fit of eq. (1)-(2), and notches proposed from the fitted modes (never switched in);
    /// prints each fitted mode against the config's plant (Table I) and the fitted table
    /// with 95 % intervals. Exit 0: every mode, the delay and the fit within the targets
    /// (1 %, 25 %, 10 %, 1 dB / 5°); 1: one is not; 5 and 6 as for `paper`.
    Experiment {
        /// Which experiment.
        #[arg(value_enum)]
        which: ExperimentArg,
        /// Config the set runs with (for the models the estimates are compared to).
        #[arg(long, default_value = "config/paper.toml")]
        config: std::path::PathBuf,
        /// Write the table as JSON here (paper: c30_off_nm, c30_on_nm, cm_nm, cmp_nm,
        /// s_drop_100_db, s_drop_150_db, plant_fit_max_db, ...; both: fitted_modes,
        /// fitted_delay_s, fit_max_db, fit_max_deg, lines, proposed_notches).
        #[arg(long, value_name = "FILE")]
        json: Option<std::path::PathBuf>,
        /// Write the report and the measured figures here (paper: report.md, Fig. 4, 5,
        /// 9, 10; identify: identify.md, Fig. 4, plant.toml with the fitted `[plant]`,
        /// and each pass's record identify-pass-K.npy for `analyzer identify`).
        #[arg(long, value_name = "DIR")]
        report: Option<std::path::PathBuf>,
        /// auto-peaks: switch the filters in tracked and follow the lines (a window to 1 s
        /// past the end of a configured sweep), then C_m and the configured C_mp where the
        /// lines came to rest; the JSON gains `tracking`.
        #[arg(long)]
        track: bool,
        /// autotune: estimate d̂ = e/S and make every prediction on this fitted `[plant]`
        /// (the plant.toml that `experiment identify --report DIR` writes) instead of the
        /// config's; the JSON's `plant` names it.
        #[arg(long, value_name = "FILE")]
        plant: Option<std::path::PathBuf>,
    },
    /// Removes what dead processes of this instance left in shared memory
    /// (iceoryx2 dead-node cleanup); run before starting a set.
    Cleanup,
    /// Asks the live analyzer's flight recorder to write the seconds around now to its
    /// event directory (<UTC>-snapshot.mcap); prints the file (exit 5: no live analyzer,
    /// 1: it runs no flight recorder).
    Snapshot,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ExperimentArg {
    /// The sequence of the paper (Sec. III-B, III-C, V).
    Paper,
    /// Automatic peak filters (issue 22), robot servo on: C_m, the configured C_mp, then
    /// the lines found in 0.5 s of C_m's error, designed, gated and switched in.
    AutoPeaks,
    /// Disturbance-aware autotuning (issue 20), robot servo on: the configured C_mp, the
    /// disturbance under C_m, the search over the crossover and γ of eq. (4)-(7) with
    /// peak filters on the lines, the chosen controller switched in (reverted if worse
    /// than predicted by more than autotune.revert_above_predicted, 10 %, or worse than the configured one).
    Autotune,
    /// Only the identification with C_60, the fit and the notch proposal (issue 15).
    Identify,
}

#[derive(Debug, Args)]
struct ExcitationArgs {
    /// Excitation signal (sent with the mode request).
    #[arg(long, value_enum, value_name = "KIND", requires_all = ["amplitude_um", "band"])]
    excitation: Option<KindArg>,
    /// Amplitude in µm: per line (multisine), peak (chirp), rms (noise).
    #[arg(long, value_name = "A", requires = "excitation", allow_negative_numbers = true,
          value_parser = console::parse_amplitude)]
    amplitude_um: Option<f64>,
    /// Band LO,HI in Hz (0 < LO < HI; the rt-loop checks HI against Nyquist).
    #[arg(long, value_name = "LO,HI", requires = "excitation", allow_hyphen_values = true,
          value_parser = console::parse_band)]
    band: Option<(f64, f64)>,
    /// Lines of a multisine (default 40; at most bus::request_limits::MAX_EXCITATION_LINES).
    #[arg(long, value_name = "N", requires = "excitation")]
    lines: Option<u32>,
    /// Seed of the random phases / noise (default 1).
    #[arg(
        long,
        value_name = "N",
        requires = "excitation",
        allow_negative_numbers = true
    )]
    seed: Option<u64>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ModeArg {
    Off,
    Identify,
    Analyze,
    Track,
    TrackPeaks,
}

impl ModeArg {
    fn mode(self) -> Mode {
        match self {
            ModeArg::Off => Mode::Off,
            ModeArg::Identify => Mode::Identify,
            ModeArg::Analyze => Mode::Analyze,
            ModeArg::Track => Mode::Track,
            ModeArg::TrackPeaks => Mode::TrackPeaks,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum KindArg {
    Multisine,
    Chirp,
    Noise,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PeaksArg {
    On,
    Off,
    Auto,
    Track,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OnOff {
    On,
    Off,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    app::run("supervisor", || run(cli))
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    // Started by a launcher (run.sh): die with it.
    if !realtime::launcher::die_with_parent_or_exit("supervisor") {
        return Ok(Exit::Failed);
    }
    // iceoryx2's own warnings (e.g. "no config file loaded") only with IOX2_LOG_LEVEL set.
    bus::iceoryx2::prelude::set_log_level_from_env_or(bus::iceoryx2::prelude::LogLevel::Error);
    let instance = cli.instance.instance.as_str();
    let code = match cli.command {
        Command::Status { json } => console::status(instance, json),
        Command::Mode {
            mode,
            excitation,
            settle_timeout_ms,
        } => {
            let mut request = Request::mode(mode.mode());
            if let (Some(kind), Some(amplitude), Some(band)) = (
                excitation.excitation,
                excitation.amplitude_um,
                excitation.band,
            ) {
                let kind = match kind {
                    KindArg::Multisine => ExcitationKind::Multisine,
                    KindArg::Chirp => ExcitationKind::Chirp,
                    KindArg::Noise => ExcitationKind::Noise,
                };
                let mut settings =
                    console::excitation(kind, amplitude, band, excitation.seed.unwrap_or(1));
                settings.lines = excitation.lines.unwrap_or(0);
                request = request.with_excitation(settings);
            }
            console::request(instance, request, Duration::from_millis(settle_timeout_ms))
        }
        Command::Peaks {
            state: PeaksArg::Auto,
            config,
            ..
        } => peaks_auto(instance, &config, None)?,
        Command::Peaks {
            state: PeaksArg::Track,
            config,
            watch,
        } => peaks_auto(instance, &config, Some(watch))?,
        Command::Peaks { state, .. } => console::request(
            instance,
            Request::peak_filters(matches!(state, PeaksArg::On)),
            console::DEFAULT_SETTLE_TIMEOUT,
        ),
        Command::Servo { state } => console::request(
            instance,
            Request::robot_servo(matches!(state, OnOff::On)),
            console::DEFAULT_SETTLE_TIMEOUT,
        ),
        Command::Watch { interval_ms } => {
            let stop = Arc::new(AtomicBool::new(false));
            realtime::signals::StopSignals::install_with(Arc::clone(&stop), true)
                .map_err(|e| Fail::failed(format!("cannot install the signal handler: {e}")))?;
            console::watch(instance, Duration::from_millis(interval_ms), &stop)
        }
        Command::Arm { mode, wait_ms } => arm(
            instance,
            mode.map(ModeArg::mode),
            Duration::from_millis(wait_ms),
        ),
        Command::Experiment {
            which,
            config,
            json,
            report,
            track,
            plant,
        } => {
            if track && !matches!(which, ExperimentArg::AutoPeaks) {
                return Err(Fail::bad_input(
                    "--track goes with `experiment auto-peaks` only".to_owned(),
                ));
            }
            if plant.is_some() && !matches!(which, ExperimentArg::Autotune) {
                return Err(Fail::bad_input(
                    "--plant goes with `experiment autotune` only".to_owned(),
                ));
            }
            experiment(
                instance,
                which,
                &config,
                json.as_deref(),
                report.as_deref(),
                track,
                plant.as_deref(),
            )?
        }
        Command::Cleanup => cleanup(instance)?,
        Command::Snapshot => snapshot(instance)?,
    };
    Ok(code)
}

fn connect(instance: &str) -> Result<supervisor::Supervisor, Fail> {
    supervisor::Supervisor::connect(instance).map_err(|e| Fail::new(e.exit(), e.to_string()))
}

fn arm(instance: &str, mode: Option<Mode>, wait: Duration) -> Exit {
    let mut sup = match supervisor::Supervisor::connect(instance) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("supervisor: {e}");
            return e.exit();
        }
    };
    match supervisor::arm::arm(&mut sup, mode, wait) {
        Ok(armed) => {
            let trip = armed.trip.map_or_else(
                || "no trip was latched".to_owned(),
                |(cause, seq)| {
                    format!(
                        "the trip ({}) at sample {seq} is cleared",
                        cause.map_or_else(|| "unknown cause".to_owned(), |c| format!("{c:?}"))
                    )
                },
            );
            println!(
                "armed: {trip}; C_30 from sample {}, {} from sample {}",
                armed.analyze_seq,
                armed.mode.as_str(),
                armed.effective_seq
            );
            Exit::Ok
        }
        Err(refusal) => {
            eprintln!("supervisor: arm: {refusal}");
            refusal.code.exit()
        }
    }
}

/// `supervisor snapshot`: one request on the analyzer's results service.
fn snapshot(instance: &str) -> Result<Exit, Fail> {
    let b = bus::Bus::open(instance, bus::Role::Tool)?;
    let client = b
        .analysis_client()
        .map_err(|e| Fail::bus(format!("results service: {e}")))?;
    let id = u64::from(std::process::id()) << 20 | u64::from(bus::monotonic_ns() as u32 >> 12);
    let request = bus::AnalysisRequest::new(id, bus::AnalysisKind::Snapshot);
    let pending = client
        .send_copy(request)
        .map_err(|e| Fail::bus(format!("cannot send the snapshot request: {e:?}")))?;
    if pending.number_of_server_connections() == 0 {
        return Err(Fail::not_running(format!(
            "no live analyzer serves {} (start `analyzer live`)",
            b.instance().analysis_service_name()
        )));
    }
    let end = std::time::Instant::now() + Duration::from_secs(2);
    loop {
        match pending.receive() {
            Ok(Some(r)) if r.payload().request_id == id => {
                let r = *r.payload();
                if r.status() == Ok(bus::AnalysisStatus::Ok) {
                    println!(
                        "supervisor: the flight recorder writes the window around seq {} to {}",
                        r.last_seq,
                        r.message()
                    );
                    return Ok(Exit::Ok);
                }
                return Err(Fail::failed(format!("snapshot refused: {}", r.message())));
            }
            Ok(_) => {}
            Err(e) => return Err(Fail::bus(format!("receiving the answer failed: {e:?}"))),
        }
        if std::time::Instant::now() >= end {
            return Err(Fail::not_running(
                "no answer from the analyzer within 2 s (outcome unknown)",
            ));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn cleanup(instance: &str) -> Result<Exit, Fail> {
    let b = bus::Bus::open(instance, bus::Role::Tool)?;
    let report = b
        .cleanup_dead_nodes()
        .map_err(|e| Fail::bus(format!("cleanup failed: {e}")))?;
    if !report.removed.is_empty() {
        eprintln!(
            "supervisor: removed {} dead node(s) of instance {instance} and their shared memory",
            report.removed.len()
        );
    }
    Ok(Exit::Ok)
}

fn experiment(
    instance: &str,
    which: ExperimentArg,
    config: &std::path::Path,
    json: Option<&std::path::Path>,
    report: Option<&std::path::Path>,
    track: bool,
    plant: Option<&std::path::Path>,
) -> Result<Exit, Fail> {
    use supervisor::experiment;
    let settings = app::load_settings(config)?;
    // A fitted plant that cannot be read or is invalid is refused before anything moves.
    let plant_model = match plant {
        None => supervisor::autotune::PlantModel::Configured,
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| Fail::bad_input(format!("--plant {}: {e}", path.display())))?;
            supervisor::autotune::PlantModel::fitted(
                &settings,
                &text,
                &format!("{}", path.display()),
            )
            .map_err(|e| Fail::bad_input(format!("--plant {e}")))?
        }
    };
    let ident_config = ident::IdentConfig::default();
    let mut sup = connect(instance)?;
    // A stop signal ends the sequence at its next wait; the loop is then left in a safe
    // mode before the process ends (a second signal waits for that, a third cuts).
    let signals = realtime::signals::StopSignals::install(false)
        .map_err(|e| Fail::failed(format!("cannot install the signal handlers: {e}")))?;
    let started = std::time::Instant::now();
    let mut log = |line: &str| {
        eprintln!(
            "experiment [{:6.1} s] {line}",
            started.elapsed().as_secs_f64()
        )
    };
    let stopped = |e: experiment::ExperimentError| {
        signals.allow_cut();
        let exit = match e {
            experiment::ExperimentError::Telemetry(_) => Exit::NotRunning,
            experiment::ExperimentError::Interrupted(_) => Exit::Interrupted,
            _ => Exit::Failed,
        };
        Fail::new(exit, format!("experiment stopped: {e}"))
    };
    if let ExperimentArg::Autotune = which {
        let outcome = supervisor::autotune::run(
            &mut sup,
            &settings,
            &plant_model,
            &control::autotune::AutotuneRules::from_settings(&settings),
            Some(std::sync::Arc::clone(signals.flag())),
            &mut log,
        )
        .map_err(stopped)?;
        signals.allow_cut();
        let results = &outcome.results;
        let text = supervisor::autotune::render(results, &settings);
        print!("{text}");
        if let Some(path) = json {
            write_json(path, results)?;
        }
        if let Some(dir) = report {
            supervisor::autotune::write_report(&outcome, &settings, &text, dir)
                .map_err(|e| Fail::failed(e.to_string()))?;
        }
        return Ok(if results.reverted {
            Exit::Failed
        } else {
            Exit::Ok
        });
    }
    if let ExperimentArg::AutoPeaks = which {
        let flag = Some(std::sync::Arc::clone(signals.flag()));
        let outcome = if track {
            supervisor::tracking::run(&mut sup, &settings, flag, &mut log)
        } else {
            supervisor::auto_peaks::run(&mut sup, &settings, flag, &mut log)
        }
        .map_err(stopped)?;
        signals.allow_cut();
        let results = &outcome.results;
        print!("{}", supervisor::auto_peaks::render(results));
        if let Some(path) = json {
            write_json(path, results)?;
        }
        if let Some(dir) = report {
            supervisor::auto_peaks::write_report(&outcome, &settings, dir)
                .map_err(|e| Fail::failed(e.to_string()))?;
        }
        // The design must help and be what it predicted; tracked, it must have followed
        // the lines from before a configured sweep began and beaten C_m at rest.
        let ok = match &results.tracking {
            Some(t) => !t.sweep_began_before && results.auto_nm <= results.baseline_nm,
            None => {
                results.auto_nm <= results.baseline_nm
                    && (results.auto_nm / results.predicted_nm - 1.0).abs() <= 0.1
            }
        };
        return Ok(if ok { Exit::Ok } else { Exit::Failed });
    }
    if let ExperimentArg::Identify = which {
        let outcome = supervisor::identify::run(
            &mut sup,
            &settings,
            &ident_config,
            Some(std::sync::Arc::clone(signals.flag())),
            &mut log,
        )
        .map_err(stopped)?;
        signals.allow_cut();
        let text = supervisor::identify::render(&outcome.results);
        print!("{text}");
        if let Some(path) = json {
            write_json(path, &outcome.results)?;
        }
        if let Some(dir) = report {
            supervisor::identify::write_report(&outcome.identified, &text, &settings, dir)
                .map_err(|e| Fail::failed(e.to_string()))?;
            eprintln!(
                "supervisor: identification report written to {}",
                dir.join("identify.md").display()
            );
        }
        return Ok(if outcome.results.all_ok {
            Exit::Ok
        } else {
            Exit::Failed
        });
    }
    let outcome = experiment::run(
        &mut sup,
        &settings,
        &experiment::Durations::default(),
        &ident_config,
        Some(std::sync::Arc::clone(signals.flag())),
        &mut log,
    )
    .map_err(stopped)?;
    // the loop is in analyze: from here a third signal may cut the report
    signals.allow_cut();
    print!("{}", experiment::render_table(&outcome.results));
    if let Some(path) = json {
        write_json(path, &outcome.results)?;
    }
    if let Some(dir) = report {
        let extra = format!(
            "Instance `{instance}`, {:.0} s of wall-clock time; every duration of the sequence is counted in samples at 20 kHz.",
            started.elapsed().as_secs_f64()
        );
        let path = experiment::write_report(&outcome, &settings, dir, &extra)
            .map_err(|e| Fail::failed(e.to_string()))?;
        eprintln!("supervisor: report written to {}", path.display());
    }
    Ok(match outcome.results.verdict {
        experiment::Verdict::Pass => Exit::Ok,
        experiment::Verdict::OutOfTolerance => Exit::Failed,
        experiment::Verdict::Machine => Exit::Machine,
    })
}

/// Writes `value` as pretty JSON (atomically: a reader never sees half a file).
fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> Result<(), Fail> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Fail::failed(format!("{}: {e}", path.display())))?;
    recfile::files::write_atomically(path, text + "\n")
        .map_err(|e| Fail::bad_input(format!("{}: {e}", path.display())))
}

/// `supervisor peaks auto`, and `peaks track` (`watch_s` given).
fn peaks_auto(
    instance: &str,
    config: &std::path::Path,
    watch_s: Option<f64>,
) -> Result<Exit, Fail> {
    if let Some(watch) = watch_s
        && !(watch.is_finite() && (0.0..=3600.0).contains(&watch))
    {
        return Err(Fail::bad_input(format!(
            "--watch {watch}: seconds from 0 to 3600"
        )));
    }
    let settings = app::load_settings(config)?;
    let mut sup = connect(instance)?;
    let mode = sup
        .wait_for_heartbeats(std::time::Duration::from_secs(2))
        .mode();
    if !matches!(mode, Some(bus::Mode::Track | bus::Mode::TrackPeaks)) {
        return Err(Fail::failed(format!(
            "peaks auto finds the lines under C_m: the loop must be tracking (it is in {})",
            mode.map_or("an unknown mode", bus::Mode::as_str)
        )));
    }
    if let Some(watch) = watch_s {
        let mut log = |line: &str| eprintln!("peaks track: {line}");
        let samples = (watch * settings.sampling.fs_hz).round() as u64;
        let report = supervisor::tracking::peaks_track(&mut sup, &settings, samples, &mut log)
            .map_err(|e| Fail::failed(e.to_string()))?;
        println!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
        return Ok(Exit::Ok);
    }
    let mut log = |line: &str| eprintln!("peaks auto: {line}");
    let designed = supervisor::auto_peaks::peaks_auto(&mut sup, &settings, &mut log)
        .map_err(|e| Fail::failed(e.to_string()))?;
    println!(
        "{}",
        serde_json::to_string_pretty(&designed).unwrap_or_default()
    );
    Ok(Exit::Ok)
}
