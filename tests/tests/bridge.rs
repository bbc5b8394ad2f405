//! The Zenoh bridge (issue 18) through the real processes: `./run.sh --headless --lockstep
//! --zenoh ENDPOINT` starts the set with `nanotrack-bridge`, and a Zenoh subscriber in this
//! process (peer mode, loopback) sees the status, a mode-change event when the supervisor
//! switches the loop, timing, and telemetry blocks whose samples are contiguous and whose
//! values equal the analyzer's recording of the same samples; tools/zenoh_rms.py (Python,
//! eclipse-zenoh) prints the live rms of the same set. Two sets of different instances,
//! each with its bridge, publish side by side, each under its own prefix; a trip forced
//! on one arrives on its `events` key with its cause; the status comes at 1-10 Hz
//! (measured); a third bridge on an endpoint already taken is refused (exit 2).

use std::collections::BTreeMap;
use std::process::Command;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use nanotrack_bridge::TelemetryBlock;
use testkit::machine::run_sh_on;
use testkit::outside::{free_port, python_module};
use testkit::{Proc, Scratch, bin, serial, wait_for};
use zenoh::Wait;

/// A peer session on loopback connected to `endpoints`, and everything published under
/// `nanotrack/**` as (key, payload), through an unbounded channel (the callback never
/// blocks Zenoh).
fn subscriber(endpoints: &[String]) -> (zenoh::Session, mpsc::Receiver<(String, Vec<u8>)>) {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", r#""peer""#).unwrap();
    config
        .insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#)
        .unwrap();
    config
        .insert_json5(
            "connect/endpoints",
            &serde_json::to_string(endpoints).unwrap(),
        )
        .unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    let session = zenoh::open(config).wait().expect("a Zenoh session");
    let (tx, rx) = mpsc::channel();
    session
        .declare_subscriber("nanotrack/**")
        .callback(move |sample| {
            let _ = tx.send((
                sample.key_expr().as_str().to_owned(),
                sample.payload().to_bytes().into_owned(),
            ));
        })
        .background()
        .wait()
        .expect("a subscriber");
    (session, rx)
}

/// What arrived of one instance, by kind.
#[derive(Default)]
struct Seen {
    status: Vec<serde_json::Value>,
    /// When each status arrived (this process's clock), for the status rate.
    status_at: Vec<Instant>,
    /// How many telemetry blocks had arrived before each status.
    blocks_before_status: Vec<usize>,
    events: Vec<serde_json::Value>,
    timing: Vec<serde_json::Value>,
    blocks: Vec<TelemetryBlock>,
}

impl Seen {
    /// Takes one message of this instance; `false` when `key` is not under its prefix.
    fn add(&mut self, instance: &str, key: &str, payload: &[u8]) -> bool {
        let json = || serde_json::from_slice(payload).expect("JSON");
        match key.strip_prefix(&format!("nanotrack/{instance}/")) {
            Some("status") => {
                self.status.push(json());
                self.status_at.push(Instant::now());
                self.blocks_before_status.push(self.blocks.len());
            }
            Some("events") => self.events.push(json()),
            Some("timing") => self.timing.push(json()),
            Some("telemetry") => self
                .blocks
                .push(TelemetryBlock::decode(payload).expect("a telemetry block")),
            _ => return false,
        }
        true
    }

    /// Everything that has arrived for `instance` (anything else is ignored).
    fn take(&mut self, rx: &mpsc::Receiver<(String, Vec<u8>)>, instance: &str) {
        while let Ok((key, payload)) = rx.try_recv() {
            self.add(instance, &key, &payload);
        }
    }

    /// The sample number of the last record received.
    fn last_seq(&self) -> u64 {
        self.blocks
            .last()
            .and_then(|b| b.records.last())
            .map_or(0, |r| r.seq)
    }
}

/// `./run.sh --headless --lockstep --no-tune --zenoh ENDPOINT` on the scratch's instance,
/// results and logs in the scratch.
fn start_set(scratch: &Scratch, endpoint: &str) -> Proc {
    run_sh_on(
        "run.sh",
        &["--headless", "--lockstep", "--no-tune", "--zenoh", endpoint],
        &scratch.instance,
        &scratch.path("out"),
        &scratch.dir,
    )
}

/// `NAME ARGS`, which must exit 0: its stdout.
fn run_ok(name: &str, args: &[&str]) -> String {
    let (code, stdout, stderr) = testkit::run(name, args);
    assert_eq!(code, 0, "{name} {args:?}: {stderr}");
    stdout
}

