//! `analyzer serve`: the live web view (issue 17). One page and a JSON API under `/api/`
//! over HTTP (axum), fed by the same telemetry intake as `analyzer live`
//! ([`crate::session::LiveSession`]).
//!
//! # Threads
//! * The intake (the calling thread): polls the session every [`crate::live::POLL_INTERVAL`]
//!   and, every [`PUBLISH_INTERVAL`], builds the panels (status, PSD, timing, sensitivity)
//!   as JSON text once and swaps them into [`Shared`] under a generation number. It never
//!   waits for a client: a request only clones an `Arc` of text already made.
//! * The HTTP server: a single-threaded tokio runtime on its own thread. A slow or stalled
//!   browser costs only its own connection; the page polls `/api/panels?since=G`, one
//!   request at a time, and the generations it did not see are counted as dropped updates
//!   (per request, no queue per client: the memory is bounded by construction).
//! * The control thread, only with `--allow-control`: mode requests from the page go
//!   through the supervisor's guarded state machine
//!   ([`supervisor::Supervisor::request_when_settled`], as `supervisor mode ...` does),
//!   one at a time, never on the intake thread.
//!
//! # Read-only unless asked
//! Without `--allow-control` every control request is refused (403) and nothing is sent.
//! With it, a random token is printed at start and written to a file only the user can
//! read (0600); a request must carry it in the `X-Nanotrack-Token` header (a header, not a
//! cookie: another site's page in the same browser cannot send it). Binding to anything
//! but loopback prints a warning that names what is exposed.

use crate::live::{CpuMeter, LiveConfig, LiveError, Periodic};
use crate::session::{LiveSession, mode_name};
use axum::Router;
use axum::extract::{Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use bus::{Mode, TimingStats, TripReason};
use control::Settings;
use control::analysis::DiscreteLoop;
use serde_json::{Value, json};
use spectra::{WelchConfig, Window};
use std::collections::{HashMap, VecDeque};
use std::net::SocketAddr;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

/// How often the panels are rebuilt (4 per second: "a few times a second").
pub const PUBLISH_INTERVAL: Duration = Duration::from_millis(250);

/// Status generations kept for `/api/status?generation=G` (16 s at 4 per second): a script
/// (or the browser test) can read the very status a page showed.
pub const STATUS_HISTORY: usize = 64;

/// Points of the page's PSD (log-spaced; each the largest bin it covers, so lines stay
/// visible). `/api/psd` has every bin.
pub const PAGE_PSD_POINTS: usize = 400;

/// The header that carries the control token.
pub const TOKEN_HEADER: &str = "x-nanotrack-token";

/// A client counts as connected while it has polled within this time.
const CLIENT_SEEN: Duration = Duration::from_secs(5);

/// The sensitivity is measured again at most this often.
const SENSITIVITY_INTERVAL: Duration = Duration::from_secs(1);

/// Segment length of the measured sensitivity (0.2 s at 20 kHz: 4.9 Hz bins).
const SENSITIVITY_NPERSEG: usize = 4096;

/// The measured sensitivity is estimated over at most this many of the newest excited
/// seconds.
const SENSITIVITY_SECONDS: f64 = 5.0;

/// The measured sensitivity keeps the bins whose coherence is at least this.
const MIN_COHERENCE: f64 = 0.8;

/// The HDR percentile curves are read again from the .hlog files at most this often.
const HDR_INTERVAL: Duration = Duration::from_secs(5);

/// µm² → nm².
const UM2_TO_NM2: f64 = 1e6;

/// What `analyzer serve` is asked.
#[derive(Clone, Debug)]
pub struct WebOptions {
    /// The telemetry intake, and its flight recorder (`config.flight`, on unless
    /// `--no-flight`): `analyzer serve` is the analyzer of a set started with `run.sh --web`,
    /// instead of `analyzer live`, so it keeps the last seconds of every stream and writes the
    /// event files on a trip, a burst, a sensor loss or a snapshot as `analyzer live` does;
    /// `/api/status` shows them (`flight_recorder`). An event still waiting for its
    /// after-window when serve stops is written with what came
    /// ([`LiveSession::finish_flight`]), as by `analyzer live`.
    pub config: LiveConfig,
    /// Where to listen.
    pub listen: SocketAddr,
    /// Accept mode changes from the page (with the token).
    pub allow_control: bool,
    /// Where the token is written (0600).
    pub token_file: PathBuf,
    /// The settings the set runs with: the model |S| of each mode.
    pub settings: Option<Settings>,
    /// rt-loop's and the I/O process's .hlog interval logs (the HDR percentile plots).
    pub hlog_dir: Option<PathBuf>,
    /// Stop after this many seconds.
    pub duration: Option<f64>,
}

/// The panels of one generation, as JSON text made once.
#[derive(Debug, Default)]
pub struct Panels {
    /// +1 per rebuild.
    pub generation: u64,
    /// `/api/status`.
    pub status: String,
    /// `/api/psd` (every bin).
    pub psd: String,
    /// The page's PSD ([`PAGE_PSD_POINTS`] points).
    pub psd_page: String,
    /// `/api/timing`.
    pub timing: String,
    /// `/api/sensitivity`.
    pub sensitivity: String,
}

/// Counters of the HTTP side, shown in the status.
#[derive(Debug, Default)]
pub struct WebCounters {
    /// Requests answered.
    pub requests: AtomicU64,
    /// Panel generations a polling page did not see (it was slower than the publishing).
    pub dropped_updates: AtomicU64,
    /// Control requests refused before they reached the supervisor (read-only, no or a
    /// wrong token, a bad body).
    pub control_refused: AtomicU64,
    /// Control requests passed to the supervisor.
    pub control_sent: AtomicU64,
}

/// What the intake and the HTTP side share.
#[derive(Debug)]
pub struct Shared {
    panels: Mutex<Arc<Panels>>,
    history: Mutex<VecDeque<(u64, Arc<Panels>)>>,
    clients: Mutex<HashMap<String, Instant>>,
    /// The counters.
    pub counters: WebCounters,
    token: String,
    /// The control thread's queue: `Some` exactly with `--allow-control`.
    control: Option<Mutex<mpsc::Sender<ControlJob>>>,
}

impl Shared {
    fn publish(&self, panels: Panels) {
        let panels = Arc::new(panels);
        {
            let mut history = self.history.lock().unwrap_or_else(|e| e.into_inner());
            history.push_back((panels.generation, Arc::clone(&panels)));
            while history.len() > STATUS_HISTORY {
                history.pop_front();
            }
        }
        *self.panels.lock().unwrap_or_else(|e| e.into_inner()) = panels;
    }

    fn latest(&self) -> Arc<Panels> {
        Arc::clone(&self.panels.lock().unwrap_or_else(|e| e.into_inner()))
    }

    fn generation(&self, generation: u64) -> Option<Arc<Panels>> {
        self.history
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .find(|(g, _)| *g == generation)
            .map(|(_, p)| Arc::clone(p))
    }

    fn clients_now(&self) -> usize {
        let mut clients = self.clients.lock().unwrap_or_else(|e| e.into_inner());
        clients.retain(|_, seen| seen.elapsed() < CLIENT_SEEN);
        clients.len()
    }
}

/// A mode request from the page, for the control thread.
#[derive(Debug)]
struct ControlJob {
    request: supervisor::Request,
    reply: tokio::sync::oneshot::Sender<Result<supervisor::Ack, String>>,
}

/// What a serve run saw, printed at its end.
#[derive(Clone, Debug, PartialEq)]
pub struct WebSummary {
    /// Samples received.
    pub received: u64,
    /// Samples lost.
    pub lost: u64,
    /// HTTP requests answered.
    pub requests: u64,
    /// Panel generations published.
    pub generations: u64,
    /// Generations polling pages did not see.
    pub dropped_updates: u64,
    /// Mean CPU use, % of a core.
    pub cpu_percent: f64,
    /// Wall time, s.
    pub seconds: f64,
}

impl std::fmt::Display for WebSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "serve: {:.1} s, received {} samples, lost {}, {} panel updates, {} requests, {} updates dropped for slow pages, cpu {:.1} % of a core",
            self.seconds,
            self.received,
            self.lost,
            self.generations,
            self.requests,
            self.dropped_updates,
            self.cpu_percent
        )
    }
}

