//! The two transports of the ping-pong: stock iceoryx2 publish-subscribe and
//! a Unix domain stream socket, both polled without blocking (busy-polled like
//! plant-sim and rt-loop poll their subscribers).

use crate::codec::{
    COMMAND_BYTES, SAMPLE_BYTES, decode_command, decode_sample, encode_command, encode_sample,
};
use bus::iceoryx2::port::publisher::Publisher;
use bus::iceoryx2::port::subscriber::Subscriber;
use bus::iceoryx2::prelude::*;
use bus::iceoryx2::service::port_factory::PortFactory as _;
use bus::iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use bus::{ActuatorCommand, Qos, SensorSample};
use std::io::{ErrorKind, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Which transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Transport {
    /// Stock iceoryx2 (`ipc::Service`), the services configured as nanotrack's
    /// bus configures its sensor and command services (history 0, buffer 2,
    /// safe overflow).
    Iceoryx2,
    /// Stock iceoryx2 with the bus's own limits (`bus::QOS_SENSOR` and
    /// `bus::QOS_LATEST`: the sensor queue 2048 deep, up to 8 subscribers and 16
    /// nodes): what the transport costs with the set's service settings.
    Iceoryx2BusQos,
    /// A Unix domain stream socket, non-blocking, each payload written as
    /// bytes, busy-polled on both sides (the same loop as iceoryx2's).
    Uds,
    /// The same socket, but the pong waits for each sample in `poll(2)`, as
    /// an event loop written without busy-polling does (the kernel wakes it).
    UdsBlocking,
}

impl Transport {
    /// Stage name of the ping-pong over this transport.
    pub fn stage(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2_raw",
            Transport::Iceoryx2BusQos => "iceoryx2_bus_qos",
            Transport::Uds => "uds",
            Transport::UdsBlocking => "uds_blocking",
        }
    }

    /// The `--transport` value.
    pub fn arg(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Iceoryx2BusQos => "iceoryx2-bus-qos",
            Transport::Uds => "uds",
            Transport::UdsBlocking => "uds-blocking",
        }
    }

    /// The limits of the iceoryx2 services: the bus's (`Some`) or the stock ones.
    pub fn bus_qos(self) -> Option<(Qos, Qos)> {
        (self == Transport::Iceoryx2BusQos).then_some((bus::QOS_SENSOR, bus::QOS_LATEST))
    }
}

/// The ping (I/O process) side: sends samples, receives commands.
pub trait PingEnd {
    /// Sends one sample; `false` if the transport refused it.
    fn send(&mut self, sample: &SensorSample) -> bool;
    /// The next received command, if any (never blocks).
    fn recv(&mut self) -> Option<ActuatorCommand>;
}

/// The pong (controller) side: receives samples, sends commands.
pub trait PongEnd {
    /// The next received sample, if any (never blocks).
    fn recv(&mut self) -> Option<SensorSample>;
    /// Sends one command; `false` if the transport refused it.
    fn send(&mut self, command: &ActuatorCommand) -> bool;
    /// The peer has gone (socket closed).
    fn peer_gone(&self) -> bool {
        false
    }
    /// Blocks until a sample may be there or `timeout_ms` passed (a
    /// busy-polled transport returns at once).
    fn wait_readable(&mut self, _timeout_ms: i32) {}
}

// ---- iceoryx2 ---------------------------------------------------------------------------

type Factory<T> = PortFactory<ipc::Service, T, ()>;

/// Opens (creates) `name`: stock limits with a queue of 2 (`qos` `None`), or the bus's.
fn open_service<T>(
    node: &Node<ipc::Service>,
    name: &str,
    qos: Option<&Qos>,
) -> Result<Factory<T>, String>
where
    T: core::fmt::Debug + ZeroCopySend + 'static,
{
    let service_name =
        ServiceName::new(name).map_err(|e| format!("service name {name:?}: {e:?}"))?;
    let builder = node.service_builder(&service_name).publish_subscribe::<T>();
    let builder = match qos {
        None => builder
            .history_size(0)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(2)
            .enable_safe_overflow(true),
        Some(q) => builder
            .history_size(q.history)
            .subscriber_max_buffer_size(q.buffer)
            .subscriber_max_borrowed_samples(q.max_borrowed)
            .enable_safe_overflow(q.safe_overflow)
            .max_publishers(q.max_publishers)
            .max_subscribers(q.max_subscribers)
            .max_nodes(q.max_nodes),
    };
    builder
        .open_or_create()
        .map_err(|e| format!("iceoryx2 service {name}: {e:?}"))
}

fn service_names(endpoint: &str) -> (String, String) {
    (
        format!("nanotrack-bench/{endpoint}/sensor"),
        format!("nanotrack-bench/{endpoint}/command"),
    )
}

