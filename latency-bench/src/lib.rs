//! Latency and jitter benchmarks of nanotrack against the floors a user knows.
//!
//! `bench/latency.sh` runs, one after the other on the same cores and with the
//! same scheduling class and wait strategy, the stages of this crate's
//! `latency-bench` binary and then its `report`:
//!
//! * [`process_set`]: the real plant-sim (the sample clock, core 0) and rt-loop
//!   (the controller, core 1) at 20 kHz; their `--out` histograms, deadline
//!   misses, CPU per process from `/proc/PID/stat`;
//! * [`cyclictest`]: rt-tests' cyclictest at a 50 µs interval on the I/O
//!   process' core (the timer wake-up floor of the machine);
//! * [`stages::run_pacing`]: the bare pacing loop: `realtime`'s [`realtime::Pacer`]
//!   with the I/O process' class, core and wait strategy, no IPC, no
//!   controller (the floor of the pacing itself);
//! * [`stages::run_ping`]: a ping-pong between two processes pinned like
//!   plant-sim and rt-loop, the same payloads ([`bus::SensorSample`] out,
//!   [`bus::ActuatorCommand`] back), the ping side paced at 20 kHz and polling
//!   between ticks exactly as plant-sim does, over stock iceoryx2
//!   (`ipc::Service`, the transport floor) or Unix domain sockets (what a user
//!   gets without shared memory).
//!
//! # What "rt-loop period lateness against the schedule" is here
//! plant-sim is the sample clock; rt-loop never paces itself but reacts to
//! every sample. A bare pacing loop's lateness is "woke up minus deadline";
//! the loop's comparable is the *reaction* to sample k against the grid:
//! the answering command's publish time minus the grid deadline of the tick
//! that published sample k (plant-sim's `reaction` histogram). It contains the
//! tick's own lateness, the transport to rt-loop and the controller's compute.
//! rt-loop's own `period` histogram (sample to sample as rt-loop sees it) is
//! printed too, but it measures intervals, not lateness.
//!
//! Every stage writes `NAME.json` (a [`summary::StageSummary`]) and its
//! histograms as an HdrHistogram log `NAME.hlog` (values in ns) into one
//! directory; [`report`] reads them back.

pub mod codec;
pub mod cyclictest;
pub mod process_set;
pub mod procstat;
pub mod report;
pub mod stages;
pub mod summary;
pub mod transport;