/// A fresh random token (32 hex digits from the OS's generator, through `rand`).
fn new_token() -> String {
    use rand::RngCore as _;
    let mut bytes = [0u8; 16];
    rand::rng().fill_bytes(&mut bytes);
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `token` to `path`, readable and writable by the user only (0600), replacing
/// what was there.
fn write_token(path: &Path, token: &str) -> std::io::Result<()> {
    use std::io::Write as _;
    use std::os::unix::fs::{OpenOptionsExt as _, PermissionsExt as _};
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let _ = std::fs::remove_file(path);
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)?;
    file.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    writeln!(file, "{token}")
}

/// Runs `analyzer serve` until SIGINT / SIGTERM / the duration.
pub fn run_serve(options: &WebOptions, stop: &AtomicBool) -> Result<WebSummary, LiveError> {
    if let Some(d) = options.duration
        && !(d.is_finite() && d > 0.0)
    {
        return Err(LiveError::Config(format!(
            "--duration: must be a finite number of seconds > 0 (got {d})"
        )));
    }
    let listener = std::net::TcpListener::bind(options.listen)
        .map_err(|e| LiveError::Config(format!("--listen {}: {e}", options.listen)))?;
    let local = listener
        .local_addr()
        .map_err(|e| LiveError::Config(format!("--listen {}: {e}", options.listen)))?;
    listener
        .set_nonblocking(true)
        .map_err(|e| LiveError::Config(format!("--listen {local}: {e}")))?;
    let token = if options.allow_control {
        let token = new_token();
        write_token(&options.token_file, &token).map_err(|e| {
            LiveError::Config(format!(
                "--token-file {}: {e}",
                options.token_file.display()
            ))
        })?;
        token
    } else {
        String::new()
    };
    if !local.ip().is_loopback() {
        eprintln!(
            "analyzer: WARNING: serving on {local}, not loopback: anyone who reaches this \
             address reads the loop's status, error spectra, timing and process health{}",
            if options.allow_control {
                ", and whoever has the token can switch the loop's modes"
            } else {
                " (read-only)"
            }
        );
    }
    let mut session = LiveSession::open(&options.config)?;
    if let Some(note) = &session.server_note {
        eprintln!("analyzer: {note}");
    }
    let (control_tx, control_thread) = if options.allow_control {
        let (tx, rx) = mpsc::channel::<ControlJob>();
        let instance = options.config.instance.clone();
        let thread = std::thread::Builder::new()
            .name("web-control".into())
            .spawn(move || control_loop(&instance, &rx))
            .map_err(|e| LiveError::Config(format!("cannot start the control thread: {e}")))?;
        (Some(Mutex::new(tx)), Some(thread))
    } else {
        (None, None)
    };
    let shared = Arc::new(Shared {
        panels: Mutex::new(Arc::new(Panels::default())),
        history: Mutex::new(VecDeque::with_capacity(STATUS_HISTORY + 1)),
        clients: Mutex::new(HashMap::new()),
        counters: WebCounters::default(),
        token: token.clone(),
        control: control_tx,
    });
    let server_stop = Arc::new(AtomicBool::new(false));
    let server = {
        let shared = Arc::clone(&shared);
        let server_stop = Arc::clone(&server_stop);
        std::thread::Builder::new()
            .name("web-http".into())
            .spawn(move || serve_http(listener, shared, server_stop))
            .map_err(|e| LiveError::Config(format!("cannot start the HTTP thread: {e}")))?
    };
    eprintln!(
        "analyzer: web view on http://{local}/ (JSON under /api/: status, psd, timing, \
         sensitivity, panels){}",
        if options.allow_control {
            format!(
                "; mode changes allowed with the token in the {TOKEN_HEADER} header: {token} \
                 (also in {})",
                options.token_file.display()
            )
        } else {
            "; read-only (--allow-control enables mode changes)".to_owned()
        }
    );
    let mut supervisor = supervisor::Supervisor::connect(&options.config.instance).ok();
    let mut cpu = CpuMeter::new();
    let mut builder = PanelBuilder::new(options);
    let publish = Periodic::starting_at(Instant::now(), PUBLISH_INTERVAL);
    let result = session.poll_until_stopped(
        &mut cpu,
        publish,
        options.duration,
        stop,
        |session, cpu, publish_due| {
            if publish_due {
                if supervisor.is_none() {
                    supervisor = supervisor::Supervisor::connect(&options.config.instance).ok();
                }
                let system = supervisor.as_mut().map(|s| s.status().to_json());
                let panels = builder.build(session, cpu, system, &shared);
                shared.publish(panels);
            }
            Ok(ControlFlow::Continue(()))
        },
    );
    server_stop.store(true, Ordering::Relaxed);
    // An event still waiting for its after-window is written with what came, as
    // `analyzer live` does.
    session.finish_flight();
    let served = server.join();
    let requests = shared.counters.requests.load(Ordering::Relaxed);
    let dropped_updates = shared.counters.dropped_updates.load(Ordering::Relaxed);
    let generations = builder.generation;
    // The last holder of the control sender: dropping it ends the control thread's loop.
    drop(shared);
    if let Some(t) = control_thread {
        let _ = t.join();
    }
    result?;
    match served {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(LiveError::Config(format!("the HTTP server: {e}"))),
        Err(_) => return Err(LiveError::Config("the HTTP server panicked".into())),
    }
    Ok(WebSummary {
        received: session.state.tracker.received,
        lost: session.state.tracker.lost,
        requests,
        generations,
        dropped_updates,
        cpu_percent: cpu.average_percent(),
        seconds: session.started.elapsed().as_secs_f64(),
    })
}

