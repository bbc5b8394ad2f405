//! The peer of `tests/liveness.rs`, a helper and not a test: joins the
//! instance given as the only argument as plant-sim, publishes one sample,
//! prints `READY <pid>`, then waits to be SIGKILLed (it exits by itself
//! after 120 s, so a failed test leaves no process behind for long).

use std::time::Duration;

use bus::{Bus, Role, SensorSample};

fn main() {
    let instance = std::env::args()
        .nth(1)
        .expect("usage: bus-liveness-peer INSTANCE");
    let bus = Bus::open(&instance, Role::Io).expect("open the bus as plant-sim");
    let tx = bus.sensor_publisher().expect("sensor publisher");
    tx.publish(SensorSample {
        seq: 1,
        ..Default::default()
    })
    .expect("publish");
    println!("READY {}", std::process::id());
    std::thread::sleep(Duration::from_secs(120));
}
