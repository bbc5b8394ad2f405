//! The loop does not allocate after start-up: ticks, command polling,
//! heartbeats, safe-state episodes with their stderr reports, refusals,
//! interval-log rotation and the record buffer, counted with `realtime`'s
//! counting allocator (per thread: only the loop's thread is counted).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use bus::{ActuatorCommand, Bus, Role, SensorFlags};
use control::Settings;
use control::plant_sim::PlantSimulator;
use nanotrack_io::record::Recorder;
use nanotrack_io::timing::create_hlogs;
use nanotrack_io::{IoConfig, IoLoop, IoPorts, RunEnd};
use plant_sim::SimBackend;
use realtime::pacing::WaitStrategy;
use testkit::alloc::{CountingAllocator, start_counting, stop_counting};

#[global_allocator]
static A: CountingAllocator = CountingAllocator::new();

fn new_loop(bus: &Bus, samples: u64) -> IoLoop<SimBackend> {
    let settings = Settings::paper();
    let ports = IoPorts::open(bus).unwrap();
    ports.warm_up().unwrap();
    let sim = PlantSimulator::new(&settings).unwrap();
    let mut io = IoLoop::new(
        SimBackend::new(sim),
        ports,
        IoConfig::from_settings(&settings, false),
    );
    io.set_recorder(Recorder::with_capacity(samples).unwrap());
    io
}

#[test]
fn ticks_heartbeats_reports_and_refusals_do_not_allocate() {
    let inst = testkit::unique_instance("psatick");
    let io_bus = Bus::open(&inst, Role::Io).unwrap();
    let ctl = Bus::open(&inst, Role::RtLoop).unwrap();
    let sensor = ctl.sensor_subscriber().unwrap();
    let command = ctl.command_publisher().unwrap();
    let status = ctl.io_status_subscriber().unwrap();
    let mut io = new_loop(&io_bus, 40_000);
    let dir = std::env::temp_dir().join(&inst);
    std::fs::create_dir_all(&dir).unwrap();
    let (recorders, loggers) = create_hlogs(&dir, "alloc test", Duration::from_millis(20)).unwrap();
    io.set_hlogs(recorders);
    io.publish_initial_status();

    // One cycle as a controller would run it: answer (or not), poll, background.
    let cycle = |io: &mut IoLoop<SimBackend>, k: u64| {
        let s = io.tick(bus::monotonic_ns());
        if let Some((got, _)) = sensor.receive_latest().unwrap() {
            assert_eq!(got.seq, s.seq);
        }
        // From k = 12_000 on (inside the counted window, so the first stderr
        // reports are counted too), every 1000 samples: 10 samples without an
        // answer (safe state and back); at k = 15_500 a refused command.
        let silent = k >= 12_000 && k % 1000 >= 990;
        if !silent {
            let current = if k == 15_500 { f64::NAN } else { 0.001 };
            command
                .publish(ActuatorCommand {
                    answers_seq: s.seq,
                    published_ns: bus::monotonic_ns(),
                    current_a: current,
                    ..Default::default()
                })
                .unwrap();
        }
        io.poll_commands();
        let now = bus::monotonic_ns();
        while io.background(now, u64::MAX) {}
        status.drain(|_| {}).unwrap();
    };
    for k in 0..10_000 {
        cycle(&mut io, k);
    }
    start_counting();
    for k in 10_000..40_000 {
        cycle(&mut io, k);
    }
    let stats = stop_counting();
    assert_eq!(stats.allocations, 0, "{stats:?}");
    let c = *io.counters();
    assert_eq!(c.safe_state_entries, 28, "{c:?}");
    assert_eq!(c.commands_refused, 1);
    assert!(c.status_published >= 19, "{c:?}");
    assert_eq!(io.recorder().unwrap().rows().len(), 40_000);
    assert_eq!(io.recorder().unwrap().overflow(), 0);
    io.shutdown();
    let files = loggers.join().unwrap();
    assert_eq!(files.len(), 3);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A controller on its own thread (own bus node) that answers every sample.
fn spawn_controller(inst: String, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let bus = Bus::open(&inst, Role::RtLoop).unwrap();
        let sensor = bus.sensor_subscriber().unwrap();
        let command = bus.command_publisher().unwrap();
        let mut answered = 0;
        while !stop.load(Ordering::Relaxed) {
            if let Some((s, _)) = sensor.receive_latest().unwrap() {
                command
                    .publish(ActuatorCommand {
                        answers_seq: s.seq,
                        sample_time_ns: s.sample_time_ns,
                        published_ns: bus::monotonic_ns(),
                        current_a: 0.0,
                        ..Default::default()
                    })
                    .unwrap();
                answered += 1;
            } else {
                std::hint::spin_loop();
            }
        }
        answered
    })
}

#[test]
fn run_loops_do_not_allocate() {
    let inst = testkit::unique_instance("psarun");
    let io_bus = Bus::open(&inst, Role::Io).unwrap();
    let mut io = new_loop(&io_bus, 30_000);
    let stop_ctl = Arc::new(AtomicBool::new(false));
    let controller = spawn_controller(inst.clone(), Arc::clone(&stop_ctl));
    let never = AtomicBool::new(false);
    assert!(io.wait_for_controller(10_000_000_000, &never));

    // Warm up both loops, then count.
    assert_eq!(
        io.run_lockstep(2_000_000_000, Some(2_000), &never),
        RunEnd::Samples
    );
    let strategy = WaitStrategy::SleepSpin {
        spin_margin_ns: 20_000,
    };
    assert_eq!(
        io.run_realtime(strategy, Some(4_000), &never),
        RunEnd::Samples
    );
    start_counting();
    let a = io.run_lockstep(2_000_000_000, Some(14_000), &never);
    let b = io.run_realtime(WaitStrategy::Spin, Some(22_000), &never);
    let c = io.run_realtime(strategy, Some(30_000), &never);
    let stats = stop_counting();
    assert_eq!(
        (a, b, c),
        (RunEnd::Samples, RunEnd::Samples, RunEnd::Samples)
    );
    assert_eq!(stats.allocations, 0, "{stats:?}");
    assert_eq!(io.seq(), 30_000);
    assert!(io.last_sample().flags.intersects(SensorFlags::SIMULATED));
    // Most answers arrive in time on an idle machine; under load many are late,
    // which exercises the hold / safe-state path instead (also counted above).
    assert!(
        io.counters().commands_applied > 1_000,
        "{:?}",
        io.counters()
    );

    // The stop flag ends a run at once.
    let stop = AtomicBool::new(true);
    assert_eq!(io.run_realtime(strategy, None, &stop), RunEnd::Signal);
    assert_eq!(io.run_lockstep(1_000, None, &stop), RunEnd::Signal);
    stop_ctl.store(true, Ordering::Relaxed);
    assert!(controller.join().unwrap() > 1_000);
}
