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
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BusError {
    /// The instance name was refused.
    InvalidInstance {
        /// The refused name.
        name: String,
        /// Why.
        reason: InstanceNameError,
    },
    /// A service of this instance was created by a binary with another contract version.
    ContractMismatch {
        /// Service name.
        service: String,
        /// This binary's [`crate::CONTRACT_VERSION`].
        ours: u32,
        /// What the existing service carries.
        theirs: SeenContract,
    },
    /// The iceoryx2 node could not be created.
    Node {
        /// Node name.
        node: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A service could not be opened or created.
    Service {
        /// Service name.
        service: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A port could not be created.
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
    Nodes {
        /// iceoryx2's error.
        detail: String,
    },
}

impl fmt::Display for BusError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BusError::InvalidInstance { name, reason } => {
                write!(f, "invalid instance name {name:?}: {reason}")
            }
            BusError::ContractMismatch {
                service,
                ours,
                theirs,
            } => write!(
                f,
                "contract version mismatch on service {service}: this binary speaks v{ours}, {theirs}"
            ),
            BusError::Node { node, detail } => {
                write!(f, "cannot create iceoryx2 node {node}: {detail}")
            }
            BusError::Service { service, detail } => {
                write!(f, "cannot open or create service {service}: {detail}")
            }
            BusError::Port {
                service,
                port,
                detail,
            } => write!(f, "cannot create {port} on service {service}: {detail}"),
            BusError::LimitMismatch {
                service,
                limit,
                ours,
                theirs,
            } => write!(
                f,
                "service {service} allows {limit} = {theirs} where the contract allows {ours}: \
                 it was not created by a nanotrack set (one writer per service); stop what \
                 created it, then `supervisor cleanup`"
            ),
            BusError::Nodes { detail } => write!(f, "cannot list or clean up nodes: {detail}"),
        }
    }
}

impl std::error::Error for BusError {}

/// Per-cycle port errors: `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortError {
    /// No sample could be loaned (all loaned samples in use, out of shared memory, ...).
    Loan(LoanError),
    /// Delivery failed.
    Send(SendError),
    /// Receiving failed.
    Receive(ReceiveError),
}

impl fmt::Display for PortError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PortError::Loan(e) => write!(f, "loan failed: {e:?}"),
            PortError::Send(e) => write!(f, "send failed: {e:?}"),
            PortError::Receive(e) => write!(f, "receive failed: {e:?}"),
        }
    }
}

impl std::error::Error for PortError {}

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
