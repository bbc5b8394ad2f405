//! The bare pacing loop and the ping-pong (ping: paced like plant-sim; pong:
//! answers like rt-loop) with their RT set-up, child process and results.

use crate::procstat::{cpu_ticks, percent, thread_cpu_ticks};
use crate::summary::{CpuUse, StageSummary, dists, write_hlog};
use crate::transport::{IoxPing, IoxPong, PingEnd, PongEnd, Transport, UdsEnd};
use bus::{ActuatorCommand, SensorSample};
use realtime::clock::{NS_PER_SEC, sleep_until_ns};
use realtime::monotonic_ns;
use realtime::pacing::{Pacer, WaitStrategy};
use realtime::setup::{Policy, RtSetup};
use realtime::timing::{TimingId, TimingSet};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, SystemTime};

/// The sample period of the loop under test (20 kHz).
pub const PERIOD_NS: u64 = 50_000;

/// Set by SIGINT/SIGTERM (after [`install_stop_handler`]): every stage ends
/// early, stops its children and reports the interruption.
pub fn stop_flag() -> &'static Arc<AtomicBool> {
    static STOP: std::sync::OnceLock<Arc<AtomicBool>> = std::sync::OnceLock::new();
    STOP.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Routes SIGINT and SIGTERM to [`stop_flag`].
pub fn install_stop_handler() -> Result<(), String> {
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, Arc::clone(stop_flag()))
            .map_err(|e| format!("signal handler: {e}"))?;
    }
    Ok(())
}

/// `Err` when a signal asked to stop.
pub fn check_stop() -> Result<(), String> {
    if stop_flag().load(Ordering::Relaxed) {
        Err("interrupted by a signal".into())
    } else {
        Ok(())
    }
}

/// Where and how a loop runs.
#[derive(Debug, Clone)]
pub struct LoopSetup {
    /// Core to pin to.
    pub core: Option<usize>,
    /// Scheduling class.
    pub policy: Policy,
    /// Wait strategy between ticks.
    pub wait: WaitStrategy,
}

impl LoopSetup {
    /// Pins, sets the class and locks memory for the calling thread; prints
    /// and returns the refused steps.
    pub fn apply(&self, who: &str) -> Vec<String> {
        let report = RtSetup {
            core: self.core,
            policy: self.policy,
            lock_memory: true,
            prefault_stack_kib: 256,
        }
        .apply();
        let mut refused = Vec::new();
        for w in report.warnings() {
            eprintln!("latency-bench {who}: {w}");
            refused.push(format!("{who}: {w}"));
        }
        refused
    }

    /// `core N, SCHED_..., wait`.
    pub fn describe(&self) -> String {
        format!(
            "core {}, {}, {}",
            self.core.map_or("-".to_string(), |c| c.to_string()),
            self.policy,
            self.wait
        )
    }
}

fn own_cpu() -> Option<(String, u64)> {
    cpu_ticks(std::process::id())
}

/// A thread that keeps one core busy, spinning, for as long as it lives: beside the bare
/// pacing loop it stands for the process set's controller on the RT core. Two busy vCPUs
/// are not one on this class of VM (the host takes more from each), so the set's I/O tick
/// is compared with a bare loop under the same load, not with one alone.
#[derive(Debug)]
pub struct BusyCore {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Vec<String>>>,
    setup: LoopSetup,
    /// The spinning thread's id, for its CPU apart from the loop's.
    tid: u32,
}