/// `supervisor --instance INSTANCE ARGS`, which must exit 0: its stdout.
fn supervisor(instance: &str, args: &[&str]) -> String {
    let all: Vec<&str> = ["--instance", instance]
        .into_iter()
        .chain(args.iter().copied())
        .collect();
    run_ok("supervisor", &all)
}

/// The bridge's counts per key in a status (`bridge.keys`): every key dropped nothing.
fn assert_nothing_dropped(status: &serde_json::Value) {
    for key in ["status", "events", "telemetry", "timing"] {
        let counts = &status["bridge"]["keys"][key];
        assert_eq!(counts["dropped"], 0, "{key}: {counts}");
        assert!(counts["capacity"].as_u64() >= Some(2), "{key}: {counts}");
    }
}

#[test]
fn a_subscriber_sees_status_events_timing_and_the_recorded_telemetry() {
    let _serial = serial();
    let scratch = Scratch::new("bridge");
    let out = scratch.path("out");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut run = start_set(&scratch, &endpoint);
    let instance = scratch.instance.clone();
    let (_session, rx) = subscriber(std::slice::from_ref(&endpoint));
    let mut seen = Seen::default();
    assert!(
        wait_for(Duration::from_secs(60), || {
            seen.take(&rx, &instance);
            seen.status
                .iter()
                .any(|s| s["rt_loop"]["mode"].is_string() && !seen.blocks.is_empty())
        }),
        "no status with rt-loop's mode and no telemetry within 60 s:\n{}",
        testkit::read_log(&scratch.dir, "run.sh")
    );
    let status = seen.status.last().unwrap().clone();
    assert_eq!(status["instance"], instance.as_str(), "{status}");
    assert_eq!(status["bridge"]["decimation"], 20, "{status}");

    // A mode change by the supervisor is an event.
    supervisor(&instance, &["mode", "analyze"]);
    assert!(
        wait_for(Duration::from_secs(20), || {
            seen.take(&rx, &instance);
            seen.events
                .iter()
                .any(|e| e["kind"] == "mode_change" && e["mode"] == "analyze")
        }),
        "no mode-change event to analyze: {:?}",
        seen.events
    );
    assert!(
        wait_for(Duration::from_secs(10), || {
            seen.take(&rx, &instance);
            seen.timing
                .iter()
                .any(|t| t["rt_loop"]["period"]["p99_ns"].is_u64() && t["io"].is_object())
        }),
        "no timing with rt-loop's and the I/O process's percentiles: {:?}",
        seen.timing.last()
    );

    // The analyzer's recording of 100 000 samples against the blocks of the same samples.
    let recording = scratch.path("record.npy");
    run_ok(
        "analyzer",
        &[
            "record",
            "--instance",
            &instance,
            "--out",
            recording.to_str().unwrap(),
            "--samples",
            "100000",
        ],
    );
    let table = recfile::read(&recording).expect("the recording");
    let column = |name: &str| table.column(name).expect(name).to_vec();
    let (seq, y, r, i, mode) = (
        column("seq"),
        column("measurement_um"),
        column("excitation_um"),
        column("command_a"),
        column("mode"),
    );
    let rows: BTreeMap<u64, usize> = seq
        .iter()
        .enumerate()
        .map(|(k, s)| (*s as u64, k))
        .collect();
    let (first, last) = (*rows.keys().next().unwrap(), *rows.keys().last().unwrap());
    assert!(
        wait_for(Duration::from_secs(20), || {
            seen.take(&rx, &instance);
            seen.last_seq() > last
        }),
        "the blocks did not pass the recording's last sample {last}"
    );
    let records: Vec<_> = seen
        .blocks
        .iter()
        .flat_map(|b| b.records.iter().copied())
        .filter(|r| (first..=last).contains(&r.seq))
        .collect();
    // What the bridge lost at its intake by then (a status that counts past `last`: it
    // read from its first sample to at least `last`, in or lost). The lockstep set runs
    // ~20× real time, so the telemetry queue's 1 000 batches are ~50 ms of it and a bridge
    // the host holds that long loses samples; that loss is allowed, uncounted loss is not.
    assert!(
        wait_for(Duration::from_secs(10), || {
            seen.take(&rx, &instance);
            seen.status.last().is_some_and(|s| {
                let counted = |k: &str| s["bridge"][k].as_u64().unwrap_or(0);
                counted("samples_in") + counted("samples_lost") >= last
            })
        }),
        "no status counting the bridge's intake past sample {last}"
    );
    let lost = seen.status.last().unwrap()["bridge"]["samples_lost"]
        .as_u64()
        .expect("bridge.samples_lost");
    let decimated_in_range = (last / 20) - (first - 1) / 20;
    let missing = decimated_in_range - records.len() as u64;
    assert!(
        records
            .windows(2)
            .all(|w| w[1].seq > w[0].seq && (w[1].seq - w[0].seq) % 20 == 0),
        "the decimated telemetry is not every 20th sample in order"
    );
    if lost == 0 {
        // Contiguous: every 20th sample of the recorded interval, none missing.
        assert_eq!(records.first().unwrap().seq, first.div_ceil(20) * 20);
        assert_eq!(
            missing, 0,
            "a gap in the decimated telemetry, none counted lost"
        );
    } else {
        // Each missing decimated sample is at least one lost sample the status counted.
        assert!(
            missing <= lost,
            "{missing} decimated samples missing, the bridge counted {lost} lost"
        );
        eprintln!("the bridge lost {lost} samples at its intake ({missing} decimated missing)");
    }
    for b in &records {
        let k = rows[&b.seq];
        // The block's error is the recording's e = r − y (recfile's derived `error_um`).
        assert_eq!(b.error_um, r[k] - y[k], "sample {}", b.seq);
        assert_eq!(b.current_a, i[k], "sample {}", b.seq);
        assert_eq!(f64::from(b.mode), mode[k], "sample {}", b.seq);
    }
    for block in &seen.blocks {
        assert!(block.records.windows(2).all(|w| w[1].seq == w[0].seq + 20));
        assert_eq!(block.sample_rate_hz, 20_000.0);
    }

    // The Python subscriber of tools/ prints the live rms (what README shows).
    if python_module(
        "zenoh",
        "NANOTRACK_SKIP_PYTHON_ZENOH",
        "pip install eclipse-zenoh",
    ) {
        let python = Command::new("python3")
            .current_dir(testkit::workspace())
            .args([
                "tools/zenoh_rms.py",
                "--instance",
                &instance,
                "--connect",
                &endpoint,
                "--seconds",
                "3",
                "--window",
                "0.5",
                "--json",
            ])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&python.stdout);
        assert!(
            python.status.success(),
            "tools/zenoh_rms.py: {}\n{stdout}",
            String::from_utf8_lossy(&python.stderr)
        );
        let lines: Vec<serde_json::Value> = stdout
            .lines()
            .map(|l| serde_json::from_str(l).expect("a JSON line"))
            .collect();
        assert!(!lines.is_empty());
        for line in &lines {
            let rms = line["rms_nm"].as_f64().unwrap();
            // The loop in analyze: C_30 holds the mover to tens of nm.
            assert!(rms > 0.0 && rms < 1_000.0, "{line}");
            assert_eq!(line["instance"], instance.as_str());
        }
    }

    // Nothing was dropped at the bridge's queue on the way to a subscriber on loopback.
    assert!(
        wait_for(Duration::from_secs(5), || {
            let before = seen.status.len();
            seen.take(&rx, &instance);
            seen.status.len() > before
        }),
        "no further status"
    );
    let status = seen.status.last().unwrap();
    assert_nothing_dropped(status);
    // The status counts what the bridge had queued when it made it: every block that
    // arrived before the status was queued before it (one publisher thread, one link, one
    // priority: the blocks arrive in the order they were put, and the status is taken
    // before any telemetry queued with or after it). Blocks that arrived after the status
    // may be newer than its counts, so they are not compared.
    let blocks_before = *seen.blocks_before_status.last().unwrap();
    assert!(
        status["bridge"]["keys"]["telemetry"]["queued"].as_u64() >= Some(blocks_before as u64),
        "{blocks_before} blocks arrived before the status: {status}"
    );

    run.terminate(Duration::from_secs(20));
    let log = std::fs::read_to_string(out.join("bridge.log")).unwrap_or_default();
    assert!(log.contains("on Zenoh under"), "{log}");
    assert!(
        log.contains("dropped at the bridge's queue: events 0, status 0, timing 0, telemetry 0"),
        "{log}"
    );
}

