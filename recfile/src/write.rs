//! The one writer: rows to an NPY or CSV file that is readable after every
//! flush.
//!
//! # Why the header is rewritten, and in which order
//!
//! An NPY header states the array's shape, so a file written row by row
//! has a header that is wrong until the row count is put in. The writer
//! keeps the rows it has not written yet in memory and, whenever it writes
//! them out (at [`StreamWriter::flush`], when [`CHUNK_ROWS`] have
//! gathered, at the finish), writes the data first and rewrites the header
//! with the new count after it. So the header never counts a row that is
//! not on disk, and after a flush it counts every row written: a reader
//! that opens the file then, or after a SIGKILL, finds a well-formed file
//! of the rows flushed (a kill between the two writes leaves whole rows
//! after the counted ones, which readers, numpy's and [`crate::read`], do
//! not read). The header is the same length for every row count (npyz pads
//! it to 64 bytes; [`NPY_HEADER_LEN`]), so it is rewritten in place.
//!
//! A CSV file has no count; the writer writes whole lines only, so a file
//! cut by a kill ends at a line.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use npyz::{Serialize, TypeWrite, WriterBuilder};

use crate::files::PartialFile;
use crate::{ErrorKind, Format, RecfileError, Schema};

/// The length of the NPY header the writer produces (magic to newline) for
/// every schema and every row count.
pub const NPY_HEADER_LEN: usize = 128;

/// Rows gathered in memory before the writer writes them out by itself
/// (and, for NPY, rewrites the header): 448 KiB of a recording.
pub const CHUNK_ROWS: usize = 8192;

/// A streaming writer of rows of one [`Schema`] (`.npy` or `.csv` by the
/// path's extension), written as `.NAME.partial`
/// ([`crate::files::PartialFile`]) and renamed to its own name by
/// [`finish`](Self::finish): a file under that name is a finished one.
/// Dropping an unfinished writer finishes it as well as it can (what was
/// recorded is kept under the file's name); [`discard`](Self::discard)
/// removes it instead.
#[derive(Debug)]
pub struct StreamWriter {
    path: PathBuf,
    schema: &'static Schema,
    out: Option<PartialFile>,
    encoder: Encoder,
    /// Rows written (gathered or on disk).
    rows: u64,
    /// Rows gathered in memory.
    pending_rows: usize,
}

enum Encoder {
    Npy {
        pending: Vec<u8>,
        value: <f64 as Serialize>::TypeWriter,
    },
    Csv {
        csv: Box<csv::Writer<Vec<u8>>>,
        field: String,
    },
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Npy { .. } => "Npy",
            Self::Csv { .. } => "Csv",
        })
    }
}

fn f8() -> npyz::DType {
    npyz::DType::Plain("<f8".parse().expect("a valid type string"))
}

/// The NPY header (npyz's) for `rows` rows of `schema`: shape `(rows,)` for
/// a signal ([`crate::SIGNAL`]), `(rows, width)` else.
fn npy_header(schema: &Schema, rows: u64) -> Vec<u8> {
    let shape: Vec<u64> = if schema.width() == 1 {
        vec![rows]
    } else {
        vec![rows, schema.width() as u64]
    };
    let mut header = Vec::with_capacity(NPY_HEADER_LEN);
    npyz::WriteOptions::new_header_only()
        .dtype(f8())
        .shape(&shape)
        .writer(&mut header)
        .write_header_only()
        .expect("writing to memory");
    debug_assert_eq!(header.len(), NPY_HEADER_LEN, "{schema:?}");
    header
}

fn csv_writer() -> Box<csv::Writer<Vec<u8>>> {
    Box::new(csv::WriterBuilder::new().from_writer(Vec::with_capacity(CHUNK_ROWS * 64)))
}

impl StreamWriter {
    /// Creates the temporary file (`path` itself is replaced only by the
    /// finish) and writes the header: an NPY of 0 rows, or the CSV header
    /// line of the schema's columns.
    pub fn create(path: &Path, schema: &'static Schema) -> Result<Self, RecfileError> {
        let format = Format::from_path(path)?;
        if format == Format::Mcap {
            return Err(RecfileError::new(
                path,
                ErrorKind::Mcap(
                    "a table writer writes .npy or .csv; an MCAP recording is written by \
                     recfile::mcap::McapWriter (analyzer record --out FILE.mcap)"
                        .into(),
                ),
            ));
        }
        let err = |e| RecfileError::new(path, ErrorKind::Write(e));
        let mut out = PartialFile::create(path).map_err(err)?;
        let encoder = match format {
            Format::Npy => {
                out.write_all(&npy_header(schema, 0)).map_err(err)?;
                Encoder::Npy {
                    pending: Vec::with_capacity(CHUNK_ROWS * schema.width() * 8),
                    value: f64::writer(&f8()).expect("f64 is <f8"),
                }
            }
            Format::Mcap => unreachable!("refused above"),
            Format::Csv => {
                let mut header = csv::Writer::from_writer(Vec::new());
                header
                    .write_record(schema.columns)
                    .map_err(|e| err(e.into()))?;
                let header = header.into_inner().map_err(|e| err(e.into_error()))?;
                out.write_all(&header).map_err(err)?;
                Encoder::Csv {
                    csv: csv_writer(),
                    field: String::with_capacity(32),
                }
            }
        };
        let mut w = Self {
            path: path.to_path_buf(),
            schema,
            out: Some(out),
            encoder,
            rows: 0,
            pending_rows: 0,
        };
        // On disk at once: a reader finds a well-formed (empty) file.
        w.write_out()?;
        Ok(w)
    }