impl BusyCore {
    /// Starts the spinning thread on `setup.core` in `setup.policy`; returns once it runs
    /// there (what the set-up refused is in [`BusyCore::stop`]'s warnings).
    pub fn start(setup: &LoopSetup) -> Result<Self, String> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let thread = {
            let stop = Arc::clone(&stop);
            let setup = setup.clone();
            std::thread::Builder::new()
                .name("busy-core".into())
                .spawn(move || {
                    let warnings = setup.apply("busy core");
                    let _ = ready_tx.send(rustix::thread::gettid().as_raw_nonzero().get() as u32);
                    while !stop.load(Ordering::Relaxed) {
                        std::hint::spin_loop();
                    }
                    warnings
                })
                .map_err(|e| format!("cannot start the busy core's thread: {e}"))?
        };
        let tid = ready_rx
            .recv_timeout(Duration::from_secs(5))
            .map_err(|_| "the busy core's thread did not start within 5 s".to_string())?;
        Ok(Self {
            stop,
            thread: Some(thread),
            setup: setup.clone(),
            tid,
        })
    }

    /// Stops the thread; what its set-up refused.
    pub fn stop(mut self) -> Vec<String> {
        self.halt()
    }

    fn halt(&mut self) -> Vec<String> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }

    /// The spinning thread's CPU ticks so far.
    pub fn cpu_ticks(&self) -> Option<u64> {
        thread_cpu_ticks(self.tid).map(|(_, ticks)| ticks)
    }

    /// `busy core N (SCHED_..., spinning)`.
    pub fn describe(&self) -> String {
        format!(
            "busy core {} ({}, spinning)",
            self.setup.core.map_or("-".to_string(), |c| c.to_string()),
            self.setup.policy
        )
    }
}

impl Drop for BusyCore {
    /// A stage that fails on the way stops the spinning thread too.
    fn drop(&mut self) {
        self.halt();
    }
}

/// The bare pacing loop: [`Pacer`] at `period_ns` (the loop's 50 µs: [`PERIOD_NS`];
/// `bench/rate-scan.sh` runs it at each rate it scans) for `seconds`, nothing else but,
/// with `busy`, a [`BusyCore`] beside it. Writes `DIR/bare_pacing.{hlog,json}`
/// (histogram `lateness`: wake-up minus deadline, as cyclictest reports it).
pub fn run_pacing(
    setup: &LoopSetup,
    busy: Option<&LoopSetup>,
    seconds: f64,
    period_ns: u64,
    dir: &Path,
) -> Result<StageSummary, String> {
    if period_ns == 0 {
        return Err("the pacing period must be positive".into());
    }
    let mut set = TimingSet::from_names(&["lateness"]).map_err(|e| e.to_string())?;
    let lateness = set.id("lateness").ok_or("lateness")?;
    let busy = busy.map(BusyCore::start).transpose()?;
    let mut warnings = setup.apply("pacing");
    let wall = SystemTime::now();
    let cpu0 = own_cpu();
    let busy_cpu0 = busy.as_ref().and_then(BusyCore::cpu_ticks);
    let t0 = monotonic_ns();
    let end = t0 + (seconds * NS_PER_SEC as f64) as u64;
    let mut pacer = Pacer::new(period_ns, setup.wait);
    loop {
        let tick = pacer.wait_next();
        set.record(lateness, tick.lateness_ns);
        if tick.woke_ns >= end || stop_flag().load(Ordering::Relaxed) {
            break;
        }
    }
    let t1 = monotonic_ns();
    let cpu1 = own_cpu();
    let busy_cpu1 = busy.as_ref().and_then(BusyCore::cpu_ticks);
    let busy_described = busy.as_ref().map(BusyCore::describe);
    if let Some(busy) = busy {
        warnings.extend(busy.stop());
    }
    check_stop()?;
    let secs = (t1 - t0) as f64 / 1e9;
    let described = match &busy_described {
        Some(b) => format!("{}; {b}", setup.describe()),
        None => setup.describe(),
    };
    let hlog = dir.join("bare_pacing.hlog");
    write_hlog(
        &hlog,
        &set,
        t0,
        t1,
        wall,
        &format!(
            "bare pacing loop, {} µs, {described}",
            period_ns as f64 / 1e3
        ),
    )?;
    let mut counters = BTreeMap::new();
    counters.insert("ticks".into(), pacer.ticks());
    counters.insert("missed_deadlines".into(), pacer.missed_total());
    // The process's ticks hold the busy thread's: the loop's own are the rest.
    let busy_ticks = match (busy_cpu0, busy_cpu1) {
        (Some(a), Some(b)) => Some((a, b)),
        _ => None,
    };
    let mut cpu = match (cpu0, cpu1) {
        (Some((comm, a)), Some((_, b))) => {
            let (busy_a, busy_b) = busy_ticks.unwrap_or((0, 0));
            vec![CpuUse {
                process: comm,
                pid: std::process::id(),
                percent_of_core: percent(a - busy_a.min(a), b - busy_b.min(b), secs),
            }]
        }
        _ => Vec::new(),
    };
    if let Some((a, b)) = busy_ticks {
        cpu.push(CpuUse {
            process: "busy core".into(),
            pid: std::process::id(),
            percent_of_core: percent(a, b, secs),
        });
    }
    let summary = StageSummary {
        stage: "bare_pacing".into(),
        setup: described,
        seconds: secs,
        histograms: dists(&set),
        counters,
        cpu,
        hlogs: vec![hlog],
        warnings,
    };
    summary.write(dir)?;
    Ok(summary)
}

