//! Round trips of every payload, instance isolation, name validation, interoperability.

use bus::iceoryx2::prelude::*;
use bus::*;
use testkit::unique_instance;

fn pair(tag: &str) -> (Bus, Bus) {
    let instance = unique_instance(tag);
    (
        Bus::open(&instance, Role::Io).unwrap(),
        Bus::open(&instance, Role::RtLoop).unwrap(),
    )
}

#[test]
fn sensor_round_trip() {
    let (io, rt) = pair("se");
    let tx = io.sensor_publisher().unwrap();
    let rx = rt.sensor_subscriber().unwrap();
    let s = SensorSample {
        seq: 42,
        sample_time_ns: 1,
        published_ns: 2,
        distance_um: 12.5,
        applied_current_a: -0.25,
        applied_command_seq: 41,
        flags: SensorFlags::SERVO_ON | SensorFlags::SIMULATED,
        _reserved: 0,
    };
    assert_eq!(tx.publish(s).unwrap(), 1);
    assert_eq!(rx.receive().unwrap(), Some(s));
    assert_eq!(rx.receive().unwrap(), None);
}

#[test]
fn command_round_trip_and_latest_only() {
    let (io, rt) = pair("co");
    let tx = rt.command_publisher().unwrap();
    let rx = io.command_subscriber().unwrap();
    for seq in 1..=10 {
        tx.publish(ActuatorCommand {
            answers_seq: seq,
            current_a: seq as f64,
            flags: CommandFlags::SERVO_ON,
            mode: Mode::Track.into(),
            ..Default::default()
        })
        .unwrap();
    }
    // queue depth 2 with overflow: the writer never blocked, the newest survived
    let (latest, skipped) = rx.receive_latest().unwrap().unwrap();
    assert_eq!(latest.answers_seq, 10);
    assert_eq!(skipped, QOS_LATEST.buffer - 1);
    assert_eq!(Mode::try_from(latest.mode), Ok(Mode::Track));
}

#[test]
fn telemetry_round_trip() {
    let instance = unique_instance("te");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let an = Bus::open(&instance, Role::Analyzer).unwrap();
    let tx = rt.telemetry_publisher().unwrap();
    let rx = an.telemetry_subscriber().unwrap();
    let mut batch = TelemetryBatch::default();
    for i in 0..TELEMETRY_BATCH_LEN as u64 {
        batch.push(TelemetrySample {
            seq: 100 + i,
            time_ns: i * 50_000,
            measurement_um: i as f64,
            command_a: -(i as f64),
            excitation_um: 0.5,
            mode: Mode::Identify.into(),
            flags: TelemetryFlags::combine(SensorFlags::SERVO_ON, CommandFlags::EXCITATION_ACTIVE),
        });
    }
    for k in 0..5u64 {
        let mut b = batch;
        b.first_seq += k * 20;
        tx.publish(b).unwrap();
    }
    let mut got = Vec::new();
    assert_eq!(rx.drain(|b| got.push(*b)).unwrap(), 5);
    assert_eq!(got[0], batch);
    assert_eq!(got[4].first_seq, 180);
    assert_eq!(got[0].valid().len(), TELEMETRY_BATCH_LEN);
}

#[test]
fn status_round_trips_with_history_for_late_joiners() {
    let (io, rt) = pair("st");
    let rt_tx = rt.rt_status_publisher().unwrap();
    let io_tx = io.io_status_publisher().unwrap();
    let rts = RtLoopStatus {
        status_seq: 3,
        pid: std::process::id(),
        deadline_misses: 7,
        mode: Mode::Track.into(),
        round_trip: TimingStats {
            p50_ns: 10_000,
            p99_ns: 20_000,
            p999_ns: 30_000,
            max_ns: 40_000,
        },
        ..Default::default()
    };
    let ios = IoStatus {
        status_seq: 9,
        pid: std::process::id(),
        commands_late: 2,
        actuator_current_a: 0.125,
        ..Default::default()
    };
    rt_tx.publish(rts).unwrap();
    io_tx.publish(ios).unwrap();
    // subscribers created after publishing still get the last heartbeat (history 1); iceoryx2
    // delivers the history when the publisher next updates its connections (any publish does)
    let sup = Bus::open(rt.instance().as_str(), Role::Supervisor).unwrap();
    let rt_rx = sup.rt_status_subscriber().unwrap();
    let io_rx = sup.io_status_subscriber().unwrap();
    rt_tx.update_connections().unwrap();
    io_tx.update_connections().unwrap();
    assert_eq!(rt_rx.receive().unwrap(), Some(rts));
    assert_eq!(io_rx.receive().unwrap(), Some(ios));
}

