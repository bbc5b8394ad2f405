//! The trust boundary on the bus (issue 7, items 2 and 5): every value that
//! arrives over shared memory is validated before it reaches the controller
//! or the actuator. The test process takes the place of the peer (it opens
//! the bus as the I/O process for rt-loop, as the controller for plant-sim)
//! and sends what a faulty or rogue peer could: readings out of range, NaN
//! and infinite readings, repeated and older sample numbers, NaN and
//! over-limit currents.
//!
//! A *second* writer on a service is not possible: every publish-subscribe
//! service allows one publisher (`bus::ports::QOS_*`, `max_publishers: 1`),
//! so the rogue publisher of these tests is the only one; that is checked
//! too.

use std::time::{Duration, Instant};

use bus::{ActuatorCommand, Bus, CommandFlags, Mode, Role, SensorFlags, SensorSample};
use testkit::io_peer::{IoPeer, assert_answers_of_an_in_process_controller};
use testkit::set::plant_sim_args;
use testkit::{
    CleanOnDrop, Proc, Scratch, clean_up_instance, number_after, read_log, serial, wait_for,
};

#[path = "common/test_io.rs"]
mod test_io;
use test_io::TestIo;

/// The test as the I/O process of one rt-loop (started in `analyze`), in
/// lockstep: each sample is answered before the next goes out, so no
/// timing is involved and rt-loop applies no sensor timeout.
impl TestIo {
    fn start(tag: &str) -> Self {
        Self(IoPeer::start(tag, &[]))
    }

    /// Publishes a sample with `seq` and waits up to `timeout` for the
    /// command that answers it.
    fn send(
        &mut self,
        seq: u64,
        distance_um: f64,
        flags: SensorFlags,
        timeout: Duration,
    ) -> Option<ActuatorCommand> {
        let now = bus::monotonic_ns();
        let sample = SensorSample {
            seq,
            sample_time_ns: now,
            published_ns: now,
            distance_um,
            flags: flags | SensorFlags::LOCKSTEP | SensorFlags::SIMULATED,
            ..SensorSample::default()
        };
        self.0.exchange(sample, timeout, |c| c.answers_seq == seq)
    }

    /// The next sample in sequence; it must be answered.
    fn next(&mut self, distance_um: f64, flags: SensorFlags) -> ActuatorCommand {
        let seq = self.0.next_seq();
        let c = self
            .send(seq, distance_um, flags, Duration::from_secs(2))
            .unwrap_or_else(|| panic!("sample {seq} not answered\n{}", self.log()));
        self.0.answered(distance_um, c);
        c
    }

    /// The answers are those of an in-process controller stepped over
    /// exactly the answered readings, bit for bit (a reading that reached
    /// rt-loop's controller without being answered would have changed its
    /// state, and every answer after it).
    fn assert_controller_saw_only_the_answered_readings(&self) {
        assert_answers_of_an_in_process_controller(&self.answered);
    }

    /// 2 000 samples of a small in-range disturbance: the loop runs in analyze.
    fn warm_up(&mut self) -> ActuatorCommand {
        let mut last = None;
        for k in 0..2000 {
            let d = 0.05 * (k as f64 * 0.01).sin();
            last = Some(self.next(d, SensorFlags::empty()));
        }
        let c = last.unwrap();
        assert_eq!(Mode::try_from(c.mode), Ok(Mode::Analyze), "{c:?}");
        assert!(c.current_a.is_finite());
        c
    }

    fn finish(self) {
        self.0.finish();
    }
}

/// The answer to a bad reading is already the safe state: 0 A, flagged,
/// mode off. The I/O process applies it from the next sample, so the
/// actuator is safe within one period of the reading; the loop stays off.
fn assert_trips(name: &str, distance_um: f64, flags: SensorFlags, message: &str) {
    let _serial = serial();
    let mut io = TestIo::start(name);
    io.warm_up();
    let c = io.next(distance_um, flags);
    println!("{name}: reading {distance_um} flags {flags:?} answered with {c:?}");
    assert_eq!(c.current_a, 0.0, "{name}: {c:?}");
    assert!(
        c.flags.intersects(CommandFlags::SAFE_STATE),
        "{name}: {c:?}"
    );
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Off), "{name}: {c:?}");
    // latched: good readings afterwards stay at 0 A in off
    for _ in 0..100 {
        let c = io.next(0.0, SensorFlags::empty());
        assert_eq!(c.current_a, 0.0);
        assert_eq!(Mode::try_from(c.mode), Ok(Mode::Off));
    }
    assert!(
        wait_for(Duration::from_secs(2), || read_log(&io.dir, "rt-loop")
            .contains(message)),
        "{name}: rt-loop did not report `{message}`:\n{}",
        read_log(&io.dir, "rt-loop")
    );
    io.finish();
}

