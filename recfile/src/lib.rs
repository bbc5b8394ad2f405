//! # nanotrack `recfile`: every recording file nanotrack writes or reads, in one place
//!
//! Three kinds of file carry samples out of the loop: `analyzer record`'s
//! recording of the telemetry ([`RECORDING`], rows of [`Sample`]), the I/O
//! process's `--record` ([`IO_RECORD`]) and a one-column signal
//! ([`SIGNAL`]: a test input, a trace). Each is NPY or CSV, chosen by the
//! file's extension ([`Format`]). They used to be written in four places
//! and read in five, with different rules for the same file; here each
//! layout is named once ([`Schema`]), NPY goes through `npyz` and CSV
//! through `csv`, and there is one writer and one reader:
//!
//! * [`StreamWriter`] writes rows as they come. The file is
//!   `.NAME.partial` until [`StreamWriter::finish`] renames it (a file
//!   under its own name is always a whole one, [`files`]), and after every
//!   [`StreamWriter::flush`] it is a well-formed file of the rows flushed so
//!   far: a reader opening it mid-run or after a SIGKILL reads them.
//!   [`write_rows`] writes a whole table through it.
//! * [`read`] (and [`read_only`], which keeps only the columns asked for)
//!   reads any of the three into a [`Table`] of named columns, or says
//!   exactly what is wrong in a [`RecfileError`] that names the file.
//!
//! ```
//! use recfile::{IO_RECORD, StreamWriter, read};
//! let dir = std::env::temp_dir().join(format!("recfile-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("record.npy");
//! let mut w = StreamWriter::create(&path, &IO_RECORD).unwrap();
//! w.write_row(&[1.0, 0.25, 0.0, 0.25, 0.0, 0.25]).unwrap();
//! w.flush().unwrap();
//! // Mid-run: the partial file already reads as a record of the flushed row.
//! let partial = read(&recfile::files::partial_path(&path)).unwrap();
//! assert_eq!(partial.column("measured_um"), Some(&[0.25][..]));
//! w.write_row(&[2.0, 0.5, 0.0, 0.5, 0.0, 0.5]).unwrap();
//! assert_eq!(w.finish().unwrap(), 2);
//! let table = read(&path).unwrap();
//! assert_eq!(table.schema(), Some(&IO_RECORD));
//! assert_eq!(table.require("seq").unwrap(), &[1.0, 2.0]);
//! # std::fs::remove_dir_all(&dir).unwrap();
//! ```

#![forbid(unsafe_code)]

#[cfg(feature = "bus")]
pub mod bus_records;
mod error;
pub mod files;
pub mod mcap;
mod read;
pub mod recording;
mod schema;
mod write;

pub use error::{ErrorKind, RecfileError};
pub use read::{Format, Table, default_column, read, read_only};
pub use recording::{Column, Recording, Sample};
pub use schema::{ERROR_COLUMN, IO_RECORD, OLD_IO_RECORD_WIDTH, RECORDING, SIGNAL, Schema};
pub use write::{CHUNK_ROWS, NPY_HEADER_LEN, StreamWriter, write_rows};
