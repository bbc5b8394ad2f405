//! Issue 13, item 8: a request answered Busy stayed in the ring and was
//! applied later, when the RT thread came back. Now the control thread
//! withdraws a request the RT thread has not claimed in time, and the RT
//! thread applies only a request it claimed (`rt_loop::handoff`): a request
//! answered Busy is never applied, one answered as applied always was.

#[allow(dead_code)]
mod common;

use control::Settings;
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use realtime::clock::{Clock, ManualClock};
use realtime::timing::{TimingSet, interval_channel};
use rt_loop::handoff::{self, Submitted};
use rt_loop::shared::SharedStatus;
use rt_loop::task::{PollOutcome, RtTask, TIMING_NAMES};
use std::collections::BTreeSet;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::time::Duration;

fn change(mode: Mode) -> ModeChange {
    ModeChange {
        mode,
        excitation: Excitation::Off,
    }
}

/// The RT thread held back (not polling) while a request times out: the
/// request is answered Busy, and when the thread runs again the loop stays
/// in its mode. A request submitted while it runs is applied.
#[test]
fn a_request_answered_busy_is_never_applied_when_the_rt_thread_comes_back() {
    let settings = Settings::paper();
    let instance = format!("rtbusy{}", std::process::id());
    let (peers, ports) = common::open(&instance);
    let (mut control, rt_end) = handoff::channel();
    let shared = Arc::new(SharedStatus::default());
    let template = TimingSet::from_names(&TIMING_NAMES).unwrap();
    let clock = common::clock();
    let (recorder, _collector) = interval_channel(&template, 1_000_000_000, clock.now_ns());
    let mut task = RtTask::new(
        LoopController::new(&settings).unwrap(),
        ports,
        rt_end,
        Arc::clone(&shared),
        recorder,
        common::paper_params(),
        clock.clone(),
    );
    let mut sim = PlantSimulator::new(&settings).unwrap();
    let mut seq = 0u64;
    let mut step = |task: &mut RtTask<ManualClock>, n: usize| {
        for _ in 0..n {
            seq += 1;
            let reading = sim.step(0.0);
            peers
                .sensor_out
                .publish(common::sample(seq, &reading, common::tick(&clock)))
                .unwrap();
            assert_eq!(task.poll(clock.now_ns()), PollOutcome::Answered);
            while peers.command_in.receive().unwrap().is_some() {}
            peers.telemetry_in.drain(|_| {}).unwrap();
        }
    };
    step(&mut task, 100);
    assert_eq!(task.controller().mode(), Mode::Off);

    // the RT thread does not run while the control thread waits
    let outcome = control.submit(1, change(Mode::Analyze), Duration::from_millis(20));
    assert_eq!(outcome, Submitted::Busy);
    // it runs again: the refused request must not take effect
    step(&mut task, 1000);
    assert_eq!(
        task.controller().mode(),
        Mode::Off,
        "a request answered Busy was applied"
    );
    assert_eq!(shared.mode.load(Relaxed), Mode::Off.as_u32());
    // it came back unapplied, to be freed on the control thread
    let back = control.applied.pop().expect("the withdrawn request back");
    assert_eq!(back.request_id, 1);
    assert!(!back.was_applied());
    assert!(control.applied.pop().is_err());

    // a request the RT thread takes is applied, and acknowledged as such
    let ticket = control.offer(2, change(Mode::Analyze)).unwrap();
    step(&mut task, 1);
    assert!(!control.withdraw(ticket), "claimed: no longer withdrawable");
    let ack = control.applied.pop().expect("the acknowledgement");
    assert_eq!((ack.request_id, ack.effective_seq), (2, seq));
    assert!(ack.was_applied());
    assert_eq!(task.controller().mode(), Mode::Analyze);
    task.finish();
}

/// The race itself: an RT side that takes requests at random moments and a
/// control side that submits with timeouts around the RT side's delay.
/// Every request answered as applied was applied, exactly once; none
/// answered Busy ever was.
#[test]
fn busy_and_applied_answers_agree_with_what_the_rt_thread_did() {
    const REQUESTS: u64 = 3000;
    let (mut control, mut rt) = handoff::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let rt_stop = Arc::clone(&stop);
    let rt_thread = std::thread::spawn(move || {
        let mut applied = Vec::new();
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut seq = 0;
        while !rt_stop.load(Relaxed) {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            // 0 .. 255 µs between polls, like a thread descheduled now and then
            std::thread::sleep(Duration::from_micros(state % 256));
            seq += 1;
            if let Some(request) = rt.take() {
                applied.push(request.request_id);
                rt.acknowledge(handoff::Applied {
                    request_id: request.request_id,
                    ticket: request.ticket,
                    effective_seq: seq,
                    replaced: request.change,
                });
            }
        }
        // what was still queued is withdrawn, or would be taken now
        while let Some(request) = rt.take() {
            applied.push(request.request_id);
        }
        applied
    });
    let (mut busy, mut accepted) = (BTreeSet::new(), BTreeSet::new());
    let mut submit = |id: u64, timeout: Duration| {
        match control.submit(id, change(Mode::Analyze), timeout) {
            Submitted::Applied { .. } => accepted.insert(id),
            Submitted::Busy => busy.insert(id),
            Submitted::RtGone => panic!("the RT side is running"),
        };
        // Whether both answers have occurred.
        !accepted.is_empty() && !busy.is_empty()
    };
    let mut both_answers = false;
    for id in 1..=REQUESTS {
        // around the RT side's delay, and every 16th long enough to be taken
        // even when this VM's sleeps overshoot by milliseconds (so that both
        // answers occur however loaded the machine is)
        let timeout = if id % 16 == 0 {
            Duration::from_millis(50)
        } else {
            Duration::from_micros((id * 37) % 300)
        };
        both_answers = submit(id, timeout);
    }
    // A host that starves one side for the whole run (a SCHED_FIFO benchmark on both
    // cores) can leave one answer unseen. Then more requests follow, alternating a
    // timeout of zero (withdrawn before the RT side polls) and one of a second (taken),
    // until both answers have occurred; each is judged like the others.
    for id in REQUESTS + 1..=2 * REQUESTS {
        if both_answers {
            break;
        }
        let timeout = if id % 2 == 0 {
            Duration::ZERO
        } else {
            Duration::from_secs(1)
        };
        both_answers = submit(id, timeout);
    }
    stop.store(true, Relaxed);
    let applied = rt_thread.join().unwrap();
    let applied_set: BTreeSet<u64> = applied.iter().copied().collect();
    assert_eq!(applied.len(), applied_set.len(), "a request applied twice");
    println!(
        "{} applied, {} busy of {}",
        accepted.len(),
        busy.len(),
        accepted.len() + busy.len()
    );
    assert!(
        !accepted.is_empty() && !busy.is_empty(),
        "the race was not exercised"
    );
    let wrongly: Vec<_> = busy.intersection(&applied_set).collect();
    assert!(wrongly.is_empty(), "answered Busy but applied: {wrongly:?}");
    assert_eq!(accepted, applied_set, "answered applied but not applied");
}
