//! An MCAP recording drives io-replay end to end, without processes: the file
//! `analyzer record --out X.mcap` (or the flight recorder) writes, made here with
//! recfile's MCAP writer, is loaded and checked as `io-replay --trace X.mcap` loads it
//! ([`io_replay::trace`]), and the backend `io-replay` runs is stepped as its I/O loop
//! steps it. What the I/O loop publishes as the sensor sample is the backend's
//! `measured_um` (`SensorSample::distance_um`), so the samples compared here are those
//! io-replay would publish.

use control::Settings;
use control::plant_sim::PlantSimulator;
use io_replay::ReplayBackend;
use io_replay::trace;
use nanotrack_io::IoBackend;
use recfile::mcap::{EventRecord, McapWriter, RecordingHeader, SampleRecord};
use std::path::{Path, PathBuf};

fn settings() -> Settings {
    Settings::from_toml_str(include_str!("../../config/paper.toml")).unwrap()
}

/// A directory of one test's files (each test its own: they run in parallel).
fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("io-replay-mcap-{test}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Writes `samples` as `analyzer record` does: one message per telemetry batch, and a
/// mode event besides (the other channels must not disturb the trace).
fn write_mcap(path: &Path, fs_hz: f64, samples: &[SampleRecord]) {
    let header = RecordingHeader {
        sample_rate_hz: fs_hz,
        writer: "analyzer record".into(),
        ..RecordingHeader::default()
    };
    let mut w = McapWriter::create(path, &header).unwrap();
    w.write_event(&EventRecord {
        kind: "mode_change".into(),
        mode: "off".into(),
        first_seq: samples[0].seq,
        time_ns: samples[0].time_ns,
        ..EventRecord::default()
    })
    .unwrap();
    for block in samples.chunks(bus::TELEMETRY_BATCH_LEN) {
        w.write_block(block).unwrap();
    }
    assert_eq!(w.finish().unwrap(), samples.len() as u64);
}

/// The sensor's readings of plant-sim with the loop off (0 A), as the telemetry
/// carries them: the disturbance plus noise, clamped and quantised by the sensor.
fn recorded_run(s: &Settings, n: u64) -> Vec<SampleRecord> {
    let mut sim = PlantSimulator::new(s).unwrap();
    let period_ns = (1e9 / s.sampling.fs_hz).round() as u64;
    (1..=n)
        .map(|seq| SampleRecord {
            seq,
            time_ns: 5_000_000_000 + seq * period_ns,
            measurement_um: sim.step(0.0).measured_um,
            mode: bus::Mode::Off.as_u32(),
            ..SampleRecord::default()
        })
        .collect()
}

/// With the loop off, as the trace was recorded, the plant model adds nothing and the
/// sensor's quantisation of a quantised reading is that reading: io-replay publishes the
/// recorded sensor values exactly (equal as numbers), N of them, then (looping) the first
/// again.
#[test]
fn an_mcap_recording_replays_its_sensor_values() {
    let s = settings();
    let fs = s.sampling.fs_hz;
    let recorded = recorded_run(&s, 4_000);
    assert!(
        recorded.iter().any(|r| r.measurement_um != 0.0),
        "the disturbance moves the reading"
    );
    let path = dir("replays").join("off.mcap");
    write_mcap(&path, fs, &recorded);

    let t = trace::load(&path, None).unwrap();
    assert_eq!(t.column, "measurement_um");
    assert!(!t.recorded_in_closed_loop);
    trace::check_rate(&t, None, fs).unwrap();
    let mut backend = ReplayBackend::new(PlantSimulator::new(&s).unwrap(), t.values, None).unwrap();
    assert_eq!(backend.samples_until_end(), recorded.len() as u64);

    for (k, want) in recorded.iter().enumerate() {
        let r = backend.sample(0.0, false);
        // Equal as numbers: a reading of -0 µm (noise that rounded to zero from below)
        // is +0 µm in the replay (0 µm of plant response + -0 µm), the one difference
        // of bits there is.
        assert_eq!(
            r.measured_um,
            want.measurement_um,
            "sample {} (seq {}): published {} µm, recorded {} µm",
            k + 1,
            want.seq,
            r.measured_um,
            want.measurement_um
        );
        assert!(!r.out_of_range, "sample {}", k + 1);
        assert_eq!(backend.model_truth().disturbance_um, want.measurement_um);
    }
    assert_eq!(
        (backend.samples(), backend.wraps()),
        (recorded.len() as u64, 1)
    );
    let again = backend.sample(0.0, false);
    assert_eq!(again.measured_um, recorded[0].measurement_um);
    std::fs::remove_dir_all(dir("replays")).unwrap();
}

/// The checks `io-replay --trace` makes of an MCAP file: a lost telemetry batch (a gap in
/// seq) is refused rather than replayed as a jump in time, a recording at another rate is
/// refused, and one made with the loop closed is flagged (its readings contain the loop's
/// response).
#[test]
fn an_mcap_recording_is_checked_before_it_is_replayed() {
    let s = settings();
    let fs = s.sampling.fs_hz;
    let mut recorded = recorded_run(&s, 400);
    let gap: Vec<SampleRecord> = recorded
        .iter()
        .filter(|r| !(101..=120).contains(&r.seq))
        .copied()
        .collect();
    let path = dir("checked").join("gap.mcap");
    write_mcap(&path, fs, &gap);
    let e = trace::load(&path, None).unwrap_err();
    assert!(e.reason.contains("seq jumps from 100 to 121"), "{e}");

    let path = dir("checked").join("rate.mcap");
    write_mcap(&path, fs / 2.0, &recorded);
    let t = trace::load(&path, None).unwrap();
    let e = trace::check_rate(&t, None, fs).unwrap_err();
    assert!(e.reason.contains("wrong sample rate"), "{e}");

    for r in &mut recorded {
        r.command_a = -0.1 * r.measurement_um;
        r.mode = bus::Mode::Track.as_u32();
    }
    let path = dir("checked").join("closed.mcap");
    write_mcap(&path, fs, &recorded);
    assert!(trace::load(&path, None).unwrap().recorded_in_closed_loop);
    std::fs::remove_dir_all(dir("checked")).unwrap();
}