#[test]
fn a_reading_beyond_the_range_trips_within_the_same_step() {
    // the sensor range is 2.5 µm: ±1.25 µm around the working point
    assert_trips(
        "oor",
        1.3,
        SensorFlags::empty(),
        "sensor out of range: safe state",
    );
    assert_trips(
        "oorn",
        -1.26,
        SensorFlags::empty(),
        "sensor out of range: safe state",
    );
}

#[test]
fn a_reading_flagged_out_of_range_trips_within_the_same_step() {
    assert_trips(
        "oorf",
        0.5,
        SensorFlags::OUT_OF_RANGE,
        "sensor out of range: safe state",
    );
}

#[test]
fn nan_and_infinite_readings_trip_within_the_same_step() {
    assert_trips(
        "nan",
        f64::NAN,
        SensorFlags::empty(),
        "invalid sensor reading: safe state",
    );
    assert_trips(
        "inf",
        f64::NEG_INFINITY,
        SensorFlags::empty(),
        "invalid sensor reading: safe state",
    );
}

/// `SensorFlags::SENSOR_FAULT` says the reading is not valid: rt-loop trips
/// on it, whatever the value, with its own cause (`SensorFault`).
#[test]
fn a_reading_flagged_as_a_sensor_fault_trips_within_the_same_step() {
    assert_trips(
        "fault",
        0.1,
        SensorFlags::SENSOR_FAULT,
        "sensor fault reported by the I/O process: safe state",
    );
}

#[test]
fn repeated_and_older_sample_numbers_are_not_answered() {
    let _serial = serial();
    let mut io = TestIo::start("seq");
    io.warm_up();
    let last = io.seq;
    // the same number again, an older one, and 0: none is answered (a
    // controller answering a sample twice would step its state twice)
    for seq in [last, last - 10, 0] {
        let c = io.send(seq, 1.0, SensorFlags::empty(), Duration::from_millis(200));
        assert!(c.is_none(), "sample {seq} answered again: {c:?}");
    }
    // and the loop goes on in analyze with the next number
    let c = io.next(0.0, SensorFlags::empty());
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Analyze), "{c:?}");
    // a short jump ahead (a publish the I/O side failed) is a gap, counted
    // and answered in analyze ...
    io.seq += 3;
    let c = io.next(0.0, SensorFlags::empty());
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Analyze), "{c:?}");
    for k in 0..200 {
        io.next(0.05 * (k as f64 * 0.01).cos(), SensorFlags::empty());
    }
    // the bogus readings of 1.0 µm did not reach the controller
    io.assert_controller_saw_only_the_answered_readings();
    // ... a longer one leaves the difference equations out of phase: the
    // loop trips (`SensorGap`) and answers with 0 A in the safe state
    io.seq += 100;
    let c = io.next(0.0, SensorFlags::empty());
    assert_eq!(Mode::try_from(c.mode), Ok(Mode::Off), "{c:?}");
    assert_eq!(c.current_a, 0.0, "{c:?}");
    assert!(c.flags.intersects(CommandFlags::SAFE_STATE), "{c:?}");
    io.finish();
}

#[test]
fn a_second_writer_is_refused_on_every_service_of_a_running_instance() {
    let _serial = serial();
    let io = TestIo::start("two");
    let rogue = Bus::open(&io.instance, Role::Tool).expect("a tool node");
    let err = rogue.sensor_publisher().unwrap_err().to_string();
    println!("second sensor publisher: {err}");
    assert!(err.contains("sensor"), "{err}");
    assert!(rogue.command_publisher().is_err(), "second command writer");
    assert!(
        rogue.telemetry_publisher().is_err(),
        "second telemetry writer"
    );
    assert!(rogue.rt_status_publisher().is_err(), "second status writer");
    assert!(rogue.event_publisher().is_err(), "second event writer");
    assert!(
        rogue.timing_histogram_publisher().is_err(),
        "second writer of rt-loop's interval histograms"
    );
    assert!(rogue.mode_server().is_err(), "second mode server");
    // and a second I/O process refuses to start, exit 2
    let (code, _, err) = testkit::run(
        "plant-sim",
        &["--instance", &io.instance, "--samples", "10"],
    );
    assert_eq!(code, 2, "{err}");
    println!(
        "second plant-sim: {}",
        err.trim().lines().last().unwrap_or("")
    );
    drop(rogue);
    io.finish();
}

