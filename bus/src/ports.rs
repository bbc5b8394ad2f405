//! [`Bus`]: one iceoryx2 node per process plus typed, correctly configured ports.

use core::fmt::Debug;
use core::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::server::Server as IoxServer;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::attribute::{AttributeKey, AttributeValue};
use iceoryx2::service::builder::Builder as ServiceBuilder;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use crate::contract::*;
use crate::error::{BusError, PortError, SeenContract};
use crate::names::{Instance, Role, ServiceNames};
use crate::service::RtIpc;

/// The node type of every nanotrack process.
pub type BusNode = Node<RtIpc>;
/// Raw iceoryx2 client of the mode service.
pub type ModeClient = iceoryx2::port::client::Client<RtIpc, ModeRequest, (), ModeResponse, ()>;
/// Raw iceoryx2 server of the mode service (owned by rt-loop).
pub type ModeServer = IoxServer<RtIpc, ModeRequest, (), ModeResponse, ()>;
/// A mode request received by the [`ModeServer`], to be answered (it can be kept past the
/// receive: rt-loop answers a design request when its proof is done).
pub type ModeActiveRequest =
    iceoryx2::active_request::ActiveRequest<RtIpc, ModeRequest, (), ModeResponse, ()>;
/// Raw iceoryx2 client of the results service `analysis`.
pub type AnalysisClient =
    iceoryx2::port::client::Client<RtIpc, AnalysisRequest, (), AnalysisResponse, ()>;
/// Raw iceoryx2 server of the results service `analysis` (owned by the live analyzer).
pub type AnalysisServer = IoxServer<RtIpc, AnalysisRequest, (), AnalysisResponse, ()>;

/// Quality of service of one publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late-joining subscriber receives.
    pub history: usize,
    /// Subscriber queue depth.
    pub buffer: usize,
    /// Samples a publisher may hold loaned at once.
    pub max_loaned: usize,
    /// Samples a subscriber may hold at once.
    pub max_borrowed: usize,
    /// When a queue is full the oldest sample is replaced: the writer never blocks.
    pub safe_overflow: bool,
    /// Publishers (1 = a second writer is refused).
    pub max_publishers: usize,
    /// Subscribers.
    pub max_subscribers: usize,
    /// Nodes that may open the service.
    pub max_nodes: usize,
}

/// Depth of the controller's sensor queue: 2048 samples (102 ms at 20 kHz), more than
/// rt-loop's default sensor-loss trip time (2000 periods). A controller that was
/// descheduled finds every sample it missed still queued and runs its difference
/// equations over all of them in order (see rt-loop's task): skipping samples would
/// leave the peak filters' resonators (eq. 11) out of phase with the disturbance.
pub const SENSOR_QUEUE_DEPTH: usize = 2048;

