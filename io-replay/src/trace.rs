//! Loading and checking a recorded trace: which files, which column, which
//! sample rate.
//!
//! # Accepted files
//!
//! Whatever `recfile` reads (its rules: NPY of any version, byte order and
//! order, CSV with comments and an optional header), replayed from:
//!
//! | file | default column |
//! |---|---|
//! | `plant-sim --record` (`.npy`, shape `(N, 6)`, [`recfile::IO_RECORD`]) | `disturbance_um` |
//! | `analyzer record` (`.npy` shape `(N, 7)`, or `.csv` with its header, [`recfile::RECORDING`]) | `measurement_um` |
//! | `analyzer record --out X.mcap` or a flight recorder's event file (`.mcap`, its telemetry as [`recfile::RECORDING`]'s columns) | `measurement_um` |
//! | one-column `.npy` (`(N,)` or `(N, 1)`) or `.csv` (header optional) | `value` / the header's name |
//! | `.csv` with a header line naming the columns | `disturbance_um`, else `measurement_um`, else the only column |
//!
//! `plant-sim`'s record written before the `disturbance_um` column existed
//! (5 columns) is refused with a message saying so.
//!
//! # Checks (each failure names the file and what is wrong)
//!
//! * the column exists; at least one value; every value finite (the row of the
//!   first NaN/inf is named);
//! * a `seq` column, if present, counts up by exactly 1 (a gap in a recording,
//!   e.g. a lost telemetry batch, would be replayed as a jump in time);
//! * the sample rate: from a `time_s` column if present (median interval),
//!   else `--trace-fs` if given, else the trace is taken to be sampled at the
//!   loop's rate (plant-sim's record carries no time, it is sampled at f_s by
//!   construction). A rate that differs from `sampling.fs_hz` by more than
//!   1e-6 (relative) is refused: the replay is sample by sample, it does not
//!   resample.

use std::fmt;
use std::path::{Path, PathBuf};

/// A trace that cannot be replayed: the file and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TraceError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub reason: String,
}

impl fmt::Display for TraceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "trace {}: {}", self.path.display(), self.reason)
    }
}

impl std::error::Error for TraceError {}

impl From<recfile::RecfileError> for TraceError {
    fn from(e: recfile::RecfileError) -> Self {
        Self {
            path: e.path,
            reason: e.kind.to_string(),
        }
    }
}

/// The columns [`load`] looks at besides the one replayed.
const CHECKED_COLUMNS: [&str; 3] = ["seq", "time_s", "command_a"];

/// One trace, checked and ready to replay.
#[derive(Debug, Clone, PartialEq)]
pub struct Trace {
    /// The file.
    pub path: PathBuf,
    /// The column replayed.
    pub column: String,
    /// The values (µm), one per sample.
    pub values: Vec<f64>,
    /// The sample rate the file states (`time_s`), if it does.
    pub file_fs_hz: Option<f64>,
    /// The loop was closed while the trace was recorded (an `analyzer
    /// record` with a non-zero command): the values contain the loop's
    /// response, not only the disturbance. Reported as a warning.
    pub recorded_in_closed_loop: bool,
}

