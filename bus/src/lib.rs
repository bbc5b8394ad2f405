//! # nanotrack `bus`: the shared-memory contract
//!
//! Everything the nanotrack processes (rt-loop, plant-sim / I/O, analyzer, supervisor)
//! exchange over iceoryx2 shared memory:
//!
//! * [`contract`]: the flat `#[repr(C)]` payloads and [`CONTRACT_VERSION`];
//! * [`flags`]: the flag words as typed bit sets ([`SensorFlags`], [`CommandFlags`],
//!   [`TelemetryFlags`], [`StallFlags`]);
//! * [`names`]: instance names (`--instance NAME`), roles and service names;
//! * [`Bus`]: one iceoryx2 node per process and typed ports with the QoS of each service,
//!   contract-version checking, liveness and dead-node clean-up;
//! * [`stall`]: what a stall of the loop is, and the tracker rt-loop and the experiment share;
//! * [`service::RtIpc`]: the iceoryx2 service flavour whose publish path makes no heap
//!   allocation (see the module docs and `README.md` for the investigation).
//!
//! See `bus/README.md` for the service table and the findings on allocation and permissions.

pub mod contract;
pub mod error;
pub mod flags;
pub mod names;
pub mod ports;
pub mod service;
pub mod stall;

pub use contract::*;
pub use error::{BusError, PortError, SeenContract};
pub use names::{DEFAULT_INSTANCE, Instance, InstanceNameError, Role, ServiceNames};
pub use ports::{
    Bus, BusNode, BusPublisher, BusSubscriber, CleanupReport, Liveness, ModeClient, ModeServer,
    Peer, PeerState, QOS_EVENTS, QOS_LATEST, QOS_SENSOR, QOS_STATUS, QOS_TELEMETRY,
    QOS_TIMING_HISTOGRAMS, Qos, SENSOR_QUEUE_DEPTH,
};
pub use service::RtIpc;

/// Re-export of the iceoryx2 version the contract is built on.
pub use iceoryx2;

/// `CLOCK_MONOTONIC` now, in ns (the time base of every `*_ns` field). Does not allocate.
pub fn monotonic_ns() -> u64 {
    // CLOCK_MONOTONIC always exists on Linux (rustix: the vDSO, no allocation).
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}
