//! The one reader: any recording file into a [`Table`] of named columns.
//!
//! # The rules
//!
//! * The format is the extension: `.npy` or `.csv`, case-insensitive; a
//!   writer's temporary `.NAME.npy.partial` is read as the NPY it is becoming
//!   (so that a file can be looked at mid-run, or after a kill).
//! * NPY (read by `npyz`): any version, float64 of either byte order, C or
//!   Fortran order. The shape says the schema: `(N,)` or `(N, 1)` a signal
//!   (column `value`), `(N, 6)` the I/O record, `(N, 7)` a recording
//!   ([`Schema::of_width`]); `(N, 5)`, the I/O record of before
//!   `disturbance_um`, is refused saying so; anything else is refused naming
//!   the shape. The header is the truth about the rows: fewer data bytes than
//!   it announces is an error ([`ErrorKind::Truncated`]); bytes after them are
//!   not read, as numpy does not read them: they are what a writer killed
//!   between its data and its header rewrite left ([`crate::StreamWriter`]).
//! * CSV (read by `csv`): comma separated, fields trimmed, quotes allowed,
//!   blank lines and lines starting with `#` skipped. The first line is a
//!   header if any of its fields is not a number; without a header only one
//!   column is allowed (`value`). Every line has the first line's number of
//!   fields; every field is a number (Rust's `f64` syntax: `NaN` and `inf`
//!   are numbers; whether they are acceptable is the caller's to say).
//! * A file with no rows is an error ([`ErrorKind::NoSamples`]).

use std::borrow::Cow;
use std::fs::File;
use std::io::{BufReader, Seek};
use std::path::{Path, PathBuf};

use crate::recording::error_um;
use crate::{ERROR_COLUMN, ErrorKind, OLD_IO_RECORD_WIDTH, RecfileError, SIGNAL, Schema};

/// File encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// NPY v1.0, `<f8`, C order (as written; read more widely).
    Npy,
    /// CSV with a header line.
    Csv,
    /// An MCAP recording ([`crate::mcap`]): its telemetry as [`crate::RECORDING`]'s columns.
    Mcap,
}

impl Format {
    /// From the file extension (`.npy` or `.csv`, case-insensitive); the
    /// temporary name of a file being written, `.NAME.partial`, has NAME's.
    pub fn from_path(path: &Path) -> Result<Self, RecfileError> {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let name = name
            .strip_suffix(".partial")
            .and_then(|n| n.strip_prefix('.'))
            .unwrap_or(name);
        match Path::new(name)
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("npy") => Ok(Self::Npy),
            Some("csv") => Ok(Self::Csv),
            Some("mcap") => Ok(Self::Mcap),
            _ => Err(RecfileError::new(path, ErrorKind::UnknownExtension)),
        }
    }
}

/// A file's columns, by name, as read.
#[derive(Clone, Debug, PartialEq)]
pub struct Table {
    path: PathBuf,
    kind: &'static str,
    schema: Option<&'static Schema>,
    names: Vec<String>,
    /// One per name; `None` for a column [`read_only`] left out.
    columns: Vec<Option<Vec<f64>>>,
    rows: usize,
}

impl Table {
    /// A table of `schema`'s columns (`None`: not kept), `rows` long.
    pub(crate) fn from_parts(
        path: &Path,
        kind: &'static str,
        schema: &'static Schema,
        columns: Vec<Option<Vec<f64>>>,
        rows: usize,
    ) -> Self {
        Self {
            path: path.to_path_buf(),
            kind,
            schema: Some(schema),
            names: schema.columns.iter().map(|c| (*c).to_owned()).collect(),
            columns,
            rows,
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What kind of file it is, for messages: the schema's name for an NPY
    /// file (`plant-sim --record`, `one-column NPY`), `CSV` for a CSV file.
    pub fn kind(&self) -> &'static str {
        self.kind
    }

    /// The schema the columns are, if they are one (an NPY file always is;
    /// a CSV file if its header names exactly a schema's columns, in any
    /// order, or it has one column).
    pub fn schema(&self) -> Option<&'static Schema> {
        self.schema
    }