/// Loads the trace `column` (or the default column) of `path` and checks it
/// (module doc), except for the sample rate ([`check_rate`]).
pub fn load(path: &Path, column: Option<&str>) -> Result<Trace, TraceError> {
    // Of a 2.2 M-row recording (100 MB) only the columns looked at are kept.
    let wanted = |names: &[String], name: &str| {
        CHECKED_COLUMNS.contains(&name) || Some(name) == column.or(recfile::default_column(names))
    };
    let table = recfile::read_only(path, wanted)?;
    let err = |reason: String| TraceError {
        path: path.to_owned(),
        reason,
    };
    let name = match column {
        Some(c) => c,
        None => table.default_column().ok_or_else(|| {
            err(format!(
                "which column? {} has {}: name one with --column",
                table.kind(),
                table.names().join(", ")
            ))
        })?,
    };
    let values = table.column(name).ok_or_else(|| {
        err(format!(
            "no column {name:?}; {} has {}",
            table.kind(),
            table.names().join(", ")
        ))
    })?;
    if let Some(row) = values.iter().position(|v| !v.is_finite()) {
        return Err(err(format!(
            "{name} of sample {} (row {}) is {}: a trace must be finite everywhere",
            row + 1,
            row + 1,
            values[row]
        )));
    }
    if let Some(seq) = table.column("seq")
        && let Some(w) = seq.windows(2).position(|w| w[1] != w[0] + 1.0)
    {
        return Err(err(format!(
            "seq jumps from {} to {} at row {}: the recording has a gap (lost samples) and \
             would replay as a jump in time",
            seq[w],
            seq[w + 1],
            w + 2
        )));
    }
    let file_fs_hz = match table.column("time_s") {
        Some(t) if t.len() >= 2 => {
            let mut dt: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
            dt.sort_by(f64::total_cmp);
            let median = dt[dt.len() / 2];
            if !(median.is_finite() && median > 0.0) {
                return Err(err(format!(
                    "time_s does not increase (median step {median} s)"
                )));
            }
            Some(1.0 / median)
        }
        _ => None,
    };
    let recorded_in_closed_loop = table
        .column("command_a")
        .is_some_and(|c| c.iter().any(|v| *v != 0.0));
    Ok(Trace {
        path: path.to_owned(),
        column: name.to_owned(),
        values: values.to_vec(),
        file_fs_hz,
        recorded_in_closed_loop,
    })
}

