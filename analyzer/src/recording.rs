//! The recording format of `analyzer record`, and the readers of the
//! offline commands.
//!
//! # The recording
//!
//! One row per loop sample, seven float64 columns in this order:
//!
//! | column | meaning |
//! |---|---|
//! | `seq` | sample number (integer; exact in float64 up to 2⁵³) |
//! | `time_s` | time of the sample (s), `seq / f_s` for a simulated loop |
//! | `measurement_um` | the sensor reading y (µm) |
//! | `command_a` | the command computed from this reading (A) |
//! | `excitation_um` | the excitation r added to the reference (µm); the error is `e = r − y` |
//! | `mode` | the loop mode's wire value (`control::loop_controller::Mode::as_u32`: 0 off, 1 identify, 2 analyze, 3 track, 4 track-peaks) |
//! | `flags` | bit set: [`FLAG_SATURATED`], [`FLAG_OUT_OF_RANGE`], [`FLAG_TRIPPED`], [`FLAG_GAP`] |
//!
//! Two encodings, chosen by the file extension:
//!
//! * `.npy`: NPY version 1.0, dtype `<f8`, C order, shape `(N, 7)`. The
//!   header is padded to 128 bytes so that a streaming writer can rewrite the
//!   row count in place when it finishes.
//! * `.csv`: a header line `seq,time_s,measurement_um,command_a,excitation_um,mode,flags`,
//!   then one line per row; numbers are written in Rust's shortest
//!   round-trip form, so a CSV reads back bit for bit.
//!
//! # What the readers accept
//!
//! [`read`] accepts the recording in either encoding, a plain one-column
//! `.npy` of float64 (shape `(N,)` or `(N, 1)`, either byte order, C or
//! Fortran order) and a `.csv` with one numeric column and an optional
//! header line. Blank lines and lines starting with `#` are skipped in CSV.
//! Errors name the file and what is wrong with it.

use std::fmt;
use std::io::Write;

use realtime::files::PartialFile;
use std::path::{Path, PathBuf};

/// The column names, in file order.
pub const COLUMNS: [&str; 7] = [
    "seq",
    "time_s",
    "measurement_um",
    "command_a",
    "excitation_um",
    "mode",
    "flags",
];

/// The command hit the current limit on this sample.
pub const FLAG_SATURATED: u32 = 1;
/// The sensor reported out of range (or the reading was clamped).
pub const FLAG_OUT_OF_RANGE: u32 = 2;
/// The loop tripped to the safe state on this sample.
pub const FLAG_TRIPPED: u32 = 4;
/// Samples are missing before this one (the `seq` jumped).
pub const FLAG_GAP: u32 = 8;

/// The length of the NPY header the writer produces (magic to newline).
pub const NPY_HEADER_LEN: usize = 128;

/// The columns of a recording, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Column {
    /// `seq`.
    Seq = 0,
    /// `time_s`.
    TimeS = 1,
    /// `measurement_um`.
    MeasurementUm = 2,
    /// `command_a`.
    CommandA = 3,
    /// `excitation_um`.
    ExcitationUm = 4,
    /// `mode`.
    Mode = 5,
    /// `flags`.
    Flags = 6,
}

impl Column {
    /// Every column in file order.
    pub const ALL: [Column; 7] = [
        Column::Seq,
        Column::TimeS,
        Column::MeasurementUm,
        Column::CommandA,
        Column::ExcitationUm,
        Column::Mode,
        Column::Flags,
    ];

    /// The column's name.
    pub fn name(self) -> &'static str {
        COLUMNS[self as usize]
    }

    /// The column of a name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }
}

/// One row of a recording.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    /// Sample number.
    pub seq: u64,
    /// Time (s).
    pub time_s: f64,
    /// Sensor reading y (µm).
    pub measurement_um: f64,
    /// Command (A).
    pub command_a: f64,
    /// Excitation r (µm).
    pub excitation_um: f64,
    /// Mode wire value.
    pub mode: u32,
    /// Flag bits.
    pub flags: u32,
}

impl Sample {
    fn row(&self) -> [f64; 7] {
        [
            self.seq as f64,
            self.time_s,
            self.measurement_um,
            self.command_a,
            self.excitation_um,
            f64::from(self.mode),
            f64::from(self.flags),
        ]
    }
}

