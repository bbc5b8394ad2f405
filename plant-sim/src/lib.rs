//! # plant-sim: the simulated plant behind nanotrack's I/O contract
//!
//! The I/O process and sample clock with the identified plant model, the floor
//! and robot vibrations, sensor noise and range. The contract itself (sample
//! clock, command choice and validation, hold, timeout → 0 A, flags, status,
//! timing, recording, the process shell) is the crate `nanotrack_io`, which
//! `io-replay` and hardware drivers made from `io-driver-template` share; this
//! crate only adds the backend ([`SimBackend`]).

pub mod backend;

pub use backend::SimBackend;
