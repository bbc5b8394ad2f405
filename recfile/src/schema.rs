//! The layouts of the recordings: which columns, in which order.

/// A recording's layout: its columns in file order. An NPY file carries no
/// column names, so its schema is told by its width ([`Schema::of_width`]);
/// a CSV file names its columns in its header line.
#[derive(Debug, PartialEq, Eq)]
pub struct Schema {
    /// What writes it, for messages (`analyzer record`).
    pub name: &'static str,
    /// The column names, in file order.
    pub columns: &'static [&'static str],
}

/// `analyzer record`: one row per loop sample as the telemetry carries it
/// ([`crate::Sample`], [`crate::Column`]). Every value is float64; `seq`,
/// `mode` and `flags` are integers, exact in float64.
pub const RECORDING: Schema = Schema {
    name: "analyzer record",
    columns: &crate::recording::COLUMNS,
};

/// The I/O process's `--record` (plant-sim, io-replay, a driver): one row
/// per sample as the I/O side saw it: `seq`, the reading `measured_um`, the
/// `applied_current_a`, the true position `z_um`, the sensor `flags` and
/// `disturbance_um` (the output disturbance at the sensor: what it reads at
/// 0 A with the plant at rest, before range and quantisation). The last was
/// added after the first five, which keep their positions.
pub const IO_RECORD: Schema = Schema {
    name: "plant-sim --record",
    columns: &[
        "seq",
        "measured_um",
        "applied_current_a",
        "z_um",
        "flags",
        "disturbance_um",
    ],
};

/// A one-column signal (an NPY of shape `(N,)` or `(N, 1)`, a CSV of one
/// column). Its column is `value` unless a CSV header names it.
pub const SIGNAL: Schema = Schema {
    name: "one-column",
    columns: &["value"],
};

/// The width of the I/O record written before `disturbance_um` existed: such
/// a file is refused with a message saying so, not read as something else.
pub const OLD_IO_RECORD_WIDTH: usize = 5;

/// The column derived from a recording: the tracking error `e = r − y`
/// (`excitation_um − measurement_um`, µm).
pub const ERROR_COLUMN: &str = "error_um";

impl Schema {
    /// Every schema, narrowest first.
    pub const ALL: [&'static Schema; 3] = [&SIGNAL, &IO_RECORD, &RECORDING];

    /// Number of columns.
    pub fn width(&self) -> usize {
        self.columns.len()
    }

    /// The schema an NPY array of `width` columns is read as.
    pub fn of_width(width: usize) -> Option<&'static Schema> {
        Self::ALL.into_iter().find(|s| s.width() == width)
    }

    /// The schema whose columns are exactly `names`, in any order (a CSV
    /// header); a single column is a signal whatever its name.
    pub fn of_names(names: &[String]) -> Option<&'static Schema> {
        if names.len() == 1 {
            return Some(&SIGNAL);
        }
        Self::ALL.into_iter().find(|s| {
            s.width() == names.len() && s.columns.iter().all(|c| names.iter().any(|n| n == c))
        })
    }

    /// The position of column `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| *c == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_tell_the_schemas_apart() {
        for s in Schema::ALL {
            assert_eq!(Schema::of_width(s.width()), Some(s));
        }
        assert_eq!(Schema::of_width(OLD_IO_RECORD_WIDTH), None);
        let names = |c: &[&str]| c.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let mut shuffled = names(RECORDING.columns);
        shuffled.reverse();
        assert_eq!(Schema::of_names(&shuffled), Some(&RECORDING));
        assert_eq!(Schema::of_names(&names(&["y_um"])), Some(&SIGNAL));
        assert_eq!(Schema::of_names(&names(&["a", "b"])), None);
    }
}
