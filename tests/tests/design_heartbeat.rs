//! rt-loop keeps its heartbeat while it proves a peak-filter design: the proof of a tracked
//! design (each filter at 9 frequencies of its range, `rt_loop::control_thread`) takes
//! about 0.85 s per filter, and the control thread that publishes the heartbeat every
//! 100 ms used to do it itself, so that a supervisor saw a live rt-loop as silent for
//! seconds. The proof now runs on a worker thread; a request that comes meanwhile is
//! answered Busy, naming the design being proven.

use std::time::{Duration, Instant};

use bus::{Bus, ModeRequest, PeakDesign, PeakFilterSpec, PeakZerosKind, ReasonCode, Role};
use testkit::io_peer::{IoPeer, lockstep_sample as sample};
use testkit::serial;

#[test]
fn the_heartbeat_goes_on_while_a_tracked_design_is_proven() {
    let _serial = serial();
    let mut io = IoPeer::start("dhb", &[]);
    let tool = Bus::open(&io.instance, Role::Tool).expect("tool node");
    let client = tool.mode_client().expect("mode client");
    let status = tool.rt_status_subscriber().expect("status subscriber");
    let step = |io: &mut IoPeer, k: u64| {
        let seq = io.next_seq();
        io.exchange(
            sample(seq, 0.05 * (k as f64 * 0.01).sin()),
            Duration::from_secs(2),
            |c| c.answers_seq == seq,
        )
        .unwrap_or_else(|| panic!("sample {seq} not answered\n{}", io.log()));
    };
    for k in 0..2_000 {
        step(&mut io, k);
    }
    // Two tracked filters: two ranges of 9 proofs each, and both ends together.
    let design = PeakDesign::new(&[
        PeakFilterSpec::fixed(100.0, 10.0, 0.005, PeakZerosKind::Lhp).tracking([85.0, 120.0], 0.02),
        PeakFilterSpec::fixed(150.0, 10.0, 0.005, PeakZerosKind::Lhp)
            .tracking([135.0, 165.0], 0.02),
    ])
    .unwrap();
    let sent = Instant::now();
    let pending = client
        .send_copy(ModeRequest::new(11).with_peak_design(design))
        .expect("send the design");
    let mut last_beat: Option<u64> = None;
    let mut longest_gap_ns = 0u64;
    let mut beats = 0u64;
    let mut busy_answer = None;
    let mut second = None;
    let mut k = 2_000;
    let answer = loop {
        assert!(
            sent.elapsed() < Duration::from_secs(30),
            "no answer to the design\n{}",
            io.log()
        );
        // Keep the loop stepping (the RT thread takes a change on a sample).
        step(&mut io, k);
        k += 1;
        while let Ok(Some(s)) = status.receive() {
            if let Some(last) = last_beat {
                longest_gap_ns = longest_gap_ns.max(s.published_ns.saturating_sub(last));
            }
            last_beat = Some(s.published_ns);
            beats += 1;
        }
        if second.is_none() && sent.elapsed() > Duration::from_millis(300) {
            second = Some(
                client
                    .send_copy(ModeRequest::new(12))
                    .expect("send a second request"),
            );
        }
        if let Some(p) = &second
            && let Ok(Some(r)) = p.receive()
        {
            busy_answer = Some(*r.payload());
        }
        if let Ok(Some(r)) = pending.receive() {
            break *r.payload();
        }
    };
    let proof = sent.elapsed();
    println!(
        "design answered after {:.2} s ({}): {beats} heartbeats meanwhile, the longest gap {:.0} ms",
        proof.as_secs_f64(),
        answer.message(),
        longest_gap_ns as f64 / 1e6
    );
    assert!(answer.is_accepted(), "{}\n{}", answer.message(), io.log());
    assert!(
        proof > Duration::from_millis(500),
        "the proof took {proof:?}: too short to tell a held heartbeat"
    );
    assert!(beats >= 3, "{beats} heartbeats during {proof:?}");
    assert!(
        longest_gap_ns < 400_000_000,
        "the heartbeat stopped for {} ms during the proof",
        longest_gap_ns / 1_000_000
    );
    let busy = busy_answer.expect("the request sent during the proof was answered");
    assert_eq!(busy.reason(), Ok(ReasonCode::Busy), "{}", busy.message());
    assert!(
        busy.message().contains("being proven"),
        "{}",
        busy.message()
    );
    drop((pending, second, client, status, tool));
    io.finish();
}
