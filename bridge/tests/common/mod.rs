//! What the bridge's wire tests share: a bridge session on a free loopback port, opened
//! with the binary's own configuration, and a plain peer that connects to it as a watcher
//! elsewhere would.

use nanotrack_bridge::{Keys, session_config};
use testkit::outside::free_port;
use zenoh::Wait;

/// The bridge's session for `instance` (its access control included), listening on a
/// free loopback port: its keys, its endpoint and the session.
pub fn bridge_on_loopback(instance: &str) -> (Keys, String, zenoh::Session) {
    let keys = Keys::of(instance);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let config = session_config(&keys, std::slice::from_ref(&endpoint), &[])
        .expect("the bridge's configuration");
    let bridge = zenoh::open(config).wait().expect("the bridge's session");
    (keys, endpoint, bridge)
}

/// A plain peer session (no access control, no scouting) connected to `endpoint`.
pub fn watcher(endpoint: &str) -> zenoh::Session {
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", r#""peer""#).unwrap();
    config.insert_json5("listen/endpoints", "[]").unwrap();
    config
        .insert_json5(
            "connect/endpoints",
            &serde_json::to_string(&[endpoint]).unwrap(),
        )
        .unwrap();
    config
        .insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    zenoh::open(config).wait().expect("the watcher's session")
}