/// A child process that is stopped (SIGTERM, then SIGKILL after 2 s) when dropped.
#[derive(Debug)]
pub struct ChildGuard {
    child: Option<Child>,
    name: String,
}

impl ChildGuard {
    /// Spawns `cmd`.
    pub fn spawn(mut cmd: Command, name: &str) -> Result<Self, String> {
        let child = cmd
            .spawn()
            .map_err(|e| format!("cannot start {name}: {e}"))?;
        Ok(Self {
            child: Some(child),
            name: name.to_string(),
        })
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Sends SIGTERM and waits (SIGKILL after `grace`); returns the exit code.
    pub fn stop(&mut self, grace: Duration) -> Option<i32> {
        let mut child = self.child.take()?;
        // our own child's pid: it is not reaped yet
        if let Some(pid) = rustix::process::Pid::from_raw(child.id() as i32) {
            let _ = rustix::process::kill_process(pid, rustix::process::Signal::TERM);
        }
        let t0 = std::time::Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(status)) => return status.code(),
                Ok(None) if t0.elapsed() < grace => std::thread::sleep(Duration::from_millis(10)),
                _ => {
                    eprintln!("latency-bench: {} did not stop: killed", self.name);
                    let _ = child.kill();
                    let _ = child.wait();
                    return None;
                }
            }
        }
    }

    /// `true` while the child has not exited.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(2));
    }
}

/// Counters of the ping loop.
#[derive(Debug, Default, Clone, Copy)]
struct PingCounters {
    unanswered: u64,
    late_commands: u64,
    send_failures: u64,
}

/// The ping loop's view of the newest sample it published.
#[derive(Debug)]
struct PingState {
    counters: PingCounters,
    /// The newest sample's number.
    seq: u64,
    /// Its `sample_time_ns` (the tick's wake-up).
    sample_time: u64,
    /// Its tick's grid deadline.
    grid_deadline: u64,
    /// A command has answered it.
    answered: bool,
}

impl PingState {
    /// Takes every command waiting: the first answer to the newest sample is recorded as
    /// the round trip (`round_trip`, received minus sample time) and the reaction
    /// (`reaction`, the command's publish time minus the tick's grid deadline); any other
    /// command is late.
    fn take_commands(
        &mut self,
        end: &mut dyn PingEnd,
        set: &mut TimingSet,
        round_trip: TimingId,
        reaction: TimingId,
    ) {
        while let Some(cmd) = end.recv() {
            if cmd.answers_seq == self.seq && !self.answered {
                let now = monotonic_ns();
                set.record(round_trip, now.saturating_sub(self.sample_time));
                set.record(
                    reaction,
                    cmd.published_ns.saturating_sub(self.grid_deadline),
                );
                self.answered = true;
            } else {
                self.counters.late_commands += 1;
            }
        }
    }
}