/// The control thread: one supervisor connection, one request at a time.
fn control_loop(instance: &str, jobs: &mpsc::Receiver<ControlJob>) {
    let mut supervisor: Option<supervisor::Supervisor> = None;
    while let Ok(job) = jobs.recv() {
        if supervisor.is_none() {
            supervisor = supervisor::Supervisor::connect(instance).ok();
        }
        let outcome = match supervisor.as_mut() {
            None => Err(format!("cannot connect to instance '{instance}'")),
            Some(sup) => {
                let _ = sup.wait_for_heartbeats(supervisor::ANSWER_TIMEOUT);
                sup.request_when_settled(job.request, Duration::from_millis(1500))
                    .map_err(|r| r.to_string())
            }
        };
        let _ = job.reply.send(outcome);
    }
}

/// The HTTP server on a single-threaded tokio runtime, until `stop`.
fn serve_http(
    listener: std::net::TcpListener,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::from_std(listener)?;
        let app = Router::new()
            .route("/", get(page))
            .route("/index.html", get(page))
            .route("/api/status", get(api_status))
            .route("/api/psd", get(api_psd))
            .route("/api/timing", get(api_timing))
            .route("/api/sensitivity", get(api_sensitivity))
            .route("/api/panels", get(api_panels))
            .route("/api/mode", post(api_mode))
            .with_state(shared);
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                while !stop.load(Ordering::Relaxed) {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            })
            .await
    })
}

/// The page, with everything it needs inside (no download at run time).
const PAGE: &str = include_str!("web_page.html");

fn json_response(status: StatusCode, body: String) -> Response {
    (
        status,
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
        .into_response()
}

fn error_response(status: StatusCode, message: &str) -> Response {
    json_response(status, json!({ "error": message }).to_string())
}

async fn page(State(shared): State<Arc<Shared>>) -> Response {
    shared.counters.requests.fetch_add(1, Ordering::Relaxed);
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        PAGE,
    )
        .into_response()
}

fn panel(shared: &Shared, pick: fn(&Panels) -> &String) -> Response {
    shared.counters.requests.fetch_add(1, Ordering::Relaxed);
    let panels = shared.latest();
    if panels.generation == 0 {
        return error_response(StatusCode::SERVICE_UNAVAILABLE, "no panel built yet");
    }
    json_response(StatusCode::OK, pick(&panels).clone())
}

