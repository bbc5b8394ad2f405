//! The nanotrack analyzer: the design report of the paper's controllers,
//! spectra and frequency responses of recordings (`psd`, `frf`), the
//! identification of the plant from recorded passes (`identify`), and the
//! live side of a running set (telemetry intake, `analyzer record`, the
//! `analysis` results service, the terminal view).

pub mod design;
pub mod identify;
pub mod live;
pub mod offline;
pub mod recorder;
pub mod replay;
pub mod results;
pub mod run;
pub mod session;
pub mod tui;
pub mod web;
