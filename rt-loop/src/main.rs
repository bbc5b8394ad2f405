//! `rt-loop`: start-up (config, ports, RT setup), then the RT thread and the
//! control thread. Exit status (`app::Exit`): 0 on a clean stop (SIGINT, SIGTERM,
//! SIGHUP, SIGQUIT, --duration), 2 on bad input (config, instance name, contract
//! version), 1 when the design is refused (unstable) or start-up fails, 4 when the
//! bus fails.

use app::{ConfigArg, Exit, Fail, InstanceArg};
use clap::{Parser, ValueEnum};
use control::loop_controller::{LoopController, Mode, ModeChange};
use realtime::clock::{MonotonicClock, monotonic_ns};
use realtime::pacing::WaitStrategy;
use realtime::setup::{Policy, RtSetup};
use realtime::timing::{HlogWriter, TimingSet, interval_channel};
use rt_loop::control_thread::{ControlThread, RequestValidator};
use rt_loop::handoff;
use rt_loop::shared::SharedStatus;
use rt_loop::task::{RtParams, RtPorts, RtTask, TIMING_NAMES};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::time::SystemTime;

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Sched {
    /// SCHED_FIFO at --priority.
    Fifo,
    /// SCHED_OTHER (at the nice value it was started with).
    Other,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum Wait {
    /// Busy-poll for the next sample (one full core).
    Spin,
    /// Sleep until --spin-margin-us before the next sample is due, then poll.
    SleepSpin,
}

/// The safety behaviour and the exit statuses, for `--help`.
const AFTER_HELP: &str = "\
SAFETY
  No sensor sample for rt_loop.sensor_timeout_periods periods: a 0 A command (SAFE_STATE) is
  published, reported on stderr; samples back within rt_loop.sensor_loss_trip_periods: resumed,
  later: the loop trips to off (latched). A reading out of the sensor range, flagged
  OUT_OF_RANGE or not finite trips to off in the same step (its answer is already 0 A); one
  flagged SENSOR_FAULT likewise. More than 4 samples missing from the sensor stream (a stall
  longer than the 2048-sample queue) trips too: the filters cannot run over samples never
  seen. Samples whose seq is not above the last one answered are not answered. Trip causes
  (status, events): out-of-range, invalid-sample, sensor-lost, sensor-gap, sensor-fault; a
  trip latches mode off until `supervisor arm`.

EXIT STATUS
  0  clean stop: SIGINT, SIGTERM, SIGHUP, SIGQUIT or --duration (timing files written; a
     second signal waits for them, a third exits at once with 1)
  1  the design is refused (a sampled loop is unstable, e.g. K_i = 1.38e4, or its modulus
     margin is below peak_design.min_modulus_margin), the I/O process runs at another sample
     rate or current limit (at start-up or when it appears; nothing is applied with it), or
     start-up failed
     (RT thread, signal handler, writing the timing table), or an internal error: a panic on
     any thread stops the process with a message naming the thread (the timing logs written
     so far are kept; the I/O process drives 0 A after its command timeout)
  2  bad input: command line, config (the message names the field), instance name, contract
     version mismatch or another rt-loop on the instance, --out path
  4  the bus failed (an iceoryx2 node, service or port could not be created)";

#[derive(Parser, Debug)]
#[command(
    name = "rt-loop",
    version,
    about = "nanotrack rt-loop: the 20 kHz controller. Reacts to every sensor sample of the I/O \
             process (plant-sim or a hardware driver) with an actuator command; modes off, \
             identify (C_60 + excitation), analyze (C_30), track (C_m), track-peaks (C_mp).",
    long_about = None,
    after_help = AFTER_HELP
)]
struct Cli {
    #[command(flatten)]
    config: ConfigArg,
    #[command(flatten)]
    instance: InstanceArg,
    /// Mode at start (the loop always starts in `off` unless told).
    #[arg(long, default_value = "off")]
    mode: String,
    /// Core to pin the RT thread to.
    #[arg(long)]
    core: Option<usize>,
    /// Scheduling class of the RT thread.
    #[arg(long, value_enum, default_value = "fifo")]
    sched: Sched,
    /// SCHED_FIFO priority (1..=99).
    #[arg(long, default_value_t = 80)]
    priority: u8,
    /// Wait strategy of the RT thread.
    #[arg(long, value_enum, default_value = "spin")]
    wait: Wait,
    /// Spin margin of `sleep-spin` (µs).
    #[arg(long, default_value_t = 20)]
    spin_margin_us: u64,
    /// Write timing logs (*.hlog) and the percentile table here at exit.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    duration: Option<f64>,
    /// Do not lock memory (mlockall).
    #[arg(long)]
    no_mlock: bool,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    app::run("rt-loop", || run(cli))
}