/// Issue 18: "several sets on one host (different instances) publish side by side". Two
/// real sets, each `./run.sh --headless --lockstep --zenoh` on its own instance and
/// endpoint, and one subscriber connected to both: each prefix carries its own set's
/// status and telemetry (set A switched to analyze, set B left off: the statuses' modes
/// and the blocks' modes tell them apart, and each key's sample numbers only go up, which
/// two sets' interleaved streams would not). A trip forced on B (an excitation that drives
/// the mover out of the sensor's range) arrives on B's `events` as a trip event with its
/// cause, and not on A's. The status rate, measured over the run, is within 1-10 Hz.
#[test]
fn two_sets_publish_side_by_side_and_a_forced_trip_arrives_as_an_event_with_its_cause() {
    let _serial = serial();
    let (scratch_a, scratch_b) = (Scratch::new("bridge-a"), Scratch::new("bridge-b"));
    let (a, b) = (scratch_a.instance.clone(), scratch_b.instance.clone());
    let endpoint_a = format!("tcp/127.0.0.1:{}", free_port());
    let endpoint_b = format!("tcp/127.0.0.1:{}", free_port());
    let mut run_a = start_set(&scratch_a, &endpoint_a);
    let mut run_b = start_set(&scratch_b, &endpoint_b);
    let (_session, rx) = subscriber(&[endpoint_a.clone(), endpoint_b.clone()]);
    let (mut seen_a, mut seen_b) = (Seen::default(), Seen::default());
    let mut elsewhere: Vec<String> = Vec::new();
    let mut take = |seen_a: &mut Seen, seen_b: &mut Seen| {
        while let Ok((key, payload)) = rx.try_recv() {
            if !seen_a.add(&a, &key, &payload) && !seen_b.add(&b, &key, &payload) {
                elsewhere.push(key);
            }
        }
    };
    let running = |seen: &Seen| {
        seen.status.iter().any(|s| s["rt_loop"]["mode"].is_string()) && !seen.blocks.is_empty()
    };
    assert!(
        wait_for(Duration::from_secs(60), || {
            take(&mut seen_a, &mut seen_b);
            running(&seen_a) && running(&seen_b)
        }),
        "not both sets' status and telemetry within 60 s:\nA:\n{}\nB:\n{}",
        testkit::read_log(&scratch_a.dir, "run.sh"),
        testkit::read_log(&scratch_b.dir, "run.sh")
    );
    // The status rate is measured from here on (both bridges publishing, the subscriber
    // connected to both).
    let measured_from = Instant::now();

    // A to analyze, B stays off: from A's mode change on, A's statuses and blocks say
    // analyze.
    supervisor(&a, &["mode", "analyze"]);
    let is_analyze = |e: &serde_json::Value| e["kind"] == "mode_change" && e["mode"] == "analyze";
    let mut a_analyzes = (0, 0);
    assert!(
        wait_for(Duration::from_secs(20), || {
            take(&mut seen_a, &mut seen_b);
            let switched = seen_a.events.iter().find(|e| is_analyze(e));
            match (
                switched,
                seen_a.status.iter().position(|s| s["mode"] == "analyze"),
            ) {
                (Some(e), Some(status)) => {
                    a_analyzes = (e["first_seq"].as_u64().unwrap(), status);
                    seen_a.last_seq() >= a_analyzes.0
                }
                _ => false,
            }
        }),
        "A's mode-change event, status and telemetry did not show analyze: {:?}",
        seen_a.events
    );
    // A trip on B: 2 µm per line at 20-60 Hz drives the mover past the sensor's ±1.25 µm
    // (in lockstep as in real time: the trip is the loop's own check of each reading).
    let accepted = supervisor(
        &b,
        &[
            "mode",
            "analyze",
            "--excitation",
            "multisine",
            "--amplitude-um",
            "2",
            "--band",
            "20,60",
            "--lines",
            "3",
        ],
    );
    assert!(accepted.contains("accepted"), "{accepted}");
    let is_trip = |e: &serde_json::Value| e["kind"] == "trip";
    let tripped = |s: &serde_json::Value| s["mode"] == "off" && s["trip"]["cause"] == "OutOfRange";
    let mut b_tripped = (0, 0);
    assert!(
        wait_for(Duration::from_secs(20), || {
            take(&mut seen_a, &mut seen_b);
            match (
                seen_b.events.iter().find(|e| is_trip(e)),
                seen_b.status.iter().position(tripped),
            ) {
                (Some(e), Some(status)) => {
                    b_tripped = (e["first_seq"].as_u64().unwrap(), status);
                    seen_b.last_seq() >= b_tripped.0
                }
                _ => false,
            }
        }),
        "no trip event on nanotrack/{b}/events, or no tripped status: {:?}\n{:?}",
        seen_b.events,
        seen_b.status.last()
    );
    let trip = seen_b.events.iter().find(|e| is_trip(e)).unwrap().clone();
    println!("the trip on nanotrack/{b}/events: {trip}");
    assert_eq!(trip["reason"], "out-of-range", "{trip}");
    assert_eq!(trip["mode"], "analyze", "the mode it tripped in: {trip}");
    // The event is the loop's trip: the one its status reports.
    let status_b = testkit::status_json(&b).1;
    assert_eq!(status_b["trip"]["cause"], "OutOfRange", "{status_b:#}");
    assert_eq!(
        trip["first_seq"], status_b["rt_loop"]["trip"]["seq"],
        "{status_b:#}"
    );
    // At least 4 s of status messages in all, and two more of each set.
    let (status_a_seen, status_b_seen) = (seen_a.status.len(), seen_b.status.len());
    assert!(
        wait_for(Duration::from_secs(20), || {
            take(&mut seen_a, &mut seen_b);
            measured_from.elapsed() >= Duration::from_secs(4)
                && seen_a.status.len() >= status_a_seen + 2
                && seen_b.status.len() >= status_b_seen + 2
        }),
        "the statuses did not go on after the trip"
    );
    let measured = measured_from.elapsed();

    // Not mixed: each prefix carries its own instance's status and its own telemetry.
    assert!(elsewhere.is_empty(), "keys of neither set: {elsewhere:?}");
    for (instance, seen) in [(&a, &seen_a), (&b, &seen_b)] {
        assert!(
            seen.status
                .iter()
                .all(|s| s["instance"] == instance.as_str()),
            "a status of another instance under nanotrack/{instance}/status"
        );
        for pair in seen.blocks.windows(2) {
            let (end, start) = (pair[0].records.last().unwrap().seq, pair[1].records[0].seq);
            assert!(
                start > end,
                "{instance}: a block from {start} after one to {end}"
            );
        }
    }
    assert!(
        !seen_a.events.iter().any(is_trip),
        "A never tripped: {:?}",
        seen_a.events
    );
    for s in &seen_a.status[a_analyzes.1..] {
        assert_eq!(s["mode"], "analyze", "A: {s}");
    }
    for s in &seen_b.status[b_tripped.1..] {
        assert!(tripped(s), "B after its trip: {s}");
    }
    // The modes of the records from a sample on: A's from its switch on are analyze, B's
    // from its trip on off.
    let modes_from = |seen: &Seen, from: u64| -> Vec<u32> {
        let mut modes: Vec<u32> = seen
            .blocks
            .iter()
            .flat_map(|blk| blk.records.iter())
            .filter(|r| r.seq >= from)
            .map(|r| r.mode)
            .collect();
        modes.dedup();
        modes
    };
    assert_eq!(
        modes_from(&seen_a, a_analyzes.0),
        [bus::Mode::Analyze.as_u32()],
        "A from {}",
        a_analyzes.0
    );
    assert_eq!(
        modes_from(&seen_b, b_tripped.0),
        [bus::Mode::Off.as_u32()],
        "B from {}",
        b_tripped.0
    );
    // The status rate: over the measured interval, the statuses that arrived in it, from
    // the first one's arrival to the last one's (a count over the interval alone is off
    // by up to one status at either end: ±25 % at 2 Hz over 4 s).
    for (instance, seen) in [(&a, &seen_a), (&b, &seen_b)] {
        let arrived: Vec<Instant> = seen
            .status_at
            .iter()
            .copied()
            .filter(|t| *t >= measured_from)
            .collect();
        assert!(
            arrived.len() >= 3,
            "{instance}: {} statuses in {measured:?}",
            arrived.len()
        );
        let span = arrived[arrived.len() - 1]
            .duration_since(arrived[0])
            .as_secs_f64();
        let hz = (arrived.len() - 1) as f64 / span;
        println!(
            "{instance}: {} statuses in {:.2} s of the {:.2} s measured: {hz:.2} Hz (--status-hz 2)",
            arrived.len(),
            span,
            measured.as_secs_f64()
        );
        assert!(
            (1.0..=10.0).contains(&hz),
            "{instance}: status at {hz:.2} Hz"
        );
    }

    // A third bridge on an endpoint already taken is refused, naming it.
    let third = testkit::unique_instance("bridge-c");
    let taken = Command::new(bin("nanotrack-bridge"))
        .current_dir(testkit::workspace())
        .args([
            "--instance",
            &third,
            "--listen",
            &endpoint_b,
            "--duration",
            "1",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&taken.stderr);
    assert_eq!(taken.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains(&endpoint_b), "{stderr}");

    run_a.terminate(Duration::from_secs(20));
    run_b.terminate(Duration::from_secs(20));
}
