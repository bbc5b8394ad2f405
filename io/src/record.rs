//! `--record FILE.npy`: per-sample values in a buffer preallocated at start-up
//! (the I/O loop pushes a row per sample, so it must not allocate), written
//! by `recfile` at exit, off the loop.

/// One recorded row, [`recfile::IO_RECORD`]'s columns: `seq, measured_um,
/// applied_current_a, z_um, flags, disturbance_um` (all f64;
/// `disturbance_um` is [`crate::ModelTruth::disturbance_um`]).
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

    /// Writes the rows to `path` (`.npy` or `.csv`, [`recfile::IO_RECORD`])
    /// under a temporary name and renames it: a reader finds the whole file
    /// or none. Off the loop, at exit.
    pub fn write(&self, path: &std::path::Path) -> Result<u64, recfile::RecfileError> {
        recfile::write_rows(path, &recfile::IO_RECORD, &self.rows)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
