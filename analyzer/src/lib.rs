//! The nanotrack analyzer: the design report of the paper's controllers,
//! and (with the live process set) spectra and frequency responses.

pub mod design;
pub mod live;
pub mod offline;
pub mod results;
pub mod tui;