/// `sensor`: every sample counts (the controller catches up after a stall, oldest
/// first); a subscriber that falls more than [`SENSOR_QUEUE_DEPTH`] behind loses the
/// oldest samples (a gap in `seq`), the I/O process never blocks.
pub const QOS_SENSOR: Qos = Qos {
    history: 0,
    buffer: SENSOR_QUEUE_DEPTH,
    max_loaned: 2,
    max_borrowed: 2,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// `command`: only the latest answer matters.
pub const QOS_LATEST: Qos = Qos {
    history: 0,
    buffer: 2,
    max_loaned: 2,
    max_borrowed: 2,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// `telemetry`: 1000 batches = 1 s at one batch per ms, so an analyzer polling every few ms
/// (or stalling for up to a second) loses nothing; beyond that the oldest batches are
/// overwritten, the publisher never blocks.
pub const QOS_TELEMETRY: Qos = Qos {
    history: 0,
    buffer: 1000,
    max_loaned: 2,
    max_borrowed: 4,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 4,
    max_nodes: 16,
};

/// `status/*`: heartbeats; a late joiner immediately gets the last one.
pub const QOS_STATUS: Qos = Qos {
    history: 1,
    buffer: 4,
    max_loaned: 2,
    max_borrowed: 2,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// `events`: rare (stalls, trips, mode changes); a late joiner gets the last 64, a reader
/// polling every 100 ms loses nothing below 10 000 events per second.
pub const QOS_EVENTS: Qos = Qos {
    history: 64,
    buffer: 1024,
    max_loaned: 2,
    max_borrowed: 4,
    safe_overflow: true,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// `timing/rt-loop`: rt-loop's HDR interval histograms, four messages a second (one per
/// histogram name of a 1 s interval). A late joiner gets the newest interval's four
/// (history 4); a queue of 32 holds 8 s of them, far beyond any reader's poll gap, and the
/// oldest are replaced beyond that: the control thread that publishes never blocks. The
/// payload is 8 296 bytes, so the publisher's data segment is about 2.4 MB.
/// The port limits are the events' (one publisher, eight readers).
pub const QOS_TIMING_HISTOGRAMS: Qos = Qos {
    history: 4,
    buffer: 32,
    ..QOS_EVENTS
};

/// Limits of one request-response service: the counterpart of [`Qos`]. Requests are
/// never overwritten; responses overflow, so a slow client never blocks the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReqResQos {
    /// Servers (1 = a second server is refused).
    pub max_servers: usize,
    /// Clients.
    pub max_clients: usize,
    /// Outstanding requests per client.
    pub max_active_requests_per_client: usize,
    /// Responses buffered per request.
    pub max_response_buffer: usize,
    /// Responses a client may hold borrowed per pending request (`None`: iceoryx2's
    /// default).
    pub max_borrowed_responses: Option<usize>,
    /// Responses the server may hold loaned per request (`None`: iceoryx2's default).
    pub max_loaned_responses: Option<usize>,
    /// Nodes that may open the service.
    pub max_nodes: usize,
}

/// The `mode` request-response service: one server (rt-loop), clients are the supervisor
/// and tools, four outstanding requests per client, two responses buffered per request.
pub const QOS_MODE: ReqResQos = ReqResQos {
    max_servers: 1,
    max_clients: 8,
    max_active_requests_per_client: 4,
    max_response_buffer: 2,
    max_borrowed_responses: None,
    max_loaned_responses: None,
    max_nodes: 16,
};

/// The `analysis` request-response service (results of the live analyzer): one server
/// (a second live analyzer in the same instance cannot serve), one request at a time per
/// client, one answer per request.
///
/// A response is [`AnalysisResponse`] (65 792 bytes). The server's response segment holds
/// `max_clients · 2 · max_active_requests_per_client · (max_response_buffer +
/// max_borrowed_responses + max_loaned_responses)` = 8 · 2 · 1 · 3 = 48 responses ≈ 3.2 MB
/// of shared memory; each client's request segment is a few hundred bytes.
pub const QOS_ANALYSIS: ReqResQos = ReqResQos {
    max_servers: 1,
    max_clients: 8,
    max_active_requests_per_client: 1,
    max_response_buffer: 1,
    max_borrowed_responses: Some(1),
    max_loaned_responses: Some(1),
    max_nodes: 16,
};

/// The server of a request-response service, with the loan limit of `qos`. Responding
/// never blocks: a response that finds a client's buffer full is discarded.
fn server_of<Req, Res>(
    service: &ReqResFactory<RtIpc, Req, (), Res, ()>,
    qos: &ReqResQos,
    name: &str,
) -> Result<IoxServer<RtIpc, Req, (), Res, ()>, BusError>
where
    Req: Debug + ZeroCopySend,
    Res: Debug + ZeroCopySend,
{
    let mut server = service.server_builder();
    if let Some(loaned) = qos.max_loaned_responses {
        server = server.max_loaned_responses_per_request(loaned);
    }
    server
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .create()
        .map_err(port_error(name, "server"))
}

/// Liveness of a role's node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Liveness {
    /// A live node has this role (pid if the node details were readable).
    Alive {
        /// Process id.
        pid: Option<i32>,
    },
    /// Only a dead node (process gone without cleaning up) has this role.
    Dead {
        /// Process id of the dead process.
        pid: Option<i32>,
    },
    /// No node has this role.
    Absent,
}

/// State of a node as seen by [`Bus::peers`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerState {
    /// Process alive.
    Alive,
    /// Process gone, resources stale.
    Dead,
    /// Not enough permissions to tell.
    Inaccessible,
    /// Inconsistent node resources.
    Undefined,
}

/// A node of this instance.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Peer {
    /// Full node name (`nanotrack/<instance>/<role>`).
    pub node_name: String,
    /// Parsed role.
    pub role: Option<Role>,
    /// Process id, if readable.
    pub pid: Option<i32>,
    /// State.
    pub state: PeerState,
}

