//! Proof of the real-time path: the RT task, fed by a plant simulator in
//! this process through real iceoryx2 ports, makes no heap allocation (and
//! no deallocation) over 100 000 control cycles, a switch to new peak filters
//! in track-peaks and a mode switch with a new excitation included. The counting allocator sees only this thread.

#[allow(dead_code)]
mod common;

use control::Settings;
use control::excitation::{Multisine, MultisineSpec, Phases};
use control::loop_controller::{Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use realtime::clock::Clock;
use realtime::timing::{TimingSet, interval_channel};
use rt_loop::handoff;
use rt_loop::shared::SharedStatus;
use rt_loop::task::{PollOutcome, RtTask, TIMING_NAMES};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use testkit::alloc::{CountingAllocator, start_counting, stop_counting};

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator::new();

const CYCLES: u64 = 100_000;

#[test]
fn rt_task_makes_no_allocation_over_100_000_cycles() {
    // The counter works: a Vec allocates once on this thread.
    start_counting();
    let v = std::hint::black_box(vec![1u8; 16]);
    drop(v);
    let control = stop_counting();
    assert_eq!((control.allocations, control.deallocations), (1, 1));

    let settings = Settings::paper();
    let instance = format!("rtalloc{}", std::process::id());
    let (peers, ports) = common::open(&instance);
    let (sensor_out, command_in, telemetry_in) =
        (&peers.sensor_out, &peers.command_in, &peers.telemetry_in);
    let controller = common::controller_in(&settings, Mode::TrackPeaks);
    let (mut control_end, rt_end) = handoff::channel();
    let shared = Arc::new(SharedStatus::default());
    let template = TimingSet::from_names(&TIMING_NAMES).unwrap();
    // Short intervals so the hand-off of timing intervals is exercised too.
    let clock = common::clock();
    let (recorder, mut collector) = interval_channel(&template, 10_000_000, clock.now_ns());
    let done = Arc::new(AtomicBool::new(false));
    let collector_done = Arc::clone(&done);
    let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let collector_received = Arc::clone(&received);
    let collector_thread = std::thread::spawn(move || {
        let mut intervals = 0;
        while !collector_done.load(Ordering::Relaxed) || !collector.is_done() {
            while let Some(s) = collector.try_recv() {
                intervals += 1;
                collector_received.store(intervals, Ordering::Relaxed);
                collector.recycle(s);
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        intervals
    });
    let params = common::paper_params();
    let mut task = RtTask::new(
        controller,
        ports,
        rt_end,
        Arc::clone(&shared),
        recorder,
        params,
        clock.clone(),
    );
    let mut sim = PlantSimulator::new(&settings).unwrap();
    sim.set_servo(true);

    let mut command_a = 0.0;
    let mut allocations = 0;
    let mut deallocations = 0;
    let mut sum_sq = 0.0;
    let mut counted = 0u64;
    let mut acknowledged = Vec::new();
    let warm_up = 1_000;
    // New peak filters that follow their lines, started off them at 105/155 Hz (the lines
    // are at 100/150 Hz): proven by rt-loop's validator and built here, off the RT path.
    // On the RT thread they lock, slew to the lines and follow them, recomputing their
    // coefficients sample by sample: all of it under the counting allocator.
    let tracked = |f: f64| {
        bus::PeakFilterSpec::fixed(f, 10.0, 0.005, bus::PeakZerosKind::Lhp)
            .tracking([0.85 * f, 1.15 * f], 0.02)
    };
    let validator =
        rt_loop::control_thread::RequestValidator::new(&settings, &settings.build().unwrap());
    let proven = validator
        .validate_peak_design(
            &bus::ModeRequest::new(8)
                .with_peak_design(bus::PeakDesign::new(&[tracked(105.0), tracked(155.0)]).unwrap()),
        )
        .expect("proven")
        .expect("a design");
    let mut new_peaks = Some(proven.track_peaks_filter());
    let mut tracking_seen = None;
    for k in 1..=CYCLES + warm_up {
        if k == CYCLES / 4 {
            let filter = new_peaks.take().unwrap();
            assert!(
                control_end
                    .offer(8, handoff::Change::TrackPeaks(filter))
                    .is_ok()
            );
        }
        if k == CYCLES / 2 - 1 {
            tracking_seen = Some(shared.tracking_status());
        }
        if k == CYCLES / 2 {
            // A mode switch with an excitation built here, off the RT path.
            let spec = MultisineSpec {
                sample_rate_hz: 20_000.0,
                record_len: 20_000,
                f_lo_hz: 200.0,
                f_hi_hz: 2_000.0,
                lines: 10,
                phases: Phases::Random { seed: 3 },
            };
            let excitation = Multisine::flat(&spec, 1e-4).unwrap().into();
            assert!(
                control_end
                    .offer(
                        7,
                        ModeChange {
                            mode: Mode::Track,
                            excitation,
                        },
                    )
                    .is_ok()
            );
        }
        let reading = sim.step(command_a);
        sensor_out
            .publish(common::sample(k, &reading, common::tick(&clock)))
            .unwrap();
        let counting = k > warm_up;
        if counting {
            start_counting();
        }
        let outcome = task.poll(clock.now_ns());
        if counting {
            let stats = stop_counting();
            allocations += stats.allocations;
            deallocations += stats.deallocations;
        }
        assert_eq!(outcome, PollOutcome::Answered, "cycle {k}");
        let command = command_in.receive().unwrap().expect("a command per sample");
        assert_eq!(command.answers_seq, k);
        command_a = command.current_a;
        telemetry_in.drain(|_| {}).unwrap();
        while let Ok(applied) = control_end.applied.pop() {
            match applied.request_id {
                8 => assert_eq!(applied.effective_seq, CYCLES / 4),
                7 => assert_eq!(applied.effective_seq, CYCLES / 2),
                other => panic!("request {other}"),
            }
            acknowledged.push(applied.request_id);
            drop(applied.replaced);
        }
        if k > 20_000 {
            sum_sq += reading.measured_um * reading.measured_um;
            counted += 1;
        }
    }
    // Then no sample for 100 ms of the clock (a stalled I/O side): the idle polls end the
    // 10 ms intervals on time, allocation-free as well (2 ms of wall time
    // between them, for the collector to hand the spare back).
    std::thread::sleep(std::time::Duration::from_millis(5));
    let before_idle = received.load(Ordering::Relaxed);
    for _ in 0..100 {
        clock.advance(1_000_000);
        start_counting();
        let outcome = task.poll(clock.now_ns());
        let stats = stop_counting();
        allocations += stats.allocations;
        deallocations += stats.deallocations;
        // Idle, and once the sensor timeout has passed its 0 A command.
        assert_ne!(outcome, PollOutcome::Answered);
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let idle_intervals = received.load(Ordering::Relaxed) - before_idle;
    assert!(
        idle_intervals >= 9,
        "{idle_intervals} intervals ended in 100 ms without samples"
    );
    task.finish();
    done.store(true, Ordering::Relaxed);
    let intervals = collector_thread.join().unwrap();
    assert_eq!(
        (allocations, deallocations),
        (0, 0),
        "the RT task allocated on its thread"
    );
    assert!(
        intervals >= 2,
        "timing intervals were handed over ({intervals})"
    );
    assert_eq!(acknowledged, [8, 7], "both changes applied, in order");
    // The tracking filters found their lines from 5 Hz off within the 1.25 s they ran
    // (status stored by the RT thread; the type-2 loop may still overshoot a little).
    let seen = tracking_seen.unwrap();
    let filters: Vec<_> = seen.filters().collect();
    assert_eq!(filters.len(), 2, "{seen:?}");
    for ((filter_hz, _, _, locked), line_hz) in filters.iter().zip([100.0, 150.0]) {
        assert!(*locked && (filter_hz - line_hz).abs() < 0.5, "{filters:?}");
    }
    assert_eq!(task_mode(&shared), Mode::Track);
    // The loop really controls: tracking error in the tens of nm.
    let rms_nm = (sum_sq / counted as f64).sqrt() * 1e3;
    assert!(
        rms_nm > 5.0 && rms_nm < 60.0,
        "tracking error {rms_nm} nm rms"
    );
}

fn task_mode(shared: &SharedStatus) -> Mode {
    Mode::from_u32(shared.mode.load(Ordering::Relaxed)).unwrap()
}
