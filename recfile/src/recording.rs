//! `analyzer record`'s recording in memory: its rows ([`Sample`]), its
//! columns by name ([`Column`]) and the whole of it by column
//! ([`Recording`]), as [`crate::RECORDING`] lays it out on disk.
//!
//! | column | meaning |
//! |---|---|
//! | `seq` | sample number (integer; exact in float64 up to 2⁵³) |
//! | `time_s` | time of the sample (s), `seq / f_s` for a simulated loop |
//! | `measurement_um` | the sensor reading y (µm) |
//! | `command_a` | the command computed from this reading (A) |
//! | `excitation_um` | the excitation r added to the reference (µm); the error is `e = r − y` |
//! | `mode` | the loop mode's wire value (`modes::Mode`: 0 off, 1 identify, 2 analyze, 3 track, 4 track-peaks) |
//! | `flags` | bit set: [`FLAG_SATURATED`], [`FLAG_OUT_OF_RANGE`], [`FLAG_TRIPPED`], [`FLAG_GAP`] |

use crate::{ErrorKind, RECORDING, RecfileError, Table};

/// The column names, in file order (those of [`RECORDING`], which are these).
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
    /// The row as it is written ([`crate::StreamWriter::write_row`]).
    pub fn row(&self) -> [f64; 7] {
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

    /// The recording a table holds: every column of [`RECORDING`], found by
    /// name (a CSV may have them in any order), or [`ErrorKind::NotSchema`].
    pub fn from_table(table: Table) -> Result<Self, RecfileError> {
        let not = |table: &Table| {
            RecfileError::new(
                table.path(),
                ErrorKind::NotSchema {
                    schema: &RECORDING,
                    have: table.names().to_vec(),
                },
            )
        };
        if !COLUMNS.iter().all(|c| table.column(c).is_some()) {
            return Err(not(&table));
        }
        let mut table = table;
        let columns = std::array::from_fn(|i| table.take(COLUMNS[i]).unwrap_or_default());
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
        error_um(
            self.column(Column::ExcitationUm),
            self.column(Column::MeasurementUm),
        )
    }

    /// Rows `range` as a new recording.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        Self {
            columns: std::array::from_fn(|i| self.columns[i][range.clone()].to_vec()),
        }
    }

    /// Writes the recording (`.npy` or `.csv` by extension) whole, through
    /// [`crate::write_rows`].
    pub fn write(&self, path: &std::path::Path) -> Result<u64, RecfileError> {
        crate::write_rows(
            path,
            &RECORDING,
            (0..self.len()).map(|i| self.sample(i).row()),
        )
    }
}

/// `e = r − y`, row by row.
pub(crate) fn error_um(excitation_um: &[f64], measurement_um: &[f64]) -> Vec<f64> {
    excitation_um
        .iter()
        .zip(measurement_um)
        .map(|(r, y)| r - y)
        .collect()
}