/// The ping loop: plant-sim's real-time loop without the plant. Tick k
/// publishes sample k (`sample_time_ns` = wake-up, as plant-sim does);
/// between ticks the commands are polled (with sleep-spin: once, then sleep
/// to `deadline - margin`, then poll; as plant-sim does), the first answer to
/// the newest sample gives the round trip (received minus sample time) and
/// the reaction (the command's publish time minus the tick's grid deadline).
fn ping_loop(
    end: &mut dyn PingEnd,
    wait: WaitStrategy,
    seconds: f64,
    set: &mut TimingSet,
) -> (Pacer, PingCounters, u64, u64) {
    let ids = (
        set.id("lateness").expect("names"),
        set.id("round_trip").expect("names"),
        set.id("reaction").expect("names"),
    );
    let mut ping = PingState {
        counters: PingCounters::default(),
        seq: 0,
        sample_time: 0,
        grid_deadline: 0,
        answered: true,
    };
    let t0 = monotonic_ns();
    let stop_at = t0 + (seconds * NS_PER_SEC as f64) as u64;
    let mut pacer = Pacer::new(PERIOD_NS, wait);
    loop {
        let deadline = pacer.next_deadline_ns();
        if let WaitStrategy::SleepSpin { spin_margin_ns } = wait {
            ping.take_commands(end, set, ids.1, ids.2);
            let wake = deadline.saturating_sub(spin_margin_ns);
            if monotonic_ns() < wake {
                sleep_until_ns(wake);
            }
        }
        loop {
            ping.take_commands(end, set, ids.1, ids.2);
            if monotonic_ns() >= deadline {
                break;
            }
            core::hint::spin_loop();
        }
        let tick = pacer.wait_next();
        set.record(ids.0, tick.lateness_ns);
        if !ping.answered {
            ping.counters.unanswered += 1;
        }
        ping.seq += 1;
        ping.sample_time = tick.woke_ns;
        ping.grid_deadline = tick.deadline_ns;
        ping.answered = false;
        let sample = SensorSample {
            seq: ping.seq,
            sample_time_ns: ping.sample_time,
            published_ns: monotonic_ns(),
            ..Default::default()
        };
        if !end.send(&sample) {
            ping.counters.send_failures += 1;
        }
        if tick.woke_ns >= stop_at || stop_flag().load(Ordering::Relaxed) {
            break;
        }
    }
    (pacer, ping.counters, t0, monotonic_ns())
}

/// Arguments the ping passes to its pong child.
#[derive(Debug, Clone)]
pub struct PongArgs {
    /// Transport.
    pub transport: Transport,
    /// iceoryx2 service prefix or socket path.
    pub endpoint: String,
    /// Where and how the pong runs.
    pub setup: LoopSetup,
}

fn pong_command(a: &PongArgs, log: &Path) -> Result<Command, String> {
    let exe = std::env::current_exe().map_err(|e| format!("own executable: {e}"))?;
    let mut cmd = Command::new(exe);
    cmd.arg("pong")
        .arg("--transport")
        .arg(a.transport.arg())
        .arg("--endpoint")
        .arg(&a.endpoint);
    push_setup_args(&mut cmd, &a.setup);
    let log = std::fs::File::create(log).map_err(|e| format!("{}: {e}", log.display()))?;
    cmd.stdin(Stdio::null()).stderr(log);
    Ok(cmd)
}

/// Appends `--core --sched --priority --wait --spin-margin-us` of `s`.
pub fn push_setup_args(cmd: &mut Command, s: &LoopSetup) {
    if let Some(c) = s.core {
        cmd.arg("--core").arg(c.to_string());
    }
    match s.policy {
        Policy::Fifo(p) => cmd.args(["--sched", "fifo", "--priority", &p.to_string()]),
        Policy::Other => cmd.args(["--sched", "other"]),
    };
    match s.wait {
        WaitStrategy::Spin => cmd.args(["--wait", "spin"]),
        WaitStrategy::SleepSpin { spin_margin_ns } => cmd.args([
            "--wait",
            "sleep-spin",
            "--spin-margin-us",
            &(spin_margin_ns / 1000).to_string(),
        ]),
    };
}

