//! Closed-loop identification of the plant (issue 15).
#![forbid(unsafe_code)]

pub mod config;
pub mod estimate;
pub mod features;
pub mod fit;
pub mod lm;
pub mod model;
pub mod plan;
pub mod session;
pub mod simulate;

pub use config::IdentConfig;
pub use session::{IdentReport, Identification};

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
