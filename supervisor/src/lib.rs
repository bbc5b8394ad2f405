//! # nanotrack `supervisor`: the operator console and the library the experiment drives
//!
//! * [`Supervisor`] ([`session`]): one connection to an instance as the `supervisor` role.
//!   [`Supervisor::request`] checks a [`Request`] against the guarded state machine
//!   ([`guard`]) from the live status **before** sending it, then waits (up to 2 s) for the
//!   rt-loop's answer: an [`Ack`] naming the sensor sample at which the change took effect, or
//!   a [`Refusal`] (the rt-loop's own refusals are passed on verbatim; on a refusal nothing
//!   changes). [`Supervisor::status`] gives a [`SystemStatus`]: the latest rt-loop and I/O
//!   heartbeats, the liveness of rt-loop, the I/O process and analyzer (iceoryx2 node liveness, so
//!   a SIGKILLed process shows as dead on the next call), heartbeat ages, and since when the
//!   loop has been in its mode. [`Supervisor::wait_for`] polls it until a predicate holds.
//! * [`guard`]: the transition table as data ([`guard::TABLE`]) and its guards (settled,
//!   sensor in range, I/O running, excitation present).
//! * [`health`]: process state changes and the safe-state response to a death.
//! * [`arm`]: bringing a tripped loop back, once its cause is gone; [`capture`]: reading
//!   stretches of telemetry (with the loop's stalls) for it and for the experiment.
//! * [`console`]: the `supervisor` commands (`status`, `mode`, `peaks`, `servo`, `watch`) and
//!   their exit statuses (`app::Exit`).
//!
//! ```no_run
//! use core::time::Duration;
//! use supervisor::{Request, Supervisor};
//! use bus::{ExcitationKind, ExcitationSettings, Mode};
//!
//! let mut sup = Supervisor::connect("nanotrack")?;
//! let ack = sup.request(Mode::Analyze)?;
//! println!("analyze from sample {}", ack.effective_seq);
//! sup.wait_for(|s| s.settled(), Duration::from_secs(3)).map_err(|_| "not settled")?;
//! sup.request(Request::mode(Mode::Track).with_robot_servo(true))?;
//! sup.request(Request::peak_filters(true))?;
//! let identify = Request::mode(Mode::Identify).with_excitation(ExcitationSettings::new(
//!     ExcitationKind::Multisine, 0.05, (10.0, 2000.0), 1));
//! let refused_or_ok = sup.request(identify);
//! # let _ = refused_or_ok;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod arm;
pub mod auto_peaks;
pub mod autotune;
pub mod capture;
pub mod console;
pub mod experiment;
pub mod guard;
pub mod health;
pub mod identify;
pub mod request;
pub mod session;
pub mod status;
pub mod tracking;
pub mod witness;

pub use guard::{Action, Conditions, Guard, Rule, SETTLE_TIME, TABLE};
pub use health::{HealthEvent, HealthMonitor, SafeAction};
pub use request::{Ack, Refusal, RefusalCode, Request};
pub use session::{ANSWER_TIMEOUT, ConnectError, Supervisor};
pub use status::{ModeEpoch, ProcessState, ProcessStatus, SystemStatus};