async fn api_status(
    State(shared): State<Arc<Shared>>,
    Query(query): Query<HashMap<String, String>>,
) -> Response {
    let Some(g) = query.get("generation") else {
        return panel(&shared, |p| &p.status);
    };
    shared.counters.requests.fetch_add(1, Ordering::Relaxed);
    let Ok(g) = g.parse::<u64>() else {
        return error_response(
            StatusCode::BAD_REQUEST,
            &format!("generation '{g}': not a number"),
        );
    };
    match shared.generation(g) {
        Some(p) => json_response(StatusCode::OK, p.status.clone()),
        None => error_response(
            StatusCode::NOT_FOUND,
            &format!("generation {g} is not held (the last {STATUS_HISTORY} are)"),
        ),
    }
}

async fn api_psd(State(shared): State<Arc<Shared>>) -> Response {
    panel(&shared, |p| &p.psd)
}

async fn api_timing(State(shared): State<Arc<Shared>>) -> Response {
    panel(&shared, |p| &p.timing)
}

async fn api_sensitivity(State(shared): State<Arc<Shared>>) -> Response {
    panel(&shared, |p| &p.sensitivity)
}

/// Everything the page shows, newest generation; `since` = the generation the page shows
/// now (the ones between are counted as dropped), `client` = the page's id (clients
/// connected = ids seen in the last 5 s).
async fn api_panels(
    State(shared): State<Arc<Shared>>,
    Query(query): Query<HashMap<String, String>>,
) -> Response {
    shared.counters.requests.fetch_add(1, Ordering::Relaxed);
    let panels = shared.latest();
    if panels.generation == 0 {
        return error_response(StatusCode::SERVICE_UNAVAILABLE, "no panel built yet");
    }
    if let Some(since) = query.get("since").and_then(|s| s.parse::<u64>().ok())
        && since > 0
        && panels.generation > since + 1
    {
        shared
            .counters
            .dropped_updates
            .fetch_add(panels.generation - since - 1, Ordering::Relaxed);
    }
    if let Some(client) = query.get("client").filter(|c| c.len() <= 64) {
        let mut clients = shared.clients.lock().unwrap_or_else(|e| e.into_inner());
        if clients.len() < 1024 || clients.contains_key(client) {
            clients.insert(client.clone(), Instant::now());
        }
    }
    json_response(
        StatusCode::OK,
        format!(
            "{{\"generation\":{},\"status\":{},\"psd\":{},\"timing\":{},\"sensitivity\":{}}}",
            panels.generation, panels.status, panels.psd_page, panels.timing, panels.sensitivity
        ),
    )
}

/// A mode request as the page sends it: exactly one of the fields.
fn parse_control(body: &str) -> Result<supervisor::Request, String> {
    let value: Value =
        serde_json::from_str(body).map_err(|e| format!("the body is not JSON: {e}"))?;
    let object = value
        .as_object()
        .ok_or("the body must be a JSON object, e.g. {\"mode\": \"analyze\"}")?;
    if object.len() != 1 {
        return Err(format!(
            "the body must have exactly one of mode, peak_filters, robot_servo (got {} keys)",
            object.len()
        ));
    }
    let (key, v) = object.iter().next().expect("one key");
    match key.as_str() {
        "mode" => {
            let name = v.as_str().ok_or("mode: must be a string")?;
            let mode = Mode::parse(name).ok_or_else(|| {
                format!("mode '{name}': one of off, identify, analyze, track, track-peaks")
            })?;
            Ok(supervisor::Request::mode(mode))
        }
        "peak_filters" => Ok(supervisor::Request::peak_filters(
            v.as_bool().ok_or("peak_filters: must be true or false")?,
        )),
        "robot_servo" => Ok(supervisor::Request::robot_servo(
            v.as_bool().ok_or("robot_servo: must be true or false")?,
        )),
        other => Err(format!(
            "unknown key '{other}': one of mode, peak_filters, robot_servo"
        )),
    }
}

async fn api_mode(State(shared): State<Arc<Shared>>, headers: HeaderMap, body: String) -> Response {
    shared.counters.requests.fetch_add(1, Ordering::Relaxed);
    let refuse = |status, message: &str| {
        shared
            .counters
            .control_refused
            .fetch_add(1, Ordering::Relaxed);
        error_response(status, message)
    };
    let Some(control) = shared.control.as_ref() else {
        return refuse(
            StatusCode::FORBIDDEN,
            "read-only: this analyzer serve was started without --allow-control",
        );
    };
    let given = headers.get(TOKEN_HEADER).and_then(|v| v.to_str().ok());
    match given {
        None => {
            return refuse(
                StatusCode::UNAUTHORIZED,
                &format!("no {TOKEN_HEADER} header: the token printed at start is needed"),
            );
        }
        Some(t) if !constant_time_eq(t.trim().as_bytes(), shared.token.as_bytes()) => {
            return refuse(StatusCode::UNAUTHORIZED, "wrong token");
        }
        Some(_) => {}
    }
    let request = match parse_control(&body) {
        Ok(r) => r,
        Err(e) => return refuse(StatusCode::BAD_REQUEST, &e),
    };
    if let Err(r) = request.validate_fields() {
        return refuse(StatusCode::BAD_REQUEST, &r.to_string());
    }
    let (reply, answer) = tokio::sync::oneshot::channel();
    let sent = control
        .lock()
        .map(|tx| tx.send(ControlJob { request, reply }).is_ok())
        .unwrap_or(false);
    if !sent {
        return error_response(StatusCode::SERVICE_UNAVAILABLE, "the control thread ended");
    }
    shared.counters.control_sent.fetch_add(1, Ordering::Relaxed);
    match tokio::time::timeout(Duration::from_secs(10), answer).await {
        Ok(Ok(Ok(ack))) => json_response(
            StatusCode::OK,
            json!({
                "accepted": true,
                "request": request.to_string(),
                "mode": ack.mode.as_str(),
                "effective_seq": ack.effective_seq,
            })
            .to_string(),
        ),
        Ok(Ok(Err(refusal))) => json_response(
            StatusCode::CONFLICT,
            json!({ "accepted": false, "request": request.to_string(), "refused": refusal })
                .to_string(),
        ),
        Ok(Err(_)) | Err(_) => error_response(
            StatusCode::GATEWAY_TIMEOUT,
            "no answer from the supervisor's request within 10 s",
        ),
    }
}