#[test]
fn mode_request_response_round_trip() {
    let instance = unique_instance("mo");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let sup = Bus::open(&instance, Role::Supervisor).unwrap();
    let server = rt.mode_server().unwrap();
    let client = sup.mode_client().unwrap();

    let req = ModeRequest::new(11)
        .with_mode(Mode::Identify)
        .with_robot_servo(true)
        .with_excitation(ExcitationSettings::new(
            ExcitationKind::Multisine,
            0.2,
            (5.0, 1500.0),
            1234,
        ));
    let pending = client.send_copy(req).unwrap();
    let active = server.receive().unwrap().unwrap();
    assert_eq!(*active.payload(), req);
    assert_eq!(active.payload().requested_mode(), Ok(Some(Mode::Identify)));
    active
        .send_copy(ModeResponse::accepted(11, 5000, Mode::Identify))
        .unwrap();
    drop(active);
    let resp = pending.receive().unwrap().unwrap();
    assert!(resp.is_accepted());
    assert_eq!(resp.effective_seq, 5000);
    assert_eq!(resp.request_id, 11);

    let pending = client
        .send_copy(ModeRequest::new(12).with_mode(Mode::Analyze))
        .unwrap();
    let active = server.receive().unwrap().unwrap();
    active
        .send_copy(ModeResponse::rejected(
            12,
            ReasonCode::SafeStateLatched,
            Mode::Off,
            "fault latched: sensor out of range",
        ))
        .unwrap();
    drop(active);
    let resp = pending.receive().unwrap().unwrap();
    assert!(!resp.is_accepted());
    assert_eq!(resp.reason(), Ok(ReasonCode::SafeStateLatched));
    assert_eq!(resp.message(), "fault latched: sensor out of range");
    assert_eq!(resp.effective_seq, ModeResponse::NOT_APPLIED);
}

