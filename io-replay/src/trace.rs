//! Loading and checking a recorded trace: which files, which column, which
//! sample rate.
//!
//! # Accepted files
//!
//! | file | layout | default column |
//! |---|---|---|
//! | `plant-sim --record` (`.npy`, shape `(N, 6)`) | [`nanotrack_io::record::COLUMNS`] | `disturbance_um` |
//! | `analyzer record` (`.npy` shape `(N, 7)`, or `.csv` with its header) | [`ANALYZER_COLUMNS`] | `measurement_um` |
//! | one-column `.npy` (`(N,)` or `(N, 1)`) or `.csv` (header optional) | `value` / the header's name | that column |
//! | `.csv` with a header line naming the columns | the header | `disturbance_um`, else `measurement_um`, else the only column |
//!
//! NPY files must be version 1, little-endian float64 in C order (what
//! nanotrack writes and `numpy.save` writes by default). CSV: comma
//! separated, blank lines and lines starting with `#` are skipped, the first
//! remaining line is a header if any of its fields is not a number.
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

/// The columns of `analyzer record`'s files (`analyzer::recording::COLUMNS`;
/// a test keeps the two in step).
pub const ANALYZER_COLUMNS: [&str; 7] = [
    "seq",
    "time_s",
    "measurement_um",
    "command_a",
    "excitation_um",
    "mode",
    "flags",
];

/// The columns of `plant-sim --record` before `disturbance_um` was added.
const OLD_PLANT_SIM_COLUMNS: usize = 5;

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

/// A file's columns, by name, as read.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// Column names, in file order.
    pub names: Vec<String>,
    /// Values, one `Vec` per column (empty for a column not read).
    pub columns: Vec<Vec<f64>>,
    /// What kind of file it is, for messages.
    pub kind: &'static str,
}

impl Table {
    /// The column called `name`.
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|i| self.columns[i].as_slice())
    }

    /// The column replayed when none is asked for (see the module doc).
    pub fn default_column(&self) -> Option<&str> {
        default_column(&self.names)
    }
}

fn default_column(names: &[String]) -> Option<&str> {
    ["disturbance_um", "measurement_um"]
        .into_iter()
        .find(|n| names.iter().any(|m| m == n))
        .or(match names {
            [only] => Some(only.as_str()),
            _ => None,
        })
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

/// Reads `path` into columns (NPY or CSV by extension). Of an NPY file only
/// the columns `wanted` says yes to are read (a 2.2 M-row recording is
/// 100 MB; the replay needs one column of it).
pub fn read_table(
    path: &Path,
    wanted: &dyn Fn(&[String], &str) -> bool,
) -> Result<Table, TraceError> {
    let err = |reason: String| TraceError {
        path: path.to_owned(),
        reason,
    };
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    match ext.as_deref() {
        Some("npy") => {
            let bytes = std::fs::read(path).map_err(|e| err(format!("cannot read it: {e}")))?;
            let ((rows, cols), start) = nanotrack_io::record::npy_f64_layout(&bytes)
                .map_err(|e| err(format!("{e} (need NPY v1, '<f8', C order)")))?;
            let (names, kind): (Vec<String>, &'static str) = match cols {
                1 => (vec!["value".into()], "one-column NPY"),
                c if c == nanotrack_io::record::COLUMNS.len() => (
                    nanotrack_io::record::COLUMNS.map(String::from).to_vec(),
                    "plant-sim --record",
                ),
                c if c == ANALYZER_COLUMNS.len() => (
                    ANALYZER_COLUMNS.map(String::from).to_vec(),
                    "analyzer record",
                ),
                OLD_PLANT_SIM_COLUMNS => {
                    return Err(err(format!(
                        "{rows} × 5 columns is plant-sim's record without the disturbance_um \
                         column; record it again with this plant-sim (columns {})",
                        nanotrack_io::record::COLUMNS.join(", ")
                    )));
                }
                c => {
                    return Err(err(format!(
                        "{rows} × {c} columns: expected 1 column, plant-sim --record's {} ({}) \
                         or analyzer record's {} ({})",
                        nanotrack_io::record::COLUMNS.len(),
                        nanotrack_io::record::COLUMNS.join(", "),
                        ANALYZER_COLUMNS.len(),
                        ANALYZER_COLUMNS.join(", ")
                    )));
                }
            };
            let data = &bytes[start..];
            let columns = names
                .iter()
                .enumerate()
                .map(|(c, name)| {
                    if !wanted(&names, name) {
                        return Vec::new();
                    }
                    (0..rows)
                        .map(|r| {
                            let at = 8 * (r * cols + c);
                            f64::from_le_bytes(data[at..at + 8].try_into().expect("8 bytes"))
                        })
                        .collect()
                })
                .collect();
            Ok(Table {
                names,
                columns,
                kind,
            })
        }
        Some("csv") => {
            let text =
                std::fs::read_to_string(path).map_err(|e| err(format!("cannot read it: {e}")))?;
            parse_csv(&text).map_err(err)
        }
        _ => Err(err(
            "unknown file type: the name must end in .npy or .csv".into()
        )),
    }
}

/// Parses CSV text (module doc); errors name the line.
pub fn parse_csv(text: &str) -> Result<Table, String> {
    let mut names: Option<Vec<String>> = None;
    let mut columns: Vec<Vec<f64>> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if names.is_none() && columns.is_empty() {
            if fields.iter().any(|f| f.parse::<f64>().is_err()) {
                names = Some(fields.iter().map(|f| f.to_string()).collect());
                columns = vec![Vec::new(); fields.len()];
                continue;
            }
            columns = vec![Vec::new(); fields.len()];
        }
        if fields.len() != columns.len() {
            return Err(format!(
                "line {}: {} fields, the first row has {}",
                i + 1,
                fields.len(),
                columns.len()
            ));
        }
        for (c, f) in fields.iter().enumerate() {
            let v = f
                .parse::<f64>()
                .map_err(|_| format!("line {}: {f:?} is not a number", i + 1))?;
            columns[c].push(v);
        }
    }
    let names = match names {
        Some(n) => n,
        None if columns.len() <= 1 => vec!["value".into()],
        None => {
            return Err(format!(
                "{} columns but no header line naming them (e.g. disturbance_um)",
                columns.len()
            ));
        }
    };
    Ok(Table {
        names,
        columns,
        kind: "CSV",
    })
}

