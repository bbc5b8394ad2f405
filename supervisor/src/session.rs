//! [`Supervisor`]: one connection to an instance; sends guarded requests, reads the status.

use core::time::Duration;
use std::time::Instant;

use bus::iceoryx2::config::Config;
use bus::iceoryx2::node::{Node, NodeState, NodeView};
use bus::iceoryx2::prelude::CallbackProgression;
use bus::{
    Bus, BusError, BusSubscriber, Instance, IoStatus, Liveness, Mode, ModeClient, ModeResponse,
    PeerState, Role, RtIpc, RtLoopStatus,
};

use crate::guard;
use crate::request::{Ack, Refusal, RefusalCode, Request};
use crate::status::{ModeTracker, ProcessStatus, SystemStatus, conditions_or_refusal};

/// How long [`Supervisor::request`] waits for the rt-loop's answer.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(2);

/// How long a request waits for a live rt-loop's late heartbeat before it is refused as
/// not running (see `decision_status`).
pub const STALLED_HEARTBEAT_WAIT: Duration = Duration::from_secs(5);

/// How long a request with tracking peak filters may take to be answered: rt-loop proves
/// the loop at every point of each filter's range first.
pub const TRACKING_PROOF_TIMEOUT: Duration = Duration::from_secs(15);

/// Why [`Supervisor::connect`] failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConnectError {
    /// The instance name is not valid (nothing was opened).
    #[error("{0}")]
    InvalidInstance(String),
    /// The bus could not be opened (node, services, contract version).
    #[error("{0}")]
    Bus(BusError),
}

impl ConnectError {
    /// Exit status of the CLI: 2 for an invalid instance name or a contract mismatch, 4 for
    /// other bus failures ([`app::bus_exit`]).
    pub fn exit(&self) -> app::Exit {
        match self {
            ConnectError::InvalidInstance(_) => app::Exit::BadInput,
            ConnectError::Bus(e) => app::bus_exit(e),
        }
    }
}

/// A connection to one nanotrack instance as [`Role::Supervisor`].
///
/// Like the [`Bus`] it holds, it is neither `Send` nor `Sync`: use it from the thread that
/// connected.
#[derive(Debug)]
pub struct Supervisor {
    bus: Bus,
    /// `None` for a read-only observer ([`Supervisor::observe`]).
    client: Option<ModeClient>,
    rt_rx: BusSubscriber<RtLoopStatus>,
    io_rx: BusSubscriber<IoStatus>,
    rt: Option<RtLoopStatus>,
    io: Option<IoStatus>,
    tracker: ModeTracker,
    /// Roles whose node was dead at connect (cleaned up by `Bus::open`), with the pid.
    dead_at_connect: Vec<(Role, Option<i32>)>,
    next_id: u64,
    answer_timeout: Duration,
    /// The node listing [`Supervisor::status`] last took (see [`LISTING_MAX_AGE`]).
    listing: Option<(Instant, Vec<bus::Peer>)>,
}

/// How old the node listing [`Supervisor::status`] uses may be. iceoryx2 lists nodes by
/// reading and parsing every node's details file on the machine (a few ms with a dozen
/// nodes: `supervisor watch` polling at 50 Hz took 13-28 % of a core,
/// `bench/cpu-bill.sh`), so `status` lists again only when the last listing is this old,
/// or at once when a process it found alive has exited (`/proc/PID`: gone, or a zombie
/// not reaped yet): a death is still seen at the next poll; a process that starts is
/// seen within this age.
pub const LISTING_MAX_AGE: Duration = Duration::from_millis(200);

/// `pid` is a running process (not gone, not a zombie).
fn process_runs(pid: i32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the command name, which is in parentheses and may hold spaces.
    let state = stat
        .rfind(')')
        .and_then(|close| stat[close + 1..].split_whitespace().next());
    !matches!(state, Some("Z" | "X" | "x") | None)
}