/// Refuses a trace whose sample rate (from the file, else `declared_fs_hz`,
/// else taken as the loop's) is not the loop's `loop_fs_hz`.
pub fn check_rate(
    trace: &Trace,
    declared_fs_hz: Option<f64>,
    loop_fs_hz: f64,
) -> Result<(), TraceError> {
    let err = |reason: String| TraceError {
        path: trace.path.clone(),
        reason,
    };
    let same = |a: f64, b: f64| (a - b).abs() <= 1e-6 * b.abs();
    if let (Some(file), Some(declared)) = (trace.file_fs_hz, declared_fs_hz)
        && !same(file, declared)
    {
        return Err(err(format!(
            "its time_s column says {file} Hz, --trace-fs says {declared} Hz"
        )));
    }
    match trace.file_fs_hz.or(declared_fs_hz) {
        Some(fs) if !same(fs, loop_fs_hz) => Err(err(format!(
            "wrong sample rate: the trace is sampled at {fs} Hz, the loop runs at {loop_fs_hz} Hz \
             (sampling.fs_hz); the replay is sample by sample: resample the trace"
        ))),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("io-replay-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn refusals_name_the_problem() {
        let nan = write("nan.csv", "disturbance_um\n0.1\nNaN\n");
        let e = load(&nan, None).unwrap_err();
        assert!(
            e.to_string().contains("sample 2") && e.reason.contains("NaN"),
            "{e}"
        );
        let gap = write("gap.csv", "seq,disturbance_um\n1,0\n2,0\n4,0\n");
        let e = load(&gap, None).unwrap_err();
        assert!(e.reason.contains("from 2 to 4"), "{e}");
        let cols = write("cols.csv", "a,b\n1,2\n");
        let e = load(&cols, None).unwrap_err();
        assert!(
            e.reason.contains("--column") && e.reason.contains("a, b"),
            "{e}"
        );
        let e = load(&cols, Some("c")).unwrap_err();
        assert!(e.reason.contains("no column \"c\""), "{e}");
        let e = load(Path::new("/nonexistent/trace.npy"), None).unwrap_err();
        assert!(e.reason.contains("cannot read"), "{e}");
        let e = load(&write("x.txt", "1\n"), None).unwrap_err();
        assert!(e.reason.contains(".npy, .csv or .mcap"), "{e}");
    }

    #[test]
    fn sample_rate_from_time_column_or_declared() {
        let p = write(
            "rate.csv",
            "seq,time_s,measurement_um\n1,0.0001,0.1\n2,0.0002,0.2\n3,0.0003,0.3\n",
        );
        let t = load(&p, None).unwrap();
        assert_eq!(t.column, "measurement_um");
        assert!((t.file_fs_hz.unwrap() - 10_000.0).abs() < 1e-3);
        let e = check_rate(&t, None, 20_000.0).unwrap_err();
        assert!(
            e.reason.contains("10000") && e.reason.contains("20000"),
            "{e}"
        );
        assert!(check_rate(&t, None, 10_000.0).is_ok());
        let e = check_rate(&t, Some(20_000.0), 20_000.0).unwrap_err();
        assert!(e.reason.contains("--trace-fs"), "{e}");
        let one = load(&write("one.csv", "0.1\n0.2\n"), None).unwrap();
        assert!(check_rate(&one, None, 20_000.0).is_ok());
        assert!(check_rate(&one, Some(10_000.0), 20_000.0).is_err());
    }

    fn write_npy<const N: usize>(
        name: &str,
        schema: &'static recfile::Schema,
        rows: &[[f64; N]],
    ) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("io-replay-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        recfile::write_rows(&p, schema, rows).unwrap();
        p
    }

    /// An MCAP recording is replayed from its telemetry's `measurement_um`, at the rate
    /// its `time_s` (`seq / f_s` of the recorded sample rate) says.
    #[test]
    fn an_mcap_recording_is_replayed_from_its_measurement() {
        use recfile::mcap::{McapWriter, RecordingHeader, SampleRecord};
        let dir = std::env::temp_dir().join(format!("io-replay-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rec.mcap");
        let header = RecordingHeader {
            sample_rate_hz: 20_000.0,
            ..RecordingHeader::default()
        };
        let mut w = McapWriter::create(&path, &header).unwrap();
        let samples: Vec<SampleRecord> = (1..=50)
            .map(|seq| SampleRecord {
                seq,
                measurement_um: 0.001 * seq as f64,
                ..SampleRecord::default()
            })
            .collect();
        for block in samples.chunks(20) {
            w.write_block(block).unwrap();
        }
        w.finish().unwrap();
        let t = load(&path, None).unwrap();
        assert_eq!(t.column, "measurement_um");
        assert_eq!(t.values.len(), 50);
        assert_eq!(t.values[49], 0.05);
        assert!(check_rate(&t, None, 20_000.0).is_ok());
        assert!(check_rate(&t, None, 10_000.0).is_err());
    }

    /// The layouts themselves (and the refusal of the 5-column record of an
    /// older plant-sim) are `recfile`'s tests; here, what is replayed of them.
    #[test]
    fn npy_layouts() {
        let rows: Vec<[f64; 6]> = (1..=4)
            .map(|k| [k as f64, 0.0, 0.0, 0.0, 16.0, 0.01 * k as f64])
            .collect();
        let t = load(&write_npy("rec.npy", &recfile::IO_RECORD, &rows), None).unwrap();
        assert_eq!(t.column, "disturbance_um");
        assert_eq!(t.values, [0.01, 0.02, 0.03, 0.04]);
        assert_eq!(t.file_fs_hz, None);
        let one: Vec<[f64; 1]> = vec![[0.5], [0.25]];
        assert_eq!(
            load(&write_npy("one.npy", &recfile::SIGNAL, &one), None)
                .unwrap()
                .values,
            [0.5, 0.25]
        );
        let mut gap = rows.clone();
        gap[2][0] = 7.0;
        let e = load(&write_npy("gap.npy", &recfile::IO_RECORD, &gap), None).unwrap_err();
        assert!(e.reason.contains("seq jumps from 2 to 7"), "{e}");
        let rec: Vec<[f64; 7]> = (1..=3)
            .map(|k| [k as f64, k as f64 / 20_000.0, 0.1, 0.0, 0.0, 2.0, 0.0])
            .collect();
        let t = load(&write_npy("analyzer.npy", &recfile::RECORDING, &rec), None).unwrap();
        assert_eq!(t.column, "measurement_um");
        assert!(!t.recorded_in_closed_loop);
        assert!((t.file_fs_hz.unwrap() - 20_000.0).abs() < 1e-6);
    }
}
