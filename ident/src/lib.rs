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
pub use session::{IdentReport, Identification};
pub use summary::IdentSummary;

/// Why an identification step failed.
#[derive(Clone, Debug, PartialEq)]
pub enum IdentError {
    /// The settings' controllers could not be built.
    Settings(String),
    /// A plan could not be made into an excitation.
    Plan(String),
    /// The record could not be analysed.
    Estimate(String),
    /// The fit failed.
    Fit(String),
    /// The in-process simulation failed.
    Simulation(String),
    /// No notches could be proposed (or analysed).
    Notch(String),
    /// Calls out of order.
    Sequence(String),
}

impl std::fmt::Display for IdentError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Settings(m) => write!(f, "identification: settings: {m}"),
            Self::Plan(m) => write!(f, "identification: plan: {m}"),
            Self::Estimate(m) => write!(f, "identification: estimate: {m}"),
            Self::Fit(m) => write!(f, "identification: fit: {m}"),
            Self::Simulation(m) => write!(f, "identification: simulation: {m}"),
            Self::Notch(m) => write!(f, "identification: notches: {m}"),
            Self::Sequence(m) => write!(f, "identification: {m}"),
        }
    }
}

impl std::error::Error for IdentError {}

/// Serialises a complex number as `[re, im]`.
pub(crate) fn serialize_complex<S: serde::Serializer>(
    z: &num_complex::Complex64,
    serializer: S,
) -> Result<S::Ok, S::Error> {
    use serde::Serialize;
    [z.re, z.im].serialize(serializer)
}
