//! The Zenoh bridge (issue 18) through the real processes: `./run.sh --headless --lockstep
//! --zenoh ENDPOINT` starts the set with `nanotrack-bridge`, and a Zenoh subscriber in this
//! process (peer mode, loopback) sees the status, a mode-change event when the supervisor
//! switches the loop, timing, and telemetry blocks whose samples are contiguous and whose
//! values equal the analyzer's recording of the same samples. A second bridge of another
//! instance publishes beside it; a third on an endpoint already taken is refused (exit 2).
//! tools/zenoh_rms.py (Python, eclipse-zenoh) prints the live rms of the same set.

use std::collections::BTreeMap;
use std::process::Command;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use nanotrack_bridge::TelemetryBlock;
use testkit::machine::run_sh_on;
use testkit::outside::{free_port, python_module};
use testkit::{Scratch, bin, serial, wait_for};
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

/// What arrived, by kind.
#[derive(Default)]
struct Seen {
    status: Vec<serde_json::Value>,
    events: Vec<serde_json::Value>,
    timing: Vec<serde_json::Value>,
    blocks: Vec<TelemetryBlock>,
}

impl Seen {
    fn take(&mut self, rx: &mpsc::Receiver<(String, Vec<u8>)>, instance: &str) {
        while let Ok((key, payload)) = rx.try_recv() {
            let json = || serde_json::from_slice(&payload).expect("JSON");
            match key.strip_prefix(&format!("nanotrack/{instance}/")) {
                Some("status") => self.status.push(json()),
                Some("events") => self.events.push(json()),
                Some("timing") => self.timing.push(json()),
                Some("telemetry") => self
                    .blocks
                    .push(TelemetryBlock::decode(&payload).expect("a telemetry block")),
                _ => {}
            }
        }
    }
}

#[test]
fn a_subscriber_sees_status_events_timing_and_the_recorded_telemetry() {
    let _serial = serial();
    let scratch = Scratch::new("bridge");
    let out = scratch.path("out");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut run = run_sh_on(
        "run.sh",
        &[
            "--headless",
            "--lockstep",
            "--no-tune",
            "--zenoh",
            &endpoint,
        ],
        &scratch.instance,
        &out,
        &scratch.dir,
    );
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
    let switched = Command::new(bin("supervisor"))
        .args(["--instance", &instance, "mode", "analyze"])
        .output()
        .unwrap();
    assert!(
        switched.status.success(),
        "{}",
        String::from_utf8_lossy(&switched.stderr)
    );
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
    let recorded = Command::new(bin("analyzer"))
        .args([
            "record",
            "--instance",
            &instance,
            "--out",
            recording.to_str().unwrap(),
            "--samples",
            "100000",
        ])
        .output()
        .unwrap();
    assert!(
        recorded.status.success(),
        "{}",
        String::from_utf8_lossy(&recorded.stderr)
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
    let last_block_seq = |seen: &Seen| {
        seen.blocks
            .last()
            .and_then(|b| b.records.last())
            .map_or(0, |r| r.seq)
    };
    assert!(
        wait_for(Duration::from_secs(20), || {
            seen.take(&rx, &instance);
            last_block_seq(&seen) > last
        }),
        "the blocks did not pass the recording's last sample {last}"
    );
    let records: Vec<_> = seen
        .blocks
        .iter()
        .flat_map(|b| b.records.iter().copied())
        .filter(|r| (first..=last).contains(&r.seq))
        .collect();
    // Contiguous: every 20th sample of the recorded interval, none missing.
    assert_eq!(records.first().unwrap().seq, first.div_ceil(20) * 20);
    assert!(
        records.windows(2).all(|w| w[1].seq == w[0].seq + 20),
        "a gap in the decimated telemetry"
    );
    assert_eq!(records.len() as u64, (last / 20) - (first - 1) / 20);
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

    // A second instance's bridge publishes beside this one (no set behind it: its status
    // says rt-loop is not running); a third on an endpoint already taken is refused.
    let other = testkit::unique_instance("bridge-b");
    let endpoint_b = format!("tcp/127.0.0.1:{}", free_port());
    let mut bridge_b = testkit::Proc::spawn_as(
        "bridge-b",
        "nanotrack-bridge",
        &[
            "--instance",
            &other,
            "--listen",
            &endpoint_b,
            "--status-hz",
            "5",
        ],
        &scratch.dir,
    );
    let (_both, rx_both) = subscriber(&[endpoint.clone(), endpoint_b.clone()]);
    let (mut seen_a, mut seen_b) = (Seen::default(), Seen::default());
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(20)
        && (seen_a.status.is_empty() || seen_b.status.is_empty())
    {
        let Ok((key, payload)) = rx_both.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let json: Option<serde_json::Value> = serde_json::from_slice(&payload).ok();
        if key == format!("nanotrack/{instance}/status") {
            seen_a.status.extend(json);
        } else if key == format!("nanotrack/{other}/status") {
            seen_b.status.extend(json);
        }
    }
    assert!(
        !seen_a.status.is_empty(),
        "no status of {instance} beside {other}"
    );
    let b = seen_b.status.last().expect("the second instance's status");
    assert_eq!(b["instance"], other.as_str());
    assert_eq!(b["processes"]["rt_loop"]["state"], "absent", "{b}");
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

    bridge_b.terminate(Duration::from_secs(10));
    run.terminate(Duration::from_secs(20));
    let log = std::fs::read_to_string(out.join("bridge.log")).unwrap_or_default();
    assert!(log.contains("on Zenoh under"), "{log}");
}