/// Loads the trace `column` (or the default column) of `path` and checks it
/// (module doc), except for the sample rate ([`check_rate`]).
pub fn load(path: &Path, column: Option<&str>) -> Result<Trace, TraceError> {
    let wanted = |names: &[String], name: &str| {
        CHECKED_COLUMNS.contains(&name) || Some(name) == column.or(default_column(names))
    };
    let table = read_table(path, &wanted)?;
    let err = |reason: String| TraceError {
        path: path.to_owned(),
        reason,
    };
    let name = match column {
        Some(c) => c,
        None => table.default_column().ok_or_else(|| {
            err(format!(
                "which column? {} has {}: name one with --column",
                table.kind,
                table.names.join(", ")
            ))
        })?,
    };
    let values = table.column(name).ok_or_else(|| {
        err(format!(
            "no column {name:?}; {} has {}",
            table.kind,
            table.names.join(", ")
        ))
    })?;
    if values.is_empty() {
        return Err(err("no samples".into()));
    }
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

    #[test]
    fn csv_with_and_without_header() {
        let t = parse_csv("# comment\n\n0.5\n-0.25\n").unwrap();
        assert_eq!(t.names, ["value"]);
        assert_eq!(t.columns[0], [0.5, -0.25]);
        let t = parse_csv("seq,disturbance_um\n1,0.1\n2,0.2\n").unwrap();
        assert_eq!(t.default_column(), Some("disturbance_um"));
        assert_eq!(t.column("seq").unwrap(), [1.0, 2.0]);
        let e = parse_csv("1,2\n3,4\n").unwrap_err();
        assert!(e.contains("no header"), "{e}");
        let e = parse_csv("a,b\n1,2\n3\n").unwrap_err();
        assert!(e.contains("line 3"), "{e}");
        let e = parse_csv("a\n1\nx1\n").unwrap_err();
        assert!(e.contains("line 3") && e.contains("not a number"), "{e}");
    }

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
        assert!(e.reason.contains(".npy or .csv"), "{e}");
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

    fn write_npy<const N: usize>(name: &str, rows: &[[f64; N]]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("io-replay-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        let mut bytes = Vec::new();
        nanotrack_io::record::write_npy(&mut bytes, rows).unwrap();
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn npy_layouts() {
        let rows: Vec<[f64; 6]> = (1..=4)
            .map(|k| [k as f64, 0.0, 0.0, 0.0, 16.0, 0.01 * k as f64])
            .collect();
        let t = load(&write_npy("rec.npy", &rows), None).unwrap();
        assert_eq!(t.column, "disturbance_um");
        assert_eq!(t.values, [0.01, 0.02, 0.03, 0.04]);
        assert_eq!(t.file_fs_hz, None);
        let old: Vec<[f64; 5]> = vec![[1.0, 0.0, 0.0, 0.0, 0.0]];
        let e = load(&write_npy("old.npy", &old), None).unwrap_err();
        assert!(e.reason.contains("without the disturbance_um"), "{e}");
        let one: Vec<[f64; 1]> = vec![[0.5], [0.25]];
        assert_eq!(
            load(&write_npy("one.npy", &one), None).unwrap().values,
            [0.5, 0.25]
        );
        let odd: Vec<[f64; 3]> = vec![[0.5, 0.0, 1.0]];
        let e = load(&write_npy("odd.npy", &odd), None).unwrap_err();
        assert!(e.reason.contains("1 × 3 columns"), "{e}");
        let mut gap = rows.clone();
        gap[2][0] = 7.0;
        let e = load(&write_npy("gap.npy", &gap), None).unwrap_err();
        assert!(e.reason.contains("seq jumps from 2 to 7"), "{e}");
    }

    #[test]
    fn analyzer_columns_are_the_analyzers() {
        assert_eq!(ANALYZER_COLUMNS, analyzer::recording::COLUMNS);
    }
}