#[test]
fn plant_sim_never_applies_a_nan_or_over_limit_current() {
    let _serial = serial();
    let scratch = Scratch::new("cmd");
    let (instance, dir) = (&scratch.instance, &scratch.dir);
    // The test as the controller: it answers every sample at once.
    let bus = Bus::open(instance, Role::RtLoop).expect("open as rt-loop");
    let commands = bus.command_publisher().expect("command publisher");
    let sensor = bus.sensor_subscriber().expect("sensor subscriber");
    let record = dir.join("record.npy");
    let args = plant_sim_args(
        instance,
        &["--samples", "20000", "--record", record.to_str().unwrap()],
    );
    let mut io = Proc::spawn("plant-sim", &args, dir);
    const VALID_A: f64 = 0.01;
    const LIMIT_A: f64 = 5.0; // actuator.current_limit_a
    // what the rogue controller sends for sample k
    let current_for = |seq: u64| match seq % 1000 {
        100..=109 => f64::NAN,
        200..=209 => 5.5, // above the limit
        300..=309 => f64::INFINITY,
        400..=409 => -7.0,
        _ => VALID_A,
    };
    let end = Instant::now() + Duration::from_secs(30);
    let mut last = 0;
    let (mut sent_valid, mut sent_bad) = (0u64, 0u64);
    let exit = loop {
        if let Some(status) = io.wait_timeout(Duration::ZERO) {
            break status;
        }
        assert!(
            Instant::now() < end,
            "plant-sim did not finish 20 000 samples in 30 s"
        );
        while let Ok(Some(s)) = sensor.receive() {
            last = s.seq;
            let now = bus::monotonic_ns();
            let current_a = current_for(s.seq);
            // a publish error would let the test pass with nothing sent
            commands
                .publish(ActuatorCommand {
                    answers_seq: s.seq,
                    sample_time_ns: s.sample_time_ns,
                    published_ns: now,
                    current_a,
                    flags: CommandFlags::empty(),
                    mode: Mode::Track as u32,
                })
                .expect("publish the command");
            if current_a == VALID_A {
                sent_valid += 1;
            } else {
                sent_bad += 1;
            }
        }
        std::hint::spin_loop();
    };
    let log = read_log(dir, "plant-sim");
    assert!(exit.success(), "plant-sim: {exit}\n{log}");
    assert!(last > 0, "no sample arrived");
    assert!(sent_bad >= 40, "only {sent_bad} bad commands sent\n{log}");

    // the first refusal is reported by name: a sample of a bad range, with
    // the value sent and the reason that value has
    let first = log
        .lines()
        .find(|l| l.contains("refused the command answering sample "))
        .unwrap_or_else(|| panic!("no refusal reported\n{log}"));
    let seq = number_after(first, "refused the command answering sample ")
        .unwrap_or_else(|| panic!("no sample number in `{first}`"));
    let sent = current_for(seq);
    assert_ne!(
        sent, VALID_A,
        "refused sample {seq} had a valid command: `{first}`"
    );
    let why = if sent.is_finite() {
        "over the current limit"
    } else {
        "not finite"
    };
    assert!(
        first.contains(&format!("current_a = {sent} A ({why}, limit ±{LIMIT_A} A)")),
        "sample {seq} was sent {sent} A: `{first}`"
    );
    assert!(
        !log.contains("which was not published"),
        "a command answering a published sample was refused as unpublished\n{log}"
    );
    // every bad command that arrived in time for its sample is refused: only
    // the late ones (counted as late; good ones count there too) and those
    // the 2-deep command queue dropped after a stall of this test (sent but
    // not received) escape it
    let received = number_after(&log, "commands received ").expect("received count");
    let refused = number_after(&log, ", refused ").expect("refused count in the exit report");
    let late = number_after(&log, ", late ").expect("late count in the exit report");
    let applied = number_after(&log, ", applied ").expect("applied count in the exit report");
    let dropped = (sent_valid + sent_bad).saturating_sub(received);
    println!(
        "sent {sent_valid} valid and {sent_bad} bad commands; plant-sim: received {received}, \
         applied {applied}, refused {refused}, late {late}"
    );
    assert!(
        refused <= sent_bad && refused + late + dropped >= sent_bad && refused > 0,
        "refused {refused} of {sent_bad} bad commands ({late} late, {dropped} dropped)\n{log}"
    );
    assert!(
        applied <= sent_valid,
        "applied {applied} > {sent_valid} valid sent"
    );

    let t = recfile::read(&record).unwrap();
    let rows = t.rows();
    assert_eq!(rows, 20_000, "record rows");
    let (seq, applied_a) = (
        t.require("seq").unwrap(),
        t.require("applied_current_a").unwrap(),
    );
    let (mut refused_rows, mut valid_rows) = (0, 0);
    for r in 0..rows {
        let applied = applied_a[r];
        assert!(
            applied.is_finite() && applied.abs() <= LIMIT_A,
            "sample {} applied {applied} A\n{log}",
            seq[r]
        );
        // the refused values are never applied: only 0.01 A (held) or 0 A
        assert!(applied == VALID_A || applied == 0.0, "row {r}: {applied}");
        if applied == VALID_A {
            valid_rows += 1;
        } else if r > 1000 {
            refused_rows += 1;
        }
    }
    println!(
        "plant-sim applied 0.01 A on {valid_rows} and 0 A on {refused_rows} of {rows} samples after start-up"
    );
    // the valid current was applied: every command that arrived in time and
    // was not refused is applied to the next sample (the exit report's
    // accounting, exact but for one answer pending at the end), each such
    // sample and the ones holding it are at 0.01 A, and that is most of them
    let duplicate = number_after(&log, ", duplicate ").expect("duplicate count");
    let early_safe = number_after(&log, ", early safe requests ").expect("early-safe count");
    let answered = received - refused - late - duplicate - early_safe;
    assert!(
        applied <= answered && applied + 1 >= answered,
        "applied {applied} of {answered} valid answers received in time\n{log}"
    );
    assert!(
        valid_rows >= applied && 2 * valid_rows > rows as u64,
        "0.01 A on {valid_rows} rows of {rows}, {applied} commands applied\n{log}"
    );
    // ten refused commands in a row outlast the 4-period timeout: 0 A
    assert!(refused_rows > 0, "no sample at 0 A after start-up\n{log}");
    drop((commands, sensor, bus));
    io.terminate(Duration::from_secs(5));
    assert!(clean_up_instance(instance).is_empty());
}

