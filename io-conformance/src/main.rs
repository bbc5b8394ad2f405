//! `io-conformance --driver 'COMMAND'`: starts an I/O process, plays the
//! controller and prints one PASS/FAIL line per check of the I/O contract
//! (the phases and checks are in the library doc).

use bus::CommandFlags;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::Duration;

use app::{ConfigArg, Exit, Fail};
use bus::iceoryx2::prelude::*;
use bus::iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use bus::{
    ActuatorCommand, Bus, BusPublisher, BusSubscriber, CONTRACT_ATTRIBUTE_KEY, CONTRACT_VERSION,
    Instance, IoStatus, Role, SensorFlags, SensorSample,
};
use clap::Parser;
use control::Settings;
use io_conformance::{
    Heartbeat, Outcome, Seen, ShutdownSeen, SilentPhase, check_command_echo, check_heartbeat,
    check_host_clock, check_out_of_range, check_sample_clock, check_sequence, check_shutdown,
    check_version, shm_entry_pid,
};
use realtime::monotonic_ns;
use rustix::process::{Pid, Signal, kill_process};

const AFTER_HELP: &str = "\
THE DRIVER
  COMMAND is run by `sh -c 'exec COMMAND --instance NAME'` (so it may hold quoted
  arguments); NAME is unique to this run. It must be an I/O process of the
  contract in docs/io-driver.md running in real time (a lockstep one fails the
  sample clock check). Its stderr goes to a log file, printed when a check fails.

PHASES
  answer    1 s and 10 000 samples (at most 10 s): every sample is answered at once with a weak PD (--kp, --kd) plus
            a dither, so every command differs: sample clock, host clock (the
            sample times are this host's CLOCK_MONOTONIC: the median lag behind
            the receipt within 100 ms, none more than 1 ms in the future),
            heartbeat, sequence numbers, command echo
  silent    no answers for 0.1 s, 2000 sample numbers and 100 samples seen past
            the deadline (at most 5 s; up to 5 attempts if the switch itself was
            not seen): timeout -> 0 A (io.command_timeout_periods)
  drive     a constant --oor-current-a until OUT_OF_RANGE (at most 10 s)
  shutdown  SIGTERM while that current is applied: exit 0 within
            --shutdown-timeout, last heartbeat 0 A with SAFE_STATE, no node,
            service or /dev/shm segment of the instance left
  version   a peer creates the instance's sensor service with contract version
            v(N+1); the driver must exit non-zero naming vN and v(N+1)
  On a bench: the PD must be stabilising for your plant, and --oor-current-a
  drives the actuator open loop to the end of the sensor range; choose both.

EXIT STATUS
  0  every check passed
  1  a check failed (or the driver did not start)
  2  bad command line or config";

/// Conformance suite of nanotrack's I/O contract: starts the I/O process
/// COMMAND, plays the controller, checks the contract.
#[derive(Debug, Parser)]
#[command(name = "io-conformance", version, after_long_help = AFTER_HELP)]
struct Cli {
    /// The I/O process to check (`--instance NAME` is appended).
    #[arg(long, value_name = "COMMAND")]
    driver: String,

    // --config: the settings the driver runs with (period, timeout, current limit, range).
    #[command(flatten)]
    config: ConfigArg,

    /// Largest |applied - sent| current accepted as an echo (A): the DAC's step.
    #[arg(long, value_name = "A", default_value_t = 1e-4)]
    echo_tolerance_a: f64,

    /// The constant current of the out-of-range phase (A).
    #[arg(long, value_name = "A", default_value_t = 0.5)]
    oor_current_a: f64,

    /// Proportional gain of the suite's PD (A/µm).
    #[arg(long, value_name = "A_PER_UM", default_value_t = 0.05)]
    kp: f64,

    /// Derivative gain of the suite's PD (A s/µm).
    #[arg(long, value_name = "A_S_PER_UM", default_value_t = 1e-4)]
    kd: f64,

    /// How long the driver may take to publish its first sample (s).
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    start_timeout: f64,

    /// How long the driver may take to exit after SIGTERM (s).
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    shutdown_timeout: f64,
}

/// The driver process; killed and reaped on drop (also when the suite fails).
struct Driver {
    child: Option<Child>,
    log: PathBuf,
}

impl Driver {
    fn spawn(command: &str, instance: &str, log: &Path) -> Result<Self, String> {
        let stderr = std::fs::File::create(log)
            .map_err(|e| format!("cannot create the driver log {}: {e}", log.display()))?;
        let child = Command::new("sh")
            .arg("-c")
            .arg(format!("exec {command} --instance {instance}"))
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .map_err(|e| format!("cannot start sh -c 'exec {command}': {e}"))?;
        Ok(Self {
            child: Some(child),
            log: log.to_owned(),
        })
    }

    fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// `Some(exit code)` (`None` inside: killed by a signal) once it exited.
    fn exited(&mut self) -> Option<Option<i32>> {
        let child = self.child.as_mut()?;
        match child.try_wait() {
            Ok(Some(status)) => {
                self.child = None;
                Some(status.code())
            }
            _ => None,
        }
    }

    fn signal(&self, sig: Signal) {
        if let Some(c) = &self.child
            && let Some(pid) = Pid::from_raw(c.id() as i32)
        {
            // our own child's pid, not reaped yet
            let _ = kill_process(pid, sig);
        }
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// The controller side of the bus.
struct Controller {
    sensor: BusSubscriber<SensorSample>,
    command: BusPublisher<ActuatorCommand>,
    status: BusSubscriber<IoStatus>,
    bus: Bus,
}

impl Controller {
    fn open(instance: &str) -> Result<Self, String> {
        let bus = Bus::open(instance, Role::RtLoop).map_err(|e| e.to_string())?;
        Ok(Self {
            sensor: bus.sensor_subscriber().map_err(|e| e.to_string())?,
            command: bus.command_publisher().map_err(|e| e.to_string())?,
            status: bus.io_status_subscriber().map_err(|e| e.to_string())?,
            bus,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Answer {
    /// PD plus dither.
    Loop,
    /// Nothing.
    Silent,
    /// A constant current.
    Constant(f64),
}

/// What the controller loop keeps.
struct Observer {
    seen: Vec<Seen>,
    beats: Vec<Heartbeat>,
    /// `sent[seq]`: the current sent in answer to `seq` (NaN: none).
    sent: Vec<f64>,
    last_answered: u64,
    last_y: Option<f64>,
    kp: f64,
    kd: f64,
    period_s: f64,
}

impl Observer {
    fn new(kp: f64, kd: f64, period_s: f64) -> Self {
        Self {
            seen: Vec::with_capacity(200_000),
            beats: Vec::with_capacity(200),
            sent: Vec::with_capacity(200_000),
            last_answered: 0,
            last_y: None,
            kp,
            kd,
            period_s,
        }
    }

    fn beat(msg: &IoStatus) -> Heartbeat {
        Heartbeat {
            published_ns: msg.published_ns,
            status_seq: msg.status_seq,
            last_seq: msg.last_seq,
            samples_published: msg.samples_published,
            actuator_current_a: msg.actuator_current_a,
            flags: msg.flags,
            period_p50_ns: msg.period.p50_ns,
            period_p99_ns: msg.period.p99_ns,
            pid: msg.pid,
        }
    }

    /// Receives everything pending, answers each new sample per `answer`.
    /// Returns the number of samples received.
    fn poll(&mut self, c: &Controller, answer: Answer) -> usize {
        let mut n = 0;
        while let Ok(Some(s)) = c.sensor.receive() {
            n += 1;
            self.seen.push(Seen {
                seq: s.seq,
                sample_time_ns: s.sample_time_ns,
                distance_um: s.distance_um,
                applied_current_a: s.applied_current_a,
                applied_command_seq: s.applied_command_seq,
                flags: s.flags,
                received_ns: monotonic_ns(),
            });
            let current = match answer {
                Answer::Silent => {
                    self.last_y = None;
                    continue;
                }
                Answer::Constant(i) => i,
                Answer::Loop => {
                    let y = s.distance_um;
                    let dy = self.last_y.map_or(0.0, |p| (y - p) / self.period_s);
                    self.last_y = Some(y);
                    // Pairs (+a, -a) of a dither that changes every pair: a
                    // unique, zero-mean signature on every command.
                    let a = 0.01 * (1.0 + ((s.seq / 2) % 10) as f64 / 10.0);
                    let dither = if s.seq % 2 == 0 { a } else { -a };
                    (-self.kp * y - self.kd * dy + dither).clamp(-0.2, 0.2)
                }
            };
            let cmd = ActuatorCommand {
                answers_seq: s.seq,
                sample_time_ns: s.sample_time_ns,
                published_ns: monotonic_ns(),
                current_a: current,
                flags: CommandFlags::empty(),
                mode: 0,
            };
            if c.command.publish(cmd).is_ok() {
                let i = s.seq as usize;
                if self.sent.len() <= i {
                    self.sent.resize(i + 1, f64::NAN);
                }
                self.sent[i] = current;
                self.last_answered = s.seq;
            }
        }
        while let Ok(Some(msg)) = c.status.receive() {
            self.beats.push(Self::beat(&msg));
        }
        n
    }

    /// Polls (spinning) for `ns`, or until `done` says so.
    fn run_for(
        &mut self,
        c: &Controller,
        answer: Answer,
        ns: u64,
        mut done: impl FnMut(&Self) -> bool,
    ) {
        let end = monotonic_ns() + ns;
        while monotonic_ns() < end && !done(self) {
            if self.poll(c, answer) == 0 {
                // Busy-polls as rt-loop does (yielding measured worse: the
                // suite then misses most samples on a loaded machine).
                std::hint::spin_loop();
            }
        }
    }

    fn sent_for(&self, seq: u64) -> Option<f64> {
        self.sent.get(seq as usize).copied().filter(|v| !v.is_nan())
    }
}

/// Silent phases tried before the timeout check gives up observing the switch.
const TIMEOUT_ATTEMPTS: u32 = 5;

fn secs_ns(s: f64) -> u64 {
    (s * 1e9) as u64
}

/// Names of the `/dev/shm` entries created by `pid` (iceoryx2's naming).
fn shm_of(pid: u32) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| shm_entry_pid(n) == Some(pid))
                .collect()
        })
        .unwrap_or_default()
}

/// Services of `instance` that still exist.
fn services_of(instance: &str) -> Vec<String> {
    let prefix = format!("nanotrack/{instance}/");
    let mut names = Vec::new();
    let _ = <bus::RtIpc as bus::iceoryx2::service::Service>::list(
        bus::iceoryx2::config::Config::global_config(),
        |s| {
            let name = s.static_details.name().as_str();
            if name.starts_with(&prefix) {
                names.push(name.to_owned());
            }
            CallbackProgression::Continue
        },
    );
    names
}

/// The I/O-role nodes of `instance` still registered (alive or dead).
fn io_nodes_of(bus: &Bus) -> Vec<String> {
    bus.peers()
        .map(|peers| {
            peers
                .into_iter()
                .filter(|p| p.role == Some(Role::Io))
                .map(|p| format!("{} ({:?}, pid {:?})", p.node_name, p.state, p.pid))
                .collect()
        })
        .unwrap_or_default()
}

struct Suite {
    cli: Cli,
    settings: Settings,
    outcomes: Vec<Outcome>,
    logs: Vec<String>,
}

impl Suite {
    fn record(&mut self, o: Outcome) {
        println!("{o}");
        self.outcomes.push(o);
    }

    /// The phases against one running driver; the version check runs after.
    fn run_contract(&mut self, instance: &str, log: &Path) -> Result<(), String> {
        let period_ns = (self.settings.sample_period_s() * 1e9).round() as u64;
        let c = Controller::open(instance)?;
        let mut driver = Driver::spawn(&self.cli.driver, instance, log)?;
        let driver_pid = driver.pid();
        let mut obs = Observer::new(self.cli.kp, self.cli.kd, self.settings.sample_period_s());

        // ---- start: the first sample ---------------------------------------------------
        let give_up = monotonic_ns() + secs_ns(self.cli.start_timeout);
        while obs.seen.is_empty() {
            if let Some(code) = driver.exited() {
                self.logs.push(driver.stderr());
                return Err(format!(
                    "the driver exited with {code:?} before publishing a sample"
                ));
            }
            if monotonic_ns() > give_up {
                self.logs.push(driver.stderr());
                return Err(format!(
                    "no sample within {} s of starting the driver",
                    self.cli.start_timeout
                ));
            }
            if obs.poll(&c, Answer::Loop) == 0 {
                std::thread::sleep(Duration::from_micros(20));
            }
        }

        // ---- answer: clock, heartbeat, numbering, echo ---------------------------------
        // At least 1 s and 10 000 samples seen (a loaded machine starves the
        // suite or the driver now and then), at most 10 s.
        let t0 = monotonic_ns();
        obs.run_for(&c, Answer::Loop, 10_000_000_000, |o| {
            monotonic_ns() >= t0 + 1_000_000_000 && o.seen.len() >= 10_000
        });
        let answer_window = monotonic_ns() - t0;
        let answered = obs.seen.len();
        if let (Some(first), Some(last)) = (obs.seen.first(), obs.seen.last()) {
            let share = answered as f64 / (last.seq - first.seq + 1) as f64;
            if share < 0.5 {
                println!(
                    "note: this subscriber saw {:.1} % of the samples (a loaded machine starves it): the statistics are over those",
                    100.0 * share
                );
            }
        }
        let beats_answer = obs.beats.len();

        // ---- silent: timeout -> 0 A ----------------------------------------------------
        // Straight on from the answer phase (the checks are computed at the
        // end: a pause here would miss the samples that show the switch).
        // A subscriber starved at the switch cannot tell a 4-period timeout
        // from a longer one: then it answers again for 50 ms and retries, up
        // to TIMEOUT_ATTEMPTS times; a violation seen in any attempt fails.
        let timeout_periods = self.settings.io.command_timeout_periods;
        let mut timeout_outcome = None;
        for attempt in 1..=TIMEOUT_ATTEMPTS {
            let from = obs.seen.len();
            let last_answered = obs.last_answered;
            let due = last_answered + 1 + u64::from(timeout_periods);
            let t1 = monotonic_ns();
            // At least 0.1 s, and 100 samples seen past the deadline (at
            // most `timeout + 1` of those seen are before it); at most 5 s.
            let enough = from + timeout_periods as usize + 1 + 100;
            obs.run_for(&c, Answer::Silent, 5_000_000_000, |o| {
                monotonic_ns() >= t1 + 100_000_000
                    && o.seen.len() >= enough
                    && o.seen.last().is_some_and(|s| s.seq >= due + 2000)
            });
            let phase = SilentPhase {
                silent: &obs.seen[from..],
                last_answered,
                timeout_periods,
                tolerance_a: self.cli.echo_tolerance_a,
            };
            let mut o = phase.check();
            o.detail = format!("attempt {attempt} of {TIMEOUT_ATTEMPTS}: {}", o.detail);
            // A violation (a sample due at 0 A that is not) ends it too.
            let done = o.pass
                || (phase.observed() && phase.silent.len() >= 100)
                || phase.violated()
                || attempt == TIMEOUT_ATTEMPTS;
            timeout_outcome = Some(o);
            if done {
                break;
            }
            obs.run_for(&c, Answer::Loop, 50_000_000, |_| false);
        }

        // ---- drive: out of range -------------------------------------------------------
        // Until a sample that applied the constant current is out of range.
        let start = obs.seen.len();
        let drive_from = obs.seen.last().map_or(0, |s| s.seq);
        let current = self.cli.oor_current_a;
        obs.run_for(&c, Answer::Constant(current), 10_000_000_000, |o| {
            o.seen[start..].iter().rev().take(4).any(|s| {
                s.applied_command_seq > drive_from && s.flags.intersects(SensorFlags::OUT_OF_RANGE)
            })
        });
        let drive_end = obs.seen.len();

        // ---- the checks of the three phases --------------------------------------------
        let answer = &obs.seen[..answered];
        self.record(check_sample_clock(answer, period_ns));
        self.record(check_host_clock(answer));
        self.record(check_heartbeat(
            &obs.beats[..beats_answer],
            answer_window,
            period_ns,
        ));
        self.record(check_sequence(answer, obs.beats[..beats_answer].last()));
        self.record(check_command_echo(
            answer,
            |k| obs.sent_for(k),
            self.cli.echo_tolerance_a,
        ));
        if let Some(o) = timeout_outcome {
            self.record(o);
        }
        // Samples that applied the constant current.
        let drive: Vec<Seen> = obs.seen[start..drive_end]
            .iter()
            .filter(|s| s.applied_command_seq > drive_from)
            .copied()
            .collect();
        self.record(check_out_of_range(
            &drive,
            current,
            self.settings.sensor.range_um / 2.0,
            period_ns,
        ));

        // ---- shutdown ------------------------------------------------------------------
        obs.run_for(&c, Answer::Constant(current), 20_000_000, |_| false);
        let beats_before = obs.beats.len();
        let term_ns = monotonic_ns();
        driver.signal(Signal::TERM);
        let limit_ns = secs_ns(self.cli.shutdown_timeout);
        let mut exit = None;
        while monotonic_ns() < term_ns + limit_ns {
            obs.poll(&c, Answer::Constant(current));
            if let Some(code) = driver.exited() {
                exit = Some((code, monotonic_ns() - term_ns));
                break;
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        // The last heartbeat may still be in flight.
        obs.run_for(&c, Answer::Silent, 50_000_000, |_| false);
        let final_beat = obs.beats[beats_before..]
            .iter()
            .rev()
            .find(|b| b.pid == driver_pid || driver_pid == 0)
            .copied();
        if exit.is_none() {
            driver.signal(Signal::KILL);
            std::thread::sleep(Duration::from_millis(100));
            let _ = driver.exited();
        }
        let nodes_left = io_nodes_of(&c.bus);
        let stderr = driver.stderr();
        drop(c);
        let services_left = services_of(instance);
        let shm_left = shm_of(driver_pid);
        let outcome = check_shutdown(
            &ShutdownSeen {
                exit_code: exit.and_then(|(c, _)| c),
                exit_after_ns: exit.map(|(_, t)| t),
                final_beat,
                nodes_left,
                services_left,
                shm_left,
            },
            limit_ns,
            self.cli.echo_tolerance_a,
        );
        self.record(outcome);
        if self.outcomes.iter().any(|o| !o.pass) {
            self.logs.push(stderr);
        }
        Ok(())
    }

    fn run_version(&mut self, instance: &str, log: &Path) -> Result<(), String> {
        let theirs = CONTRACT_VERSION + 1;
        let names = Instance::new(instance)
            .map_err(|e| e.to_string())?
            .services();
        let node = NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| format!("foreign node: {e:?}"))?;
        let attr = AttributeSpecifier::new()
            .define(
                &AttributeKey::try_from(CONTRACT_ATTRIBUTE_KEY).map_err(|e| format!("{e:?}"))?,
                &AttributeValue::try_from(theirs.to_string().as_str())
                    .map_err(|e| format!("{e:?}"))?,
            )
            .map_err(|e| format!("{e:?}"))?;
        let service_name = ServiceName::new(&names.sensor).map_err(|e| format!("{e:?}"))?;
        let foreign = node
            .service_builder(&service_name)
            .publish_subscribe::<SensorSample>()
            .create_with_attributes(&attr)
            .map_err(|e| format!("creating the v{theirs} service: {e:?}"))?;
        let mut driver = Driver::spawn(&self.cli.driver, instance, log)?;
        let give_up = monotonic_ns() + secs_ns(self.cli.start_timeout);
        let mut code = None;
        while monotonic_ns() < give_up {
            if let Some(c) = driver.exited() {
                code = c.or(Some(-1)).filter(|c| *c >= 0);
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let stderr = driver.stderr();
        drop(driver);
        drop(foreign);
        drop(node);
        let o = check_version(code, &stderr, CONTRACT_VERSION, theirs);
        if !o.pass {
            self.logs.push(stderr);
        }
        self.record(o);
        Ok(())
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    set_log_level(LogLevel::Error);
    app::run("io-conformance", || run(cli))
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    if cli.driver.trim().is_empty() {
        return Err(Fail::bad_input("--driver needs a command"));
    }
    for (name, v) in [
        ("echo-tolerance-a", cli.echo_tolerance_a),
        ("start-timeout", cli.start_timeout),
        ("shutdown-timeout", cli.shutdown_timeout),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Fail::bad_input(format!(
                "--{name} must be a positive number (got {v})"
            )));
        }
    }
    if !(cli.oor_current_a.is_finite() && cli.kp.is_finite() && cli.kd.is_finite()) {
        return Err(Fail::bad_input(
            "--oor-current-a, --kp and --kd must be finite",
        ));
    }
    let settings = app::load_settings(&cli.config.config)?;
    if cli.oor_current_a.abs() > settings.actuator.current_limit_a {
        return Err(Fail::bad_input(format!(
            "--oor-current-a {} A is above actuator.current_limit_a {} A (the driver would refuse it)",
            cli.oor_current_a, settings.actuator.current_limit_a
        )));
    }
    let instance = format!("conf{}", std::process::id());
    let log = std::env::temp_dir().join(format!("io-conformance-{instance}.log"));
    println!(
        "io-conformance: driver `{}`, instance {instance}",
        cli.driver
    );
    let mut suite = Suite {
        cli,
        settings,
        outcomes: Vec::new(),
        logs: Vec::new(),
    };
    if let Err(e) = suite.run_contract(&instance, &log) {
        suite.record(Outcome::fail("driver start", e));
    }
    let version_instance = format!("{instance}v");
    if let Err(e) = suite.run_version(&version_instance, &log) {
        suite.record(Outcome::fail("contract version", e));
    }
    let failed = suite.outcomes.iter().filter(|o| !o.pass).count();
    for l in &suite.logs {
        if !l.is_empty() {
            println!("---- driver stderr ----\n{}", l.trim_end());
        }
    }
    println!(
        "RESULT: {} of {} checks passed",
        suite.outcomes.len() - failed,
        suite.outcomes.len()
    );
    Ok(if failed == 0 { Exit::Ok } else { Exit::Failed })
}