/// A recording held in columns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Recording {
    columns: [Vec<f64>; 7],
}

impl Recording {
    /// An empty recording.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty recording with room for `rows` rows.
    pub fn with_capacity(rows: usize) -> Self {
        Self {
            columns: std::array::from_fn(|_| Vec::with_capacity(rows)),
        }
    }

    /// From seven equally long columns in file order.
    pub fn from_columns(columns: [Vec<f64>; 7]) -> Result<Self, String> {
        let n = columns[0].len();
        if let Some(c) = Column::ALL
            .iter()
            .find(|c| columns[**c as usize].len() != n)
        {
            return Err(format!(
                "column {} has {} rows, column seq has {n}",
                c.name(),
                columns[*c as usize].len()
            ));
        }
        Ok(Self { columns })
    }

    /// Appends a row.
    pub fn push(&mut self, sample: &Sample) {
        for (column, v) in self.columns.iter_mut().zip(sample.row()) {
            column.push(v);
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.columns[0].len()
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// One column.
    pub fn column(&self, column: Column) -> &[f64] {
        &self.columns[column as usize]
    }

    /// Row `i` (`seq`, `mode` and `flags` converted back to integers).
    pub fn sample(&self, i: usize) -> Sample {
        let c = &self.columns;
        Sample {
            seq: c[0][i] as u64,
            time_s: c[1][i],
            measurement_um: c[2][i],
            command_a: c[3][i],
            excitation_um: c[4][i],
            mode: c[5][i] as u32,
            flags: c[6][i] as u32,
        }
    }

    /// The tracking error `e = r − y` per row (µm).
    pub fn error_um(&self) -> Vec<f64> {
        self.column(Column::ExcitationUm)
            .iter()
            .zip(self.column(Column::MeasurementUm))
            .map(|(r, y)| r - y)
            .collect()
    }

    /// Rows `range` as a new recording.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        Self {
            columns: std::array::from_fn(|i| self.columns[i][range.clone()].to_vec()),
        }
    }
}

/// A reader or writer failure, naming the file.
#[derive(Debug)]
pub struct RecordingError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong.
    pub reason: String,
}

impl fmt::Display for RecordingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.reason)
    }
}

impl std::error::Error for RecordingError {}

fn error(path: &Path, reason: impl Into<String>) -> RecordingError {
    RecordingError {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// File encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// NPY (float64, C order).
    Npy,
    /// CSV with a header line.
    Csv,
}

impl Format {
    /// From the file extension (`.npy` or `.csv`, case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, RecordingError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("npy") => Ok(Self::Npy),
            Some("csv") => Ok(Self::Csv),
            _ => Err(error(
                path,
                "unknown file type: expected a .npy or .csv extension",
            )),
        }
    }
}

/// What a file held.
#[derive(Clone, Debug, PartialEq)]
pub enum Loaded {
    /// A recording (all seven columns).
    Recording(Recording),
    /// A single column.
    Signal {
        /// Its name: the CSV header, or `value` when there is none.
        name: String,
        /// The samples.
        values: Vec<f64>,
    },
}

/// The name of the derived error column `e = r − y` of a recording.
pub const ERROR_COLUMN: &str = "error_um";

impl Loaded {
    /// The names [`column`](Self::column) accepts.
    pub fn column_names(&self) -> Vec<String> {
        match self {
            Self::Recording(_) => COLUMNS
                .iter()
                .chain(std::iter::once(&ERROR_COLUMN))
                .map(|s| (*s).to_owned())
                .collect(),
            Self::Signal { name, .. } => vec![name.clone()],
        }
    }

    /// The default column to analyse: `measurement_um` of a recording, the
    /// only column of a signal.
    pub fn default_column(&self) -> &str {
        match self {
            Self::Recording(_) => Column::MeasurementUm.name(),
            Self::Signal { name, .. } => name,
        }
    }