/// One end of the iceoryx2 ping-pong: publishes `Out`, subscribes to `In`.
pub struct IoxEnd<Out, In>
where
    Out: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    In: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    publisher: Publisher<ipc::Service, Out, ()>,
    subscriber: Subscriber<ipc::Service, In, ()>,
    out_service: Factory<Out>,
    in_service: Factory<In>,
    _node: Node<ipc::Service>,
}

impl<Out, In> core::fmt::Debug for IoxEnd<Out, In>
where
    Out: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    In: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("IoxEnd").finish_non_exhaustive()
    }
}

impl<Out, In> IoxEnd<Out, In>
where
    Out: core::fmt::Debug + ZeroCopySend + Copy + 'static,
    In: core::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    fn open(out_name: &str, in_name: &str, qos: Option<(&Qos, &Qos)>) -> Result<Self, String> {
        let node = NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| format!("iceoryx2 node: {e:?}"))?;
        let out_service = open_service::<Out>(&node, out_name, qos.map(|q| q.0))?;
        let in_service = open_service::<In>(&node, in_name, qos.map(|q| q.1))?;
        let publisher = out_service
            .publisher_builder()
            .max_loaned_samples(qos.map_or(2, |q| q.0.max_loaned))
            .create()
            .map_err(|e| format!("iceoryx2 publisher {out_name}: {e:?}"))?;
        let subscriber = in_service
            .subscriber_builder()
            .create()
            .map_err(|e| format!("iceoryx2 subscriber {in_name}: {e:?}"))?;
        Ok(Self {
            publisher,
            subscriber,
            out_service,
            in_service,
            _node: node,
        })
    }

    fn send_value(&mut self, v: Out) -> bool {
        self.publisher.send_copy(v).is_ok()
    }

    fn recv_value(&mut self) -> Option<In> {
        match self.subscriber.receive() {
            Ok(Some(sample)) => Some(*sample.payload()),
            _ => None,
        }
    }
}

/// The ping side over iceoryx2.
pub type IoxPing = IoxEnd<SensorSample, ActuatorCommand>;
/// The pong side over iceoryx2.
pub type IoxPong = IoxEnd<ActuatorCommand, SensorSample>;

impl IoxPing {
    /// Opens (creates) the services of `endpoint` and the ping's ports.
    /// `qos`: the sensor's and the command's limits (`None`: stock).
    pub fn create(endpoint: &str, qos: Option<(Qos, Qos)>) -> Result<Self, String> {
        let (sensor, command) = service_names(endpoint);
        Self::open(&sensor, &command, qos.as_ref().map(|(s, c)| (s, c)))
    }