    /// The column names, in file order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The column `name`, if the file has it and it was read.
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        let i = self.names.iter().position(|n| n == name)?;
        self.columns[i].as_deref()
    }

    /// The column `name`, or an error naming the columns there are.
    pub fn require(&self, name: &str) -> Result<&[f64], RecfileError> {
        self.column(name).ok_or_else(|| self.no_column(name))
    }

    /// Takes the column `name` out of the table.
    pub fn take(&mut self, name: &str) -> Option<Vec<f64>> {
        let i = self.names.iter().position(|n| n == name)?;
        self.columns[i].take()
    }

    /// The column to analyse or replay when none is named
    /// ([`default_column`]).
    pub fn default_column(&self) -> Option<&str> {
        default_column(&self.names)
    }

    /// The names [`values`](Self::values) takes: the columns, and
    /// [`ERROR_COLUMN`] where it can be derived.
    pub fn value_names(&self) -> Vec<String> {
        let mut names = self.names.clone();
        if self.derives_error() {
            names.push(ERROR_COLUMN.to_owned());
        }
        names
    }

    /// A column by name, or the derived [`ERROR_COLUMN`] (`excitation_um −
    /// measurement_um`) of a file that has both.
    pub fn values(&self, name: &str) -> Result<Cow<'_, [f64]>, RecfileError> {
        if let Some(c) = self.column(name) {
            return Ok(Cow::Borrowed(c));
        }
        if name == ERROR_COLUMN
            && let (Some(r), Some(y)) =
                (self.column("excitation_um"), self.column("measurement_um"))
        {
            return Ok(Cow::Owned(error_um(r, y)));
        }
        Err(self.no_column(name))
    }

    fn derives_error(&self) -> bool {
        !self.names.iter().any(|n| n == ERROR_COLUMN)
            && ["excitation_um", "measurement_um"]
                .iter()
                .all(|c| self.names.iter().any(|n| n == c))
    }

    fn no_column(&self, name: &str) -> RecfileError {
        RecfileError::new(
            &self.path,
            ErrorKind::NoColumn {
                name: name.to_owned(),
                have: self.value_names(),
            },
        )
    }
}

/// The column to analyse or replay when none is named, of a file with the
/// columns `names`: the disturbance of an I/O record, else the measurement
/// of a recording, else the only column.
pub fn default_column(names: &[String]) -> Option<&str> {
    ["disturbance_um", "measurement_um"]
        .into_iter()
        .find(|n| names.iter().any(|m| m == n))
        .or(match names {
            [only] => Some(only.as_str()),
            _ => None,
        })
}

/// Reads every column of `path` (the module doc's rules).
pub fn read(path: &Path) -> Result<Table, RecfileError> {
    read_only(path, |_, _| true)
}

/// Reads `path` keeping only the columns `wanted(names, name)` says yes to
/// (given every column's name): a 2.2 M-row recording is 100 MB, a replay
/// needs one column of it. The others are still checked (a CSV's numbers)
/// and named, but not kept ([`Table::column`] gives `None`).
pub fn read_only(
    path: &Path,
    wanted: impl Fn(&[String], &str) -> bool,
) -> Result<Table, RecfileError> {
    let table = match Format::from_path(path)? {
        Format::Npy => read_npy(path, &wanted)?,
        Format::Csv => read_csv(path, &wanted)?,
        Format::Mcap => {
            let mut table = crate::mcap::read_mcap(path)?.to_table(path);
            for (name, column) in table.names.iter().zip(table.columns.iter_mut()) {
                if !wanted(&table.names, name) {
                    *column = None;
                }
            }
            table
        }
    };
    if table.rows == 0 {
        return Err(RecfileError::new(path, ErrorKind::NoSamples));
    }
    Ok(table)
}

