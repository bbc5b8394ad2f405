//! rt-loop against an I/O peer in real time (no LOCKSTEP flag), played by
//! the test: what the sample times and the gaps between samples do to it.
//!
//! - Issue 13, item 5: one bad timestamp must not hang the RT thread. Under
//!   `--wait sleep-spin` rt-loop sleeps until shortly before the next
//!   sample is due, computed from the last sample's `sample_time_ns`; a
//!   sample stamped at the end of time (or `seq = u64::MAX`) must neither
//!   put it to sleep beyond one period nor keep it from its stop flag.
//! - The sensor-loss trip timer (`rt_loop.sensor_loss_trip_periods`, 2000
//!   periods = 100 ms): samples back after a short loss are resumed as is
//!   (the controller kept its state: its answers are those of a controller
//!   that never saw the gap, bit for bit); after a loss longer than the
//!   trip time the loop trips to `off` (`SensorLost`), latched.

use std::time::{Duration, Instant};

use bus::{ActuatorCommand, CommandFlags, Mode, SensorFlags, SensorSample};
use testkit::io_peer::{IoPeer, assert_answers_of_an_in_process_controller};
use testkit::{serial, status_json, wait_for};

#[path = "common/test_io.rs"]
mod test_io;
use test_io::TestIo;

/// The test as the I/O process of one rt-loop in real time.
impl TestIo {
    fn start(tag: &str, wait: &str) -> Self {
        Self(IoPeer::start(tag, &["--wait", wait]))
    }

    /// Publishes a sample stamped `sample_time_ns` and waits up to
    /// `timeout` for the command that answers it (a sensor-timeout 0 A
    /// for the missing sample has the same `answers_seq` but echoes the
    /// previous sample's time: it is skipped).
    fn send_at(
        &mut self,
        seq: u64,
        sample_time_ns: u64,
        distance_um: f64,
        timeout: Duration,
    ) -> Option<ActuatorCommand> {
        let sample = SensorSample {
            seq,
            sample_time_ns,
            published_ns: bus::monotonic_ns(),
            distance_um,
            flags: SensorFlags::SIMULATED,
            ..SensorSample::default()
        };
        // the answer to the sample itself echoes its time
        self.0.exchange(sample, timeout, |c| {
            c.answers_seq == seq && c.sample_time_ns == sample_time_ns
        })
    }

    /// The next sample, stamped now; it must be answered.
    fn next(&mut self, distance_um: f64) -> ActuatorCommand {
        let seq = self.0.next_seq();
        let c = self
            .send_at(
                seq,
                bus::monotonic_ns(),
                distance_um,
                Duration::from_secs(2),
            )
            .unwrap_or_else(|| panic!("sample {seq} not answered\n{}", self.log()));
        self.0.answered(distance_um, c);
        c
    }

    /// `n` samples, one per period (as far as this process keeps up).
    fn run(&mut self, n: usize) -> ActuatorCommand {
        let mut last = None;
        for _ in 0..n {
            let k = self.seq as f64;
            let t = Instant::now();
            last = Some(self.next(0.05 * (k * 0.01).sin()));
            while t.elapsed() < Duration::from_micros(50) {
                std::hint::spin_loop();
            }
        }
        last.expect("n > 0")
    }

    fn finish(self) {
        let log = self.log();
        let status = self.0.finish();
        assert_eq!(
            status.and_then(|s| s.code()),
            Some(0),
            "rt-loop did not stop cleanly on SIGTERM ({status:?})\n{log}"
        );
    }
}