    /// A column by name (`error_um` is derived: excitation − measurement).
    pub fn column(&self, name: &str) -> Result<Vec<f64>, String> {
        match self {
            Self::Recording(r) if name == ERROR_COLUMN => Ok(r.error_um()),
            Self::Recording(r) => Column::parse(name)
                .map(|c| r.column(c).to_vec())
                .ok_or_else(|| self.unknown_column(name)),
            Self::Signal { name: own, values } if own == name => Ok(values.clone()),
            Self::Signal { .. } => Err(self.unknown_column(name)),
        }
    }

    fn unknown_column(&self, name: &str) -> String {
        format!(
            "no column `{name}` (the file has: {})",
            self.column_names().join(", ")
        )
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        match self {
            Self::Recording(r) => r.len(),
            Self::Signal { values, .. } => values.len(),
        }
    }

    /// No rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

// ---------------------------------------------------------------------------
// Reading
// ---------------------------------------------------------------------------

/// Reads a recording or a one-column signal (see the module doc).
pub fn read(path: &Path) -> Result<Loaded, RecordingError> {
    let format = Format::from_path(path)?;
    let bytes = std::fs::read(path).map_err(|e| error(path, format!("cannot read: {e}")))?;
    let loaded = match format {
        Format::Npy => parse_npy(&bytes).map_err(|r| error(path, r))?,
        Format::Csv => {
            let text = std::str::from_utf8(&bytes)
                .map_err(|e| error(path, format!("not UTF-8 text: {e}")))?;
            parse_csv(text).map_err(|r| error(path, r))?
        }
    };
    if loaded.is_empty() {
        return Err(error(path, "the file holds no samples"));
    }
    Ok(loaded)
}

/// Reads a file that must be a recording (not a single column).
pub fn read_recording(path: &Path) -> Result<Recording, RecordingError> {
    match read(path)? {
        Loaded::Recording(r) => Ok(r),
        Loaded::Signal { .. } => Err(error(
            path,
            format!(
                "a single column, not a recording: the recording's columns are {}",
                COLUMNS.join(", ")
            ),
        )),
    }
}

struct NpyHeader {
    little_endian: bool,
    fortran_order: bool,
    shape: Vec<usize>,
}

fn parse_npy_header(dict: &str) -> Result<NpyHeader, String> {
    let value_after = |key: &str| -> Result<&str, String> {
        let pattern = format!("'{key}'");
        let at = dict
            .find(&pattern)
            .or_else(|| dict.find(&format!("\"{key}\"")))
            .ok_or_else(|| format!("the NPY header has no '{key}' entry"))?;
        let rest = &dict[at + pattern.len()..];
        let colon = rest
            .find(':')
            .ok_or_else(|| format!("malformed NPY header near '{key}'"))?;
        Ok(rest[colon + 1..].trim_start())
    };
    let descr = value_after("descr")?;
    let quote = descr
        .chars()
        .next()
        .filter(|c| *c == '\'' || *c == '"')
        .ok_or("the NPY dtype ('descr') is not a simple type string (structured arrays are not supported)")?;
    let end = descr[1..]
        .find(quote)
        .ok_or("malformed NPY header: unterminated 'descr'")?;
    let dtype = &descr[1..1 + end];
    let little_endian = match dtype {
        "<f8" | "=f8" => true,
        ">f8" => false,
        other => {
            return Err(format!(
                "dtype '{other}' is not float64: save the array as float64 \
                 (numpy: a.astype(np.float64))"
            ));
        }
    };
    let fortran = value_after("fortran_order")?;
    let fortran_order = if fortran.starts_with("True") {
        true
    } else if fortran.starts_with("False") {
        false
    } else {
        return Err("malformed NPY header: 'fortran_order' is neither True nor False".into());
    };
    let shape_text = value_after("shape")?;
    let close = shape_text
        .find(')')
        .filter(|_| shape_text.starts_with('('))
        .ok_or("malformed NPY header: 'shape' is not a tuple")?;
    let shape = shape_text[1..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.trim_end_matches('L')
                .parse::<usize>()
                .map_err(|_| format!("malformed NPY header: shape entry '{s}'"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(NpyHeader {
        little_endian,
        fortran_order,
        shape,
    })
}

fn parse_npy(bytes: &[u8]) -> Result<Loaded, String> {
    const MAGIC: &[u8] = b"\x93NUMPY";
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err("not an NPY file (no \\x93NUMPY magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated NPY header".into());
            }
            let len = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (len as usize, 12)
        }
        v => return Err(format!("unsupported NPY version {v}")),
    };
    let data_start = start + header_len;
    if bytes.len() < data_start {
        return Err("truncated NPY header".into());
    }
    let dict =
        std::str::from_utf8(&bytes[start..data_start]).map_err(|_| "the NPY header is not text")?;
    let header = parse_npy_header(dict)?;
    let (rows, cols) = match header.shape.as_slice() {
        [n] => (*n, 1),
        [n, c] if *c == 1 || *c == COLUMNS.len() => (*n, *c),
        [n, c] => {
            return Err(format!(
                "shape ({n}, {c}): expected (N,) or (N, 1) for a signal, or (N, {}) for a \
                 recording with columns {}",
                COLUMNS.len(),
                COLUMNS.join(", ")
            ));
        }
        other => {
            return Err(format!(
                "a {}-dimensional array (shape {other:?}): expected a 1-D signal or a 2-D recording",
                other.len()
            ));
        }
    };
    let count = rows.checked_mul(cols).ok_or("the NPY shape is too large")?;
    let data = &bytes[data_start..];
    let needed = count * 8;
    if data.len() < needed {
        return Err(format!(
            "truncated: the header announces {rows} rows × {cols} columns ({needed} bytes), \
             the file holds {} bytes of data",
            data.len()
        ));
    }
    if data.len() > needed {
        return Err(format!(
            "{} bytes after the announced {rows} rows × {cols} columns",
            data.len() - needed
        ));
    }
    let values: Vec<f64> = data
        .chunks_exact(8)
        .map(|c| {
            let b: [u8; 8] = c.try_into().expect("chunks of 8");
            if header.little_endian {
                f64::from_le_bytes(b)
            } else {
                f64::from_be_bytes(b)
            }
        })
        .collect();
    if cols == 1 {
        return Ok(Loaded::Signal {
            name: "value".into(),
            values,
        });
    }
    let columns: [Vec<f64>; 7] = std::array::from_fn(|c| {
        (0..rows)
            .map(|r| {
                if header.fortran_order {
                    values[c * rows + r]
                } else {
                    values[r * cols + c]
                }
            })
            .collect()
    });
    Ok(Loaded::Recording(Recording { columns }))
}

fn parse_csv(text: &str) -> Result<Loaded, String> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let Some((first_no, first)) = lines.next() else {
        return Err("the file holds no samples".into());
    };
    let fields = |line: &str| -> Vec<String> {
        line.split(',')
            .map(|f| f.trim().trim_matches('"').to_owned())
            .collect()
    };
    let head = fields(first);
    let is_header = head.iter().any(|f| f.parse::<f64>().is_err());
    let (names, mut pending) = if is_header {
        (Some(head), None)
    } else {
        (None, Some((first_no, first)))
    };
    let width = names.as_ref().map_or_else(|| fields(first).len(), Vec::len);
    let order: Option<Vec<usize>> = match (&names, width) {
        (_, 1) => None,
        (Some(names), n) if n == COLUMNS.len() => {
            let order = COLUMNS
                .iter()
                .map(|want| names.iter().position(|n| n == want))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| {
                    format!(
                        "header line {first_no} `{first}`: expected the recording's columns {} \
                         or a single column",
                        COLUMNS.join(",")
                    )
                })?;
            Some(order)
        }
        (Some(_), n) => {
            return Err(format!(
                "header line {first_no} has {n} columns: expected the recording's {} columns \
                 ({}) or a single column",
                COLUMNS.len(),
                COLUMNS.join(",")
            ));
        }
        (None, n) => {
            return Err(format!(
                "line {first_no} has {n} columns but no header names them: a recording needs \
                 the header line {}; a signal has one column",
                COLUMNS.join(",")
            ));
        }
    };
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); width];
    let mut rows = 0usize;
    while let Some((no, line)) = pending.take().or_else(|| lines.next()) {
        let row = fields(line);
        if row.len() != width {
            return Err(format!(
                "line {no} has {} fields, expected {width}",
                row.len()
            ));
        }
        for (i, f) in row.iter().enumerate() {
            let v = f.parse::<f64>().map_err(|_| {
                let name = names.as_ref().map_or_else(
                    || format!("column {}", i + 1),
                    |n| format!("column {}", n[i]),
                );
                format!("line {no}, {name}: `{f}` is not a number")
            })?;
            columns[i].push(v);
        }
        rows += 1;
    }
    if rows == 0 {
        return Err("the file holds a header but no samples".into());
    }
    match order {
        None => Ok(Loaded::Signal {
            name: names
                .and_then(|n| n.into_iter().next())
                .unwrap_or_else(|| "value".into()),
            values: columns.pop().expect("one column"),
        }),
        Some(order) => {
            let mut taken: Vec<Option<Vec<f64>>> = columns.into_iter().map(Some).collect();
            let columns: [Vec<f64>; 7] =
                std::array::from_fn(|c| taken[order[c]].take().expect("distinct columns"));
            Ok(Loaded::Recording(Recording { columns }))
        }
    }
}

