//! What a test asks of an instance: its status, what is left of it in shared memory, the
//! clean-up of what killed processes left.

use std::path::PathBuf;

use crate::names::{temp_dir, unique_instance};
use crate::process::run;

/// `supervisor --instance INSTANCE status --json`, parsed (`Null` if it did
/// not print one JSON object), and its exit code.
pub fn status_json(instance: &str) -> (i32, serde_json::Value) {
    let (code, out, _) = run("supervisor", &["--instance", instance, "status", "--json"]);
    (
        code,
        serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null),
    )
}

/// What is left of `instance` in shared memory: the iceoryx2 services named
/// `nanotrack/<instance>/...` and the nodes of the instance (alive or dead),
/// as names. iceoryx2 hashes the file names in `/dev/shm` and
/// `/tmp/iceoryx2`, so the instance is found through iceoryx2's own listing
/// of the static service configs and the node directories those files hold.
pub fn leftovers(instance: &str) -> Vec<String> {
    use bus::iceoryx2::node::{NodeState, NodeView};
    use bus::iceoryx2::prelude::*;
    let prefix = format!("nanotrack/{instance}/");
    let config = bus::iceoryx2::config::Config::global_config();
    let mut found = Vec::new();
    // a listing that fails would report nothing left: it must not pass
    bus::service::RtIpc::list(config, |s| {
        let name = s.static_details.name().as_str();
        if name.starts_with(&prefix) {
            found.push(format!("service {name}"));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 services failed: {e:?}"));
    Node::<bus::service::RtIpc>::list(config, |state| {
        let (details, what) = match &state {
            NodeState::Alive(v) => (v.details().clone(), "alive"),
            NodeState::Dead(v) => (v.details().clone(), "dead"),
            _ => (None, ""),
        };
        if let Some(d) = details
            && d.name().as_str().starts_with(&prefix)
        {
            found.push(format!("{what} node {}", d.name().as_str()));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 nodes failed: {e:?}"));
    found
}

/// Removes what killed processes of `instance` left (iceoryx2 dead-node
/// cleanup, as `supervisor cleanup` does) and returns what is still there
/// afterwards; a test asserts that this is empty once its children are gone.
pub fn clean_up_instance(instance: &str) -> Vec<String> {
    if let Ok(tool) = bus::Bus::open(instance, bus::Role::Tool) {
        let _ = tool.cleanup_dead_nodes();
    }
    leftovers(instance)
}

/// Cleans up an instance when dropped (declare it before the children so
/// that it drops after them): a failing test that SIGKILLs its children
/// still leaves no dead node or service behind.
#[derive(Debug)]
pub struct CleanOnDrop(pub String);

impl CleanOnDrop {
    /// A fresh instance ([`unique_instance`] of `tag`) with its clean-up: a test that starts
    /// its processes on the instance itself and needs no scratch directory (else
    /// [`Scratch`]).
    pub fn unique(tag: &str) -> Self {
        Self(unique_instance(tag))
    }

    /// The instance's name.
    pub fn name(&self) -> &str {
        &self.0
    }
}

impl Drop for CleanOnDrop {
    fn drop(&mut self) {
        let _ = clean_up_instance(&self.0);
    }
}

/// One test's own instance and scratch directory, for a test that starts its processes
/// itself (a [`crate::ProcessSet`] has its own). Declare it before the children so that it
/// drops after them: it then removes what their killed processes left of the instance in
/// shared memory, and the directory unless the test failed (its logs stay then).
#[derive(Debug)]
pub struct Scratch {
    /// The instance ([`unique_instance`]).
    pub instance: String,
    /// The directory for logs and outputs ([`temp_dir`]).
    pub dir: PathBuf,
}

impl Scratch {
    /// A fresh instance and directory, both named after `tag`.
    pub fn new(tag: &str) -> Self {
        Self {
            instance: unique_instance(tag),
            dir: temp_dir(tag),
        }
    }

    /// `<dir>/<name>`.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = clean_up_instance(&self.instance);
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}