/// Issue 13, item 7: "one writer per service" held only when the set created
/// the service. A tool that creates `command` first, allowing two
/// publishers, could drive the actuator beside rt-loop. The set's binaries
/// now check an existing service's limits on open and refuse one that is not
/// configured as the contract's, naming the service and the limit (exit 2).
#[test]
fn a_service_created_first_with_room_for_a_second_writer_is_refused() {
    let _serial = serial();
    for service in ["command", "sensor"] {
        let clean = CleanOnDrop::unique("twow");
        let instance = clean.name();
        let names = bus::Instance::new(instance).unwrap().services();
        // the rogue tool: the right payload type and contract version, one
        // publisher more than the contract allows, and it holds one
        let tool = Bus::open(instance, Role::Tool).expect("a tool node");
        let (name, writer): (String, Box<dyn std::any::Any>) = if service == "command" {
            let qos = bus::Qos {
                max_publishers: 2,
                ..bus::QOS_LATEST
            };
            let f = tool
                .pubsub::<ActuatorCommand>(&names.command, &qos)
                .unwrap();
            let p = f.publisher_builder().create().expect("publisher");
            (names.command.clone(), Box::new((f, p)))
        } else {
            let qos = bus::Qos {
                max_publishers: 2,
                ..bus::QOS_SENSOR
            };
            let f = tool.pubsub::<SensorSample>(&names.sensor, &qos).unwrap();
            let p = f.publisher_builder().create().expect("publisher");
            (names.sensor.clone(), Box::new((f, p)))
        };
        for bin in ["rt-loop", "plant-sim"] {
            let args: Vec<&str> = if bin == "rt-loop" {
                vec![
                    "--instance",
                    instance,
                    "--sched",
                    "other",
                    "--no-mlock",
                    "--duration",
                    "3",
                ]
            } else {
                vec!["--instance", instance, "--samples", "2000", "--quiet"]
            };
            let (code, _, err) = testkit::run(bin, &args);
            println!(
                "{bin} beside a {service} service with two publishers: exit {code}: {}",
                err.trim().lines().last().unwrap_or("")
            );
            assert_eq!(
                code, 2,
                "{bin} ran beside a second {service} writer:\n{err}"
            );
            assert!(
                err.contains(&format!(
                    "service {name} allows max_publishers = 2 where the contract allows 1"
                )),
                "{bin}: {err}"
            );
        }
        drop((writer, tool));
        assert!(clean_up_instance(instance).is_empty());
    }
}
