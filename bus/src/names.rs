//! Instance names, process roles and the service names derived from them.

use core::fmt;

/// Default instance name (`--instance` default).
pub const DEFAULT_INSTANCE: &str = "nanotrack";

/// Longest accepted instance name, in bytes.
pub const MAX_INSTANCE_LEN: usize = 32;

/// Prefix of every nanotrack service and node name.
pub const NAME_PREFIX: &str = "nanotrack";

/// Why an instance name was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InstanceNameError {
    /// The name is empty.
    #[error("the instance name is empty")]
    Empty,
    /// The name is longer than [`MAX_INSTANCE_LEN`] bytes.
    #[error("the instance name is {len} bytes long, at most {MAX_INSTANCE_LEN} are allowed")]
    TooLong {
        /// Length of the refused name in bytes.
        len: usize,
    },
    /// The name contains a character outside `[A-Za-z0-9_-]`.
    #[error(
        "the instance name contains {ch:?} at byte {pos}; only ASCII letters, digits, '-' and '_' are allowed"
    )]
    InvalidChar {
        /// The offending character.
        ch: char,
        /// Its byte position.
        pos: usize,
    },
    /// The name does not start with an ASCII letter or digit.
    #[error("the instance name starts with {ch:?}; it must start with an ASCII letter or digit")]
    BadFirstChar {
        /// The offending first character.
        ch: char,
    },
}

/// A validated instance name: 1 to [`MAX_INSTANCE_LEN`] characters from `[A-Za-z0-9_-]`,
/// starting with a letter or digit. Every accepted name yields valid iceoryx2 service and node
/// names (checked by the tests).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Instance(String);

impl Instance {
    /// Validates `name`.
    pub fn new(name: &str) -> Result<Self, InstanceNameError> {
        let first = name.chars().next().ok_or(InstanceNameError::Empty)?;
        if let Some((pos, ch)) = name
            .char_indices()
            .find(|&(_, c)| !(c.is_ascii_alphanumeric() || c == '-' || c == '_'))
        {
            return Err(InstanceNameError::InvalidChar { ch, pos });
        }
        if name.len() > MAX_INSTANCE_LEN {
            return Err(InstanceNameError::TooLong { len: name.len() });
        }
        if !first.is_ascii_alphanumeric() {
            return Err(InstanceNameError::BadFirstChar { ch: first });
        }
        Ok(Self(name.to_owned()))
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The service names of this instance.
    pub fn services(&self) -> ServiceNames {
        ServiceNames::new(self)
    }

    /// Node name of `role` in this instance: `nanotrack/<instance>/<role>`.
    pub fn node_name(&self, role: Role) -> String {
        format!("{NAME_PREFIX}/{}/{}", self.0, role.as_str())
    }
}

impl Default for Instance {
    fn default() -> Self {
        Self(DEFAULT_INSTANCE.to_owned())
    }
}

impl fmt::Display for Instance {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl core::str::FromStr for Instance {
    type Err = InstanceNameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// The process roles of a nanotrack instance. The node of each process is named after its role
/// so that liveness / dead-node detection can tell who died.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The 20 kHz control loop.
    RtLoop,
    /// The I/O process (plant simulator or hardware driver).
    Io,
    /// Telemetry analysis.
    Analyzer,
    /// Supervision / operator front end.
    Supervisor,
    /// The read-only bridge to Zenoh (`nanotrack-bridge`): subscribers only.
    Bridge,
    /// Anything else (tests, tools).
    Tool,
}

impl Role {
    /// All roles.
    pub const ALL: [Role; 6] = [
        Role::RtLoop,
        Role::Io,
        Role::Analyzer,
        Role::Supervisor,
        Role::Bridge,
        Role::Tool,
    ];

    /// The role's name as used in node names.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::RtLoop => "rt-loop",
            Role::Io => "io",
            Role::Analyzer => "analyzer",
            Role::Supervisor => "supervisor",
            Role::Bridge => "bridge",
            Role::Tool => "tool",
        }
    }

    /// Parses a role name.
    pub fn from_name(name: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.as_str() == name)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// All service names of one instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// `nanotrack/<instance>/sensor`: [`crate::SensorSample`], publish-subscribe.
    pub sensor: String,
    /// `nanotrack/<instance>/command`: [`crate::ActuatorCommand`], publish-subscribe.
    pub command: String,
    /// `nanotrack/<instance>/telemetry`: [`crate::TelemetryBatch`], publish-subscribe.
    pub telemetry: String,
    /// `nanotrack/<instance>/status/rt-loop`: [`crate::RtLoopStatus`], publish-subscribe.
    pub status_rt_loop: String,
    /// `nanotrack/<instance>/status/io`: [`crate::IoStatus`], publish-subscribe.
    pub status_io: String,
    /// `nanotrack/<instance>/mode`: [`crate::ModeRequest`] → [`crate::ModeResponse`],
    /// request-response.
    pub mode: String,
    /// `nanotrack/<instance>/events`: [`crate::LoopEvent`], publish-subscribe.
    pub events: String,
    /// `nanotrack/<instance>/timing/rt-loop`: [`crate::TimingHistogramInterval`],
    /// publish-subscribe.
    pub timing_rt_loop: String,
}