// ---------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------

/// How often `analyzer record` flushes its file (and the NPY header's row
/// count): what a SIGKILL can lose at most.
pub const FLUSH_EVERY: std::time::Duration = std::time::Duration::from_millis(250);

fn npy_header(shape: &str) -> Vec<u8> {
    let dict = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': {shape}, }}");
    let mut header = Vec::with_capacity(NPY_HEADER_LEN);
    header.extend_from_slice(b"\x93NUMPY\x01\x00");
    let len = NPY_HEADER_LEN.max((10 + dict.len() + 1).div_ceil(64) * 64);
    header.extend_from_slice(&u16::try_from(len - 10).expect("short header").to_le_bytes());
    header.extend_from_slice(dict.as_bytes());
    header.resize(len - 1, b' ');
    header.push(b'\n');
    header
}

/// A streaming writer of a recording (`.npy` or `.csv` by extension),
/// written as `.NAME.partial` (`realtime::files::PartialFile`) and renamed to
/// its own name by [`finish`](Self::finish): a file under that name is a
/// finished recording. Rows go through a buffer; [`flush`](Self::flush)
/// (called by `analyzer record` every [`FLUSH_EVERY`]) writes them out and,
/// for NPY, rewrites the row count in the header, so that the partial file
/// is a readable recording of the rows flushed whenever the process dies.
/// Dropping an unfinished writer finishes it as well as it can.
#[derive(Debug)]
pub struct RecordingWriter {
    path: PathBuf,
    format: Format,
    out: Option<PartialFile>,
    rows: u64,
}

