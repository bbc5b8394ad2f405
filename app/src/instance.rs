//! `--instance` and the exit status of a bus failure.

use bus::{Bus, BusError, Instance, PeerState, Role};

use crate::{Exit, Fail};

/// Validates an instance name (the `--instance` value parser): 1-32
/// characters `[A-Za-z0-9_-]`, starting with a letter or digit. The refusal
/// reads as the bus's (`invalid instance name "a/b": ...`).
pub fn parse_instance(s: &str) -> Result<String, String> {
    Instance::new(s)
        .map(|i| i.as_str().to_owned())
        .map_err(|e| format!("invalid instance name {s:?}: {e}"))
}

/// `--instance NAME` (default `nanotrack`), checked when the command line is
/// parsed: a bad name is a usage error (status 2) naming `--instance`.
#[derive(Debug, Clone, clap::Args)]
pub struct InstanceArg {
    /// Instance name: services are nanotrack/NAME/... (1-32 characters
    /// [A-Za-z0-9_-], starting with a letter or digit).
    #[arg(long, global = true, value_name = "NAME", default_value = bus::DEFAULT_INSTANCE,
          value_parser = parse_instance)]
    pub instance: String,
}

/// The status of a bus error: an invalid instance name, a contract version
/// mismatch and a service whose limits are not the contract's (created by
/// something else) are bad input (2); anything else is a bus failure (4).
pub fn bus_exit(e: &BusError) -> Exit {
    match e {
        // The instance is not usable as given: a bad name, another contract
        // version, or a service someone else created with room for a second
        // writer (trust model). Choose another instance or stop what holds it.
        BusError::InvalidInstance { .. }
        | BusError::ContractMismatch { .. }
        | BusError::LimitMismatch { .. } => Exit::BadInput,
        BusError::Node { .. }
        | BusError::Service { .. }
        | BusError::Port { .. }
        | BusError::Nodes { .. } => Exit::Bus,
    }
}

impl From<BusError> for Fail {
    fn from(e: BusError) -> Self {
        Fail::new(bus_exit(&e), e.to_string())
    }
}

/// A port of `role` that could not be opened on `bus`: when another live
/// process of that role (not this one) holds the instance, that is bad input
/// (2: choose another instance) naming it as `what` and its pid; otherwise
/// the status of the error itself ([`bus_exit`]).
pub fn taken_by_peer(bus: &Bus, role: Role, what: &str, e: BusError) -> Fail {
    let me = std::process::id() as i32;
    let other = bus.peers().ok().and_then(|peers| {
        peers
            .into_iter()
            .find(|p| p.role == Some(role) && p.state == PeerState::Alive && p.pid != Some(me))
    });
    match other {
        Some(p) => Fail::bad_input(format!(
            "instance {} already has {what} (pid {}): {e}",
            bus.instance().as_str(),
            p.pid.map_or("?".to_string(), |pid| pid.to_string())
        )),
        None => e.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_names_and_contract_mismatches_are_bad_input_the_rest_the_bus() {
        assert!(
            parse_instance("a/b")
                .unwrap_err()
                .starts_with("invalid instance name \"a/b\": ")
        );
        assert_eq!(parse_instance("set-1").unwrap(), "set-1");
        let mismatch = BusError::ContractMismatch {
            service: "s".into(),
            ours: 3,
            theirs: bus::SeenContract::Version(4),
        };
        assert_eq!(Fail::from(mismatch).exit, Exit::BadInput);
        let port = BusError::Port {
            service: "s".into(),
            port: "publisher",
            detail: "d".into(),
        };
        assert_eq!(Fail::from(port).exit, Exit::Bus);
    }
}
