//! Fake peers on the bus for in-process tests: the I/O side and a tool, opened on one
//! instance beside the ports of the code under test.

use bus::{ActuatorCommand, Bus, BusPublisher, BusSubscriber, Role, SensorSample, TelemetryBatch};

/// The I/O side (sensor samples out, commands in) and a tool (telemetry in) of an
/// instance; their buses stay open as long as this lives.
#[derive(Debug)]
pub struct IoAndTool {
    /// Sensor samples out (the I/O side).
    pub sensor_out: BusPublisher<SensorSample>,
    /// Commands in (the I/O side).
    pub command_in: BusSubscriber<ActuatorCommand>,
    /// Telemetry in (a tool).
    pub telemetry_in: BusSubscriber<TelemetryBatch>,
    _buses: [Bus; 2],
}

impl IoAndTool {
    /// Opens both on `instance`.
    pub fn open(instance: &str) -> Self {
        let io = Bus::open(instance, Role::Io).unwrap();
        let tool = Bus::open(instance, Role::Tool).unwrap();
        Self {
            sensor_out: io.sensor_publisher().unwrap(),
            command_in: io.command_subscriber().unwrap(),
            telemetry_in: tool.telemetry_subscriber().unwrap(),
            _buses: [io, tool],
        }
    }
}
