//! Node liveness and recovery after a SIGKILL of a peer.
//!
//! The peer is the helper binary `bus-liveness-peer` (`tests/bin/liveness_peer.rs`, a bin
//! target of this crate that cargo builds for these tests), started as a child and killed.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bus::*;
use testkit::unique_instance;

/// Kills the child if the test fails before it does.
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_child(instance: &str) -> KillOnDrop {
    KillOnDrop(
        Command::new(env!("CARGO_BIN_EXE_bus-liveness-peer"))
            .arg(instance)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn own_role_is_alive_with_pid() {
    let instance = unique_instance("lv");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    assert_eq!(
        rt.liveness(Role::RtLoop).unwrap(),
        Liveness::Alive {
            pid: Some(std::process::id() as i32)
        }
    );
    assert_eq!(rt.liveness(Role::Io).unwrap(), Liveness::Absent);
}

#[test]
fn sigkilled_peer_is_detected_cleaned_up_and_can_rejoin() {
    let instance = unique_instance("dk");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let rx = rt.sensor_subscriber().unwrap();

    let mut child = spawn_child(&instance);
    let mut lines = BufReader::new(child.0.stdout.take().unwrap()).lines();
    let child_pid = loop {
        let line = lines.next().expect("child exited before READY").unwrap();
        if let Some(pid) = line.strip_prefix("READY ") {
            break pid.trim().parse::<i32>().unwrap();
        }
    };
    assert_eq!(child_pid as u32, child.0.id());
    assert_eq!(
        rt.liveness(Role::Io).unwrap(),
        Liveness::Alive {
            pid: Some(child_pid)
        }
    );
    wait_for("the child's sample", || {
        rx.receive().unwrap().is_some_and(|s| s.seq == 1)
    });

    child.0.kill().unwrap(); // SIGKILL: no clean-up in the child
    child.0.wait().unwrap();

    wait_for("the dead node", || {
        rt.liveness(Role::Io).unwrap()
            == Liveness::Dead {
                pid: Some(child_pid),
            }
    });
    assert!(
        rt.peers()
            .unwrap()
            .iter()
            .any(|p| p.pid == Some(child_pid) && p.state == PeerState::Dead)
    );

    // the restarted I/O process: Bus::open cleans up the dead node of its instance, so the
    // single sensor-publisher slot is free again
    let restarted = Bus::open(&instance, Role::Io).unwrap();
    assert_eq!(
        rt.liveness(Role::Io).unwrap(),
        Liveness::Alive {
            pid: Some(std::process::id() as i32)
        }
    );
    assert!(
        rt.peers().unwrap().iter().all(|p| p.pid != Some(child_pid)),
        "dead node still listed"
    );
    let tx = restarted.sensor_publisher().unwrap();
    tx.publish(SensorSample {
        seq: 2,
        ..Default::default()
    })
    .unwrap();
    // the rt-loop's existing subscriber keeps working with the new publisher
    wait_for("the restarted publisher's sample", || {
        rx.receive().unwrap().is_some_and(|s| s.seq == 2)
    });
}

#[test]
fn explicit_cleanup_reports_removed_nodes() {
    let instance = unique_instance("cl");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let mut child = spawn_child(&instance);
    let mut lines = BufReader::new(child.0.stdout.take().unwrap()).lines();
    while !lines
        .next()
        .expect("child exited before READY")
        .unwrap()
        .contains("READY ")
    {}
    child.0.kill().unwrap();
    child.0.wait().unwrap();
    wait_for("the dead node", || {
        matches!(rt.liveness(Role::Io).unwrap(), Liveness::Dead { .. })
    });
    let report = rt.cleanup_dead_nodes().unwrap();
    assert_eq!(report.removed.len(), 1, "{report:?}");
    assert_eq!(report.removed[0].role, Some(Role::Io));
    assert!(report.failed.is_empty());
    assert_eq!(rt.liveness(Role::Io).unwrap(), Liveness::Absent);
}