impl ServiceNames {
    /// Names for `instance`.
    pub fn new(instance: &Instance) -> Self {
        let base = format!("{NAME_PREFIX}/{}", instance.as_str());
        Self {
            sensor: format!("{base}/sensor"),
            command: format!("{base}/command"),
            telemetry: format!("{base}/telemetry"),
            status_rt_loop: format!("{base}/status/rt-loop"),
            status_io: format!("{base}/status/io"),
            mode: format!("{base}/mode"),
            events: format!("{base}/events"),
            timing_rt_loop: format!("{base}/timing/rt-loop"),
        }
    }

    /// All names.
    pub fn all(&self) -> [&str; 8] {
        [
            &self.sensor,
            &self.command,
            &self.telemetry,
            &self.status_rt_loop,
            &self.status_io,
            &self.mode,
            &self.events,
            &self.timing_rt_loop,
        ]
    }
}

/// Last component of the results service name, `nanotrack/<instance>/analysis`.
pub const ANALYSIS_SERVICE: &str = "analysis";

/// `nanotrack/<instance>/analysis`: [`crate::AnalysisRequest`] → [`crate::AnalysisResponse`],
/// request-response, served by the live analyzer.
pub fn analysis_service_name(instance: &Instance) -> String {
    format!("{NAME_PREFIX}/{}/{ANALYSIS_SERVICE}", instance.as_str())
}

impl Instance {
    /// The results service of this instance, `nanotrack/<instance>/analysis`.
    pub fn analysis_service_name(&self) -> String {
        analysis_service_name(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::{NodeName, ServiceName};

    #[test]
    fn accepts_reasonable_names() {
        for n in [
            "nanotrack",
            "a",
            "bench-2",
            "T_1",
            "0lab",
            &"x".repeat(MAX_INSTANCE_LEN),
        ] {
            let i = Instance::new(n).unwrap();
            assert_eq!(i.as_str(), n);
        }
    }

    #[test]
    fn refuses_bad_names_with_reason() {
        let cases: [(&str, &str); 7] = [
            ("", "empty"),
            ("a/b", "'/' at byte 1"),
            ("a b", "' ' at byte 1"),
            ("läb", "'ä' at byte 1"),
            ("-x", "starts with '-'"),
            ("_x", "starts with '_'"),
            (
                &"y".repeat(MAX_INSTANCE_LEN + 1),
                "33 bytes long, at most 32",
            ),
        ];
        for (name, expected) in cases {
            let msg = Instance::new(name).unwrap_err().to_string();
            assert!(msg.contains(expected), "{name:?}: {msg}");
        }
    }

    #[test]
    fn every_accepted_name_is_valid_for_iceoryx2() {
        let longest = "Z".repeat(MAX_INSTANCE_LEN);
        for n in ["a", "nanotrack", "a-b_c-0", &longest] {
            let i = Instance::new(n).unwrap();
            for s in i.services().all() {
                ServiceName::new(s).unwrap_or_else(|e| panic!("{s}: {e:?}"));
            }
            for r in Role::ALL {
                let node = i.node_name(r);
                NodeName::new(&node).unwrap_or_else(|e| panic!("{node}: {e:?}"));
            }
        }
    }

    #[test]
    fn service_names_follow_the_scheme() {
        let s = Instance::new("lab1").unwrap().services();
        assert_eq!(s.sensor, "nanotrack/lab1/sensor");
        assert_eq!(s.command, "nanotrack/lab1/command");
        assert_eq!(s.telemetry, "nanotrack/lab1/telemetry");
        assert_eq!(s.status_rt_loop, "nanotrack/lab1/status/rt-loop");
        assert_eq!(s.status_io, "nanotrack/lab1/status/io");
        assert_eq!(s.mode, "nanotrack/lab1/mode");
        assert_eq!(s.timing_rt_loop, "nanotrack/lab1/timing/rt-loop");
        assert_eq!(Role::from_name("io"), Some(Role::Io));
    }
}

#[cfg(test)]
mod analysis_name_tests {
    use super::*;
    use iceoryx2::prelude::ServiceName;

    #[test]
    fn analysis_service_name_follows_the_scheme() {
        let i = Instance::new("lab1").unwrap();
        assert_eq!(i.analysis_service_name(), "nanotrack/lab1/analysis");
        let longest = Instance::new(&"Z".repeat(MAX_INSTANCE_LEN)).unwrap();
        ServiceName::new(&longest.analysis_service_name()).unwrap();
    }
}