impl RecordingWriter {
    /// Creates the temporary file (`path` itself is replaced only by the
    /// finish) and writes the header.
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let format = Format::from_path(path)?;
        let mut out = PartialFile::with_capacity(1 << 16, path)
            .map_err(|e| error(path, format!("cannot create: {e}")))?;
        let header = match format {
            Format::Npy => npy_header(&format!("(0, {})", COLUMNS.len())),
            Format::Csv => format!("{}\n", COLUMNS.join(",")).into_bytes(),
        };
        out.write_all(&header)
            .map_err(|e| error(path, format!("cannot write: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            format,
            out: Some(out),
            rows: 0,
        })
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Appends one row.
    pub fn write(&mut self, sample: &Sample) -> Result<(), RecordingError> {
        let out = self
            .out
            .as_mut()
            .ok_or_else(|| error(&self.path, "the writer is finished"))?;
        let row = sample.row();
        let result = match self.format {
            Format::Npy => row.iter().try_for_each(|v| out.write_all(&v.to_le_bytes())),
            Format::Csv => {
                let s = sample;
                writeln!(
                    out,
                    "{},{},{},{},{},{},{}",
                    s.seq,
                    s.time_s,
                    s.measurement_um,
                    s.command_a,
                    s.excitation_um,
                    s.mode,
                    s.flags
                )
            }
        };
        result.map_err(|e| error(&self.path, format!("cannot write: {e}")))?;
        self.rows += 1;
        Ok(())
    }

    /// Writes the buffered rows out and, for NPY, rewrites the header's
    /// shape to the rows written so far: the file on disk is a complete
    /// recording of them whenever the process stops (even by SIGKILL) after
    /// a flush. No-op once finished.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let Some(out) = self.out.as_mut() else {
            return Ok(());
        };
        let io = |e: std::io::Error| error(&self.path, format!("cannot write: {e}"));
        out.flush().map_err(io)?;
        if self.format == Format::Npy {
            let header = npy_header(&format!("({}, {})", self.rows, COLUMNS.len()));
            out.overwrite_at(0, &header).map_err(io)?;
        }
        Ok(())
    }

    /// Flushes, fixes the NPY row count; returns the rows written.
    pub fn finish(mut self) -> Result<u64, RecordingError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<u64, RecordingError> {
        let Some(out) = self.out.take() else {
            return Ok(self.rows);
        };
        let io = |e: std::io::Error| error(&self.path, format!("cannot write: {e}"));
        let mut out = out;
        if self.format == Format::Npy {
            let header = npy_header(&format!("({}, {})", self.rows, COLUMNS.len()));
            debug_assert_eq!(header.len(), NPY_HEADER_LEN);
            out.overwrite_at(0, &header).map_err(io)?;
        }
        out.commit().map_err(io)?;
        Ok(self.rows)
    }
}