/// Equality whose time does not depend on where the first difference is.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Builds the panels from the session; keeps what is costly to make between generations
/// (the measured sensitivity, the HDR curves).
struct PanelBuilder {
    generation: u64,
    settings: Option<Settings>,
    hlog_dir: Option<PathBuf>,
    started: Instant,
    instance: String,
    allow_control: bool,
    sensitivity: String,
    sensitivity_at: Option<Instant>,
    sensitivity_key: Option<(u64, u64)>,
    hdr: Value,
    hdr_at: Option<Instant>,
    hlogs: HlogTail,
}

impl PanelBuilder {
    fn new(options: &WebOptions) -> Self {
        Self {
            generation: 0,
            settings: options.settings.clone(),
            hlog_dir: options.hlog_dir.clone(),
            started: Instant::now(),
            instance: options.config.instance.clone(),
            allow_control: options.allow_control,
            sensitivity: json!({"measured": null, "model": []}).to_string(),
            sensitivity_at: None,
            sensitivity_key: None,
            hdr: json!({}),
            hdr_at: None,
            hlogs: HlogTail::default(),
        }
    }

    fn build(
        &mut self,
        session: &mut LiveSession,
        cpu: &CpuMeter,
        system: Option<Value>,
        shared: &Shared,
    ) -> Panels {
        self.generation += 1;
        let (psd, psd_page, rms_nm) = psd_panels(session);
        if self
            .sensitivity_at
            .is_none_or(|t| t.elapsed() >= SENSITIVITY_INTERVAL)
        {
            self.sensitivity_at = Some(Instant::now());
            self.update_sensitivity(session);
        }
        if self.hdr_at.is_none_or(|t| t.elapsed() >= HDR_INTERVAL) {
            self.hdr_at = Some(Instant::now());
            if let Some(dir) = &self.hlog_dir {
                self.hlogs.refresh(dir);
                self.hdr = self.hlogs.curves();
            }
        }
        let status = self.status(session, cpu, system, shared, rms_nm);
        let timing = timing_panel(session, &self.hdr);
        Panels {
            generation: self.generation,
            status: status.to_string(),
            psd,
            psd_page,
            timing: timing.to_string(),
            sensitivity: self.sensitivity.clone(),
        }
    }

    fn status(
        &self,
        session: &LiveSession,
        cpu: &CpuMeter,
        system: Option<Value>,
        shared: &Shared,
        rms_nm: Option<f64>,
    ) -> Value {
        let st = &session.state;
        let rt = session.rt.as_ref();
        let last_trip = session.last_trip.as_ref().map(|e| {
            json!({
                "seq": e.first_seq,
                "cause": TripReason::try_from(e.detail).map_or_else(|_| format!("code {}", e.detail), |r| format!("{r:?}")),
            })
        });
        let process = |key: &str| {
            system
                .as_ref()
                .and_then(|s| s["processes"][key]["state"].as_str().map(str::to_owned))
        };
        json!({
            "generation": self.generation,
            "instance": self.instance,
            "time_s": self.started.elapsed().as_secs_f64(),
            "mode": st.mode.map(|_| mode_name(st.mode)),
            "rms_nm": rms_nm,
            "psd_segments": st.welch.segments(),
            "newest_seq": st.ring.newest(),
            "received": st.tracker.received,
            "lost": st.tracker.lost,
            "gaps": st.tracker.gaps,
            "restarts": st.tracker.restarts,
            "rt_loop_missed": session.loop_gaps(),
            "peak_filters_on": rt.map(|s| s.flags.intersects(bus::CommandFlags::PEAK_FILTERS_ON)),
            "robot_servo_on": rt.map(|s| s.flags.intersects(bus::CommandFlags::SERVO_ON)),
            "actuator_current_a": rt.map(|s| s.actuator_current_a),
            "deadline_misses": rt.map(|s| s.deadline_misses),
            "trips": session.trips,
            "last_trip": last_trip,
            "stalls": {
                "count": session.stalls.count,
                "total_ms": session.stalls.total_ns as f64 * 1e-6,
                "max_ms": session.stalls.max_ns as f64 * 1e-6,
                "io_zero": session.stalls.io_zero,
            },
            "events_lost": session.events_lost,
            "flight_recorder": flight_status(session.flight.as_ref()),
            "processes": {
                "rt_loop": process("rt_loop"),
                "io": process("io"),
                "analyzer": process("analyzer"),
            },
            "analyzer_cpu_percent": cpu.recent_percent(),
            "web": {
                "clients": shared.clients_now(),
                "requests": shared.counters.requests.load(Ordering::Relaxed),
                "dropped_updates": shared.counters.dropped_updates.load(Ordering::Relaxed),
                "control_allowed": self.allow_control,
                "control_refused": shared.counters.control_refused.load(Ordering::Relaxed),
                "control_sent": shared.counters.control_sent.load(Ordering::Relaxed),
            },
            "supervisor": system,
        })
    }

