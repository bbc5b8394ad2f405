//! `--record FILE.npy`: per-sample values in a buffer preallocated at start-up,
//! written as NPY v1.0 at exit.

use std::io::{self, Write};

/// Columns of a recorded row, in order. `disturbance_um` is the output
/// disturbance at the sensor ([`crate::ModelTruth::disturbance_um`]: what the
/// sensor reads at 0 A with the plant at rest, before range and quantisation);
/// it was added after the first five, which keep their positions.
pub const COLUMNS: [&str; 6] = [
    "seq",
    "measured_um",
    "applied_current_a",
    "z_um",
    "flags",
    "disturbance_um",
];

/// One recorded row: `seq, measured_um, applied_current_a, z_um, flags,
/// disturbance_um` (all f64).
pub type Row = [f64; 6];

/// Why the record buffer cannot be allocated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordAllocError {
    /// Rows asked for.
    pub rows: u64,
}

impl std::fmt::Display for RecordAllocError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "cannot allocate the --record buffer for {} samples ({:.1} MiB)",
            self.rows,
            self.rows as f64 * std::mem::size_of::<Row>() as f64 / (1024.0 * 1024.0)
        )
    }
}

impl std::error::Error for RecordAllocError {}

/// A fixed-capacity row buffer: `push` never reallocates.
#[derive(Debug)]
pub struct Recorder {
    rows: Vec<Row>,
    overflow: u64,
}

impl Recorder {
    /// Allocates room for `capacity` rows (start-up only).
    pub fn with_capacity(capacity: u64) -> Result<Self, RecordAllocError> {
        let err = RecordAllocError { rows: capacity };
        let n = usize::try_from(capacity).map_err(|_| err.clone())?;
        let mut rows = Vec::new();
        rows.try_reserve_exact(n).map_err(|_| err)?;
        Ok(Self { rows, overflow: 0 })
    }

    /// Touches every page of the spare capacity, so that the first pushes do not
    /// page-fault (needed only when `mlockall` was refused).
    pub fn prefault(&mut self) {
        let _ = realtime::setup::prefault_spare_capacity(&mut self.rows);
    }

    /// Appends a row if there is room, else counts it as lost. Never allocates.
    #[inline]
    pub fn push(&mut self, row: Row) {
        if self.rows.len() < self.rows.capacity() {
            self.rows.push(row);
        } else {
            self.overflow += 1;
        }
    }

    /// The rows recorded.
    pub fn rows(&self) -> &[Row] {
        &self.rows
    }

    /// Rows that did not fit.
    pub fn overflow(&self) -> u64 {
        self.overflow
    }

    /// Writes the rows as NPY.
    pub fn write_npy<W: Write>(&self, out: W) -> io::Result<()> {
        write_npy(out, &self.rows)
    }
}

/// The NPY v1.0 header for a C-ordered little-endian f64 array of shape
/// `(rows, N)`: magic, version, header length, the dict, padded with spaces
/// and a final `\n` so that the data starts at a multiple of 64 bytes.
pub fn npy_header(rows: usize, cols: usize) -> Vec<u8> {
    let dict = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // magic (6) + version (2) + header length (2) + dict + padding + '\n'
    let unpadded = 10 + dict.len() + 1;
    let total = unpadded.div_ceil(64) * 64;
    let header_len = total - 10;
    let mut h = Vec::with_capacity(total);
    h.extend_from_slice(b"\x93NUMPY");
    h.extend_from_slice(&[1, 0]);
    h.extend_from_slice(&(header_len as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.resize(total - 1, b' ');
    h.push(b'\n');
    h
}

/// Writes `rows` as an NPY v1.0 file of shape `(rows.len(), N)`, `<f8`, C order.
pub fn write_npy<W: Write, const N: usize>(mut out: W, rows: &[[f64; N]]) -> io::Result<()> {
    out.write_all(&npy_header(rows.len(), N))?;
    let mut buf = Vec::with_capacity(8 * N * 1024);
    for chunk in rows.chunks(1024) {
        buf.clear();
        for row in chunk {
            for v in row {
                buf.extend_from_slice(&v.to_le_bytes());
            }
        }
        out.write_all(&buf)?;
    }
    out.flush()
}

/// The layout of an NPY v1 file of little-endian f64 in C order (as
/// [`write_npy`] writes it; also `analyzer record`'s files): the shape (a
/// 1-d array as `(N, 1)`) and the byte offset of the data, checked against
/// the file's length. Value `(r, c)` is at `offset + 8 (r·cols + c)`.
pub fn npy_f64_layout(bytes: &[u8]) -> Result<((usize, usize), usize), String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" || bytes[6] != 1 {
        return Err("not an NPY v1 file".into());
    }
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let data_start = 10 + header_len;
    if !data_start.is_multiple_of(64) || bytes.len() < data_start {
        return Err("header is not padded to 64 bytes".into());
    }
    let header = std::str::from_utf8(&bytes[10..data_start]).map_err(|e| e.to_string())?;
    if !header.contains("'descr': '<f8'") || !header.contains("'fortran_order': False") {
        return Err(format!("unsupported header {header:?}"));
    }
    let shape = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or("no shape")?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|e| e.to_string()))
        .collect::<Result<_, _>>()?;
    let (r, c) = match dims[..] {
        [r] => (r, 1),
        [r, c] => (r, c),
        _ => return Err(format!("shape {shape:?} is not 1-d or 2-d")),
    };
    let data = bytes.len() - data_start;
    if Some(data) != r.checked_mul(c).and_then(|n| n.checked_mul(8)) {
        return Err(format!(
            "data is {data} bytes, shape ({r}, {c}) needs {}",
            r.saturating_mul(c).saturating_mul(8)
        ));
    }
    Ok(((r, c), data_start))
}

/// Reads an NPY file of the layout of [`npy_f64_layout`]: the shape and the
/// values in C order.
pub fn read_npy_f64(bytes: &[u8]) -> Result<((usize, usize), Vec<f64>), String> {
    let (shape, start) = npy_f64_layout(bytes)?;
    let values = bytes[start..]
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    Ok((shape, values))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_is_padded_and_parsable() {
        for rows in [0, 1, 5, 123_456_789] {
            let h = npy_header(rows, 5);
            assert_eq!(h.len() % 64, 0);
            assert_eq!(&h[..8], b"\x93NUMPY\x01\x00");
            assert_eq!(u16::from_le_bytes([h[8], h[9]]) as usize, h.len() - 10);
            assert_eq!(*h.last().unwrap(), b'\n');
            let text = std::str::from_utf8(&h[10..]).unwrap();
            assert!(text.starts_with(&format!(
                "{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, 5), }}"
            )));
        }
    }

    #[test]
    fn round_trip() {
        let rows = vec![
            [1.0, -2.5, 3.0, f64::NAN, 17.0],
            [2.0, 0.1, -0.0, 1e-300, 0.0],
        ];
        let mut out = Vec::new();
        write_npy(&mut out, &rows).unwrap();
        let ((r, c), v) = read_npy_f64(&out).unwrap();
        assert_eq!((r, c), (2, 5));
        for (a, b) in rows.iter().flatten().zip(&v) {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }

    #[test]
    fn recorder_never_grows() {
        let mut rec = Recorder::with_capacity(3).unwrap();
        let cap = rec.rows.capacity();
        for i in 0..(cap + 2) {
            rec.push([i as f64; 6]);
        }
        assert_eq!(rec.rows().len(), cap);
        assert_eq!(rec.overflow(), 2);
        assert_eq!(rec.rows.capacity(), cap);
        assert!(Recorder::with_capacity(u64::MAX).is_err());
    }
}