/// "another rt-loop" when a port of the role is held by a live one.
fn port_fail(bus: &bus::Bus, e: bus::BusError) -> Fail {
    app::taken_by_peer(bus, bus::Role::RtLoop, "an rt-loop", e)
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    // A panic on any thread stops the process (exit 1) with a message that
    // names the thread; the loop never runs on without its RT thread.
    rt_loop::shared::install_panic_hook();
    let test_panic = rt_loop::shared::PanicHook::from_env();
    // Started by a launcher (run.sh): die with it (SIGTERM: the clean stop).
    if !realtime::launcher::die_with_parent_or_exit("rt-loop") {
        return Ok(Exit::Failed);
    }
    let settings = app::load_settings(&cli.config.config)?;
    let Some(initial_mode) = Mode::parse(&cli.mode) else {
        return Err(Fail::bad_input(format!(
            "--mode: unknown mode `{}` (off, identify, analyze, track, track-peaks)",
            cli.mode
        )));
    };
    if initial_mode == Mode::Identify {
        return Err(Fail::bad_input(
            "--mode identify needs an excitation: start in off and request it from the supervisor",
        ));
    }
    if cli.priority == 0 || cli.priority > 99 {
        return Err(Fail::bad_input(format!(
            "--priority must be 1..=99 (got {})",
            cli.priority
        )));
    }
    if cli.duration.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
        return Err(Fail::bad_input(
            "--duration must be a positive number of seconds",
        ));
    }

    // The design must be proven before anything drives the actuator: every
    // sampled loop stable, its modulus margin at the configured floor
    // (`Settings::build`, the one discretisation everything below uses).
    let built = match settings.build() {
        Ok(b) => b,
        Err(e) => return Err(Fail::failed(e.to_string())),
    };

    let bus = bus::Bus::open(&cli.instance.instance, bus::Role::RtLoop)?;
    match bus.cleanup_dead_nodes() {
        Ok(report) if !report.removed.is_empty() => {
            eprintln!(
                "rt-loop: removed {} dead node(s) of an earlier run",
                report.removed.len()
            );
        }
        Ok(_) => {}
        Err(e) => eprintln!("rt-loop: warning: dead-node cleanup failed: {e}"),
    }
    let (server, status, events, histograms) = match (
        bus.mode_server(),
        bus.rt_status_publisher(),
        bus.event_publisher(),
        bus.timing_histogram_publisher(),
    ) {
        (Ok(s), Ok(p), Ok(e), Ok(h)) => (s, p, e, h),
        (Err(e), _, _, _) | (_, Err(e), _, _) | (_, _, Err(e), _) | (_, _, _, Err(e)) => {
            return Err(port_fail(&bus, e));
        }
    };
    // An I/O process of another sample rate or current limit: refused
    // before the RT thread answers a single sample (its last heartbeat is
    // the service's history); one that starts later is refused by the
    // control thread within 10 ms.
    let io_expectation = rt_loop::control_thread::IoExpectation::from_settings(&settings);
    let io_status = bus.io_status_subscriber()?;
    // A running I/O process hands its last heartbeat to a new subscriber
    // with its next publish (10 Hz): wait that long for it.
    let io_running = matches!(bus.liveness(bus::Role::Io), Ok(bus::Liveness::Alive { .. }));
    let wait_until = monotonic_ns() + if io_running { 300_000_000 } else { 0 };
    loop {
        let (mut seen, mut io_mismatch) = (false, None);
        let _ = io_status.drain(|s| {
            seen = true;
            if io_mismatch.is_none() {
                io_mismatch = io_expectation.check(s).err();
            }
        });
        if let Some(why) = io_mismatch {
            return Err(Fail::failed(why));
        }
        if seen || monotonic_ns() >= wait_until {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }

    let mut controller = LoopController::from_built(&settings, &built);
    if initial_mode != Mode::Off {
        controller.change_mode(ModeChange {
            mode: initial_mode,
            excitation: control::excitation::Excitation::Off,
        });
    }
    let validator = RequestValidator::new(&settings, &built);

    let template = match TimingSet::from_names(&TIMING_NAMES) {
        Ok(t) => t,
        Err(e) => return Err(Fail::failed(format!("timing: {e:?}"))),
    };
    let start_ns = monotonic_ns();
    let start_wall = SystemTime::now();
    let (recorder, collector) = interval_channel(&template, 1_000_000_000, start_ns);
    let mut hlogs = Vec::new();
    if let Some(dir) = &cli.out {
        if let Err(e) = std::fs::create_dir_all(dir) {
            return Err(Fail::bad_input(format!("--out {}: {e}", dir.display())));
        }
        for name in TIMING_NAMES {
            let path = dir.join(format!("rt-loop-{name}.hlog"));
            // Written as .NAME.partial, renamed when the log is complete.
            let file = match recfile::files::PartialFile::create(&path) {
                Ok(f) => f,
                Err(e) => return Err(Fail::bad_input(format!("{}: {e}", path.display()))),
            };
            match HlogWriter::new(
                file,
                start_ns,
                start_wall,
                Some(&format!("[rt-loop {name}, ns]")),
            ) {
                Ok(w) => hlogs.push((name.to_owned(), w)),
                Err(e) => return Err(Fail::bad_input(format!("{}: {e}", path.display()))),
            }
        }
    }

    let shared = Arc::new(SharedStatus::default());
    // SIGINT, SIGTERM, SIGHUP, SIGQUIT: the clean stop; a second signal
    // waits for the timing files, a third cuts (`realtime::signals`).
    let stop = Arc::new(AtomicBool::new(false));
    if let Err(e) = realtime::signals::StopSignals::install_with(Arc::clone(&stop), true) {
        return Err(Fail::failed(format!(
            "cannot install the signal handler: {e}"
        )));
    }
    let (control_end, rt_end) = handoff::channel();
    let wait = match cli.wait {
        Wait::Spin => WaitStrategy::Spin,
        Wait::SleepSpin => WaitStrategy::SleepSpin {
            spin_margin_ns: cli.spin_margin_us.saturating_mul(1000),
        },
    };
    let params = RtParams {
        test_panic_on_request: test_panic.rt_on_request,
        ..RtParams::from_settings(&settings, wait)
    };
    let setup = RtSetup {
        core: cli.core,
        policy: match cli.sched {
            Sched::Fifo => Policy::Fifo(cli.priority),
            Sched::Other => Policy::Other,
        },
        lock_memory: !cli.no_mlock,
        prefault_stack_kib: 256,
    };
    let env = realtime::environment::EnvReport::read();
    for warning in env.warnings(&realtime::environment::Plan {
        fifo_spin: matches!(cli.sched, Sched::Fifo) && matches!(cli.wait, Wait::Spin),
        sleeps: matches!(cli.wait, Wait::SleepSpin),
        rt_core: cli.core,
    }) {
        eprintln!("rt-loop: warning: {warning}");
    }

    // iceoryx2 ports of the allocation-free flavour belong to the thread that
    // made them: the RT thread opens its own node and ports, then reports
    // whether start-up succeeded before it enters the loop.
    let rt_shared = Arc::clone(&shared);
    let instance = cli.instance.instance.clone();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), bus::BusError>>();
    let rt_thread = std::thread::Builder::new()
        // its own name: the main thread (the control thread) carries the
        // process name `rt-loop`, and `strace -p` / `chrt -p` need this one
        .name("rt-loop-rt".into())
        .stack_size(1 << 20)
        .spawn(move || {
            // `finished` (and `rt_failed` on a panic) when this thread ends,
            // however it ends.
            let _exit = rt_loop::shared::RtThreadExit(Arc::clone(&rt_shared));
            let opened = bus::Bus::open(&instance, bus::Role::RtLoop).and_then(|rt_bus| {
                Ok((
                    rt_bus.sensor_subscriber()?,
                    rt_bus.command_publisher()?,
                    rt_bus.telemetry_publisher()?,
                    rt_bus,
                ))
            });
            let (sensor, command, telemetry, _rt_bus) = match opened {
                Ok(p) => p,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let ports = RtPorts {
                sensor,
                command,
                telemetry,
            };
            let task = RtTask::new(
                controller,
                ports,
                rt_end,
                Arc::clone(&rt_shared),
                recorder,
                params,
                MonotonicClock,
            );
            let report = setup.apply();
            for warning in report.warnings() {
                eprintln!("rt-loop: warning: {warning}");
            }
            // For the outside witness of stolen time (/proc/<pid>/task/<tid>).
            let tid = rustix::thread::gettid().as_raw_nonzero().get();
            rt_shared
                .rt_tid
                .store(u32::try_from(tid).unwrap_or(0), Relaxed);
            let _ = ready_tx.send(Ok(()));
            drop(ready_tx);
            task.run().finish();
        });
    let rt_thread = match rt_thread {
        Ok(t) => t,
        Err(e) => return Err(Fail::failed(format!("cannot start the RT thread: {e}"))),
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            let _ = rt_thread.join();
            return Err(port_fail(&bus, e));
        }
        Err(_) => return Err(Fail::failed("the RT thread died during start-up")),
    }
    eprintln!(
        "rt-loop: instance {}, mode {}, {} Hz, wait {}, started",
        cli.instance.instance,
        initial_mode.as_str(),
        settings.sampling.fs_hz,
        params.wait
    );

    // This (control) thread never runs on the RT core.
    let off_core = realtime::setup::keep_off_core(cli.core);
    if off_core.is_refused() {
        eprintln!("rt-loop: warning: {off_core}");
    }

    let control = ControlThread {
        server,
        status,
        events,
        rt_core: cli.core.and_then(|c| i32::try_from(c).ok()).unwrap_or(-1),
        events_published: 0,
        stall_reports: (0, 1),
        handoff: control_end,
        shared: Arc::clone(&shared),
        validator,
        collector,
        histograms: rt_loop::histograms::HistogramPublisher::new(histograms, TIMING_NAMES.len()),
        hlogs: rt_loop::control_thread::Hlogs(hlogs),
        totals: template.empty_clone(),
        started_ns: start_ns,
        accepted: 0,
        rejected: 0,
        status_seq: 0,
        test_panic_on_request: test_panic.control_on_request,
        io_status,
        io_expectation,
        proof: None,
        stop_requested: stop,
        deadline_ns: cli.duration.map(|d| start_ns + (d * 1e9) as u64),
    };
    // A panic of the control thread (this one) is caught here so that the
    // RT thread is stopped and the process exits like for any panic; the
    // timing logs were flushed as the control thread's state was dropped.
    let control_shared = Arc::clone(&shared);
    let totals = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| control.run()));
    let control_panicked = totals.is_err();
    if control_panicked {
        control_shared.stop.store(true, Relaxed);
    }
    let rt_panicked = rt_thread.join().is_err();
    let failed = rt_panicked
        || control_panicked
        || rt_loop::shared::PANICKED.load(Relaxed)
        || shared.io_refused.load(Relaxed);
    let Ok(totals) = totals else {
        // The run's totals went with the control thread: no table.
        eprintln!(
            "rt-loop: stopped by an internal error on the control thread (reported above); \
             the timing logs hold what was measured until then"
        );
        return Ok(Exit::Failed);
    };
    if failed && !shared.io_refused.load(Relaxed) {
        eprintln!(
            "rt-loop: stopped by an internal error (a panic, reported above){}; the timing \
             logs hold what was measured until then",
            if rt_panicked {
                ": the RT thread is gone, no command follows (the I/O process drives 0 A \
                 after its command timeout)"
            } else {
                ""
            }
        );
    }

    let table = totals.percentiles();
    eprintln!(
        "rt-loop: stopped after {} cycles; deadline misses {} (of them caught up after a stall {}), \
         sensor gaps {}, telemetry drops {}, I/O process restarts {}",
        shared.cycles.load(Relaxed),
        shared.deadline_misses.load(Relaxed),
        shared.caught_up.load(Relaxed),
        shared.sensor_gaps.load(Relaxed),
        shared.telemetry_drops.load(Relaxed),
        shared.io_restarts.load(Relaxed)
    );
    let stalls = shared.stalls.load(Relaxed);
    eprintln!(
        "rt-loop: stalls {stalls} (the plant not driven by a fresh answer: {:.3} ms in all, the longest {:.3} ms; \
         the I/O side drove 0 A in {} of them){}",
        shared.stall_total_ns.load(Relaxed) as f64 * 1e-6,
        shared.stall_max_ns.load(Relaxed) as f64 * 1e-6,
        shared.stalls_io_zero.load(Relaxed),
        match shared.events_dropped.load(Relaxed) {
            0 => String::new(),
            n => format!("; {n} event(s) dropped (ring full)"),
        }
    );
    eprint!("{table}");
    if let Some(dir) = &cli.out {
        let path = dir.join("rt-loop-timing.txt");
        if let Err(e) = recfile::files::write_atomically(&path, table.to_string()) {
            return Err(Fail::failed(format!("{}: {e}", path.display())));
        }
    }
    if failed {
        return Ok(Exit::Failed);
    }
    Ok(Exit::Ok)
}