    /// |S| = |E/R| measured (H1 from the excitation to the error) over the newest excited
    /// stretch the ring holds, beside the model |S| of that mode's controller.
    fn update_sensitivity(&mut self, session: &LiveSession) {
        let st = &session.state;
        let Some((run_first, run_last, mode)) = newest_excited_run(&st.ring) else {
            return;
        };
        if self.sensitivity_key == Some((run_first, run_last)) {
            return;
        }
        // The newest SENSITIVITY_SECONDS of the stretch at most: the estimate's cost stays
        // bounded (about 50 segment FFTs) however long the excitation has run.
        let run_first =
            run_first.max(run_last.saturating_sub((SENSITIVITY_SECONDS * st.fs_hz) as u64) + 1);
        let samples = (run_last - run_first + 1) as usize;
        if samples < 2 * SENSITIVITY_NPERSEG {
            return;
        }
        self.sensitivity_key = Some((run_first, run_last));
        let (r, e): (Vec<f64>, Vec<f64>) = (run_first..=run_last)
            .filter_map(|q| st.ring.get(q))
            .map(|s| (s.excitation_um, s.excitation_um - s.measurement_um))
            .unzip();
        if r.len() < 2 * SENSITIVITY_NPERSEG {
            return;
        }
        let config = WelchConfig::new(st.fs_hz, SENSITIVITY_NPERSEG, Window::Hann);
        let Ok(h) = spectra::frf::h1(&r, &e, &config) else {
            return;
        };
        // The bins the excitation drives: coherence high enough to read (a multisine's
        // lines are near 1, the bins between them near 0).
        let measured: Vec<[f64; 3]> = h
            .spectra
            .f_hz
            .iter()
            .zip(&h.h)
            .zip(&h.coherence)
            .filter(|((f, hk), c)| **f > 0.0 && hk.norm().is_finite() && **c >= MIN_COHERENCE)
            .map(|((f, hk), c)| [*f, 20.0 * hk.norm().log10(), *c])
            .collect();
        let model = self.model_sensitivity(mode);
        self.sensitivity = json!({
            "mode": Mode::name_of(mode),
            "first_seq": run_first,
            "last_seq": run_last,
            "seconds": samples as f64 / st.fs_hz,
            "nperseg": SENSITIVITY_NPERSEG,
            "measured": measured.iter().map(|p| json!({"f_hz": p[0], "s_db": p[1], "coherence": p[2]})).collect::<Vec<_>>(),
            "model": model,
        })
        .to_string();
    }

    /// The model |S| (dB) of `mode`'s controller on the settings' plant, log-spaced.
    fn model_sensitivity(&self, mode: u32) -> Vec<Value> {
        let Some(settings) = &self.settings else {
            return Vec::new();
        };
        let Ok(controllers) = settings.discrete_controllers() else {
            return Vec::new();
        };
        let controller = match Mode::try_from(mode) {
            Ok(Mode::Identify) => &controllers.c_60,
            Ok(Mode::Analyze) => &controllers.c_30,
            Ok(Mode::Track) => &controllers.c_m,
            Ok(Mode::TrackPeaks) => &controllers.c_mp,
            _ => return Vec::new(),
        };
        let sampled = DiscreteLoop::new(controller, &settings.plant());
        let nyquist = 0.5 * settings.sampling.fs_hz;
        (0..300)
            .map(|i| 10.0 * (0.99 * nyquist / 10.0).powf(f64::from(i) / 299.0))
            .map(|f| {
                let s = 1.0 / (1.0 + sampled.response(f));
                json!({"f_hz": f, "s_db": 20.0 * s.norm().log10()})
            })
            .collect()
    }
}

/// The newest run of samples in one mode whose excitation is on (not all zero), as
/// `(first_seq, last_seq, mode)`; more than 100 samples without excitation, or more than
/// 2000 lost in a row, end it. Lost samples are left out of the estimate.
fn newest_excited_run(ring: &crate::live::SampleRing) -> Option<(u64, u64, u32)> {
    let (lo, hi) = ring.held()?;
    let last = (lo..=hi)
        .rev()
        .find(|&q| ring.get(q).is_some_and(|s| s.excitation_um != 0.0))?;
    let mode = ring.get(last)?.mode;
    let mut first = last;
    let mut quiet = 0u64;
    let mut lost_run = 0u64;
    let mut q = last;
    while q > lo {
        q -= 1;
        match ring.get(q) {
            Some(s) if s.mode == mode && s.excitation_um != 0.0 => {
                first = q;
                quiet = 0;
                lost_run = 0;
            }
            Some(s) if s.mode == mode => {
                quiet += 1;
                if quiet > 100 {
                    break;
                }
            }
            Some(_) => break,
            // A sample this analyzer lost (it runs at nice 19 in real time): skipped, up to
            // 0.1 s of them in a row.
            None => {
                lost_run += 1;
                if lost_run > 2000 {
                    break;
                }
                continue;
            }
        }
    }
    Some((first, last, mode))
}