/// Under `--wait sleep-spin`, a sample stamped at the end of time
/// (`u64::MAX - 1`) is answered and the next sample, stamped now, is
/// answered too (rt-loop did not go to sleep until the end of time); the
/// largest sample number, `u64::MAX`, stamped at the end of time, neither
/// panics nor hangs it, and SIGTERM still stops it cleanly within 5 s.
#[test]
fn a_sample_from_the_far_future_neither_hangs_rt_loop_nor_keeps_it_from_stopping() {
    let _serial = serial();
    let mut io = TestIo::start("farfut", "sleep-spin");
    io.run(2000);
    io.seq += 1;
    let far = u64::MAX - 1;
    let seq = io.seq;
    let c = io
        .send_at(seq, far, 0.01, Duration::from_secs(2))
        .unwrap_or_else(|| panic!("the far-future sample was not answered\n{}", io.log()));
    assert!(c.current_a.is_finite(), "{c:?}");
    // the next sample, stamped now: answered at once, not at the end of time
    let c = io.run(200);
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Analyze), "{c:?}");
    // the largest sample number at the end of time, then the stop
    let c = io
        .send_at(u64::MAX, far, 0.01, Duration::from_secs(2))
        .unwrap_or_else(|| panic!("seq u64::MAX was not answered\n{}", io.log()));
    assert_eq!(c.answers_seq, u64::MAX);
    // rt-loop keeps running (its status is published) and is not in a panic
    std::thread::sleep(Duration::from_millis(300));
    assert!(io.rt.running(), "rt-loop ended\n{}", io.log());
    let v = status_json(&io.instance).1;
    assert_eq!(v["rt_loop"]["last_seq"].as_u64(), Some(u64::MAX), "{v:#}");
    let started = Instant::now();
    io.finish();
    println!(
        "stopped {:.3} s after SIGTERM",
        started.elapsed().as_secs_f64()
    );
}

/// A loss of the sensor shorter than the trip time (30 ms of 100 ms) is
/// resumed as is: no trip, the mode kept, and the controller's answers
/// after it are those of an in-process controller stepped over the same
/// readings without any gap, bit for bit. A loss longer than the trip time
/// (300 ms) trips the loop to off with the cause `SensorLost`: the answer to
/// the first sample back is already 0 A, `SAFE_STATE`, and the trip stays
/// latched while samples keep coming.
#[test]
fn a_short_sensor_loss_is_resumed_as_is_and_a_long_one_trips() {
    let _serial = serial();
    let mut io = TestIo::start("senloss", "spin");
    io.run(2000);

    // short loss: 30 ms without a sample
    std::thread::sleep(Duration::from_millis(30));
    let c = io.run(2000);
    assert_eq!(
        Mode::try_from(c.mode),
        Ok(Mode::Analyze),
        "{c:?}\n{}",
        io.log()
    );
    assert!(!c.flags.intersects(CommandFlags::SAFE_STATE), "{c:?}");
    assert!(
        io.answered
            .iter()
            .all(|(_, c)| !c.flags.intersects(CommandFlags::SAFE_STATE)),
        "an answer in the safe state\n{}",
        io.log()
    );
    // (the status is read while no sample comes: a trip is judged when the
    // samples are back, by the time since the last one)
    let v = status_json(&io.instance).1;
    assert!(v["rt_loop"]["trip"].is_null(), "tripped: {v:#}");
    // resumed as is: the controller's state carried over the gap
    assert_answers_of_an_in_process_controller(&io.answered);

    // long loss: 300 ms without a sample
    std::thread::sleep(Duration::from_millis(300));
    let c = io.next(0.01);
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Off), "{c:?}\n{}", io.log());
    assert_eq!(c.current_a, 0.0, "{c:?}");
    assert!(c.flags.intersects(CommandFlags::SAFE_STATE), "{c:?}");
    let c = io.run(200);
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Off), "not latched: {c:?}");
    assert_eq!(c.current_a, 0.0, "{c:?}");
    assert!(
        wait_for(Duration::from_secs(3), || {
            status_json(&io.instance).1["rt_loop"]["trip"]["cause"] == "SensorLost"
        }),
        "no SensorLost trip: {:#}",
        status_json(&io.instance).1
    );
    io.finish();
}