impl Drop for RecordingWriter {
    fn drop(&mut self) {
        let _ = self.finish_inner();
    }
}

/// Writes a whole recording (`.npy` or `.csv` by extension).
pub fn write_recording(path: &Path, recording: &Recording) -> Result<(), RecordingError> {
    let mut w = RecordingWriter::create(path)?;
    for i in 0..recording.len() {
        w.write(&recording.sample(i))?;
    }
    w.finish().map(|_| ())
}

/// Writes a 1-D float64 `.npy` (shape `(N,)`).
pub fn write_signal_npy(path: &Path, values: &[f64]) -> Result<(), RecordingError> {
    let mut bytes = npy_header(&format!("({},)", values.len()));
    bytes.reserve(values.len() * 8);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    realtime::files::write_atomically(path, bytes)
        .map_err(|e| error(path, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("nanotrack-recording-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    fn sample(i: u64) -> Sample {
        Sample {
            seq: i + 1,
            time_s: i as f64 / 20_000.0,
            measurement_um: 0.1 * (i as f64 * 0.37).sin() + 1e-17,
            command_a: -0.3 * i as f64 / 7.0,
            excitation_um: if i.is_multiple_of(3) { 0.0 } else { 1.0 / 3.0 },
            mode: (i % 5) as u32,
            flags: (i % 16) as u32,
        }
    }

    fn recording(n: u64) -> Recording {
        let mut r = Recording::new();
        for i in 0..n {
            r.push(&sample(i));
        }
        r
    }

    #[test]
    fn npy_and_csv_round_trip_bit_for_bit() {
        let r = recording(1000);
        for name in ["rec.npy", "rec.csv"] {
            let path = temp(name);
            write_recording(&path, &r).unwrap();
            let Loaded::Recording(back) = read(&path).unwrap() else {
                panic!("{name}: not a recording");
            };
            assert_eq!(back, r, "{name}");
            assert_eq!(back.sample(7), sample(7));
        }
        let bytes = std::fs::read(temp("rec.npy")).unwrap();
        assert_eq!(bytes.len(), NPY_HEADER_LEN + 1000 * 7 * 8);
        let header = std::str::from_utf8(&bytes[10..NPY_HEADER_LEN]).unwrap();
        assert!(header.contains("'shape': (1000, 7)"), "{header}");
        assert!(header.ends_with('\n'));
        let csv = std::fs::read_to_string(temp("rec.csv")).unwrap();
        assert!(csv.starts_with("seq,time_s,measurement_um,command_a,excitation_um,mode,flags\n"));
    }

    #[test]
    fn a_dropped_writer_leaves_a_readable_file() {
        let path = temp("dropped.npy");
        {
            let mut w = RecordingWriter::create(&path).unwrap();
            for i in 0..10 {
                w.write(&sample(i)).unwrap();
            }
        }
        assert_eq!(read_recording(&path).unwrap().len(), 10);
    }

    #[test]
    fn one_column_files() {
        let path = temp("one.npy");
        write_signal_npy(&path, &[1.0, 2.5, -3.0]).unwrap();
        assert_eq!(
            read(&path).unwrap(),
            Loaded::Signal {
                name: "value".into(),
                values: vec![1.0, 2.5, -3.0]
            }
        );
        // (N, 1), big-endian, Fortran order, version 2.
        let dict = "{'descr': '>f8', 'fortran_order': True, 'shape': (2, 1), }";
        let mut bytes = b"\x93NUMPY\x02\x00".to_vec();
        bytes.extend_from_slice(&(dict.len() as u32 + 1).to_le_bytes());
        bytes.extend_from_slice(dict.as_bytes());
        bytes.push(b'\n');
        bytes.extend_from_slice(&4.0f64.to_be_bytes());
        bytes.extend_from_slice(&(-0.5f64).to_be_bytes());
        std::fs::write(&path, bytes).unwrap();
        assert_eq!(
            read(&path).unwrap().column("value").unwrap(),
            vec![4.0, -0.5]
        );

        let path = temp("one.csv");
        std::fs::write(&path, "y_um\n1.5\n\n-2e-3\n").unwrap();
        let loaded = read(&path).unwrap();
        assert_eq!(loaded.default_column(), "y_um");
        assert_eq!(loaded.column("y_um").unwrap(), vec![1.5, -0.002]);
        assert!(loaded.column("x").unwrap_err().contains("y_um"));
        std::fs::write(&path, "# comment\n1\n2\n3\n").unwrap();
        assert_eq!(
            read(&path).unwrap().column("value").unwrap(),
            vec![1.0, 2.0, 3.0]
        );
    }

    #[test]
    fn errors_name_the_file_and_the_problem() {
        let check = |name: &str, content: &[u8], needle: &str| {
            let path = temp(name);
            std::fs::write(&path, content).unwrap();
            let e = read(&path).unwrap_err().to_string();
            assert!(e.contains(name), "{e}");
            assert!(e.contains(needle), "{name}: {e}");
        };
        check("bad.npy", b"hello", "not an NPY file");
        check("empty.csv", b"", "no samples");
        check("header-only.csv", b"x\n", "no samples");
        check("text.csv", b"1\n2\nabc\n", "line 3");
        check("wide.csv", b"1,2\n3,4\n", "no header");
        check("ragged.csv", b"a\n1\n2,3\n", "line 3 has 2 fields");
        check(
            "names.csv",
            b"a,b,c,d,e,f,g\n1,2,3,4,5,6,7\n",
            "expected the recording",
        );
        check("ext.txt", b"1\n", "extension");
        let mut npy = npy_header("(4,)");
        npy.extend_from_slice(&[0u8; 16]);
        check("short.npy", &npy, "truncated");
        let mut npy = npy_header("(2, 3)");
        npy.extend_from_slice(&[0u8; 48]);
        check("shape.npy", &npy, "shape (2, 3)");
        let mut npy = npy_header("(2,)");
        let at = npy.windows(3).position(|w| w == b"<f8").unwrap();
        npy[at + 2] = b'4';
        npy.extend_from_slice(&[0u8; 8]);
        check("f4.npy", &npy, "not float64");
        let missing = temp("missing.npy");
        let _ = std::fs::remove_file(&missing);
        assert!(
            read(&missing)
                .unwrap_err()
                .to_string()
                .contains("cannot read")
        );
        let path = temp("one-col.npy");
        write_signal_npy(&path, &[1.0]).unwrap();
        assert!(
            read_recording(&path)
                .unwrap_err()
                .to_string()
                .contains("not a recording")
        );
    }

    #[test]
    fn csv_recording_columns_may_come_in_any_order() {
        let path = temp("shuffled.csv");
        std::fs::write(
            &path,
            "flags,mode,excitation_um,command_a,measurement_um,time_s,seq\n0,1,0.5,0.25,0.125,0.001,7\n",
        )
        .unwrap();
        let r = read_recording(&path).unwrap();
        assert_eq!(
            r.sample(0),
            Sample {
                seq: 7,
                time_s: 0.001,
                measurement_um: 0.125,
                command_a: 0.25,
                excitation_um: 0.5,
                mode: 1,
                flags: 0
            }
        );
        assert_eq!(r.error_um(), vec![0.375]);
    }
}