/// The PSD panels: every bin (`/api/psd`) and the page's log-spaced points; and the rms.
fn psd_panels(session: &mut LiveSession) -> (String, String, Option<f64>) {
    let welch = &mut session.state.welch;
    let df = welch.config().df_hz();
    let nperseg = welch.config().nperseg;
    let window = welch.config().window.name();
    let segments = welch.segments();
    let rms_nm = welch.rms().map(|r| r * 1000.0);
    let Some(p) = welch.psd() else {
        let empty = json!({
            "f_hz": [], "psd_nm2_per_hz": [], "cumulative_nm2": [], "rms_nm": null,
            "df_hz": df, "nperseg": nperseg, "window": window, "segments": segments,
        })
        .to_string();
        return (empty.clone(), empty, None);
    };
    let f: Vec<f64> = (0..p.len()).map(|k| k as f64 * df).collect();
    let psd: Vec<f64> = p.iter().map(|v| v * UM2_TO_NM2).collect();
    let mut acc = 0.0;
    let cumulative: Vec<f64> = psd
        .iter()
        .map(|v| {
            acc += v * df;
            acc
        })
        .collect();
    let full = json!({
        "f_hz": f, "psd_nm2_per_hz": psd, "cumulative_nm2": cumulative, "rms_nm": rms_nm,
        "df_hz": df, "nperseg": nperseg, "window": window, "segments": segments,
    })
    .to_string();
    let (pf, pp, pc) = log_decimate(&f, &psd, &cumulative, PAGE_PSD_POINTS);
    let page = json!({
        "f_hz": pf, "psd_nm2_per_hz": pp, "cumulative_nm2": pc, "rms_nm": rms_nm,
        "df_hz": df, "nperseg": nperseg, "window": window, "segments": segments,
    })
    .to_string();
    (full, page, rms_nm)
}

/// At most `points` log-spaced points from bin 1 up: each the largest PSD bin it covers
/// (a line is not averaged away) at that bin's frequency, with the cumulative PSD there.
fn log_decimate(
    f: &[f64],
    psd: &[f64],
    cumulative: &[f64],
    points: usize,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let (mut of, mut op, mut oc) = (Vec::new(), Vec::new(), Vec::new());
    let n = f.len();
    if n < 2 {
        return (of, op, oc);
    }
    let ratio = ((n - 1) as f64).powf(1.0 / points as f64);
    let mut start = 1usize;
    let mut edge = 1.0f64;
    while start < n {
        edge *= ratio;
        let end = (edge.floor() as usize + 1).clamp(start + 1, n);
        let best = (start..end)
            .max_by(|&a, &b| psd[a].total_cmp(&psd[b]))
            .unwrap_or(start);
        of.push(f[best]);
        op.push(psd[best]);
        oc.push(cumulative[end - 1]);
        start = end;
    }
    (of, op, oc)
}

fn percentiles_us(t: &TimingStats) -> Value {
    json!({
        "p50_us": t.p50_ns as f64 / 1e3,
        "p99_us": t.p99_ns as f64 / 1e3,
        "p999_us": t.p999_ns as f64 / 1e3,
        "max_us": t.max_ns as f64 / 1e3,
    })
}

/// The timing panel: the heartbeats' percentiles (the last interval) and the HDR curves of
/// the whole run from the .hlog files.
fn timing_panel(session: &LiveSession, hdr: &Value) -> Value {
    let rt = session.rt.as_ref().map(|s| {
        json!({
            "period": percentiles_us(&s.period),
            "sample_to_command": percentiles_us(&s.latency),
            "compute": percentiles_us(&s.compute),
            "round_trip": percentiles_us(&s.round_trip),
            "deadline_misses": s.deadline_misses,
            "cycles": s.cycles,
            "caught_up": s.caught_up,
        })
    });
    let io = session.io.as_ref().map(|s| {
        json!({
            "period": percentiles_us(&s.period),
            "latency": percentiles_us(&s.latency),
            "round_trip": percentiles_us(&s.round_trip),
            "deadline_misses": s.deadline_misses,
            "commands_late": s.commands_late,
            "commands_missing": s.commands_missing,
        })
    });
    json!({
        "rt_loop": rt,
        "io": io,
        "stalls": session.stalls.count,
        "hdr": hdr,
    })
}

/// The .hlog interval logs of a run, read as they grow: each file from where the last read
/// stopped (whole lines only), its intervals merged into the run's histogram. A file that
/// shrank (a new run) is read again from its start. The cost is the new lines' only, so a
/// long run costs no more per refresh than a short one.
#[derive(Debug, Default)]
struct HlogTail {
    files: std::collections::BTreeMap<String, (u64, hdrhistogram::Histogram<u64>)>,
}

impl HlogTail {
    fn refresh(&mut self, dir: &Path) {
        use std::io::{Read as _, Seek as _};
        let Ok(files) = crate::recorder::hlog_files(dir) else {
            return;
        };
        for (name, path) in files {
            let Ok(mut file) = std::fs::File::open(&path) else {
                continue;
            };
            let len = file.metadata().map_or(0, |m| m.len());
            let entry = self.files.entry(name).or_insert_with(|| {
                let mut h = hdrhistogram::Histogram::new(3).expect("3 significant figures");
                h.auto(true);
                (0, h)
            });
            if len < entry.0 {
                entry.0 = 0;
                entry.1.reset();
            }
            let mut fresh = Vec::new();
            if file.seek(std::io::SeekFrom::Start(entry.0)).is_err()
                || file.read_to_end(&mut fresh).is_err()
            {
                continue;
            }
            let Some(last_newline) = fresh.iter().rposition(|&b| b == b'\n') else {
                continue;
            };
            if let Ok(h) = realtime::timing::read_hlog_bytes(&fresh[..=last_newline], None)
                && entry.1.add(&h).is_ok()
            {
                entry.0 += last_newline as u64 + 1;
            }
        }
    }