    /// Waits until the pong's ports are connected.
    pub fn wait_connected(&self, timeout: Duration) -> Result<(), String> {
        let t0 = Instant::now();
        // The own command publisher does not exist here: one peer publisher suffices.
        while !(self.out_service.dynamic_config().number_of_subscribers() >= 1
            && self.in_service.dynamic_config().number_of_publishers() >= 1)
        {
            if t0.elapsed() > timeout {
                return Err(format!("the pong did not connect within {timeout:?}"));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }
}

impl IoxPong {
    /// Opens the services of `endpoint` and the pong's ports.
    /// `qos` as the ping's: the sensor's and the command's limits.
    pub fn connect(endpoint: &str, qos: Option<(Qos, Qos)>) -> Result<Self, String> {
        let (sensor, command) = service_names(endpoint);
        Self::open(&command, &sensor, qos.as_ref().map(|(s, c)| (c, s)))
    }
}

impl PingEnd for IoxPing {
    #[inline]
    fn send(&mut self, sample: &SensorSample) -> bool {
        self.send_value(*sample)
    }
    #[inline]
    fn recv(&mut self) -> Option<ActuatorCommand> {
        self.recv_value()
    }
}

impl PongEnd for IoxPong {
    #[inline]
    fn recv(&mut self) -> Option<SensorSample> {
        self.recv_value()
    }
    #[inline]
    fn send(&mut self, command: &ActuatorCommand) -> bool {
        self.send_value(*command)
    }
}

// ---- Unix domain socket -------------------------------------------------------------------

/// A non-blocking Unix stream with the frame reassembly of fixed-size payloads.
#[derive(Debug)]
pub struct UdsEnd {
    stream: UnixStream,
    buf: [u8; 1024],
    have: usize,
    closed: bool,
    /// [`PongEnd::wait_readable`] blocks in `poll(2)`.
    wait_in_poll: bool,
    /// The socket file the ping side created (removed on drop).
    path: Option<PathBuf>,
}

impl UdsEnd {
    /// Ping side: binds `path` and returns the listener (accept with [`Self::accept`]).
    pub fn listen(path: &Path) -> Result<UnixListener, String> {
        let _ = std::fs::remove_file(path);
        let listener = UnixListener::bind(path).map_err(|e| format!("{}: {e}", path.display()))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(listener)
    }

    /// Ping side: accepts the pong's connection within `timeout`.
    pub fn accept(listener: &UnixListener, path: &Path, timeout: Duration) -> Result<Self, String> {
        let t0 = Instant::now();
        loop {
            match listener.accept() {
                Ok((stream, _)) => return Self::from_stream(stream, Some(path.to_path_buf())),
                Err(e) if e.kind() == ErrorKind::WouldBlock => {
                    if t0.elapsed() > timeout {
                        return Err(format!("the pong did not connect within {timeout:?}"));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => return Err(format!("accept on {}: {e}", path.display())),
            }
        }
    }

    /// Pong side: connects to `path`, retrying for `timeout`.
    pub fn connect(path: &Path, timeout: Duration) -> Result<Self, String> {
        let t0 = Instant::now();
        loop {
            match UnixStream::connect(path) {
                Ok(stream) => return Self::from_stream(stream, None),
                Err(e) if t0.elapsed() > timeout => {
                    return Err(format!("connect to {}: {e}", path.display()));
                }
                Err(_) => std::thread::sleep(Duration::from_millis(5)),
            }
        }
    }

    fn from_stream(stream: UnixStream, path: Option<PathBuf>) -> Result<Self, String> {
        stream
            .set_nonblocking(true)
            .map_err(|e| format!("socket: {e}"))?;
        Ok(Self {
            stream,
            buf: [0; 1024],
            have: 0,
            closed: false,
            wait_in_poll: false,
            path,
        })
    }

    /// Makes [`PongEnd::wait_readable`] block in `poll(2)`.
    pub fn wait_in_poll(mut self) -> Self {
        self.wait_in_poll = true;
        self
    }

    /// Writes all of `bytes`, retrying while the socket buffer is full.
    fn write_frame(&mut self, bytes: &[u8]) -> bool {
        let mut done = 0;
        while done < bytes.len() {
            match self.stream.write(&bytes[done..]) {
                Ok(0) => return false,
                Ok(n) => done += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => core::hint::spin_loop(),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => {
                    self.closed = true;
                    return false;
                }
            }
        }
        true
    }

    /// The next complete frame of `size` bytes, if one has arrived.
    fn read_frame(&mut self, size: usize) -> Option<[u8; 64]> {
        if self.have < size {
            match self.stream.read(&mut self.buf[self.have..]) {
                Ok(0) => self.closed = true,
                Ok(n) => self.have += n,
                Err(e) if e.kind() == ErrorKind::WouldBlock => {}
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(_) => self.closed = true,
            }
        }
        if self.have < size {
            return None;
        }
        let mut frame = [0u8; 64];
        frame[..size].copy_from_slice(&self.buf[..size]);
        self.buf.copy_within(size..self.have, 0);
        self.have -= size;
        Some(frame)
    }
}

impl Drop for UdsEnd {
    fn drop(&mut self) {
        if let Some(p) = &self.path {
            let _ = std::fs::remove_file(p);
        }
    }
}

impl PingEnd for UdsEnd {
    #[inline]
    fn send(&mut self, sample: &SensorSample) -> bool {
        self.write_frame(&encode_sample(sample))
    }
    #[inline]
    fn recv(&mut self) -> Option<ActuatorCommand> {
        self.read_frame(COMMAND_BYTES)
            .map(|f| decode_command(&f[..COMMAND_BYTES]))
    }
}

impl PongEnd for UdsEnd {
    #[inline]
    fn recv(&mut self) -> Option<SensorSample> {
        self.read_frame(SAMPLE_BYTES)
            .map(|f| decode_sample(&f[..SAMPLE_BYTES]))
    }
    #[inline]
    fn send(&mut self, command: &ActuatorCommand) -> bool {
        self.write_frame(&encode_command(command))
    }
    fn peer_gone(&self) -> bool {
        self.closed
    }
    fn wait_readable(&mut self, timeout_ms: i32) {
        if !self.wait_in_poll || self.have >= SAMPLE_BYTES {
            return;
        }
        use rustix::event::{PollFd, PollFlags, Timespec, poll};
        let mut fds = [PollFd::new(&self.stream, PollFlags::IN)];
        let timeout = Timespec {
            tv_sec: i64::from(timeout_ms / 1000),
            tv_nsec: i64::from(timeout_ms % 1000) * 1_000_000,
        };
        let _ = poll(&mut fds, (timeout_ms >= 0).then_some(&timeout));
    }
}