#[test]
fn instances_are_isolated() {
    let a = Bus::open(&unique_instance("ia"), Role::Io).unwrap();
    let b = Bus::open(&unique_instance("ib"), Role::Io).unwrap();
    let a_rt = Bus::open(a.instance().as_str(), Role::RtLoop).unwrap();
    let b_rt = Bus::open(b.instance().as_str(), Role::RtLoop).unwrap();
    let a_tx = a.sensor_publisher().unwrap();
    // each instance may have its own single sensor publisher
    let b_tx = b.sensor_publisher().unwrap();
    let a_rx = a_rt.sensor_subscriber().unwrap();
    let b_rx = b_rt.sensor_subscriber().unwrap();
    assert_eq!(
        a_tx.publish(SensorSample {
            seq: 1,
            ..Default::default()
        })
        .unwrap(),
        1
    );
    assert_eq!(b_rx.receive().unwrap(), None);
    assert_eq!(a_rx.receive().unwrap().unwrap().seq, 1);
    b_tx.publish(SensorSample {
        seq: 2,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(a_rx.receive().unwrap(), None);
    assert_eq!(b_rx.receive().unwrap().unwrap().seq, 2);

    // node listings are per instance too
    let a_peers = a.peers().unwrap();
    assert_eq!(a_peers.len(), 2, "{a_peers:?}");
    assert!(a_peers.iter().all(|p| {
        p.node_name
            .starts_with(&format!("nanotrack/{}/", a.instance()))
    }));
}

#[test]
fn timing_histograms_round_trip_with_the_newest_interval_for_late_joiners() {
    let (_io, rt) = pair("th");
    let tx = rt.timing_histogram_publisher().unwrap();
    let rx = rt.timing_histogram_subscriber().unwrap();
    let interval = |seq: u64, name: &str| {
        let mut h = TimingHistogramInterval {
            interval_seq: seq,
            start_ns: seq * 1_000_000_000,
            end_ns: (seq + 1) * 1_000_000_000,
            total_count: 20_000,
            max_ns: 61_000,
            ..TimingHistogramInterval::default()
        };
        h.set_name(name).unwrap();
        assert!(h.set_encoding(&[0x1c, 0x84, 0x93, 0x14, seq as u8]));
        h
    };
    let names = ["period", "transport", "compute", "sample_to_command"];
    for seq in 1..=2 {
        for name in names {
            tx.publish(interval(seq, name)).unwrap();
        }
    }
    let mut got = Vec::new();
    rx.drain(|h| got.push(*h)).unwrap();
    assert_eq!(got.len(), 8);
    assert_eq!(got[7], interval(2, "sample_to_command"));
    assert_eq!(got[7].encoding(), Some(&[0x1c, 0x84, 0x93, 0x14, 2][..]));
    // A subscriber that joins later gets the newest interval's four (history 4).
    let late = Bus::open(rt.instance().as_str(), Role::Analyzer).unwrap();
    let late_rx = late.timing_histogram_subscriber().unwrap();
    tx.update_connections().unwrap();
    let mut history = Vec::new();
    late_rx
        .drain(|h| history.push((h.interval_seq, h.name().to_owned())))
        .unwrap();
    assert_eq!(
        history,
        names.map(|n| (2, n.to_owned())).to_vec(),
        "the last interval, every name"
    );
    // One writer: a second publisher is refused.
    let other = Bus::open(rt.instance().as_str(), Role::Tool).unwrap();
    assert!(other.timing_histogram_publisher().is_err());
}

#[test]
fn second_writer_is_refused() {
    let (io, _rt) = pair("sw");
    let _first = io.sensor_publisher().unwrap();
    let other = Bus::open(io.instance().as_str(), Role::Io).unwrap();
    let err = other.sensor_publisher().unwrap_err();
    assert!(
        matches!(
            err,
            BusError::Port {
                port: "publisher",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn invalid_instance_names_are_refused_with_a_message() {
    for (name, needle) in [
        ("", "empty"),
        ("lab/1", "'/'"),
        ("lab 1", "' '"),
        ("-lab", "must start with an ASCII letter or digit"),
        (
            "a-very-long-instance-name-that-exceeds-the-limit",
            "at most 32",
        ),
    ] {
        let err = Bus::open(name, Role::Tool).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, BusError::InvalidInstance { .. }));
        assert!(msg.contains(needle), "{name:?}: {msg}");
        assert!(msg.contains(&format!("{name:?}")), "{msg}");
    }
}

/// `RtIpc` uses exactly the concepts of `ipc::Service`: a plain iceoryx2 process (or the
/// iceoryx2 CLI tools) can talk to a nanotrack bus.
#[test]
fn interoperates_with_plain_ipc_service() {
    let instance = unique_instance("ip");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let rx = rt.sensor_subscriber().unwrap();

    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let service = node
        .service_builder(&ServiceName::new(&rt.names().sensor).unwrap())
        .publish_subscribe::<SensorSample>()
        .open()
        .unwrap();
    assert!(
        service
            .attributes()
            .iter()
            .any(|a| format!("{}={}", a.key(), a.value())
                == format!("{CONTRACT_ATTRIBUTE_KEY}={CONTRACT_VERSION}"))
    );
    let tx = service.publisher_builder().create().unwrap();
    tx.send_copy(SensorSample {
        seq: 77,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(rx.receive().unwrap().unwrap().seq, 77);
}
