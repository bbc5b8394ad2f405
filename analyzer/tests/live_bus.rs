//! The live reader and the results service over real bus ports, in process:
//! a test thread publishes synthetic telemetry batches (a known sine plus
//! noise, an excitation) on a unique instance; the analyzer runs its
//! [`LiveSession`] on its own thread (ports are `!Send`), as `analyzer live`
//! does.

use analyzer::live::{LiveConfig, POLL_INTERVAL};
use analyzer::results::{self, QueryError, ResultsClient};
use analyzer::session::LiveSession;
use bus::TelemetryFlags;
use bus::{
    AnalysisKind, AnalysisRequest, AnalysisSignal, AnalysisStatus, Bus, FrfOutput, Role,
    TELEMETRY_BATCH_LEN, TelemetryBatch, TelemetrySample,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use testkit::unique_instance;

const FS: f64 = 20_000.0;
const SINE_HZ: f64 = 150.0;
const SINE_UM: f64 = 0.05;
const NOISE_UM: f64 = 0.02; // peak-to-peak of the uniform noise
const EXCITATION_UM: f64 = 0.04; // peak-to-peak of the uniform excitation
const GAIN: f64 = 0.5; // y contains GAIN · r

/// What the analyzer thread saw.
#[derive(Debug)]
struct Seen {
    received: u64,
    lost: u64,
    gaps: u64,
    restarts: u64,
    held: Option<(u64, u64)>,
    served: u64,
}

struct AnalyzerThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Seen>>,
}

impl AnalyzerThread {
    /// Opens a live session on its own thread; returns once its ports exist.
    fn start(config: LiveConfig) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread_stop = Arc::clone(&stop);
        let handle = std::thread::spawn(move || {
            let mut session = LiveSession::open(&config).expect("live session");
            assert!(session.serving(), "{:?}", session.server_note);
            ready_tx.send(()).unwrap();
            while !thread_stop.load(Ordering::Relaxed) {
                session.poll().expect("poll");
                std::thread::sleep(POLL_INTERVAL);
            }
            // Everything published before the stop is queued: take it in.
            session.poll().expect("final poll");
            let t = session.state.tracker;
            Seen {
                received: t.received,
                lost: t.lost,
                gaps: t.gaps,
                restarts: t.restarts,
                held: session.state.ring.held(),
                served: session.requests_served,
            }
        });
        ready_rx
            .recv_timeout(Duration::from_secs(20))
            .expect("analyzer thread ready");
        Self {
            stop,
            handle: Some(handle),
        }
    }

    fn finish(mut self) -> Seen {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.take().unwrap().join().expect("analyzer thread")
    }
}

impl Drop for AnalyzerThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A deterministic uniform generator in [-0.5, 0.5).
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
}

/// The synthetic signal: (y, r) of sample `seq`.
fn signal(rng: &mut XorShift, seq: u64) -> (f64, f64) {
    let t = seq as f64 / FS;
    let r = EXCITATION_UM * rng.next();
    let y =
        SINE_UM * (std::f64::consts::TAU * SINE_HZ * t).sin() + NOISE_UM * rng.next() + GAIN * r;
    (y, r)
}

/// Publishes batches at 4× real time (20 batches per 5 ms poll of the
/// analyzer, far below its 1000-batch queue).
fn publish_paced(publisher: &bus::BusPublisher<TelemetryBatch>, batches: &[TelemetryBatch]) {
    let start = Instant::now();
    for (i, b) in batches.iter().enumerate() {
        let reached = publisher.publish(*b).expect("publish");
        assert_eq!(reached, 1, "the analyzer's subscriber must be connected");
        if i % 20 == 19 {
            let due = start + Duration::from_millis(5 * (i as u64 + 1) / 20);
            if let Some(rest) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(rest);
            }
        }
    }
}

fn batch_from(first_seq: u64, rng: &mut XorShift, out: &mut Vec<f64>) -> TelemetryBatch {
    let mut b = TelemetryBatch::default();
    for k in 0..TELEMETRY_BATCH_LEN as u64 {
        let seq = first_seq + k;
        let (y, r) = signal(rng, seq);
        out.push(y);
        assert!(b.push(TelemetrySample {
            seq,
            time_ns: seq * 50_000,
            measurement_um: y,
            command_a: -0.1 * y,
            excitation_um: r,
            mode: bus::Mode::Identify.into(),
            flags: TelemetryFlags::from_bits_retain(0),
        }));
    }
    b
}

fn small_config(instance: &str) -> LiveConfig {
    LiveConfig {
        instance: instance.to_owned(),
        ring_seconds: 10.0,
        ..LiveConfig::default()
    }
}