/// The ping-pong over `transport`: this process is the ping (paced like
/// plant-sim with `ping`), a child process the pong (answers like rt-loop
/// with `pong`). Writes `DIR/STAGE.{hlog,json}` and the pong's stderr
/// `DIR/STAGE-pong.log` (STAGE: `iceoryx2_raw`, `uds`, `uds_blocking`).
pub fn run_ping(
    transport: Transport,
    ping: &LoopSetup,
    pong: &LoopSetup,
    seconds: f64,
    dir: &Path,
) -> Result<StageSummary, String> {
    let endpoint_name = format!("lb{}", std::process::id());
    let connect_timeout = Duration::from_secs(10);
    let sock_path: PathBuf = std::env::temp_dir().join(format!("nanotrack-{endpoint_name}.sock"));
    let pong_args = PongArgs {
        transport,
        endpoint: match transport {
            Transport::Iceoryx2 | Transport::Iceoryx2BusQos => endpoint_name.clone(),
            Transport::Uds | Transport::UdsBlocking => sock_path.display().to_string(),
        },
        setup: pong.clone(),
    };
    let pong_log = dir.join(format!("{}-pong.log", transport.stage()));
    // The ping's end exists before the child starts; the child is started
    // before this thread's RT set-up, so it inherits neither core nor class.
    match transport {
        Transport::Iceoryx2 | Transport::Iceoryx2BusQos => {
            let mut end = IoxPing::create(&endpoint_name, transport.bus_qos())?;
            let child = ChildGuard::spawn(pong_command(&pong_args, &pong_log)?, "pong")?;
            end.wait_connected(connect_timeout)?;
            measure_ping(&mut end, child, transport, ping, pong, seconds, dir)
        }
        Transport::Uds | Transport::UdsBlocking => {
            let listener = UdsEnd::listen(&sock_path)?;
            let child = ChildGuard::spawn(pong_command(&pong_args, &pong_log)?, "pong")?;
            let accepted = UdsEnd::accept(&listener, &sock_path, connect_timeout);
            let mut end = match accepted {
                Ok(end) => end,
                Err(e) => {
                    let _ = std::fs::remove_file(&sock_path);
                    return Err(e);
                }
            };
            measure_ping(&mut end, child, transport, ping, pong, seconds, dir)
        }
    }
}

fn measure_ping(
    end: &mut dyn PingEnd,
    mut child: ChildGuard,
    transport: Transport,
    ping: &LoopSetup,
    pong: &LoopSetup,
    seconds: f64,
    dir: &Path,
) -> Result<StageSummary, String> {
    let stage = transport.stage();
    let mut set = TimingSet::from_names(&["lateness", "round_trip", "reaction"])
        .map_err(|e| e.to_string())?;
    let mut warnings = ping.apply("ping");
    let wall = SystemTime::now();
    let pong_pid = child.pid();
    let cpu0 = (own_cpu(), cpu_ticks(pong_pid));
    let (pacer, counters, t0, t1) = ping_loop(end, ping.wait, seconds, &mut set);
    let cpu1 = (own_cpu(), cpu_ticks(pong_pid));
    let code = child.stop(Duration::from_secs(2));
    check_stop()?;
    let pong_log = dir.join(format!("{stage}-pong.log"));
    let pong_text = std::fs::read_to_string(&pong_log).unwrap_or_default();
    warnings.extend(crate::summary::refusals("pong", &pong_text));
    if code != Some(0) {
        return Err(format!(
            "the pong exited with {code:?}: {}",
            pong_text.trim()
        ));
    }
    let secs = (t1 - t0) as f64 / 1e9;
    let setup = format!(
        "{transport:?} ping-pong, SensorSample out / ActuatorCommand back; ping {}; pong {}",
        ping.describe(),
        pong.describe()
    );
    let hlog = dir.join(format!("{stage}.hlog"));
    write_hlog(&hlog, &set, t0, t1, wall, &setup)?;
    let mut cpu = Vec::new();
    for (who, pid, before, after) in [
        ("ping", std::process::id(), &cpu0.0, &cpu1.0),
        ("pong", pong_pid, &cpu0.1, &cpu1.1),
    ] {
        if let (Some((_, a)), Some((_, b))) = (before, after) {
            cpu.push(CpuUse {
                process: who.to_string(),
                pid,
                percent_of_core: percent(*a, *b, secs),
            });
        }
    }
    let mut c = BTreeMap::new();
    c.insert("ticks".into(), pacer.ticks());
    c.insert("missed_deadlines".into(), pacer.missed_total());
    c.insert("unanswered".into(), counters.unanswered);
    c.insert("late_commands".into(), counters.late_commands);
    c.insert("send_failures".into(), counters.send_failures);
    let summary = StageSummary {
        stage: stage.into(),
        setup,
        seconds: secs,
        histograms: dists(&set),
        counters: c,
        cpu,
        hlogs: vec![hlog],
        warnings,
    };
    summary.write(dir)?;
    Ok(summary)
}