/// Result of [`Bus::cleanup_dead_nodes`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CleanupReport {
    /// Dead nodes of this instance whose resources were removed.
    pub removed: Vec<Peer>,
    /// Dead nodes that could not be removed (with the reason).
    pub failed: Vec<(Peer, String)>,
}

/// One process's connection to a nanotrack instance.
///
/// Holds the iceoryx2 node (named `nanotrack/<instance>/<role>`); ports are created from it.
/// Like the ports, a `Bus` is neither `Send` nor `Sync`: the real-time thread opens its own.
#[derive(Debug)]
pub struct Bus {
    node: BusNode,
    instance: Instance,
    role: Role,
    names: ServiceNames,
}

impl Bus {
    /// Opens `instance` as `role` with the global iceoryx2 config.
    pub fn open(instance: &str, role: Role) -> Result<Bus, BusError> {
        Self::open_with_config(instance, role, Config::global_config())
    }

    /// Opens `instance` as `role` with `config`.
    ///
    /// iceoryx2's automatic clean-up of *all* dead nodes on node creation/destruction is
    /// switched off; instead the dead nodes of this instance (and only those) are cleaned up
    /// here, so a process restarted after a SIGKILL of itself or a peer can rejoin, and
    /// independent instances never touch each other.
    pub fn open_with_config(instance: &str, role: Role, config: &Config) -> Result<Bus, BusError> {
        let instance = Instance::new(instance).map_err(|reason| BusError::InvalidInstance {
            name: instance.to_owned(),
            reason,
        })?;
        let mut config = config.clone();
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;

        let node_name = instance.node_name(role);
        let node_err = |detail: String| BusError::Node {
            node: node_name.clone(),
            detail,
        };
        let name = NodeName::new(&node_name).map_err(|e| node_err(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .create::<RtIpc>()
            .map_err(|e| node_err(format!("{e:?}")))?;
        let names = instance.services();
        let bus = Bus {
            node,
            instance,
            role,
            names,
        };
        bus.cleanup_dead_nodes()?;
        Ok(bus)
    }

    /// The instance.
    pub fn instance(&self) -> &Instance {
        &self.instance
    }

    /// This process's role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The service names of the instance.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// The underlying iceoryx2 node (e.g. for `wait()` or event services).
    pub fn node(&self) -> &BusNode {
        &self.node
    }

    // ---- publish-subscribe -------------------------------------------------------------

    /// Publisher of sensor samples (I/O process).
    pub fn sensor_publisher(&self) -> Result<BusPublisher<SensorSample>, BusError> {
        self.publisher(&self.names.sensor, &QOS_SENSOR)
    }

    /// Subscriber of sensor samples (rt-loop, monitors).
    pub fn sensor_subscriber(&self) -> Result<BusSubscriber<SensorSample>, BusError> {
        self.subscriber(&self.names.sensor, &QOS_SENSOR)
    }

    /// Publisher of actuator commands (rt-loop).
    pub fn command_publisher(&self) -> Result<BusPublisher<ActuatorCommand>, BusError> {
        self.publisher(&self.names.command, &QOS_LATEST)
    }

    /// Subscriber of actuator commands (I/O process).
    pub fn command_subscriber(&self) -> Result<BusSubscriber<ActuatorCommand>, BusError> {
        self.subscriber(&self.names.command, &QOS_LATEST)
    }

    /// Publisher of telemetry batches (rt-loop).
    pub fn telemetry_publisher(&self) -> Result<BusPublisher<TelemetryBatch>, BusError> {
        self.publisher(&self.names.telemetry, &QOS_TELEMETRY)
    }

    /// Subscriber of telemetry batches (analyzer).
    pub fn telemetry_subscriber(&self) -> Result<BusSubscriber<TelemetryBatch>, BusError> {
        self.subscriber(&self.names.telemetry, &QOS_TELEMETRY)
    }

    /// Publisher of the rt-loop heartbeat.
    pub fn rt_status_publisher(&self) -> Result<BusPublisher<RtLoopStatus>, BusError> {
        self.publisher(&self.names.status_rt_loop, &QOS_STATUS)
    }

    /// Subscriber of the rt-loop heartbeat.
    pub fn rt_status_subscriber(&self) -> Result<BusSubscriber<RtLoopStatus>, BusError> {
        self.subscriber(&self.names.status_rt_loop, &QOS_STATUS)
    }

    /// Publisher of the I/O heartbeat.
    pub fn io_status_publisher(&self) -> Result<BusPublisher<IoStatus>, BusError> {
        self.publisher(&self.names.status_io, &QOS_STATUS)
    }

    /// Subscriber of the I/O heartbeat.
    pub fn io_status_subscriber(&self) -> Result<BusSubscriber<IoStatus>, BusError> {
        self.subscriber(&self.names.status_io, &QOS_STATUS)
    }

    /// Publisher of the loop's events (rt-loop).
    pub fn event_publisher(&self) -> Result<BusPublisher<LoopEvent>, BusError> {
        self.publisher(&self.names.events, &QOS_EVENTS)
    }

    /// Subscriber of the loop's events.
    pub fn event_subscriber(&self) -> Result<BusSubscriber<LoopEvent>, BusError> {
        self.subscriber(&self.names.events, &QOS_EVENTS)
    }

    /// Publisher of rt-loop's HDR interval histograms (rt-loop's control thread).
    pub fn timing_histogram_publisher(
        &self,
    ) -> Result<BusPublisher<TimingHistogramInterval>, BusError> {
        self.publisher(&self.names.timing_rt_loop, &QOS_TIMING_HISTOGRAMS)
    }

    /// Subscriber of rt-loop's HDR interval histograms (the analyzer's recordings).
    pub fn timing_histogram_subscriber(
        &self,
    ) -> Result<BusSubscriber<TimingHistogramInterval>, BusError> {
        self.subscriber(&self.names.timing_rt_loop, &QOS_TIMING_HISTOGRAMS)
    }

    fn publisher<T: Debug + Copy + ZeroCopySend>(
        &self,
        name: &str,
        qos: &Qos,
    ) -> Result<BusPublisher<T>, BusError> {
        let service = self.pubsub::<T>(name, qos)?;
        let inner = service
            .publisher_builder()
            .max_loaned_samples(qos.max_loaned)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .create()
            .map_err(port_error(name, "publisher"))?;
        Ok(BusPublisher {
            inner,
            service,
            ahead: LoanedAhead(core::cell::Cell::new(None)),
        })
    }

    fn subscriber<T: Debug + Copy + ZeroCopySend>(
        &self,
        name: &str,
        qos: &Qos,
    ) -> Result<BusSubscriber<T>, BusError> {
        let service = self.pubsub::<T>(name, qos)?;
        let inner = service
            .subscriber_builder()
            .buffer_size(qos.buffer)
            .create()
            .map_err(port_error(name, "subscriber"))?;
        Ok(BusSubscriber { inner, service })
    }

    /// Opens (or creates) a publish-subscribe service of this instance with the contract
    /// check and the check that an existing service has exactly the limits of `qos`. Public so
    /// that tests and tools can open a service with custom settings.
    pub fn pubsub<T: Debug + ZeroCopySend>(
        &self,
        name: &str,
        qos: &Qos,
    ) -> Result<PubSubFactory<RtIpc, T, ()>, BusError> {
        let service = self.open_checked(name, MessagingPattern::PublishSubscribe, |builder| {
            builder
                .publish_subscribe::<T>()
                .history_size(qos.history)
                .subscriber_max_buffer_size(qos.buffer)
                .subscriber_max_borrowed_samples(qos.max_borrowed)
                .enable_safe_overflow(qos.safe_overflow)
                .max_publishers(qos.max_publishers)
                .max_subscribers(qos.max_subscribers)
                .max_nodes(qos.max_nodes)
                .open_or_create_with_attributes(&contract_verifier())
        })?;
        // iceoryx2 opens an existing service that allows *at least* what is asked; the
        // set's services allow exactly the contract's limits, so anything else was created
        // by someone else (e.g. with two publishers: a second writer beside the set's).
        // The payload type (name with the contract version, size, alignment) is checked
        // by iceoryx2 itself.
        let c = service.static_config();
        check_limits(
            name,
            &[
                ("max_publishers", qos.max_publishers, c.max_publishers()),
                ("max_subscribers", qos.max_subscribers, c.max_subscribers()),
                ("max_nodes", qos.max_nodes, c.max_nodes()),
                ("history_size", qos.history, c.history_size()),
                (
                    "subscriber_max_buffer_size",
                    qos.buffer,
                    c.subscriber_max_buffer_size(),
                ),
                (
                    "subscriber_max_borrowed_samples",
                    qos.max_borrowed,
                    c.subscriber_max_borrowed_samples(),
                ),
            ],
        )?;
        Ok(service)
    }

    /// Opens (or creates) the service `name` of this instance with `open`, which configures
    /// iceoryx2's builder and opens: refused first if an existing service of `pattern`
    /// carries another contract version, and an open that fails is reported as that
    /// mismatch when it is one (a service created meanwhile), else as the service's error.
    /// The callers check the limits of what was opened.
    fn open_checked<S, E: Debug>(
        &self,
        name: &str,
        pattern: MessagingPattern,
        open: impl FnOnce(ServiceBuilder<RtIpc>) -> Result<S, E>,
    ) -> Result<S, BusError> {
        let service_name = service_name(name)?;
        check_contract(&service_name, pattern, self.node.config())?;
        open(self.node.service_builder(&service_name))
            .map_err(|e| open_failure(&service_name, pattern, self.node.config(), format!("{e:?}")))
    }

    // ---- request-response --------------------------------------------------------------

    /// Opens (or creates) a request-response service with the contract
    /// check and the QoS of [`ReqResQos`]: requests are never overwritten,
    /// responses overflow (a slow client never blocks the server).
    fn request_response_service<Req, Res>(
        &self,
        name: &str,
        qos: &ReqResQos,
    ) -> Result<ReqResFactory<RtIpc, Req, (), Res, ()>, BusError>
    where
        Req: Debug + ZeroCopySend,
        Res: Debug + ZeroCopySend,
    {
        let service = self.open_checked(name, MessagingPattern::RequestResponse, |builder| {
            let mut builder = builder
                .request_response::<Req, Res>()
                .max_servers(qos.max_servers)
                .max_clients(qos.max_clients)
                .max_active_requests_per_client(qos.max_active_requests_per_client)
                .max_response_buffer_size(qos.max_response_buffer)
                .max_nodes(qos.max_nodes)
                .enable_safe_overflow_for_requests(false)
                .enable_safe_overflow_for_responses(true)
                .enable_fire_and_forget_requests(false);
            if let Some(borrowed) = qos.max_borrowed_responses {
                builder = builder.max_borrowed_responses_per_pending_response(borrowed);
            }
            builder.open_or_create_with_attributes(&contract_verifier())
        })?;
        // As for publish-subscribe: exactly the contract's limits (one server).
        let c = service.static_config();
        let mut limits = vec![
            ("max_servers", qos.max_servers, c.max_servers()),
            ("max_clients", qos.max_clients, c.max_clients()),
            (
                "max_active_requests_per_client",
                qos.max_active_requests_per_client,
                c.max_active_requests_per_client(),
            ),
            (
                "max_response_buffer_size",
                qos.max_response_buffer,
                c.max_response_buffer_size(),
            ),
            ("max_nodes", qos.max_nodes, c.max_nodes()),
        ];
        if let Some(borrowed) = qos.max_borrowed_responses {
            limits.push((
                "max_borrowed_responses_per_pending_response",
                borrowed,
                c.max_borrowed_responses_per_pending_response(),
            ));
        }
        check_limits(name, &limits)?;
        Ok(service)
    }

    /// The mode service (request-response).
    pub fn mode_service(
        &self,
    ) -> Result<ReqResFactory<RtIpc, ModeRequest, (), ModeResponse, ()>, BusError> {
        self.request_response_service(&self.names.mode, &QOS_MODE)
    }

    /// Server of the mode service (rt-loop). Responding never blocks.
    pub fn mode_server(&self) -> Result<ModeServer, BusError> {
        server_of(&self.mode_service()?, &QOS_MODE, &self.names.mode)
    }

    /// Client of the mode service (supervisor, tools).
    pub fn mode_client(&self) -> Result<ModeClient, BusError> {
        self.mode_service()?
            .client_builder()
            .create()
            .map_err(port_error(&self.names.mode, "client"))
    }

    /// The results service `nanotrack/<instance>/analysis` (request-response; see
    /// [`QOS_ANALYSIS`]).
    pub fn analysis_service(
        &self,
    ) -> Result<ReqResFactory<RtIpc, AnalysisRequest, (), AnalysisResponse, ()>, BusError> {
        self.request_response_service(&self.instance.analysis_service_name(), &QOS_ANALYSIS)
    }

    /// Server of the results service (the live analyzer). Responding never blocks.
    pub fn analysis_server(&self) -> Result<AnalysisServer, BusError> {
        server_of(
            &self.analysis_service()?,
            &QOS_ANALYSIS,
            &self.instance.analysis_service_name(),
        )
    }

    /// Client of the results service (supervisor, tools).
    pub fn analysis_client(&self) -> Result<AnalysisClient, BusError> {
        self.analysis_service()?
            .client_builder()
            .create()
            .map_err(port_error(&self.instance.analysis_service_name(), "client"))
    }

    // ---- liveness ----------------------------------------------------------------------

    /// All nodes of this instance.
    pub fn peers(&self) -> Result<Vec<Peer>, BusError> {
        let mut peers = Vec::new();
        list_instance_nodes(&self.instance, self.node.config(), |peer, _| {
            peers.push(peer);
        })?;
        Ok(peers)
    }

    /// Whether a node of `role` is alive in this instance (a live node wins over a dead one).
    pub fn liveness(&self, role: Role) -> Result<Liveness, BusError> {
        let mut result = Liveness::Absent;
        for p in self.peers()?.into_iter().filter(|p| p.role == Some(role)) {
            match p.state {
                PeerState::Alive => return Ok(Liveness::Alive { pid: p.pid }),
                PeerState::Dead => result = Liveness::Dead { pid: p.pid },
                _ => {}
            }
        }
        Ok(result)
    }

    /// Removes the stale resources of every dead node of this instance (ports, connections,
    /// node files), so that e.g. a restarted publisher fits into `max_publishers` again.
    /// Nodes of other instances are left alone.
    pub fn cleanup_dead_nodes(&self) -> Result<CleanupReport, BusError> {
        let mut report = CleanupReport::default();
        list_instance_nodes(&self.instance, self.node.config(), |peer, state| {
            if let NodeState::Dead(view) = state {
                match view.blocking_remove_stale_resources(Duration::from_millis(500)) {
                    Ok(()) => report.removed.push(peer),
                    Err(e) => report.failed.push((peer, format!("{e:?}"))),
                }
            }
        })?;
        Ok(report)
    }
}

fn list_instance_nodes(
    instance: &Instance,
    config: &Config,
    mut f: impl FnMut(Peer, NodeState<RtIpc>),
) -> Result<(), BusError> {
    let prefix = format!("{}/{}/", crate::names::NAME_PREFIX, instance.as_str());
    Node::<RtIpc>::list(config, |state| {
        let (details, peer_state) = match &state {
            NodeState::Alive(v) => (v.details().clone(), PeerState::Alive),
            NodeState::Dead(v) => (v.details().clone(), PeerState::Dead),
            NodeState::Inaccessible(_) => (None, PeerState::Inaccessible),
            NodeState::Undefined(_) => (None, PeerState::Undefined),
        };
        if let Some(d) = details {
            let name = d.name().as_str();
            if let Some(role) = name.strip_prefix(&prefix) {
                let peer = Peer {
                    node_name: name.to_owned(),
                    role: Role::from_name(role),
                    pid: Some(d.process_id().value()),
                    state: peer_state,
                };
                f(peer, state);
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| BusError::Nodes {
        detail: format!("{e:?}"),
    })
}

/// Refuses a service whose limits are not the contract's: `(limit, ours, theirs)`.
/// The error of a port of `service` (`port`: "publisher", "server", ...) that could not be
/// created.
fn port_error<E: Debug>(service: &str, port: &'static str) -> impl FnOnce(E) -> BusError {
    let service = service.to_owned();
    move |e| BusError::Port {
        service,
        port,
        detail: format!("{e:?}"),
    }
}

fn check_limits(service: &str, limits: &[(&'static str, usize, usize)]) -> Result<(), BusError> {
    match limits.iter().find(|(_, ours, theirs)| ours != theirs) {
        Some(&(limit, ours, theirs)) => Err(BusError::LimitMismatch {
            service: service.to_owned(),
            limit,
            ours,
            theirs,
        }),
        None => Ok(()),
    }
}

fn service_name(name: &str) -> Result<ServiceName, BusError> {
    ServiceName::new(name).map_err(|e| BusError::Service {
        service: name.to_owned(),
        detail: format!("invalid service name: {e:?}"),
    })
}

fn contract_key() -> AttributeKey {
    AttributeKey::try_from(CONTRACT_ATTRIBUTE_KEY).expect("constant key is valid")
}

fn contract_verifier() -> AttributeVerifier {
    let value = AttributeValue::try_from(CONTRACT_VERSION.to_string().as_str())
        .expect("a decimal number is a valid attribute value");
    AttributeVerifier::new()
        .require(&contract_key(), &value)
        .expect("one attribute fits")
}

/// The contract advertised by an existing service, `None` if the service does not exist.
pub fn existing_contract(
    name: &ServiceName,
    pattern: MessagingPattern,
    config: &Config,
) -> Result<Option<SeenContract>, BusError> {
    let details = RtIpc::details(name, config, pattern).map_err(|e| BusError::Service {
        service: name.as_str().to_owned(),
        detail: format!("cannot read service details: {e:?}"),
    })?;
    let Some(details) = details else {
        return Ok(None);
    };
    let key = contract_key();
    let seen = details
        .static_details
        .attributes()
        .iter()
        .find(|a| *a.key() == key)
        .map(|a| {
            let text = a.value().to_string();
            match text.parse::<u32>() {
                Ok(v) => SeenContract::Version(v),
                Err(_) => SeenContract::Unparsable(text),
            }
        })
        .unwrap_or(SeenContract::Missing);
    Ok(Some(seen))
}

fn check_contract(
    name: &ServiceName,
    pattern: MessagingPattern,
    config: &Config,
) -> Result<(), BusError> {
    match existing_contract(name, pattern, config)? {
        None => Ok(()),
        Some(SeenContract::Version(v)) if v == CONTRACT_VERSION => Ok(()),
        Some(theirs) => Err(BusError::ContractMismatch {
            service: name.as_str().to_owned(),
            ours: CONTRACT_VERSION,
            theirs,
        }),
    }
}

/// Maps an open failure; if the service turned out to carry another contract (e.g. it was
/// created concurrently by another binary) that is reported instead of iceoryx2's generic error.
fn open_failure(
    name: &ServiceName,
    pattern: MessagingPattern,
    config: &Config,
    detail: String,
) -> BusError {
    match check_contract(name, pattern, config) {
        Err(e @ BusError::ContractMismatch { .. }) => e,
        _ => BusError::Service {
            service: name.as_str().to_owned(),
            detail,
        },
    }
}

/// Typed publisher. `publish` does not allocate after the first call on this thread (see
/// [`crate::service`]).
#[derive(Debug)]
pub struct BusPublisher<T: Debug + Copy + ZeroCopySend + 'static> {
    inner: IoxPublisher<RtIpc, T, ()>,
    service: PubSubFactory<RtIpc, T, ()>,
    ahead: LoanedAhead<T>,
}

/// A chunk loaned before it is needed ([`BusPublisher::loan_ahead`]).
struct LoanedAhead<T: Debug + Copy + ZeroCopySend + 'static>(
    core::cell::Cell<Option<SampleMutUninit<RtIpc, core::mem::MaybeUninit<T>, ()>>>,
);

impl<T: Debug + Copy + ZeroCopySend + 'static> Debug for LoanedAhead<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let held = self.0.take();
        let text = if held.is_some() { "one chunk" } else { "none" };
        self.0.set(held);
        f.write_str(text)
    }
}

impl<T: Debug + Copy + ZeroCopySend + 'static> BusPublisher<T> {
    /// Copies `value` into shared memory and delivers it; returns the number of subscribers
    /// reached. Never blocks (overflow replaces the oldest queued sample).
    pub fn publish(&self, value: T) -> Result<usize, PortError> {
        Ok(self.loaned()?.write_payload(value).send()?)
    }

    /// Writes `init` into the loaned shared-memory sample, lets `fill` modify it in place,
    /// then delivers it.
    pub fn publish_with(&self, init: T, fill: impl FnOnce(&mut T)) -> Result<usize, PortError> {
        let mut sample = self.loaned()?.write_payload(init);
        fill(sample.payload_mut());
        Ok(sample.send()?)
    }

    /// Loans the chunk the next publish fills, now. A loan is the largest part of a
    /// publish (about 0.4 µs of the 0.65 µs on this machine class: the pool allocator,
    /// reclaiming the chunks subscribers returned, the sample's bookkeeping); loaned
    /// right after a publish, it is off the path from a tick (or a received sample) to
    /// the next sample (or command) leaving, which is the loop's round trip
    /// (BENCHMARKS.md, the round trip taken apart). Holds one of the publisher's
    /// loans until then; a second call keeps the chunk it holds. Does not allocate
    /// (see [`crate::service`]).
    pub fn loan_ahead(&self) -> Result<(), PortError> {
        let held = match self.ahead.0.take() {
            Some(sample) => sample,
            None => self.inner.loan_uninit()?,
        };
        self.ahead.0.set(Some(held));
        Ok(())
    }

    /// The chunk loaned ahead, or a new loan.
    fn loaned(&self) -> Result<SampleMutUninit<RtIpc, core::mem::MaybeUninit<T>, ()>, PortError> {
        match self.ahead.0.take() {
            Some(sample) => Ok(sample),
            None => Ok(self.inner.loan_uninit()?),
        }
    }

    /// Connects to subscribers that joined since the last publish and hands them the history.
    /// `publish` does this implicitly; calling it outside the real-time loop keeps the
    /// connection set-up (which allocates and maps shared memory) off the next cycle.
    pub fn update_connections(&self) -> Result<(), BusError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.inner.update_connections().map_err(|e| BusError::Port {
            service: self.service.name().as_str().to_owned(),
            port: "publisher",
            detail: format!("update_connections: {e:?}"),
        })
    }

    /// The raw iceoryx2 publisher.
    pub fn inner(&self) -> &IoxPublisher<RtIpc, T, ()> {
        &self.inner
    }

    /// The service the publisher belongs to.
    pub fn service(&self) -> &PubSubFactory<RtIpc, T, ()> {
        &self.service
    }
}

/// Typed subscriber. Receiving does not allocate.
#[derive(Debug)]
pub struct BusSubscriber<T: Debug + Copy + ZeroCopySend + 'static> {
    inner: IoxSubscriber<RtIpc, T, ()>,
    service: PubSubFactory<RtIpc, T, ()>,
}