/// A live session on a new instance, and this test's bus node publishing telemetry to it.
struct LiveBus {
    instance: String,
    analyzer: AnalyzerThread,
    bus: Bus,
    publisher: bus::BusPublisher<TelemetryBatch>,
}

impl LiveBus {
    /// On a new instance named after `tag`.
    fn start(tag: &str) -> Self {
        let instance = unique_instance(tag);
        let analyzer = AnalyzerThread::start(small_config(&instance));
        let bus = Bus::open(&instance, Role::Tool).unwrap();
        let publisher = bus.telemetry_publisher().unwrap();
        Self {
            instance,
            analyzer,
            bus,
            publisher,
        }
    }
}

#[test]
fn the_reader_sees_every_sample_and_counts_forced_gaps_exactly() {
    // `_bus` keeps this test's node open while it publishes.
    let LiveBus {
        analyzer,
        bus: _bus,
        publisher,
        ..
    } = LiveBus::start("g");

    let mut rng = XorShift(0x1234_5678_9abc_def1);
    let mut ys = Vec::new();
    let mut batches = Vec::new();
    let mut seq = 1;
    let mut published = 0u64;
    for i in 0..3000 {
        // Whole batches never published: 2 · 20 samples.
        if i == 700 || i == 701 {
            seq += TELEMETRY_BATCH_LEN as u64;
            continue;
        }
        // A gap of 7 samples between two batches.
        if i == 1500 {
            seq += 7;
        }
        batches.push(batch_from(seq, &mut rng, &mut ys));
        seq += TELEMETRY_BATCH_LEN as u64;
        published += TELEMETRY_BATCH_LEN as u64;
    }
    // A gap inside a batch: 3 samples missing between its 5th and 6th.
    let mut inner = TelemetryBatch::default();
    for k in 0..TELEMETRY_BATCH_LEN as u64 {
        let s = seq + k + if k >= 5 { 3 } else { 0 };
        inner.push(TelemetrySample {
            seq: s,
            ..Default::default()
        });
    }
    batches.push(inner);
    published += TELEMETRY_BATCH_LEN as u64;
    let last_seq = seq + TELEMETRY_BATCH_LEN as u64 + 2;

    publish_paced(&publisher, &batches);
    let seen = analyzer.finish();
    assert_eq!(seen.received, published, "{seen:?}");
    assert_eq!(seen.lost, 2 * 20 + 7 + 3, "{seen:?}");
    assert_eq!(seen.gaps, 3, "{seen:?}");
    assert_eq!(seen.restarts, 0);
    assert_eq!(seen.held, Some((1, last_seq)));
}