/// Dead nodes of `instance` before `Bus::open` cleans them up, so that `status` can still
/// name the process that died.
fn dead_nodes(instance: &Instance) -> Vec<(Role, Option<i32>)> {
    let prefix = format!("{}/{}/", bus::names::NAME_PREFIX, instance.as_str());
    let mut dead = Vec::new();
    let _ = Node::<RtIpc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = &state
            && let Some(d) = view.details()
            && let Some(role) = d
                .name()
                .as_str()
                .strip_prefix(&prefix)
                .and_then(Role::from_name)
        {
            dead.push((role, Some(d.process_id().value())));
        }
        CallbackProgression::Continue
    });
    dead
}

impl Supervisor {
    /// Connects to `instance` (opens the bus node `nanotrack/<instance>/supervisor`, the mode
    /// client and the status subscribers). Works whether or not the processes run.
    pub fn connect(instance: &str) -> Result<Supervisor, ConnectError> {
        Self::open(instance, Role::Supervisor, true)
    }

    /// Connects read-only as `role` (the Zenoh bridge: [`Role::Bridge`]): the status
    /// subscribers and no mode client, so nothing this handle does can reach the loop
    /// (every request is refused, `not-allowed`, before anything is sent).
    pub fn observe(instance: &str, role: Role) -> Result<Supervisor, ConnectError> {
        Self::open(instance, role, false)
    }

    fn open(instance: &str, role: Role, requests: bool) -> Result<Supervisor, ConnectError> {
        let valid = Instance::new(instance).map_err(|reason| {
            ConnectError::InvalidInstance(format!("invalid instance name {instance:?}: {reason}"))
        })?;
        let dead_at_connect = dead_nodes(&valid);
        let bus = Bus::open(instance, role).map_err(ConnectError::Bus)?;
        let client = if requests {
            Some(bus.mode_client().map_err(ConnectError::Bus)?)
        } else {
            None
        };
        let rt_rx = bus.rt_status_subscriber().map_err(ConnectError::Bus)?;
        let io_rx = bus.io_status_subscriber().map_err(ConnectError::Bus)?;
        Ok(Supervisor {
            bus,
            client,
            rt_rx,
            io_rx,
            rt: None,
            io: None,
            tracker: ModeTracker::default(),
            dead_at_connect,
            next_id: (u64::from(std::process::id()) << 32) | 1,
            answer_timeout: ANSWER_TIMEOUT,
            listing: None,
        })
    }

    /// The instance name.
    pub fn instance(&self) -> &str {
        self.bus.instance().as_str()
    }

