//! Binaries built against different contract versions refuse to connect, and say so with both
//! version numbers. The "other binary" is simulated by creating the services with plain
//! iceoryx2 and a different `nanotrack.contract` attribute.

use bus::iceoryx2::prelude::*;
use bus::iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use bus::*;
use testkit::unique_instance;

fn foreign_node() -> Node<ipc::Service> {
    NodeBuilder::new().create::<ipc::Service>().unwrap()
}

fn contract_attr(version: &str) -> AttributeSpecifier {
    AttributeSpecifier::new()
        .define(
            &AttributeKey::try_from(CONTRACT_ATTRIBUTE_KEY).unwrap(),
            &AttributeValue::try_from(version).unwrap(),
        )
        .unwrap()
}

#[test]
fn older_running_set_is_detected_with_both_versions() {
    let instance = unique_instance("cv");
    let names = Instance::new(&instance).unwrap().services();
    let theirs = CONTRACT_VERSION + 1;
    let node = foreign_node();
    let _foreign = node
        .service_builder(&ServiceName::new(&names.sensor).unwrap())
        .publish_subscribe::<SensorSample>()
        .create_with_attributes(&contract_attr(&theirs.to_string()))
        .unwrap();

    let bus = Bus::open(&instance, Role::RtLoop).unwrap();
    let err = bus.sensor_subscriber().unwrap_err();
    let msg = err.to_string();
    assert_eq!(
        err,
        BusError::ContractMismatch {
            service: names.sensor.clone(),
            ours: CONTRACT_VERSION,
            theirs: SeenContract::Version(theirs),
        }
    );
    assert_eq!(
        msg,
        format!(
            "contract version mismatch on service {}: this binary speaks v{CONTRACT_VERSION}, the running set speaks v{theirs}",
            names.sensor
        )
    );
    println!("{msg}");

    // services that the other binary did not create are unaffected
    bus.command_subscriber().unwrap();
}

#[test]
fn mismatch_on_request_response_service() {
    let instance = unique_instance("cr");
    let names = Instance::new(&instance).unwrap().services();
    let node = foreign_node();
    let _foreign = node
        .service_builder(&ServiceName::new(&names.mode).unwrap())
        .request_response::<ModeRequest, ModeResponse>()
        .create_with_attributes(&contract_attr("0"))
        .unwrap();
    let bus = Bus::open(&instance, Role::Supervisor).unwrap();
    let msg = bus.mode_client().unwrap_err().to_string();
    assert!(
        msg.contains(&format!("this binary speaks v{CONTRACT_VERSION}"))
            && msg.contains("the running set speaks v0")
            && msg.contains(&names.mode),
        "{msg}"
    );
}

#[test]
fn service_without_contract_attribute_is_refused() {
    let instance = unique_instance("cm");
    let names = Instance::new(&instance).unwrap().services();
    let node = foreign_node();
    let _foreign = node
        .service_builder(&ServiceName::new(&names.telemetry).unwrap())
        .publish_subscribe::<TelemetryBatch>()
        .create()
        .unwrap();
    let bus = Bus::open(&instance, Role::Analyzer).unwrap();
    let err = bus.telemetry_subscriber().unwrap_err();
    assert!(
        matches!(
            err,
            BusError::ContractMismatch {
                theirs: SeenContract::Missing,
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("carries no contract version"),
        "{err}"
    );
}

/// Second line of defence: even with a matching attribute, iceoryx2 refuses a payload whose
/// type name carries another version suffix (or whose layout differs).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("nanotrack.SensorSample.v999")]
#[repr(C)]
struct FutureSensorSample {
    seq: u64,
    sample_time_ns: u64,
    published_ns: u64,
    distance_um: f64,
    applied_current_a: f64,
    applied_command_seq: u64,
    flags: u32,
    _reserved: u32,
}

#[test]
fn iceoryx2_refuses_a_type_name_of_another_version() {
    let instance = unique_instance("ct");
    let names = Instance::new(&instance).unwrap().services();
    let node = foreign_node();
    let _foreign = node
        .service_builder(&ServiceName::new(&names.sensor).unwrap())
        .publish_subscribe::<FutureSensorSample>()
        .create_with_attributes(&contract_attr(&CONTRACT_VERSION.to_string()))
        .unwrap();
    let bus = Bus::open(&instance, Role::RtLoop).unwrap();
    let err = bus.sensor_subscriber().unwrap_err();
    assert!(matches!(err, BusError::Service { .. }), "{err}");
    assert!(err.to_string().contains("IncompatibleTypes"), "{err}");
}

#[test]
fn same_version_connects() {
    let instance = unique_instance("cs");
    let names = Instance::new(&instance).unwrap().services();
    let node = foreign_node();
    let foreign = node
        .service_builder(&ServiceName::new(&names.sensor).unwrap())
        .publish_subscribe::<SensorSample>()
        .history_size(QOS_SENSOR.history)
        .subscriber_max_buffer_size(QOS_SENSOR.buffer)
        .subscriber_max_borrowed_samples(QOS_SENSOR.max_borrowed)
        .enable_safe_overflow(true)
        .max_publishers(QOS_SENSOR.max_publishers)
        .max_subscribers(QOS_SENSOR.max_subscribers)
        .max_nodes(QOS_SENSOR.max_nodes)
        .create_with_attributes(&contract_attr(&CONTRACT_VERSION.to_string()))
        .unwrap();
    let bus = Bus::open(&instance, Role::RtLoop).unwrap();
    let rx = bus.sensor_subscriber().unwrap();
    let tx = foreign.publisher_builder().create().unwrap();
    tx.send_copy(SensorSample {
        seq: 5,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(rx.receive().unwrap().unwrap().seq, 5);
}
