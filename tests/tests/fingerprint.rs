//! The sample stream of the process set, fingerprinted: plant-sim in lockstep with rt-loop
//! in each of the paper's loop configurations records exactly the stream it recorded when
//! the fixture was made (`tests/fixtures/lockstep-fingerprint.json`).
//!
//! This is the guard of a refactor that must change nothing the loop does (issue 14): every
//! column plant-sim records (sequence, reading, applied current, true position, flags,
//! disturbance) of every sample, bit for bit. The paper's whole experiment cannot be
//! compared this way: its mode switches land where the supervisor's requests happen to meet
//! the running loop, so its windows start at other samples from run to run (the loop itself
//! is bit-identical, `lockstep.rs`); the five scenarios here start each configuration from
//! the first sample instead.
//!
//! Each scenario has two fingerprints: `loop`, of the columns the loop sees and makes (the
//! sequence, the reading, the applied current and the flags), and `record`, of every column,
//! the simulation's truth (`z_um`, `disturbance_um`) too. A change of the simulated
//! disturbance's last bits below the sensor's step (issue 19's sine) changes `record` and
//! leaves `loop`; a change of what the loop does changes both.
//!
//! An intended change of what the loop computes (the plant, the disturbance model, a
//! controller) changes the fingerprints: regenerate the fixture with
//! `NANOTRACK_WRITE_FINGERPRINT=1 cargo test --release -p nanotrack-tests --test fingerprint`
//! and say why in the commit.

use std::collections::BTreeMap;
use testkit::set::record_lockstep;
use testkit::{temp_dir, unique_instance, workspace};

/// Samples per scenario (2 s at 20 kHz).
const SAMPLES: u64 = 40_000;

/// (name, rt-loop start mode, robot servo).
const SCENARIOS: [(&str, &str, &str); 5] = [
    ("off", "off", "off"),
    ("c30-servo-off", "analyze", "off"),
    ("c30-servo-on", "analyze", "on"),
    ("cm", "track", "on"),
    ("cmp", "track-peaks", "on"),
];

/// FNV-1a (64 bit) over bytes: a stable, dependency-free checksum.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The columns of the simulation's truth, which the loop never sees.
const TRUTH_COLUMNS: [&str; 2] = ["z_um", "disturbance_um"];

/// FNV-1a of `columns` as the file holds them: little-endian float64, row after row.
fn columns_fingerprint(columns: &[&[f64]]) -> String {
    let rows = columns.first().map_or(0, |c| c.len());
    let data: Vec<u8> = (0..rows)
        .flat_map(|r| columns.iter().flat_map(move |c| c[r].to_le_bytes()))
        .collect();
    format!("{:016x} {} bytes", fnv1a(&data), data.len())
}

/// One lockstep run; the fingerprints (`loop`, `record`) of plant-sim's record (its data,
/// header excluded).
fn fingerprint(name: &str, mode: &str, servo: &str) -> BTreeMap<String, String> {
    let dir = temp_dir(&format!("fp{name}"));
    let instance = unique_instance("fp");
    let record = dir.join("record.npy");
    record_lockstep(name, &instance, &dir, mode, servo, SAMPLES, &record);
    // The data as the file holds it: little-endian float64, row after row.
    let table = recfile::read(&record).expect("record");
    assert_eq!(table.rows() as u64, SAMPLES, "{name}: whole rows");
    for truth in TRUTH_COLUMNS {
        assert!(
            table.names().iter().any(|n| n == truth),
            "{name}: no column {truth}"
        );
    }
    let all: Vec<&[f64]> = table
        .names()
        .iter()
        .map(|n| table.require(n).unwrap())
        .collect();
    let seen_by_the_loop: Vec<&[f64]> = table
        .names()
        .iter()
        .filter(|n| !TRUTH_COLUMNS.contains(&n.as_str()))
        .map(|n| table.require(n).unwrap())
        .collect();
    let _ = std::fs::remove_dir_all(&dir);
    BTreeMap::from([
        ("loop".to_owned(), columns_fingerprint(&seen_by_the_loop)),
        ("record".to_owned(), columns_fingerprint(&all)),
    ])
}

#[test]
fn the_loop_records_the_same_stream_as_when_the_fixture_was_made() {
    let got: BTreeMap<String, BTreeMap<String, String>> = SCENARIOS
        .iter()
        .map(|(name, mode, servo)| ((*name).to_owned(), fingerprint(name, mode, servo)))
        .collect();
    let path = workspace().join("tests/fixtures/lockstep-fingerprint.json");
    if std::env::var_os("NANOTRACK_WRITE_FINGERPRINT").is_some() {
        std::fs::create_dir_all(path.parent().expect("fixtures dir")).expect("fixtures dir");
        let text = serde_json::to_string_pretty(&got).expect("json");
        std::fs::write(&path, text + "\n").expect("writing the fixture");
        eprintln!("wrote {}", path.display());
        return;
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (make it with NANOTRACK_WRITE_FINGERPRINT=1)",
            path.display()
        )
    });
    let want: BTreeMap<String, BTreeMap<String, String>> =
        serde_json::from_str(&text).expect("fixture json (scenario → loop, record)");
    assert_eq!(
        want.keys().collect::<Vec<_>>(),
        got.keys().collect::<Vec<_>>(),
        "the fixture's scenarios"
    );
    for (name, fp) in &got {
        assert_eq!(
            want[name].get("loop"),
            fp.get("loop"),
            "scenario {name}: the loop no longer reads and commands the same sample stream"
        );
        assert_eq!(
            want[name].get("record"),
            fp.get("record"),
            "scenario {name}: the loop's own columns are the same, the simulation's truth \
             (z_um, disturbance_um) is not"
        );
    }
}
