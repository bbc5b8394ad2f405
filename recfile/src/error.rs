//! What can be wrong with a recording file.

use std::path::{Path, PathBuf};

/// A reader or writer failure: the file and what is wrong with it. Its text
/// is `FILE: what`, so a command can print it as it is.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct RecfileError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong.
    pub kind: ErrorKind,
}

/// What is wrong with a file. Each names the part at fault (the line, the
/// column, the dtype, the shape) and, where it is not obvious, what would
/// be right.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The file cannot be opened or read.
    #[error("cannot read: {0}")]
    Read(#[source] std::io::Error),
    /// The file cannot be created or written.
    #[error("cannot write: {0}")]
    Write(#[source] std::io::Error),
    /// Neither `.npy`, `.csv` nor `.mcap` (nor `.NAME.npy.partial` / `.NAME.csv.partial`).
    #[error("unknown file type: expected a .npy, .csv or .mcap extension")]
    UnknownExtension,
    /// An MCAP file the `mcap` crate cannot read or write, or one whose nanotrack channels
    /// do not decode (the layout of docs/recording.md).
    #[error("MCAP: {0}")]
    Mcap(String),
    /// No NPY header could be read.
    #[error("not an NPY file ({0})")]
    NotNpy(String),
    /// An NPY array of another element type than float64.
    #[error("dtype {0} is not float64: save the array as float64 (numpy: a.astype(np.float64))")]
    DType(String),
    /// An NPY array of a shape no schema has.
    #[error("shape {shape}: expected {expected}")]
    Shape {
        /// The shape the header gives, as numpy prints it.
        shape: String,
        /// The shapes that would be read.
        expected: String,
    },
    /// The I/O record of a plant-sim older than the `disturbance_um` column.
    #[error(
        "{rows} × 5 columns is plant-sim's record without the disturbance_um column; record it \
         again with this plant-sim (columns {})",
        crate::IO_RECORD.columns.join(", ")
    )]
    OldIoRecord {
        /// Rows in the file.
        rows: u64,
    },
    /// Fewer data bytes than the NPY header announces.
    #[error(
        "truncated: the header announces {rows} rows × {cols} columns ({needed} bytes), the file \
         holds {have} bytes of data"
    )]
    Truncated {
        /// Rows announced.
        rows: u64,
        /// Columns announced.
        cols: u64,
        /// Data bytes they need.
        needed: u64,
        /// Data bytes there are.
        have: u64,
    },
    /// A CSV line the `csv` crate cannot read (bad UTF-8, a broken quote).
    #[error("line {line}: {reason}")]
    Csv {
        /// The line (1-based).
        line: u64,
        /// What the CSV reader says.
        reason: String,
    },
    /// A CSV line with another number of fields than the first.
    #[error("line {line} has {fields} fields, expected {expected}")]
    Ragged {
        /// The line (1-based).
        line: u64,
        /// Its fields.
        fields: usize,
        /// The fields of the header (or of the first line).
        expected: usize,
    },
    /// A CSV field that is not a number.
    #[error("line {line}, column {column}: `{field}` is not a number")]
    NotANumber {
        /// The line (1-based).
        line: u64,
        /// The column's name (or `column 3` without a header).
        column: String,
        /// The field as written.
        field: String,
    },
    /// A CSV of several columns with no header line to name them.
    #[error(
        "line {line} has {columns} columns but no header names them: a recording needs the \
         header line {}; a signal has one column",
        crate::RECORDING.columns.join(",")
    )]
    NoHeader {
        /// The first line.
        line: u64,
        /// Its fields.
        columns: usize,
    },
    /// A CSV header naming a column twice.
    #[error("the header names column `{0}` twice")]
    DuplicateColumn(String),
    /// A file with no rows.
    #[error("the file holds no samples")]
    NoSamples,
    /// A column asked for that the file does not have.
    #[error("no column `{name}` (the file has: {})", have.join(", "))]
    NoColumn {
        /// The column asked for.
        name: String,
        /// The columns there are.
        have: Vec<String>,
    },
    /// The file is not of the schema asked for.
    #[error("{}", not_schema(.schema, .have))]
    NotSchema {
        /// The schema asked for.
        schema: &'static crate::Schema,
        /// The columns the file has.
        have: Vec<String>,
    },
    /// A row of another width than the writer's schema.
    #[error("a row of {got} values, the {} has {} columns", schema.name, schema.width())]
    RowWidth {
        /// The writer's schema.
        schema: &'static crate::Schema,
        /// The row's values.
        got: usize,
    },
    /// A row written after the writer was finished.
    #[error("the writer is finished")]
    Finished,
}

fn not_schema(schema: &crate::Schema, have: &[String]) -> String {
    let want = schema.columns.join(", ");
    match have {
        [_] => format!(
            "a single column, not a recording: the {}'s columns are {want}",
            schema.name
        ),
        _ => format!(
            "the columns {}, not the {}'s {want}",
            have.join(", "),
            schema.name
        ),
    }
}

impl RecfileError {
    pub(crate) fn new(path: &Path, kind: ErrorKind) -> Self {
        Self {
            path: path.to_path_buf(),
            kind,
        }
    }
}
