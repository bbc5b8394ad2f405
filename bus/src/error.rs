//! Error types.

use core::fmt;

use iceoryx2::port::{LoanError, ReceiveError, SendError};

use crate::names::InstanceNameError;

/// What the running set of processes advertises as its contract version.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SeenContract {
    /// The service carries this contract version.
    Version(u32),
    /// The service exists but carries no contract attribute (created by something that is not a
    /// nanotrack bus).
    Missing,
    /// The attribute exists but is not a decimal `u32`.
    Unparsable(String),
}

impl fmt::Display for SeenContract {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SeenContract::Version(v) => write!(f, "the running set speaks v{v}"),
            SeenContract::Missing => write!(
                f,
                "the existing service carries no contract version (not created by a nanotrack bus?)"
            ),
            SeenContract::Unparsable(s) => write!(
                f,
                "the existing service carries the unreadable contract version {s:?}"
            ),
        }
    }
}

/// Set-up errors of [`crate::Bus`] (these allocate; they never occur on the per-cycle path).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    /// The instance name was refused.
    #[error("invalid instance name {name:?}: {reason}")]
    InvalidInstance {
        /// The refused name.
        name: String,
        /// Why.
        reason: InstanceNameError,
    },
    /// A service of this instance was created by a binary with another contract version.
    #[error("contract version mismatch on service {service}: this binary speaks v{ours}, {theirs}")]
    ContractMismatch {
        /// Service name.
        service: String,
        /// This binary's [`crate::CONTRACT_VERSION`].
        ours: u32,
        /// What the existing service carries.
        theirs: SeenContract,
    },
    /// The iceoryx2 node could not be created.
    #[error("cannot create iceoryx2 node {node}: {detail}")]
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A service could not be opened or created.
    #[error("cannot open or create service {service}: {detail}")]
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A port could not be created.
    #[error("cannot create {port} on service {service}: {detail}")]
    Port {
        /// Service name.
        service: String,
        /// Which port.
        port: &'static str,
        /// iceoryx2's error.
        detail: String,
    },
    /// An existing service is not configured as the contract's: e.g. a tool created it
    /// first allowing two publishers, so a second writer could drive the actuator beside
    /// the set's. Refused on open.
    #[error(
        "service {service} allows {limit} = {theirs} where the contract allows {ours}: \
                 it was not created by a nanotrack set (one writer per service); stop what \
                 created it, then `supervisor cleanup`"
    )]
    LimitMismatch {
        /// Service name.
        service: String,
        /// Which limit (`max_publishers`, ...).
        limit: &'static str,
        /// The contract's value.
        ours: usize,
        /// The existing service's value.
        theirs: usize,
    },
    /// Listing or cleaning up nodes failed.
    #[error("cannot list or clean up nodes: {detail}")]
    Nodes {
        /// iceoryx2's error.
        detail: String,
    },
}

/// Per-cycle port errors: `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PortError {
    /// No sample could be loaned (all loaned samples in use, out of shared memory, ...).
    #[error("loan failed: {0:?}")]
    Loan(LoanError),
    /// Delivery failed.
    #[error("send failed: {0:?}")]
    Send(SendError),
    /// Receiving failed.
    #[error("receive failed: {0:?}")]
    Receive(ReceiveError),
}

impl From<LoanError> for PortError {
    fn from(e: LoanError) -> Self {
        PortError::Loan(e)
    }
}

impl From<SendError> for PortError {
    fn from(e: SendError) -> Self {
        PortError::Send(e)
    }
}

impl From<ReceiveError> for PortError {
    fn from(e: ReceiveError) -> Self {
        PortError::Receive(e)
    }
}