    /// Percentile curves (percentile, µs) of every file, the whole run.
    fn curves(&self) -> Value {
        let mut curves = serde_json::Map::new();
        for (name, (_, h)) in &self.files {
            if h.is_empty() {
                continue;
            }
            // Percentiles 0, 90, 99, 99.9, ... in quarter decades of 1/(1-p), to the largest.
            let mut points = Vec::new();
            let mut k = 0.0f64;
            loop {
                let q = (1.0 - 10f64.powf(-k)).min(1.0);
                points.push(json!({
                    "percentile": 100.0 * q,
                    "us": h.value_at_quantile(q) as f64 / 1e3,
                }));
                if 10f64.powf(k) > h.len() as f64 {
                    break;
                }
                k += 0.25;
            }
            points.push(json!({"percentile": 100.0, "us": h.max() as f64 / 1e3}));
            curves.insert(
                name.clone(),
                json!({"count": h.len(), "points": points, "max_us": h.max() as f64 / 1e3}),
            );
        }
        Value::Object(curves)
    }
}

/// `/api/status`'s `flight_recorder`: `null` when off; else its directory, what waits, the
/// files written and not written, and the newest one (`path`, `cause`, `event_seq`,
/// `samples` or `error`), so that a page or a script sees which file to open after a trip.
fn flight_status(flight: Option<&crate::recorder::FlightRecorder>) -> Value {
    let Some(f) = flight else {
        return Value::Null;
    };
    let last = f.last_file().map(|l| {
        json!({
            "path": l.path.display().to_string(),
            "cause": l.cause.name(),
            "event_seq": l.event_seq,
            "samples": l.result.as_ref().ok(),
            "error": l.result.as_ref().err(),
        })
    });
    json!({
        "dir": f.config().dir.display().to_string(),
        "seconds": f.config().seconds,
        "pending": f.pending().map(crate::recorder::Cause::name),
        "files_written": f.files_written(),
        "files_failed": f.files_failed(),
        "last_file": last,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `/api/status`'s `flight_recorder` names the newest event file, its cause and the
    /// count written (null when the recorder is off).
    #[test]
    fn the_status_json_names_the_last_event_file() {
        use crate::recorder::Cause;
        assert_eq!(flight_status(None), Value::Null);
        let (mut fr, dir) = crate::recorder::test_recorder("web");
        let idle = flight_status(Some(&fr));
        assert_eq!(idle["files_written"], 0);
        assert_eq!(idle["last_file"], Value::Null);
        assert_eq!(idle["dir"], dir.display().to_string());
        for seq in 1..=3 {
            fr.push_sample(recfile::mcap::SampleRecord {
                seq,
                ..Default::default()
            });
        }
        let (path, seq) = fr.trigger(Cause::Snapshot, 0);
        assert_eq!(flight_status(Some(&fr))["pending"], "snapshot");
        fr.write_pending().unwrap().result.unwrap();
        let after = flight_status(Some(&fr));
        assert_eq!(after["pending"], Value::Null);
        assert_eq!(after["files_written"], 1);
        assert_eq!(after["files_failed"], 0);
        let last = &after["last_file"];
        assert_eq!(last["path"], path.display().to_string());
        assert_eq!(last["cause"], "snapshot");
        assert_eq!(last["event_seq"], seq);
        assert_eq!(last["samples"], 3);
        assert_eq!(last["error"], Value::Null);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_control_body_names_what_is_wrong() {
        assert!(parse_control("{\"mode\": \"analyze\"}").is_ok());
        assert!(parse_control("{\"peak_filters\": true}").is_ok());
        assert!(
            parse_control("{\"mode\": \"warp\"}")
                .unwrap_err()
                .contains("mode 'warp'")
        );
        assert!(
            parse_control("{\"mode\": 3}")
                .unwrap_err()
                .contains("must be a string")
        );
        assert!(
            parse_control("{\"speed\": 1}")
                .unwrap_err()
                .contains("unknown key 'speed'")
        );
        assert!(
            parse_control("{\"mode\": \"off\", \"peak_filters\": true}")
                .unwrap_err()
                .contains("exactly one")
        );
        assert!(parse_control("mode=off").unwrap_err().contains("not JSON"));
    }

    #[test]
    fn the_page_psd_keeps_a_line_and_is_log_spaced() {
        let n = 2049;
        let f: Vec<f64> = (0..n).map(|k| k as f64 * 5.0).collect();
        let mut psd = vec![1.0; n];
        psd[1234] = 1e6;
        let cumulative: Vec<f64> = (0..n).map(|k| k as f64).collect();
        let (pf, pp, pc) = log_decimate(&f, &psd, &cumulative, 100);
        assert!(pf.len() <= 101, "{}", pf.len());
        assert!(pf.windows(2).all(|w| w[0] < w[1]));
        assert!(pp.contains(&1e6), "the line survives");
        assert_eq!(*pc.last().unwrap(), (n - 1) as f64);
    }

    #[test]
    fn the_token_file_is_the_users_only() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = std::env::temp_dir().join(format!("nanotrack-web-token-{}", std::process::id()));
        let path = dir.join("token");
        write_token(&path, "abc").unwrap();
        write_token(&path, "def").unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), "def");
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(new_token().len(), 32);
        assert_ne!(new_token(), new_token());
        assert!(constant_time_eq(b"abc", b"abc"));
        assert!(!constant_time_eq(b"abc", b"abd"));
        assert!(!constant_time_eq(b"abc", b"ab"));
    }
}
