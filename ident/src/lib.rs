//! Closed-loop identification of the plant (issue 15): a line plan that
//! resolves the modes of eq. (2) (`plan`), P̂ with its uncertainty at every
//! line (`estimate`), the fit of eq. (1)-(2) on the ZOH plant (`fit`),
//! notches proposed by the rule of Sec. IV-A / Table II and proven on the
//! fitted loop (`notches`), and what is handed on (`summary`: the fitted
//! table beside Table I, the experiment's JSON keys, the `[plant]`
//! fragment). Pure: no I/O, threads, clocks or bus; `simulate` runs the
//! loop in process for tests and design studies.
#![forbid(unsafe_code)]

pub mod config;
pub mod estimate;
pub mod features;
pub mod fit;
pub mod lm;
pub mod model;
pub mod notches;
pub mod plan;
pub mod session;
pub mod simulate;
pub mod summary;

pub use config::IdentConfig;
pub use session::{IdentReport, Identification, RecordedPass};
pub use summary::IdentSummary;

/// Why an identification step failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IdentError {
    /// The settings' controllers could not be built.
    #[error("identification: settings: {0}")]
    Settings(String),
    /// A plan could not be made into an excitation.
    #[error("identification: plan: {0}")]
    Plan(String),
    /// The record could not be analysed.
    #[error("identification: estimate: {0}")]
    Estimate(String),
    /// The fit failed.
    #[error("identification: fit: {0}")]
    Fit(String),
    /// The in-process simulation failed.
    #[error("identification: simulation: {0}")]
    Simulation(String),
    /// No notches could be proposed (or analysed).
    #[error("identification: notches: {0}")]
    Notch(String),
    /// Calls out of order.
    #[error("identification: {0}")]
    Sequence(String),
}

/// Serialises a complex number as `[re, im]`.
pub(crate) fn serialize_complex<S: serde::Serializer>(
    z: &num_complex::Complex64,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    use serde::Serialize;
    [z.re, z.im].serialize(serializer)
}