    /// The schema of the rows.
    pub fn schema(&self) -> &'static Schema {
        self.schema
    }

    /// Rows written so far (flushed or not).
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Appends one row of the schema's width. NPY holds it as float64; CSV
    /// writes it in Rust's shortest round-trip form, so that it reads back
    /// bit for bit (and integers, `seq`, `mode`, `flags`, as integers).
    pub fn write_row(&mut self, row: &[f64]) -> Result<(), RecfileError> {
        if self.out.is_none() {
            return Err(RecfileError::new(&self.path, ErrorKind::Finished));
        }
        if row.len() != self.schema.width() {
            return Err(RecfileError::new(
                &self.path,
                ErrorKind::RowWidth {
                    schema: self.schema,
                    got: row.len(),
                },
            ));
        }
        let err = |e| RecfileError::new(&self.path, ErrorKind::Write(e));
        match &mut self.encoder {
            Encoder::Npy { pending, value } => {
                for v in row {
                    value.write_one(&mut *pending, v).map_err(err)?;
                }
            }
            Encoder::Csv { csv, field } => {
                for v in row {
                    field.clear();
                    write!(field, "{v}").expect("formatting to a String");
                    csv.write_field(&*field).map_err(|e| err(e.into()))?;
                }
                csv.write_record(None::<&[u8]>).map_err(|e| err(e.into()))?;
            }
        }
        self.rows += 1;
        self.pending_rows += 1;
        if self.pending_rows >= CHUNK_ROWS {
            self.write_out()?;
        }
        Ok(())
    }

    /// Writes the gathered rows out and, for NPY, then rewrites the header's
    /// shape to count them: from here on the file on disk is a complete
    /// file of every row written, whenever the process stops (even by
    /// SIGKILL). No-op once finished.
    pub fn flush(&mut self) -> Result<(), RecfileError> {
        self.write_out()
    }

    fn write_out(&mut self) -> Result<(), RecfileError> {
        let Some(out) = self.out.as_mut() else {
            return Ok(());
        };
        let err = |e| RecfileError::new(&self.path, ErrorKind::Write(e));
        match &mut self.encoder {
            Encoder::Npy { pending, .. } => {
                out.write_all(pending).map_err(err)?;
                pending.clear();
                out.overwrite_at(0, &npy_header(self.schema, self.rows))
                    .map_err(err)?;
            }
            Encoder::Csv { csv, .. } => {
                let lines = std::mem::replace(csv, csv_writer())
                    .into_inner()
                    .map_err(|e| err(e.into_error()))?;
                out.write_all(&lines).map_err(err)?;
                out.flush().map_err(err)?;
            }
        }
        self.pending_rows = 0;
        Ok(())
    }

    /// Writes the rest, fixes the NPY row count, syncs and gives the file
    /// its own name; returns the rows written.
    pub fn finish(mut self) -> Result<u64, RecfileError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<u64, RecfileError> {
        let written = self.write_out();
        let Some(out) = self.out.take() else {
            return Ok(self.rows);
        };
        // A file whose last rows could not be written keeps its temporary name.
        written?;
        out.commit()
            .map_err(|e| RecfileError::new(&self.path, ErrorKind::Write(e)))?;
        Ok(self.rows)
    }

    /// Removes the temporary file: nothing is left of the writing, and the
    /// file under its own name (an earlier run's) is as it was.
    pub fn discard(mut self) {
        if let Some(out) = self.out.take() {
            let partial = out.partial().to_path_buf();
            drop(out);
            let _ = std::fs::remove_file(partial);
        }
    }
}

impl Drop for StreamWriter {
    fn drop(&mut self) {
        let _ = self.finish_inner();
    }
}

/// Writes a whole table of `schema` rows (`.npy` or `.csv` by extension)
/// through a [`StreamWriter`]: the file appears under its name whole, or on
/// an error not at all (an earlier file of that name is left as it was).
/// Returns the rows written.
pub fn write_rows<R: AsRef<[f64]>>(
    path: &Path,
    schema: &'static Schema,
    rows: impl IntoIterator<Item = R>,
) -> Result<u64, RecfileError> {
    let mut w = StreamWriter::create(path, schema)?;
    match rows
        .into_iter()
        .try_for_each(|row| w.write_row(row.as_ref()))
    {
        Ok(()) => w.finish(),
        Err(e) => {
            w.discard();
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{IO_RECORD, RECORDING, SIGNAL};

    /// The header is rewritten in place, so its length must not depend on
    /// the row count: npyz pads it to 64 bytes, and every count of every
    /// schema fits in the same 128.
    #[test]
    fn the_header_is_the_same_length_for_every_row_count() {
        for schema in [&SIGNAL, &IO_RECORD, &RECORDING] {
            // (npyz multiplies the shape out: the largest count a file can hold)
            for rows in [0, 1, 40_000, u64::MAX / 64] {
                let h = npy_header(schema, rows);
                assert_eq!(h.len(), NPY_HEADER_LEN, "{} {rows}", schema.name);
                assert_eq!(&h[..8], b"\x93NUMPY\x01\x00");
                assert_eq!(*h.last().unwrap(), b'\n');
            }
        }
    }
}