impl<T: Debug + Copy + ZeroCopySend + 'static> BusSubscriber<T> {
    /// The oldest queued sample, copied out.
    pub fn receive(&self) -> Result<Option<T>, PortError> {
        Ok(self.inner.receive()?.map(|s| *s.payload()))
    }

    /// Drains the queue and returns the newest sample together with the number of older
    /// samples that were skipped.
    pub fn receive_latest(&self) -> Result<Option<(T, usize)>, PortError> {
        let mut latest = None;
        let mut skipped = 0;
        while let Some(s) = self.inner.receive()? {
            if latest.is_some() {
                skipped += 1;
            }
            latest = Some(*s.payload());
        }
        Ok(latest.map(|v| (v, skipped)))
    }

    /// Calls `f` for every queued sample, oldest first; returns how many there were.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<usize, PortError> {
        let mut n = 0;
        while let Some(s) = self.inner.receive()? {
            f(s.payload());
            n += 1;
        }
        Ok(n)
    }

    /// The raw iceoryx2 subscriber.
    pub fn inner(&self) -> &IoxSubscriber<RtIpc, T, ()> {
        &self.inner
    }

    /// The service the subscriber belongs to.
    pub fn service(&self) -> &PubSubFactory<RtIpc, T, ()> {
        &self.service
    }
}
