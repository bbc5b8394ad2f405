//! What some tests need from outside the workspace: a free loopback port, and a
//! Python module (`.ci/run` installs the ones the tests use).

use std::process::Command;

/// A TCP port on 127.0.0.1 that nothing listens on now (the OS's choice).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free loopback port")
        .port()
}

/// Whether `python3` can import `module`. Where it cannot, the test fails unless the
/// environment variable `skip_var` is `1` (then a note says what was skipped):
/// `install` is the hint the failure gives (e.g. `pip install mcap`).
pub fn python_module(module: &str, skip_var: &str, install: &str) -> bool {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert_eq!(
            std::env::var(skip_var).as_deref(),
            Ok("1"),
            "python3 cannot import {module}: {install} (.ci/run does), or set {skip_var}=1 to \
             skip what needs it"
        );
        eprintln!("note: python3 cannot import {module}, {skip_var}=1: skipped");
    }
    ok
}
