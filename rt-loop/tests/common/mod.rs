//! The in-process harness of the RT-task tests: the three peers of a set
//! (I/O side, tool, rt-loop) on one instance, the task's ports, the paper's
//! parameters on a manual clock, and sensor samples built from the plant
//! simulator.

use bus::{Bus, Role, SensorFlags, SensorSample};
use control::Settings;
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::SensorReading;
use realtime::clock::{Clock, ManualClock};
use realtime::pacing::WaitStrategy;
use realtime::timing::{IntervalCollector, TimingSet, interval_channel};
use rt_loop::handoff::{self, ControlEnd};
use rt_loop::shared::SharedStatus;
use rt_loop::task::{RtParams, RtPorts, RtTask, TIMING_NAMES};
use std::sync::Arc;
use testkit::peers::IoAndTool;

/// The peers' ports (the I/O side and a tool); the buses stay open as long as this lives.
pub struct Peers {
    /// The I/O side and a tool.
    pub peers: IoAndTool,
    _rt: Bus,
}

impl std::ops::Deref for Peers {
    type Target = IoAndTool;
    fn deref(&self) -> &IoAndTool {
        &self.peers
    }
}

/// Opens the peers on `instance` and the RT task's ports.
pub fn open(instance: &str) -> (Peers, RtPorts) {
    let peers = IoAndTool::open(instance);
    let rt = Bus::open(instance, Role::RtLoop).unwrap();
    let ports = RtPorts {
        sensor: rt.sensor_subscriber().unwrap(),
        command: rt.command_publisher().unwrap(),
        telemetry: rt.telemetry_publisher().unwrap(),
    };
    (Peers { peers, _rt: rt }, ports)
}

/// T of the paper's loop (ns).
pub const PERIOD_NS: u64 = 50_000;

/// 20 kHz, spinning, with the paper's timeouts (`config/paper.toml`): no
/// sample for 4 periods → 0 A, for 2000 periods → trip. The tests run the
/// task on a [`ManualClock`] stepped a period per sample, so these act only
/// where a test makes them act, never because the test thread was
/// descheduled.
pub fn paper_params() -> RtParams {
    let params = RtParams::from_settings(&Settings::paper(), WaitStrategy::Spin);
    assert_eq!(params.period_ns, PERIOD_NS);
    params
}

/// The tests' clock: it starts at 1 s and moves only when a test moves it.
pub fn clock() -> ManualClock {
    ManualClock::starting_at(1_000_000_000)
}

/// Moves `clock` on by one period and returns the new time: the time of the
/// next sample.
pub fn tick(clock: &ManualClock) -> u64 {
    clock.advance(PERIOD_NS);
    clock.now_ns()
}

/// The paper's controller, already in `mode`.
pub fn controller_in(settings: &Settings, mode: Mode) -> LoopController {
    let mut controller = LoopController::new(settings).unwrap();
    controller.change_mode(ModeChange {
        mode,
        excitation: Excitation::Off,
    });
    controller
}

/// Sample `seq` of a simulated reading, robot servo on, stamped `now_ns`.
pub fn sample(seq: u64, reading: &SensorReading, now_ns: u64) -> SensorSample {
    let mut flags = SensorFlags::SERVO_ON | SensorFlags::SIMULATED;
    if reading.out_of_range {
        flags |= SensorFlags::OUT_OF_RANGE;
    }
    SensorSample {
        seq,
        sample_time_ns: now_ns,
        published_ns: now_ns,
        distance_um: reading.measured_um,
        applied_current_a: reading.applied_a,
        applied_command_seq: seq - 1,
        flags,
        _reserved: 0,
    }
}

/// An RT task under test and everything around it: its peers on a bus of
/// its own, the shared status the test reads, the manual clock it steps, and
/// the other ends of the task's hand-off and timing rings. Keep the whole
/// value alive for the test (a test may move `task` out to finish it).
pub struct TaskUnderTest {
    /// The I/O side and a tool.
    pub peers: Peers,
    /// The task, with the paper's parameters on [`Self::clock`].
    pub task: RtTask<ManualClock>,
    /// The control thread's end of the hand-off, held so that the task runs as
    /// beside a live control thread (no test sends a request through it).
    _control: ControlEnd,
    /// What the task publishes to the other threads.
    pub shared: Arc<SharedStatus>,
    /// The task's clock (a shared handle).
    pub clock: ManualClock,
    /// The other end of the task's timing intervals, held for the same reason
    /// (it takes the intervals the task hands over).
    _collector: IntervalCollector,
}

/// `controller` as the RT task on instance `<tag><pid>`, with the paper's
/// parameters, on a manual clock starting at 1 s, with 1 s timing intervals.
pub fn task_under_test(tag: &str, controller: LoopController) -> TaskUnderTest {
    let instance = format!("{tag}{}", std::process::id());
    let (peers, ports) = open(&instance);
    let (control, rt_end) = handoff::channel();
    let shared = Arc::new(SharedStatus::default());
    let template = TimingSet::from_names(&TIMING_NAMES).unwrap();
    let clock = clock();
    let (recorder, collector) = interval_channel(&template, 1_000_000_000, clock.now_ns());
    let task = RtTask::new(
        controller,
        ports,
        rt_end,
        Arc::clone(&shared),
        recorder,
        paper_params(),
        clock.clone(),
    );
    TaskUnderTest {
        peers,
        task,
        _control: control,
        shared,
        clock,
        _collector: collector,
    }
}