fn read_npy(path: &Path, wanted: &dyn Fn(&[String], &str) -> bool) -> Result<Table, RecfileError> {
    let err = |kind| RecfileError::new(path, kind);
    let file = File::open(path).map_err(|e| err(ErrorKind::Read(e)))?;
    let file_len = file.metadata().map_err(|e| err(ErrorKind::Read(e)))?.len();
    let mut input = BufReader::with_capacity(1 << 16, file);
    let header = npyz::NpyHeader::from_reader(&mut input)
        .map_err(|e| err(ErrorKind::NotNpy(e.to_string())))?;
    let data_start = input
        .stream_position()
        .map_err(|e| err(ErrorKind::Read(e)))?;
    let descr = header.dtype().descr();
    if !matches!(descr.as_str(), "'<f8'" | "'>f8'") {
        return Err(err(ErrorKind::DType(descr)));
    }
    let shape = header.shape().to_vec();
    let shape_text = match shape.as_slice() {
        [n] => format!("({n},)"),
        dims => format!(
            "({})",
            dims.iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let (rows, cols) = match shape.as_slice() {
        [n] => (*n, 1),
        [n, c] => (*n, *c),
        _ => {
            return Err(err(ErrorKind::Shape {
                shape: shape_text,
                expected: "a 1-D signal or a 2-D recording".into(),
            }));
        }
    };
    let schema = match usize::try_from(cols).ok().and_then(Schema::of_width) {
        Some(s) => s,
        None if cols == OLD_IO_RECORD_WIDTH as u64 => {
            return Err(err(ErrorKind::OldIoRecord { rows }));
        }
        None => {
            return Err(err(ErrorKind::Shape {
                shape: shape_text,
                expected: Schema::ALL
                    .iter()
                    .map(|s| match s.width() {
                        1 => "(N,) or (N, 1) for a signal".to_owned(),
                        w => format!("(N, {w}) for {} ({})", s.name, s.columns.join(", ")),
                    })
                    .collect::<Vec<_>>()
                    .join(", "),
            }));
        }
    };
    let needed = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(8))
        .ok_or_else(|| {
            err(ErrorKind::Shape {
                shape: shape_text.clone(),
                expected: "a shape that fits in memory".into(),
            })
        })?;
    let have = file_len.saturating_sub(data_start);
    if have < needed {
        return Err(err(ErrorKind::Truncated {
            rows,
            cols,
            needed,
            have,
        }));
    }
    let names: Vec<String> = schema.columns.iter().map(|c| (*c).to_owned()).collect();
    let keep: Vec<bool> = names.iter().map(|n| wanted(&names, n)).collect();
    let rows_usize = usize::try_from(rows).expect("checked against the file's length");
    let cols_usize = schema.width();
    let mut columns: Vec<Option<Vec<f64>>> = keep
        .iter()
        .map(|k| k.then(|| Vec::with_capacity(rows_usize)))
        .collect();
    let order = header.order();
    let data = npyz::NpyFile::with_header(header, input)
        .data::<f64>()
        .map_err(|e| err(ErrorKind::DType(format!("{descr} ({e})"))))?;
    for (i, v) in data.enumerate() {
        let v = v.map_err(|e| err(ErrorKind::Read(e)))?;
        let c = match order {
            npyz::Order::C => i % cols_usize,
            npyz::Order::Fortran => i / rows_usize.max(1),
        };
        if let Some(column) = &mut columns[c] {
            column.push(v);
        }
    }
    Ok(Table {
        path: path.to_path_buf(),
        kind: if schema.width() == 1 {
            "one-column NPY"
        } else {
            schema.name
        },
        schema: Some(schema),
        names,
        columns,
        rows: rows_usize,
    })
}

fn read_csv(path: &Path, wanted: &dyn Fn(&[String], &str) -> bool) -> Result<Table, RecfileError> {
    let err = |kind| RecfileError::new(path, kind);
    let file = File::open(path).map_err(|e| err(ErrorKind::Read(e)))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .comment(Some(b'#'))
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(BufReader::new(file));
    let mut record = csv::StringRecord::new();
    let mut names: Option<Vec<String>> = None;
    let mut width: Option<usize> = None;
    let mut columns: Vec<Option<Vec<f64>>> = Vec::new();
    let mut rows = 0usize;
    loop {
        match reader.read_record(&mut record) {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => {
                let line = e.position().map_or(0, csv::Position::line);
                let reason = e.to_string();
                return Err(err(match e.into_kind() {
                    csv::ErrorKind::Io(e) => ErrorKind::Read(e),
                    _ => ErrorKind::Csv { line, reason },
                }));
            }
        }
        let line = record.position().map_or(0, csv::Position::line);
        if width.is_none() {
            width = Some(record.len());
            let header = record.iter().any(|f| f.parse::<f64>().is_err());
            let these: Vec<String> = if header {
                record.iter().map(str::to_owned).collect()
            } else if record.len() == 1 {
                vec![SIGNAL.columns[0].to_owned()]
            } else {
                return Err(err(ErrorKind::NoHeader {
                    line,
                    columns: record.len(),
                }));
            };
            if let Some(twice) = these
                .iter()
                .enumerate()
                .find(|(i, n)| these[..*i].contains(n))
            {
                return Err(err(ErrorKind::DuplicateColumn(twice.1.clone())));
            }
            columns = these
                .iter()
                .map(|n| wanted(&these, n).then(Vec::new))
                .collect();
            let named = header.then_some(these.clone());
            names = Some(these);
            if named.is_some() {
                continue;
            }
        }
        let expected = width.expect("set by the first line");
        if record.len() != expected {
            return Err(err(ErrorKind::Ragged {
                line,
                fields: record.len(),
                expected,
            }));
        }
        for (i, field) in record.iter().enumerate() {
            let v = field.parse::<f64>().map_err(|_| {
                err(ErrorKind::NotANumber {
                    line,
                    column: names.as_ref().expect("named")[i].clone(),
                    field: field.to_owned(),
                })
            })?;
            if let Some(column) = &mut columns[i] {
                column.push(v);
            }
        }
        rows += 1;
    }
    let names = names.unwrap_or_default();
    Ok(Table {
        path: path.to_path_buf(),
        kind: "CSV",
        schema: Schema::of_names(&names),
        names,
        columns,
        rows,
    })
}