#[test]
fn results_service_answers_rms_psd_frf_and_refuses_windows_it_does_not_hold() {
    let LiveBus {
        instance,
        analyzer,
        bus,
        publisher,
    } = LiveBus::start("r");

    // 5 s of signal starting at seq 1001.
    let first = 1001u64;
    let mut rng = XorShift(0x0bad_cafe_f00d_1234);
    let mut ys = Vec::new();
    let batches: Vec<TelemetryBatch> = (0..5000)
        .map(|i| batch_from(first + i * 20, &mut rng, &mut ys))
        .collect();
    publish_paced(&publisher, &batches);
    let last = first + ys.len() as u64 - 1;
    // Let the analyzer drain the last batches before asking.
    std::thread::sleep(POLL_INTERVAL * 4);

    let client = ResultsClient::new(&bus).unwrap();
    let timeout = Duration::from_secs(10);

    // rms over samples 20 001 ..= 80 000 of the stream.
    let (a, b) = (first + 20_000, first + 79_999);
    let r = client
        .query(
            &AnalysisRequest::new(1, AnalysisKind::Rms).with_seq_range(a, b),
            timeout,
        )
        .unwrap();
    assert!(r.is_ok(), "{r:?}");
    assert_eq!((r.request_id, r.first_seq, r.last_seq), (1, a, b));
    assert_eq!((r.samples, r.lost_samples), (60_000, 0));
    let window = &ys[20_000..80_000];
    let mean = window.iter().sum::<f64>() / window.len() as f64;
    let want =
        (window.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / window.len() as f64).sqrt();
    assert!((r.rms / want - 1.0).abs() < 1e-12, "{} vs {want}", r.rms);
    let theory =
        (SINE_UM.powi(2) / 2.0 + (NOISE_UM.powi(2) + (GAIN * EXCITATION_UM).powi(2)) / 12.0).sqrt();
    assert!((r.rms / theory - 1.0).abs() < 0.02, "{} vs {theory}", r.rms);

    // PSD over the last 2 s: the peak is the sine.
    let p = client
        .query(
            &AnalysisRequest::new(2, AnalysisKind::Psd)
                .with_last_seconds(2.0)
                .with_nperseg(4096),
            timeout,
        )
        .unwrap();
    assert!(p.is_ok(), "{p:?}");
    assert_eq!((p.last_seq, p.samples, p.bins), (last, 40_000, 2049));
    assert!((p.df_hz - FS / 4096.0).abs() < 1e-12);
    let (k, _) = p
        .psd()
        .iter()
        .enumerate()
        .skip(1)
        .fold((0, 0.0), |m, (k, &v)| if v > m.1 { (k, v) } else { m });
    let f_peak = p.frequencies()[k];
    assert!(
        (f_peak - SINE_HZ).abs() <= p.df_hz,
        "peak at {f_peak} Hz, want {SINE_HZ} Hz"
    );
    assert!((p.rms / theory - 1.0).abs() < 0.05, "{} vs {theory}", p.rms);
    assert_eq!(p.cumulative_psd().last().copied().unwrap().sqrt(), p.rms);

    // The excitation's rms, and the frequency responses T = y/r ≈ GAIN, S = e/r ≈ 1 − GAIN.
    let e = client
        .query(
            &AnalysisRequest::new(3, AnalysisKind::Rms)
                .with_last_seconds(4.0)
                .with_signal(AnalysisSignal::Excitation),
            timeout,
        )
        .unwrap();
    assert!(
        (e.rms / (EXCITATION_UM / 12f64.sqrt()) - 1.0).abs() < 0.02,
        "{e:?}"
    );
    for (output, want) in [
        (FrfOutput::Measurement, GAIN),
        (FrfOutput::Error, 1.0 - GAIN),
    ] {
        let t = client
            .query(
                &AnalysisRequest::new(4, AnalysisKind::Frf)
                    .with_last_seconds(4.0)
                    .with_nperseg(1024)
                    .with_frf_output(output),
                timeout,
            )
            .unwrap();
        assert!(t.is_ok(), "{t:?}");
        assert_eq!(t.bins, 513);
        let re = t.frf_re();
        let mean_re = re[1..].iter().sum::<f64>() / (re.len() - 1) as f64;
        assert!((mean_re - want).abs() < 0.02, "{output:?}: {mean_re}");
        let mean_im = t.frf_im()[1..].iter().sum::<f64>() / (re.len() - 1) as f64;
        assert!(mean_im.abs() < 0.02, "{output:?}: {mean_im}");
        assert!(t.coherence()[1..].iter().all(|c| (0.0..=1.0).contains(c)));
    }

    // Windows it does not hold are refused, with what it holds.
    let refused = client
        .query(
            &AnalysisRequest::new(5, AnalysisKind::Psd).with_seq_range(1, 5000),
            timeout,
        )
        .unwrap();
    assert_eq!(
        refused.status(),
        Ok(AnalysisStatus::WindowNotHeld),
        "{refused:?}"
    );
    assert_eq!(refused.request_id, 5);
    assert!(
        refused.message().contains("not held") && refused.message().contains("held: seq 1001..="),
        "{}",
        refused.message()
    );
    let refused = client
        .query(
            &AnalysisRequest::new(6, AnalysisKind::Rms).with_last_seconds(30.0),
            timeout,
        )
        .unwrap();
    assert_eq!(refused.status(), Ok(AnalysisStatus::WindowNotHeld));
    assert!(
        refused.message().contains("last 30 s not held"),
        "{}",
        refused.message()
    );
    let refused = client
        .query(
            &AnalysisRequest::new(7, AnalysisKind::Rms).with_seq_range(last, last + 10),
            timeout,
        )
        .unwrap();
    assert_eq!(refused.status(), Ok(AnalysisStatus::WindowNotHeld));

    // The convenience function opens its own node.
    let once = results::query(
        &instance,
        &AnalysisRequest::new(8, AnalysisKind::Rms).with_seq_range(a, b),
        timeout,
    )
    .unwrap();
    assert_eq!(once.rms, r.rms);

    drop(client);
    let seen = analyzer.finish();
    assert_eq!(seen.lost, 0);
    assert_eq!(seen.served, 9);
}

#[test]
fn a_query_without_a_live_analyzer_says_so() {
    let instance = unique_instance("n");
    let e = results::query(
        &instance,
        &AnalysisRequest::new(1, AnalysisKind::Rms),
        Duration::from_secs(2),
    )
    .unwrap_err();
    assert!(matches!(e, QueryError::NotServed(_)), "{e:?}");
    assert!(e.to_string().contains("analyzer live"), "{e}");
}
