//! `analyzer live --no-tui` as a process against telemetry published at
//! exactly 20 kHz (1000 batches/s) by this test: it keeps up (it receives
//! every sample sent, none lost), answers a results query, and stays under
//! 10 % of a core.

use bus::{AnalysisKind, AnalysisRequest, Bus, Role, TELEMETRY_BATCH_LEN, TelemetryBatch};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Stops the child on every path.
struct Guard(std::process::Child);

impl Drop for Guard {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[test]
fn live_keeps_up_with_20_khz_on_a_few_per_cent_of_a_core() {
    let instance = format!("lc{}", std::process::id());
    let bus = Bus::open(&instance, Role::Tool).unwrap();
    let publisher = bus.telemetry_publisher().unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_analyzer"))
        .args([
            "live",
            "--instance",
            &instance,
            "--no-tui",
            "--duration",
            "6",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut child = Guard(child);

    // Wait for the analyzer's subscriber, then publish 1000 batches/s on
    // absolute deadlines for 5.5 s and wait for it to exit. Its 6 s run
    // started before its subscriber existed, so it ends at most 6 s after
    // the connection: the last batch is sent at least 0.5 s before that,
    // and every sample sent must have been received.
    const BATCHES: u64 = 5_500;
    let start = Instant::now();
    let mut batch = TelemetryBatch::default();
    let mut seq = 1u64;
    let mut sent = 0u64;
    let mut connected_at = None;
    let mut queried = None;
    loop {
        if child.0.try_wait().unwrap().is_some() {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "live did not end"
        );
        if sent == BATCHES {
            std::thread::sleep(Duration::from_millis(10));
            continue;
        }
        let Some(t0) = connected_at else {
            batch.count = 0;
            if publisher.publish(batch).unwrap() > 0 {
                connected_at = Some(Instant::now());
            } else {
                std::thread::sleep(Duration::from_millis(10));
            }
            continue;
        };
        let due = t0 + Duration::from_millis(sent);
        if let Some(rest) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(rest);
        }
        batch.count = 0;
        for _ in 0..TELEMETRY_BATCH_LEN {
            let t = seq as f64 / 20_000.0;
            batch.push(bus::TelemetrySample {
                seq,
                measurement_um: 0.01 * (std::f64::consts::TAU * 100.0 * t).sin(),
                mode: bus::Mode::Analyze.into(),
                ..Default::default()
            });
            seq += 1;
        }
        let _ = publisher.publish(batch).unwrap();
        sent += 1;
        if queried.is_none() && sent == 3000 {
            // Asked from this thread: the 20 kHz stream pauses for the
            // round trip, the analyzer must not mind.
            let r = analyzer::results::query(
                &instance,
                &AnalysisRequest::new(7, AnalysisKind::Rms).with_last_seconds(1.0),
                Duration::from_secs(5),
            )
            .unwrap();
            queried = Some(r);
        }
    }
    let mut out = String::new();
    use std::io::Read as _;
    child
        .0
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    println!("{out}");
    let r = queried.expect("a query was made");
    assert!(r.is_ok(), "{r:?}");
    assert_eq!((r.samples, r.lost_samples), (20_000, 0));
    assert!((r.rms / (0.01 / 2f64.sqrt()) - 1.0).abs() < 1e-3, "{r:?}");
    assert_eq!(
        sent, BATCHES,
        "the analyzer ended before the test had sent its batches"
    );
    let summary = out.lines().last().unwrap_or_default();
    let received = summary
        .split_once("received ")
        .and_then(|(_, rest)| rest.split_whitespace().next())
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("no received count in {summary}"));
    assert_eq!(
        received,
        BATCHES * TELEMETRY_BATCH_LEN as u64,
        "samples received of those sent: {summary}"
    );
    assert!(summary.contains("lost 0,"), "{out}");
    let cpu: f64 = summary
        .rsplit_once("cpu ")
        .and_then(|(_, rest)| rest.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no cpu in {summary}"));
    eprintln!("analyzer live at 20 kHz: {cpu} % of a core");
    assert!(cpu < 10.0, "{summary}");
}
