//! # nanotrack-io: the I/O side of nanotrack's sensor/command contract, for every I/O process
//!
//! The I/O process owns the sample clock. Every period it applies the
//! controller's answer to the previous sample, samples the sensor and
//! publishes a [`bus::SensorSample`]; rt-loop answers with a
//! [`bus::ActuatorCommand`]. This crate implements the I/O side of that
//! contract once ([`IoLoop`]) around an [`IoBackend`]: plant-sim's `SimBackend` is the
//! exact-ZOH plant simulator with the seeded disturbance model of `control`; a
//! hardware driver implements [`IoBackend`] (DAC write, ADC read) and runs
//! behind the same loop, ports, flags, timeout and heartbeat.
//!
//! * [`arbiter`]: the pure [`CommandArbiter`] — which command drives the
//!   actuator (choice and validation, hold, timeout → 0 A and `SAFE_STATE`,
//!   robot servo); no ports, no clock, unit-tested without a bus;
//! * [`io_loop`]: the ports, the sample clock and the flags around the
//!   arbiter, the `realtime` and `lockstep` run loops and the clean shutdown;
//! * [`status`]: the `IoStatus` heartbeat, built in slices between ticks;
//! * [`timing`]: whole-run HDR histograms and the `--out` interval logs;
//! * [`record`]: the preallocated `--record` buffer (written by `recfile`);
//! * [`report`]: allocation-free one-time stderr reports;
//! * [`process`]: the start-up (bus, ports, real-time set-up), run and
//!   shutdown of an I/O process around any backend, with the common
//!   command-line options: `plant-sim`, `io-replay` and drivers made from
//!   `io-driver-template` differ only in the backend they build.
//!
//! Everything the loop touches is allocated before it starts. The contract is
//! written down in `docs/io-driver.md`.

pub mod arbiter;
pub mod backend;
pub mod io_loop;
pub mod process;
pub mod record;
pub mod report;
pub mod status;
pub mod timing;

pub use arbiter::{CommandArbiter, Decision, Offered, Refusal};
pub use backend::{IoBackend, ModelTruth, Reading};
pub use io_loop::{Answer, Counters, IoConfig, IoLoop, IoPorts, RunEnd, STATUS_EVERY};