    /// The underlying bus (e.g. for [`Bus::peers`] or [`Bus::cleanup_dead_nodes`]).
    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Changes how long [`Supervisor::request`] waits for an answer (default
    /// [`ANSWER_TIMEOUT`]).
    pub fn set_answer_timeout(&mut self, timeout: Duration) {
        self.answer_timeout = timeout;
    }

    /// The peers of the last node listing, listed again when it is [`LISTING_MAX_AGE`]
    /// old or a process it found alive has exited.
    fn peers(&mut self) -> Result<Vec<bus::Peer>, bus::BusError> {
        let fresh = self.listing.as_ref().is_some_and(|(taken, peers)| {
            taken.elapsed() < LISTING_MAX_AGE
                && peers
                    .iter()
                    .filter(|p| p.state == PeerState::Alive)
                    .all(|p| p.pid.is_some_and(process_runs))
        });
        if !fresh {
            let peers = self.bus.peers()?;
            self.listing = Some((Instant::now(), peers));
        }
        Ok(self
            .listing
            .as_ref()
            .map(|(_, p)| p.clone())
            .unwrap_or_default())
    }

    fn drain_heartbeats(&mut self) {
        let tracker = &mut self.tracker;
        let mut rt = self.rt;
        let _ = self.rt_rx.drain(|s| {
            tracker.observe(s);
            rt = Some(*s);
        });
        self.rt = rt;
        if let Ok(Some((s, _))) = self.io_rx.receive_latest() {
            self.io = Some(s);
        }
    }

    /// The latest status: newest heartbeats (drained, never waits), liveness of rt-loop,
    /// plant-sim and analyzer (one node listing at most [`LISTING_MAX_AGE`] old, taken
    /// again at once when a process it found alive has exited), and since when the loop
    /// is in its mode.
    pub fn status(&mut self) -> SystemStatus {
        self.drain_heartbeats();
        let now = bus::monotonic_ns();
        let (liveness, error) = match self.peers() {
            Ok(peers) => {
                // `Bus::liveness`'s rule (a live node wins over a dead one) on one listing for
                // all three roles
                let of = |role: Role| {
                    let mut l = Liveness::Absent;
                    for p in peers.iter().filter(|p| p.role == Some(role)) {
                        match p.state {
                            PeerState::Alive => return Liveness::Alive { pid: p.pid },
                            PeerState::Dead => l = Liveness::Dead { pid: p.pid },
                            _ => {}
                        }
                    }
                    l
                };
                (
                    Some([of(Role::RtLoop), of(Role::Io), of(Role::Analyzer)]),
                    None,
                )
            }
            Err(e) => (None, Some(e.to_string())),
        };
        let rt_heartbeat = self.rt.map(|s| (s.published_ns, s.pid));
        let io_heartbeat = self.io.map(|s| (s.published_ns, s.pid));
        let dead_at_connect = &mut self.dead_at_connect;
        let mut process = |i: usize, role: Role, heartbeat: Option<(u64, u32)>| {
            let mut l = liveness.map(|l| l[i]);
            let mut cleaned_up = false;
            if l == Some(Liveness::Absent)
                && let Some((_, pid)) = dead_at_connect.iter().find(|(r, _)| *r == role)
            {
                l = Some(Liveness::Dead { pid: *pid });
                cleaned_up = true;
            }
            if matches!(l, Some(Liveness::Alive { .. })) {
                // It came back: forget the dead one.
                dead_at_connect.retain(|(r, _)| *r != role);
            }
            ProcessStatus::new(role, l, cleaned_up, heartbeat, now)
        };
        let rt_loop = process(0, Role::RtLoop, rt_heartbeat);
        let io_process = process(1, Role::Io, io_heartbeat);
        let analyzer = process(2, Role::Analyzer, None);
        SystemStatus {
            instance: self.instance().to_owned(),
            taken_ns: now,
            rt: self.rt,
            io: self.io,
            rt_loop,
            io_process,
            analyzer,
            mode_epoch: self.tracker.epoch(),
            liveness_error: error,
        }
    }

    /// Polls [`Supervisor::status`] every 5 ms until `predicate` holds (`Ok`) or `timeout`
    /// passes (`Err` with the last status).
    pub fn wait_for(
        &mut self,
        mut predicate: impl FnMut(&SystemStatus) -> bool,
        timeout: Duration,
    ) -> Result<SystemStatus, Box<SystemStatus>> {
        let end = Instant::now() + timeout;
        loop {
            let st = self.status();
            if predicate(&st) {
                return Ok(st);
            }
            if Instant::now() >= end {
                return Err(Box::new(st));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits (up to `timeout`) until the live processes have sent a heartbeat, so that a
    /// freshly connected supervisor sees the mode. Returns the status either way.
    pub fn wait_for_heartbeats(&mut self, timeout: Duration) -> SystemStatus {
        use crate::status::ProcessState::Starting;
        match self.wait_for(
            |s| s.rt_loop.state != Starting && s.io_process.state != Starting,
            timeout,
        ) {
            Ok(s) => s,
            Err(s) => *s,
        }
    }

    /// The status for a decision: right after connecting, waits (up to [`ANSWER_TIMEOUT`])
    /// for the first heartbeats of the live rt-loop and I/O process.
    fn decision_status(&mut self) -> SystemStatus {
        use crate::status::ProcessState::{Stalled, Starting};
        let st = self.status();
        if st.rt_loop.state == Starting || st.io_process.state == Starting {
            self.wait_for_heartbeats(ANSWER_TIMEOUT)
        } else if st.rt_loop.state == Stalled && st.rt_loop.alive() {
            // rt-loop's control thread proves a design before it answers a request, and
            // publishes no heartbeat meanwhile (a tracked design's ranges: a second or two
            // on a busy core); a live rt-loop whose heartbeat is late gets that long before
            // a request is refused for it.
            self.wait_for(|s| s.rt_loop.state != Stalled, STALLED_HEARTBEAT_WAIT)
                .unwrap_or_else(|s| *s)
        } else {
            st
        }
    }

    /// Checks `request` against the state machine without sending it.
    pub fn check(&mut self, request: impl Into<Request>) -> Result<Mode, Refusal> {
        let request = request.into();
        let st = self.decision_status();
        let conditions = conditions_or_refusal(&st)?;
        guard::check(&request, &conditions)
    }

    /// Sends `request` if the state machine allows it from the live status, and waits for the
    /// rt-loop's answer (up to [`ANSWER_TIMEOUT`]; right after connecting, first up to as long
    /// again for the first heartbeats).
    ///
    /// * `Ok(Ack)`: accepted; `effective_seq` is the sensor sample of the first cycle that ran
    ///   with the change.
    /// * `Err(Refusal)` with [`RefusalCode::by_supervisor`]: refused here, nothing sent;
    ///   [`RefusalCode::RtLoop`]: refused by the rt-loop (message verbatim), nothing changed;
    ///   [`RefusalCode::RtLoopNotRunning`]: nothing sent; [`RefusalCode::NoAnswer`]: sent but
    ///   unanswered, the outcome is unknown.
    ///
    /// A robot-servo switch combined with other changes is sent after them, as a second
    /// request, and only if they were accepted: the rt-loop takes the servo switch of a
    /// request even when it refuses the rest, which would break "on a refusal nothing
    /// changes".
    pub fn request(&mut self, request: impl Into<Request>) -> Result<Ack, Refusal> {
        let request = request.into();
        let st = self.decision_status();
        let conditions = conditions_or_refusal(&st)?;
        guard::check(&request, &conditions)?;
        if request.robot_servo.is_some() && request.changes_loop() {
            let ack = self.send(&request.without_servo())?;
            let mut servo = Request::default();
            servo.robot_servo = request.robot_servo;
            return match self.send(&servo) {
                Ok(_) => Ok(ack),
                Err(mut r) => {
                    r.message = format!(
                        "the loop change was accepted (effective from sample {}), the robot servo switch was not: {}",
                        ack.effective_seq, r.message
                    );
                    Err(r)
                }
            };
        }
        self.send(&request)
    }

    /// Like [`Supervisor::request`], but while the only obstacle is that the loop has not yet
    /// been seen settled for [`guard::SETTLE_TIME`] (a freshly connected supervisor cannot
    /// know how long the loop has been in analyze before it connected), keeps watching for up
    /// to `timeout` and sends as soon as the guard allows it.
    pub fn request_when_settled(
        &mut self,
        request: impl Into<Request>,
        timeout: Duration,
    ) -> Result<Ack, Refusal> {
        self.request_waiting_out(request.into(), timeout, &[RefusalCode::NotSettled])
    }

    /// Like [`Supervisor::request_when_settled`], and also waits out an I/O status that shows
    /// `OUT_OF_RANGE` or `SAFE_STATE` (or is not fresh): a step of a sequence (re-arming
    /// after a trip, the paper's experiment) asks again as an operator would. On a loaded
    /// machine a short stall of rt-loop makes the I/O process drive 0 A and raise
    /// `SAFE_STATE` in a heartbeat (10 Hz) taken during it; one that lasts past `timeout` is
    /// still refused, with the guard's reason, and nothing is sent while it is refused.
    pub fn request_when_clear(
        &mut self,
        request: impl Into<Request>,
        timeout: Duration,
    ) -> Result<Ack, Refusal> {
        self.request_waiting_out(
            request.into(),
            timeout,
            &[RefusalCode::NotSettled, RefusalCode::SensorNotInRange],
        )
    }

    /// Sends `request` as soon as the guard allows it, watching for up to `timeout` while
    /// its only refusals are the `passing` ones; then the guard's answer, whatever it is.
    fn request_waiting_out(
        &mut self,
        request: Request,
        timeout: Duration,
        passing: &[RefusalCode],
    ) -> Result<Ack, Refusal> {
        let end = Instant::now() + timeout;
        loop {
            match self.check(request) {
                Err(r) if passing.contains(&r.code) && Instant::now() < end => {
                    std::thread::sleep(Duration::from_millis(10));
                }
                _ => return self.request(request),
            }
        }
    }

    fn send(&mut self, request: &Request) -> Result<Ack, Refusal> {
        let Some(client) = &self.client else {
            return Err(Refusal::new(
                RefusalCode::NotAllowed,
                format!(
                    "a read-only observer of instance {} ({}) sends no mode requests: nothing sent",
                    self.instance(),
                    self.bus.role()
                ),
            ));
        };
        let id = self.next_id;
        self.next_id += 1;
        let pending = client.send_copy(request.to_mode_request(id)).map_err(|e| {
            Refusal::new(
                RefusalCode::Bus,
                format!("cannot send the mode request: {e:?}"),
            )
        })?;
        if pending.number_of_server_connections() == 0 {
            return Err(Refusal::new(
                RefusalCode::RtLoopNotRunning,
                format!(
                    "no rt-loop serves mode requests on instance {}: nothing delivered",
                    self.instance()
                ),
            ));
        }
        // rt-loop proves a tracking design's loop across each filter's range before it
        // answers (about 0.1 s per point on this machine class, ~2 s for two filters).
        let tracks = request
            .peak_design
            .is_some_and(|d| d.valid().iter().any(|f| f.tracks()));
        let timeout = if tracks {
            self.answer_timeout.max(TRACKING_PROOF_TIMEOUT)
        } else {
            self.answer_timeout
        };
        let end = Instant::now() + timeout;
        let response = loop {
            let connected = pending.is_connected();
            match pending.receive() {
                Ok(Some(r)) if r.payload().request_id == id => break *r.payload(),
                Ok(Some(_)) => continue,
                Ok(None) => {}
                Err(e) => {
                    return Err(Refusal::new(
                        RefusalCode::Bus,
                        format!("receiving the answer failed: {e:?}; the outcome is unknown"),
                    ));
                }
            }
            if !connected {
                return Err(Refusal::new(
                    RefusalCode::NoAnswer,
                    "the rt-loop dropped the request without answering; the outcome is unknown (see `supervisor status`)",
                ));
            }
            if Instant::now() >= end {
                return Err(Refusal::new(
                    RefusalCode::NoAnswer,
                    format!(
                        "no answer from rt-loop within {:.1} s; the outcome is unknown (see `supervisor status`)",
                        timeout.as_secs_f64()
                    ),
                ));
            }
            std::thread::sleep(Duration::from_millis(1));
        };
        self.answer(request, &response)
    }

    fn answer(&mut self, request: &Request, r: &ModeResponse) -> Result<Ack, Refusal> {
        let mode = Mode::try_from(r.mode).map_err(|v| {
            Refusal::new(
                RefusalCode::Bus,
                format!(
                    "the rt-loop answered with an unknown mode value {}",
                    v.value
                ),
            )
        })?;
        if r.is_accepted() {
            self.tracker.acknowledged(
                mode,
                r.effective_seq,
                request.changes_loop(),
                bus::monotonic_ns(),
            );
            return Ok(Ack {
                effective_seq: r.effective_seq,
                mode,
            });
        }
        let code = r.reason().map_or(
            RefusalCode::RtLoop(bus::ReasonCode::Internal),
            RefusalCode::RtLoop,
        );
        Err(Refusal::new(code, r.message()))
    }
}