/// The pong: rt-loop's reaction without the controller. Busy-polls (with
/// sleep-spin: sleeps until `margin` before the next sample is due, as
/// rt-loop does; with `uds-blocking` waits in `poll(2)`), answers the newest sample received with a command carrying
/// its `seq` and `sample_time_ns`. Ends on SIGINT/SIGTERM, when the socket
/// closes, or 10 s after the last sample (20 s before the first).
pub fn run_pong(transport: Transport, endpoint: &str, setup: &LoopSetup) -> Result<u64, String> {
    let stop = stop_flag();
    let timeout = Duration::from_secs(10);
    match transport {
        Transport::Iceoryx2 | Transport::Iceoryx2BusQos => {
            let mut end = IoxPong::connect(endpoint, transport.bus_qos())?;
            setup.apply("pong");
            Ok(pong_loop(&mut end, setup.wait, stop))
        }
        Transport::Uds | Transport::UdsBlocking => {
            let mut end = UdsEnd::connect(Path::new(endpoint), timeout)?;
            if transport == Transport::UdsBlocking {
                end = end.wait_in_poll();
            }
            setup.apply("pong");
            Ok(pong_loop(&mut end, setup.wait, stop))
        }
    }
}

fn pong_loop(end: &mut dyn PongEnd, wait: WaitStrategy, stop: &AtomicBool) -> u64 {
    let started = monotonic_ns();
    let mut last_ns = 0u64;
    let mut answered = 0u64;
    while !stop.load(Ordering::Relaxed) && !end.peer_gone() {
        end.wait_readable(100);
        let mut newest = None;
        while let Some(s) = end.recv() {
            newest = Some(s);
        }
        let now = monotonic_ns();
        let Some(sample) = newest else {
            // A ping that died leaves no orphan for long; a stalled one
            // (seconds on an overloaded machine) is waited for.
            let idle = if last_ns == 0 {
                now - started > 20 * NS_PER_SEC
            } else {
                now - last_ns > 10 * NS_PER_SEC
            };
            if idle {
                break;
            }
            core::hint::spin_loop();
            continue;
        };
        let command = ActuatorCommand {
            answers_seq: sample.seq,
            sample_time_ns: sample.sample_time_ns,
            published_ns: monotonic_ns(),
            ..Default::default()
        };
        end.send(&command);
        answered += 1;
        last_ns = now;
        if let WaitStrategy::SleepSpin { spin_margin_ns } = wait {
            let wake = (sample.sample_time_ns + PERIOD_NS).saturating_sub(spin_margin_ns);
            if monotonic_ns() < wake {
                sleep_until_ns(wake);
            }
        }
    }
    answered
}
