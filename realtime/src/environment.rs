//! Inspection of the real-time environment, with a warning for every setting that
//! costs jitter.
//!
//! Parsing is done by pure functions (tested on sample strings); the reader
//! [`read_environment`] takes a root directory (`/` in production, a temp dir with
//! a fake `proc/` and `sys/` tree in tests).
//!
//! What is inspected and why it matters for a 50 µs loop:
//! * **RT throttling** (`/proc/sys/kernel/sched_rt_runtime_us`, `..._period_us`):
//!   unless the runtime is -1, SCHED_FIFO/RR tasks are stopped for
//!   `period - runtime` (50 ms of every second by default) once they have used
//!   their budget: a SCHED_FIFO spin loop hits that every second.
//! * **`/dev/cpu_dma_latency`**: the PM-QoS CPU latency target. Reading it returns
//!   the current aggregated target in µs (2000000000 = nobody asked). While a
//!   process holds it open with 0, cpuidle only uses polling idle states; on a VM
//!   with the `haltpoll` cpuidle driver that keeps an idle vCPU from executing
//!   HLT and being descheduled by the host. (Who holds it cannot be read, only
//!   the resulting value.)
//! * **Isolated cores / `nohz_full`**: without them the RT core runs other tasks,
//!   kernel threads and the scheduler tick.
//! * **Preemption model**: only PREEMPT_RT bounds kernel non-preemptible sections
//!   to tens of µs; `full` is next best; `none`/`voluntary` can hold the CPU for ms.
//! * **cpuidle driver/governor, cpufreq governor**: deep idle states and frequency
//!   ramps add wake-up latency; `performance` is wanted.
//! * **Fair deadline server** (kernel >= 6.12, debugfs `sched/fair_server`): when
//!   SCHED_OTHER tasks on the RT core are starved, they get up to `runtime`
//!   (default 50 ms) of every `period` (1 s) *even with `sched_rt_runtime_us` =
//!   -1*; a SCHED_FIFO spin on a core shared with a busy build was measured here
//!   stopped for 45 ms. Debugfs is locked down on the project VM, so only the
//!   kernel version tells.
//! * **Online CPUs**: a spinning RT thread on a 1-CPU machine starves everything.

use std::fmt;
use std::fs;
use std::io;
use std::path::{Path, PathBuf};

/// Value of `sched_rt_runtime_us` that disables RT throttling.
pub const RT_RUNTIME_UNLIMITED: i64 = -1;
/// Value read from `/dev/cpu_dma_latency` when nobody holds a request (µs).
pub const DMA_LATENCY_DEFAULT_US: i32 = 2_000_000_000;

/// Relative paths (under the root) of the files inspected.
pub mod paths {
    /// RT throttling runtime (µs per period, -1 = unlimited).
    pub const RT_RUNTIME: &str = "proc/sys/kernel/sched_rt_runtime_us";
    /// RT throttling period (µs).
    pub const RT_PERIOD: &str = "proc/sys/kernel/sched_rt_period_us";
    /// PM-QoS CPU latency device.
    pub const CPU_DMA_LATENCY: &str = "dev/cpu_dma_latency";
    /// Isolated CPUs (cpulist).
    pub const ISOLATED: &str = "sys/devices/system/cpu/isolated";
    /// nohz_full CPUs (cpulist; file absent when the kernel lacks NO_HZ_FULL).
    pub const NOHZ_FULL: &str = "sys/devices/system/cpu/nohz_full";
    /// Online CPUs (cpulist).
    pub const ONLINE: &str = "sys/devices/system/cpu/online";
    /// Dynamic preemption mode (debugfs, PREEMPT_DYNAMIC kernels only).
    pub const PREEMPT_DEBUGFS: &str = "sys/kernel/debug/sched/preempt";
    /// Kernel version string (same text as `uname -v` plus release).
    pub const PROC_VERSION: &str = "proc/version";
    /// Kernel command line.
    pub const CMDLINE: &str = "proc/cmdline";
    /// CPU directory (cpuN/cpufreq/scaling_governor lives below).
    pub const CPU_DIR: &str = "sys/devices/system/cpu";
    /// cpuidle driver.
    pub const CPUIDLE_DRIVER: &str = "sys/devices/system/cpu/cpuidle/current_driver";
    /// cpuidle governor.
    pub const CPUIDLE_GOVERNOR: &str = "sys/devices/system/cpu/cpuidle/current_governor_ro";
    /// Fair deadline server directory (debugfs, kernel >= 6.12): cpuN/runtime in ns.
    pub const FAIR_SERVER: &str = "sys/kernel/debug/sched/fair_server";
    /// CPUs of the cpuset that `rt-tune hold --shield-core` moves every other
    /// task into (see [`crate::shield`]); absent when no shield is up.
    pub const SHIELD_SYSTEM_CPUS: &str = "sys/fs/cgroup/cpuset/nanotrack-system/cpuset.cpus";
}

/// A value read from the system.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reading<T> {
    /// Read and parsed.
    Value(T),
    /// The file does not exist (feature absent or filesystem not mounted).
    Absent,
    /// The file exists but could not be read or parsed.
    Error(String),
}

impl<T> Reading<T> {
    /// The value, if read.
    pub fn value(&self) -> Option<&T> {
        match self {
            Reading::Value(v) => Some(v),
            _ => None,
        }
    }

    /// Text for a missing value (`"(not present)"`, `"(unreadable: ...)"`; empty
    /// for a value).
    pub fn missing_text(&self) -> String {
        match self {
            Reading::Value(_) => String::new(),
            Reading::Absent => "(not present)".to_string(),
            Reading::Error(e) => format!("(unreadable: {e})"),
        }
    }
}

impl<T: fmt::Display> fmt::Display for Reading<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reading::Value(v) => write!(f, "{v}"),
            other => f.write_str(&other.missing_text()),
        }
    }
}

/// Kernel preemption model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum PreemptModel {
    /// No forced preemption (server).
    None,
    /// Voluntary preemption points.
    Voluntary,
    /// Fully preemptible (`PREEMPT`).
    Full,
    /// Lazy preemption (`PREEMPT_LAZY`).
    Lazy,
    /// `PREEMPT_RT`.
    Rt,
    /// `PREEMPT_DYNAMIC` kernel whose current mode could not be read
    /// (debugfs not mounted or not readable).
    DynamicUnknown,
    /// No `PREEMPT*` flag in the version string: `none` or `voluntary`.
    NoneOrVoluntary,
}

impl fmt::Display for PreemptModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            PreemptModel::None => "none",
            PreemptModel::Voluntary => "voluntary",
            PreemptModel::Full => "full",
            PreemptModel::Lazy => "lazy",
            PreemptModel::Rt => "PREEMPT_RT",
            PreemptModel::DynamicUnknown => "PREEMPT_DYNAMIC (current mode unknown)",
            PreemptModel::NoneOrVoluntary => "none or voluntary",
        };
        f.write_str(s)
    }
}

/// Preemption model and where it was learnt.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Preemption {
    /// The model.
    pub model: PreemptModel,
    /// `true` for a PREEMPT_DYNAMIC kernel (mode selectable with `preempt=` at boot).
    pub dynamic: bool,
    /// Which file or heuristic gave the answer.
    pub source: String,
}

// ---------------------------------------------------------------------------
// Pure parsers
// ---------------------------------------------------------------------------

/// Parses an integer file such as `sched_rt_runtime_us` (`"950000\n"`, `"-1\n"`).
pub fn parse_int(s: &str) -> Option<i64> {
    s.trim().parse().ok()
}

/// Parses a kernel cpulist (`"0-3,5,7-8"`; empty or whitespace → empty list).
pub fn parse_cpu_list(s: &str) -> Option<Vec<usize>> {
    let s = s.trim();
    let mut cpus = Vec::new();
    if s.is_empty() || s == "(null)" {
        return Some(cpus);
    }
    for part in s.split(',') {
        let part = part.trim();
        // Ranges may carry a stride ("0-7:2") in newer kernels' cmdline syntax.
        let (range, stride) = match part.split_once(':') {
            Some((r, st)) => (r, st.parse::<usize>().ok().filter(|&v| v > 0)?),
            None => (part, 1),
        };
        match range.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().ok()?, b.parse().ok()?);
                if b < a {
                    return None;
                }
                cpus.extend((a..=b).step_by(stride));
            }
            None => cpus.push(range.parse().ok()?),
        }
    }
    Some(cpus)
}

/// Parses `/sys/kernel/debug/sched/preempt` (`"none voluntary (full) lazy\n"`):
/// the parenthesised entry is the active mode.
pub fn parse_preempt_debugfs(s: &str) -> Option<PreemptModel> {
    let active = s
        .split_whitespace()
        .find(|w| w.starts_with('(') && w.ends_with(')'))?;
    match active.trim_matches(|c| c == '(' || c == ')') {
        "none" => Some(PreemptModel::None),
        "voluntary" => Some(PreemptModel::Voluntary),
        "full" => Some(PreemptModel::Full),
        "lazy" => Some(PreemptModel::Lazy),
        _ => None,
    }
}

/// Classifies a kernel version string (`/proc/version` or `uname -v`, e.g.
/// `"#1 SMP PREEMPT_DYNAMIC Thu ..."`). Returns the model and whether the kernel
/// is PREEMPT_DYNAMIC.
pub fn parse_kernel_version_preempt(version: &str) -> (PreemptModel, bool) {
    let has = |t: &str| version.split_whitespace().any(|w| w == t);
    let dynamic = has("PREEMPT_DYNAMIC");
    let model = if has("PREEMPT_RT") {
        PreemptModel::Rt
    } else if dynamic {
        PreemptModel::DynamicUnknown
    } else if has("PREEMPT_LAZY") {
        PreemptModel::Lazy
    } else if has("PREEMPT") {
        PreemptModel::Full
    } else {
        PreemptModel::NoneOrVoluntary
    };
    (model, dynamic)
}

/// Parses the kernel release from `/proc/version` (`"Linux version 6.18.44-..."`)
/// or a bare release string (`"6.18.44-fc"`) into `(major, minor)`.
pub fn parse_kernel_release(s: &str) -> Option<(u32, u32)> {
    let rel = match s.split_whitespace().position(|w| w == "version") {
        Some(i) => s.split_whitespace().nth(i + 1)?,
        None => s.split_whitespace().next()?,
    };
    let mut it = rel.split(|c: char| !c.is_ascii_digit());
    let major = it.next()?.parse().ok()?;
    let minor = it.next()?.parse().ok()?;
    Some((major, minor))
}

/// First kernel release with the fair deadline server.
pub const FAIR_SERVER_SINCE: (u32, u32) = (6, 12);

/// Parses the `preempt=` boot parameter.
pub fn parse_preempt_param(value: &str) -> Option<PreemptModel> {
    match value {
        "none" => Some(PreemptModel::None),
        "voluntary" => Some(PreemptModel::Voluntary),
        "full" => Some(PreemptModel::Full),
        "lazy" => Some(PreemptModel::Lazy),
        _ => None,
    }
}

/// Parses what a read of `/dev/cpu_dma_latency` returns: a native-endian `i32`
/// (4 bytes). A decimal or `0x` hex text value (as some tools write into fake
/// trees) is accepted too.
pub fn parse_cpu_dma_latency(bytes: &[u8]) -> Option<i32> {
    if bytes.len() == 4 {
        let arr: [u8; 4] = bytes.try_into().ok()?;
        return Some(i32::from_ne_bytes(arr));
    }
    let s = std::str::from_utf8(bytes).ok()?.trim();
    if let Some(hex) = s.strip_prefix("0x") {
        return i32::from_str_radix(hex, 16).ok();
    }
    s.parse().ok()
}

/// Finds `name=value` on a kernel command line.
pub fn cmdline_param<'a>(cmdline: &'a str, name: &str) -> Option<&'a str> {
    cmdline
        .split_whitespace()
        .take_while(|w| *w != "--")
        .filter_map(|w| w.split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v)
}

// ---------------------------------------------------------------------------
// Report
// ---------------------------------------------------------------------------

/// What the caller plans to run (decides which findings are warnings).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Plan {
    /// A SCHED_FIFO (or RR) busy loop is planned (→ RT throttling matters).
    pub fifo_spin: bool,
    /// The loop sleeps part of each period (→ idle-state exit latency matters more).
    pub sleeps: bool,
    /// Core the RT thread will be pinned to.
    pub rt_core: Option<usize>,
}

/// The real-time environment as read from a root directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EnvReport {
    /// `sched_rt_runtime_us`.
    pub rt_runtime_us: Reading<i64>,
    /// `sched_rt_period_us`.
    pub rt_period_us: Reading<i64>,
    /// Current PM-QoS CPU latency target in µs.
    pub cpu_dma_latency_us: Reading<i32>,
    /// Isolated CPUs.
    pub isolated: Reading<Vec<usize>>,
    /// nohz_full CPUs.
    pub nohz_full: Reading<Vec<usize>>,
    /// Online CPUs.
    pub online: Reading<Vec<usize>>,
    /// Preemption model.
    pub preemption: Reading<Preemption>,
    /// cpuidle driver and governor (`"haltpoll/haltpoll"`).
    pub cpuidle: Reading<String>,
    /// cpufreq scaling governor per CPU (empty when no cpufreq).
    pub governors: Vec<(usize, String)>,
    /// Kernel command line.
    pub cmdline: Reading<String>,
    /// Kernel release `(major, minor)`.
    pub kernel_release: Reading<(u32, u32)>,
    /// Fair-server runtime per CPU in ns (debugfs; usually not readable).
    pub fair_server_runtime_ns: Reading<Vec<(usize, u64)>>,
    /// CPUs the core shield keeps every other task on (`Absent`: no shield up).
    pub shield_system_cpus: Reading<Vec<usize>>,
}

fn read_text(path: &Path) -> Reading<String> {
    match fs::read_to_string(path) {
        Ok(s) => Reading::Value(s),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Reading::Absent,
        Err(e) => Reading::Error(e.to_string()),
    }
}

fn read_parsed<T>(path: &Path, parse: impl FnOnce(&str) -> Option<T>) -> Reading<T> {
    match read_text(path) {
        Reading::Value(s) => match parse(&s) {
            Some(v) => Reading::Value(v),
            None => Reading::Error(format!("cannot parse {:?}", s.trim())),
        },
        Reading::Absent => Reading::Absent,
        Reading::Error(e) => Reading::Error(e),
    }
}

/// Reads `/dev/cpu_dma_latency` under `root` (needs root on a real system).
pub fn read_cpu_dma_latency(root: &Path) -> Reading<i32> {
    let path = root.join(paths::CPU_DMA_LATENCY);
    match fs::read(&path) {
        Ok(b) => match parse_cpu_dma_latency(&b) {
            Some(v) => Reading::Value(v),
            None => Reading::Error(format!("unexpected content {b:?}")),
        },
        Err(e) if e.kind() == io::ErrorKind::NotFound => Reading::Absent,
        Err(e) => Reading::Error(e.to_string()),
    }
}

/// Determines the preemption model: debugfs if readable, else `/proc/version`
/// (plus a `preempt=` boot parameter for PREEMPT_DYNAMIC kernels).
pub fn read_preemption(root: &Path) -> Reading<Preemption> {
    let version = read_text(&root.join(paths::PROC_VERSION));
    let (ver_model, dynamic) = match &version {
        Reading::Value(v) => parse_kernel_version_preempt(v),
        _ => (PreemptModel::DynamicUnknown, false),
    };
    if let Reading::Value(s) = read_text(&root.join(paths::PREEMPT_DEBUGFS))
        && let Some(m) = parse_preempt_debugfs(&s)
    {
        return Reading::Value(Preemption {
            model: m,
            dynamic: true,
            source: paths::PREEMPT_DEBUGFS.to_string(),
        });
    }
    match version {
        Reading::Value(_) => {
            if ver_model == PreemptModel::DynamicUnknown
                && let Reading::Value(cl) = read_text(&root.join(paths::CMDLINE))
                && let Some(m) = cmdline_param(&cl, "preempt").and_then(parse_preempt_param)
            {
                return Reading::Value(Preemption {
                    model: m,
                    dynamic,
                    source: "proc/version + preempt= boot parameter".to_string(),
                });
            }
            Reading::Value(Preemption {
                model: ver_model,
                dynamic,
                source: paths::PROC_VERSION.to_string(),
            })
        }
        Reading::Absent => Reading::Absent,
        Reading::Error(e) => Reading::Error(e),
    }
}

fn read_fair_server(root: &Path) -> Reading<Vec<(usize, u64)>> {
    let dir = root.join(paths::FAIR_SERVER);
    let entries = match fs::read_dir(&dir) {
        Ok(d) => d,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Reading::Absent,
        Err(e) => return Reading::Error(e.to_string()),
    };
    let mut out = Vec::new();
    for entry in entries.flatten() {
        let Some(n) = entry
            .file_name()
            .to_str()
            .and_then(|s| s.strip_prefix("cpu"))
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        match fs::read_to_string(entry.path().join("runtime")) {
            Ok(v) => match v.trim().parse() {
                Ok(ns) => out.push((n, ns)),
                Err(_) => return Reading::Error(format!("cannot parse {:?}", v.trim())),
            },
            Err(e) => return Reading::Error(e.to_string()),
        }
    }
    out.sort();
    Reading::Value(out)
}

fn read_governors(root: &Path) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let Ok(dir) = fs::read_dir(root.join(paths::CPU_DIR)) else {
        return out;
    };
    for entry in dir.flatten() {
        let name = entry.file_name();
        let Some(n) = name
            .to_str()
            .and_then(|s| s.strip_prefix("cpu"))
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        if let Ok(g) = fs::read_to_string(entry.path().join("cpufreq/scaling_governor")) {
            out.push((n, g.trim().to_string()));
        }
    }
    out.sort();
    out
}

/// Reads the whole environment below `root` (`Path::new("/")` for the real system).
pub fn read_environment(root: &Path) -> EnvReport {
    let cpuidle = match read_text(&root.join(paths::CPUIDLE_DRIVER)) {
        Reading::Value(d) => {
            let gov = match read_text(&root.join(paths::CPUIDLE_GOVERNOR)) {
                Reading::Value(g) => g.trim().to_string(),
                _ => "?".to_string(),
            };
            Reading::Value(format!("{}/{}", d.trim(), gov))
        }
        Reading::Absent => Reading::Absent,
        Reading::Error(e) => Reading::Error(e),
    };
    EnvReport {
        rt_runtime_us: read_parsed(&root.join(paths::RT_RUNTIME), parse_int),
        rt_period_us: read_parsed(&root.join(paths::RT_PERIOD), parse_int),
        cpu_dma_latency_us: read_cpu_dma_latency(root),
        isolated: read_parsed(&root.join(paths::ISOLATED), parse_cpu_list),
        nohz_full: read_parsed(&root.join(paths::NOHZ_FULL), parse_cpu_list),
        online: read_parsed(&root.join(paths::ONLINE), parse_cpu_list),
        preemption: read_preemption(root),
        cpuidle,
        governors: read_governors(root),
        cmdline: read_text(&root.join(paths::CMDLINE)).map_value(|s| s.trim().to_string()),
        kernel_release: read_parsed(&root.join(paths::PROC_VERSION), parse_kernel_release),
        fair_server_runtime_ns: read_fair_server(root),
        shield_system_cpus: read_parsed(&root.join(paths::SHIELD_SYSTEM_CPUS), parse_cpu_list),
    }
}

impl<T> Reading<T> {
    fn map_value<U>(self, f: impl FnOnce(T) -> U) -> Reading<U> {
        match self {
            Reading::Value(v) => Reading::Value(f(v)),
            Reading::Absent => Reading::Absent,
            Reading::Error(e) => Reading::Error(e),
        }
    }
}

fn cpus_to_string(c: &[usize]) -> String {
    if c.is_empty() {
        "(none)".to_string()
    } else {
        format!("{c:?}")
    }
}

impl EnvReport {
    /// Reads the real system (`/`).
    pub fn read() -> Self {
        read_environment(Path::new("/"))
    }

    /// One warning per setting that costs jitter for `plan`.
    pub fn warnings(&self, plan: &Plan) -> Vec<String> {
        let mut w = Vec::new();
        match (&self.rt_runtime_us, &self.rt_period_us) {
            (Reading::Value(rt), period) if *rt != RT_RUNTIME_UNLIMITED && plan.fifo_spin => {
                let p = period.value().copied().unwrap_or(1_000_000);
                w.push(format!(
                    "RT throttling active (sched_rt_runtime_us={rt}, period {p} µs): a SCHED_FIFO \
                     spin is stopped for {} ms every {} ms; use `rt-tune hold` or write -1",
                    (p - rt) / 1000,
                    p / 1000
                ));
            }
            (Reading::Value(_), _) => {}
            (r, _) if plan.fifo_spin => {
                w.push(format!(
                    "cannot read sched_rt_runtime_us {r}: RT throttling state unknown"
                ));
            }
            _ => {}
        }
        if plan.fifo_spin {
            match &self.fair_server_runtime_ns {
                Reading::Value(cpus) => {
                    let active: Vec<String> = cpus
                        .iter()
                        .filter(|(c, ns)| *ns > 0 && plan.rt_core.is_none_or(|rc| rc == *c))
                        .map(|(c, ns)| format!("cpu{c}={} ms", ns / 1_000_000))
                        .collect();
                    if !active.is_empty() {
                        w.push(format!(
                            "fair deadline server active ({}): starved SCHED_OTHER tasks on the RT \
                             core preempt a SCHED_FIFO spin for that long every period, even with \
                             RT throttling off; write 0 to {}/cpuN/runtime or keep other tasks off \
                             the core",
                            active.join(", "),
                            paths::FAIR_SERVER
                        ));
                    }
                }
                r => {
                    if let Some(rel) = self.kernel_release.value()
                        && *rel >= FAIR_SERVER_SINCE
                    {
                        w.push(format!(
                            "kernel {}.{} has the fair deadline server (state {}): starved \
                             SCHED_OTHER tasks on the RT core preempt a SCHED_FIFO spin for up to \
                             50 ms every second even with RT throttling off; keep other tasks off \
                             the core (isolcpus) or disable it via debugfs",
                            rel.0,
                            rel.1,
                            if r.missing_text().is_empty() {
                                "unknown".to_string()
                            } else {
                                r.missing_text()
                            }
                        ));
                    }
                }
            }
        }
        match &self.cpu_dma_latency_us {
            Reading::Value(v) if *v > 0 => w.push(format!(
                "cpu_dma_latency target is {v} µs{}: CPU idle states with exit latency up to \
                 that are allowed (on a VM: an idle vCPU halts and is descheduled){}; hold it at \
                 0 with `rt-tune hold`",
                if *v == DMA_LATENCY_DEFAULT_US {
                    " (nobody holds it)"
                } else {
                    ""
                },
                if plan.sleeps {
                    ", which every sleeping wait pays on wake-up"
                } else {
                    ""
                }
            )),
            Reading::Value(_) => {}
            r => w.push(format!("cannot read /dev/cpu_dma_latency {r}")),
        }
        let isolated = self.isolated.value().cloned().unwrap_or_default();
        let shield_cpus = self.shield_system_cpus.value();
        match plan.rt_core {
            // The shield moves tasks and IRQs away, but it is not isolation:
            // say what still reaches the core rather than a plain "not isolated".
            Some(c) if !isolated.contains(&c) && shield_cpus.is_some_and(|s| !s.contains(&c)) => {
                w.push(format!(
                "RT core {c} is shielded, not isolated: the other tasks and the movable IRQs run \
                 on CPUs {} (cpuset {}), but per-CPU kernel threads, the tick and, on a VM, the \
                 host's scheduling of this vCPU still reach it (boot with isolcpus=/nohz_full= \
                 for more)",
                    cpus_to_string(shield_cpus.map_or(&[][..], Vec::as_slice)),
                    crate::shield::SYSTEM_CPUSET
                ))
            }
            Some(c) if !isolated.contains(&c) => w.push(format!(
                "RT core {c} is not isolated (isolated: {}): other tasks and kernel threads \
                 share it (boot with isolcpus=/nohz_full=)",
                cpus_to_string(&isolated)
            )),
            None if isolated.is_empty() => w.push(
                "no isolated cores (isolcpus=): the RT thread shares its core with other tasks"
                    .to_string(),
            ),
            _ => {}
        }
        let nohz = self.nohz_full.value().cloned().unwrap_or_default();
        let tick_free = match plan.rt_core {
            Some(c) => nohz.contains(&c),
            None => !nohz.is_empty(),
        };
        if !tick_free {
            w.push(format!(
                "no nohz_full on the RT core (nohz_full: {}): the scheduler tick interrupts it",
                match &self.nohz_full {
                    Reading::Value(v) => cpus_to_string(v),
                    other => other.missing_text(),
                }
            ));
        }
        match &self.preemption {
            Reading::Value(p) => match p.model {
                PreemptModel::Rt => {}
                PreemptModel::Full | PreemptModel::Lazy => w.push(format!(
                    "kernel is not PREEMPT_RT (preemption: {}): worst-case scheduling latency \
                     is not bounded to tens of µs",
                    p.model
                )),
                m => w.push(format!(
                    "kernel preemption is {m}{}: non-preemptible kernel sections can delay the RT \
                     thread by ms{}",
                    if p.dynamic { " (PREEMPT_DYNAMIC)" } else { "" },
                    if p.dynamic {
                        "; boot with preempt=full (or mount debugfs to see the mode)"
                    } else {
                        ""
                    }
                )),
            },
            r => w.push(format!("preemption model unknown {}", r.missing_text())),
        }
        let slow: Vec<String> = self
            .governors
            .iter()
            .filter(|(_, g)| g != "performance")
            .map(|(c, g)| format!("cpu{c}={g}"))
            .collect();
        if !slow.is_empty() {
            w.push(format!(
                "cpufreq governor is not `performance` ({}): frequency ramps add latency",
                slow.join(", ")
            ));
        }
        if let Reading::Value(cpus) = &self.online {
            if cpus.len() < 2 && plan.fifo_spin {
                w.push(format!(
                    "only {} online CPU: a SCHED_FIFO spin starves everything else",
                    cpus.len()
                ));
            }
            if let Some(c) = plan.rt_core
                && !cpus.contains(&c)
            {
                w.push(format!(
                    "RT core {c} is not online (online: {})",
                    cpus_to_string(cpus)
                ));
            }
        }
        w
    }
}

impl fmt::Display for EnvReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "sched_rt_runtime_us : {}", self.rt_runtime_us)?;
        writeln!(f, "sched_rt_period_us  : {}", self.rt_period_us)?;
        match &self.cpu_dma_latency_us {
            Reading::Value(v) if *v == DMA_LATENCY_DEFAULT_US => {
                writeln!(f, "cpu_dma_latency     : {v} µs (default: no request held)")?
            }
            Reading::Value(v) => writeln!(f, "cpu_dma_latency     : {v} µs (a request is held)")?,
            r => writeln!(f, "cpu_dma_latency     : {r}")?,
        }
        let list = |r: &Reading<Vec<usize>>| match r {
            Reading::Value(v) => cpus_to_string(v),
            other => other.missing_text(),
        };
        writeln!(f, "online CPUs         : {}", list(&self.online))?;
        writeln!(f, "isolated CPUs       : {}", list(&self.isolated))?;
        writeln!(f, "nohz_full CPUs      : {}", list(&self.nohz_full))?;
        writeln!(
            f,
            "shield (other CPUs) : {}",
            match &self.shield_system_cpus {
                Reading::Absent => "(none: no rt-tune shield up)".to_string(),
                r => list(r),
            }
        )?;
        match &self.preemption {
            Reading::Value(p) => writeln!(
                f,
                "preemption          : {}{} (from {})",
                p.model,
                if p.dynamic && p.model != PreemptModel::DynamicUnknown {
                    " [PREEMPT_DYNAMIC]"
                } else {
                    ""
                },
                p.source
            )?,
            r => writeln!(f, "preemption          : {}", r.missing_text())?,
        }
        writeln!(f, "cpuidle driver/gov  : {}", self.cpuidle)?;
        match &self.fair_server_runtime_ns {
            Reading::Value(v) => {
                let g: Vec<String> = v
                    .iter()
                    .map(|(c, ns)| format!("cpu{c}={} ms", ns / 1_000_000))
                    .collect();
                writeln!(f, "fair server runtime : {}", g.join(", "))?
            }
            r => writeln!(
                f,
                "fair server runtime : {}{}",
                r.missing_text(),
                match self.kernel_release.value() {
                    Some(rel) if *rel >= FAIR_SERVER_SINCE =>
                        format!(" (kernel {}.{}: present, default 50 ms/1 s)", rel.0, rel.1),
                    Some(rel) => format!(" (kernel {}.{}: none)", rel.0, rel.1),
                    None => String::new(),
                }
            )?,
        }
        if self.governors.is_empty() {
            writeln!(f, "cpufreq governor    : (no cpufreq)")?;
        } else {
            let g: Vec<String> = self
                .governors
                .iter()
                .map(|(c, g)| format!("cpu{c}={g}"))
                .collect();
            writeln!(f, "cpufreq governor    : {}", g.join(", "))?;
        }
        Ok(())
    }
}

/// Helper for tests and tools: writes `content` at `root/rel`, creating parents.
pub fn write_fake(root: &Path, rel: &str, content: &[u8]) -> io::Result<PathBuf> {
    let p = root.join(rel);
    if let Some(parent) = p.parent() {
        fs::create_dir_all(parent)?;
    }
    fs::write(&p, content)?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists() {
        assert_eq!(parse_cpu_list("0-1\n"), Some(vec![0, 1]));
        assert_eq!(parse_cpu_list(""), Some(vec![]));
        assert_eq!(parse_cpu_list("\n"), Some(vec![]));
        assert_eq!(parse_cpu_list("0,2-4,7"), Some(vec![0, 2, 3, 4, 7]));
        assert_eq!(parse_cpu_list("0-6:2"), Some(vec![0, 2, 4, 6]));
        assert_eq!(parse_cpu_list("3-1"), None);
        assert_eq!(parse_cpu_list("x"), None);
    }

    #[test]
    fn ints() {
        assert_eq!(parse_int("950000\n"), Some(950_000));
        assert_eq!(parse_int("-1\n"), Some(-1));
        assert_eq!(parse_int("abc"), None);
    }

    #[test]
    fn preempt_debugfs() {
        assert_eq!(
            parse_preempt_debugfs("none voluntary (full) lazy\n"),
            Some(PreemptModel::Full)
        );
        assert_eq!(
            parse_preempt_debugfs("(none) voluntary full\n"),
            Some(PreemptModel::None)
        );
        assert_eq!(
            parse_preempt_debugfs("none (voluntary) full\n"),
            Some(PreemptModel::Voluntary)
        );
        assert_eq!(parse_preempt_debugfs("none voluntary full\n"), None);
    }

    #[test]
    fn kernel_version() {
        let this_vm = "Linux version 6.18.44-fc-v1607 (builder@sandboxing) (gcc (GCC) 16.2.0) \
                       #1 SMP PREEMPT_DYNAMIC @0";
        for (version, expected) in [
            (this_vm, (PreemptModel::DynamicUnknown, true)),
            (
                "#1 SMP PREEMPT_RT Thu Jan 1 00:00:00 UTC 2025",
                (PreemptModel::Rt, false),
            ),
            (
                "#1 SMP PREEMPT_DYNAMIC PREEMPT_RT Thu",
                (PreemptModel::Rt, true),
            ),
            ("#1 SMP PREEMPT Fri", (PreemptModel::Full, false)),
            (
                "#1 SMP Debian 6.1.0",
                (PreemptModel::NoneOrVoluntary, false),
            ),
        ] {
            assert_eq!(parse_kernel_version_preempt(version), expected, "{version}");
        }
    }

    #[test]
    fn kernel_release() {
        assert_eq!(
            parse_kernel_release("Linux version 6.18.44-fc-v1607 (builder@sandboxing) #1 SMP"),
            Some((6, 18))
        );
        assert_eq!(parse_kernel_release("5.15.0-91-generic"), Some((5, 15)));
        assert_eq!(parse_kernel_release("Linux version x"), None);
    }

    #[test]
    fn dma_latency_and_cmdline() {
        assert_eq!(parse_cpu_dma_latency(&0i32.to_ne_bytes()), Some(0));
        assert_eq!(
            parse_cpu_dma_latency(&DMA_LATENCY_DEFAULT_US.to_ne_bytes()),
            Some(DMA_LATENCY_DEFAULT_US)
        );
        assert_eq!(parse_cpu_dma_latency(b"0x00000000\n"), Some(0));
        assert_eq!(parse_cpu_dma_latency(b"12\n"), Some(12));
        assert_eq!(parse_cpu_dma_latency(b"x"), None);
        let cl = "quiet isolcpus=1 nohz_full=1 preempt=full -- --init preempt=none";
        assert_eq!(cmdline_param(cl, "isolcpus"), Some("1"));
        assert_eq!(cmdline_param(cl, "preempt"), Some("full"));
        assert_eq!(cmdline_param("a=1 -- preempt=none", "preempt"), None);
    }

    fn fake_root(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!(
            "realtime-env-{tag}-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        fs::create_dir_all(&d).unwrap();
        d
    }

    fn like_this_vm(root: &Path) {
        write_fake(root, paths::RT_RUNTIME, b"950000\n").unwrap();
        write_fake(root, paths::RT_PERIOD, b"1000000\n").unwrap();
        write_fake(
            root,
            paths::CPU_DMA_LATENCY,
            &DMA_LATENCY_DEFAULT_US.to_ne_bytes(),
        )
        .unwrap();
        write_fake(root, paths::ISOLATED, b"\n").unwrap();
        write_fake(root, paths::ONLINE, b"0-1\n").unwrap();
        write_fake(
            root,
            paths::PROC_VERSION,
            b"Linux version 6.18.44 #1 SMP PREEMPT_DYNAMIC @0\n",
        )
        .unwrap();
        write_fake(root, paths::CMDLINE, b"quiet -- --init\n").unwrap();
        write_fake(root, paths::CPUIDLE_DRIVER, b"haltpoll\n").unwrap();
        write_fake(root, paths::CPUIDLE_GOVERNOR, b"haltpoll\n").unwrap();
    }

    #[test]
    fn report_from_fake_tree_like_this_vm() {
        let root = fake_root("vm");
        like_this_vm(&root);
        let r = read_environment(&root);
        assert_eq!(r.rt_runtime_us, Reading::Value(950_000));
        assert_eq!(r.cpu_dma_latency_us, Reading::Value(DMA_LATENCY_DEFAULT_US));
        assert_eq!(r.online, Reading::Value(vec![0, 1]));
        assert_eq!(r.isolated, Reading::Value(vec![]));
        assert_eq!(r.nohz_full, Reading::Absent);
        assert_eq!(
            r.preemption.value().unwrap().model,
            PreemptModel::DynamicUnknown
        );
        assert_eq!(r.cpuidle, Reading::Value("haltpoll/haltpoll".into()));
        assert!(r.governors.is_empty());

        let plan = Plan {
            fifo_spin: true,
            sleeps: false,
            rt_core: Some(1),
        };
        let w = r.warnings(&plan);
        let has = |s: &str| w.iter().any(|l| l.contains(s));
        assert!(has("RT throttling active"), "{w:#?}");
        assert!(has("stopped for 50 ms every 1000 ms"), "{w:#?}");
        assert!(has("nobody holds it"));
        assert!(has("RT core 1 is not isolated"));
        assert!(!has("shielded"), "{w:#?}");
        // With the shield up, the warning says what it does and does not keep away.
        write_fake(&root, paths::SHIELD_SYSTEM_CPUS, b"0\n").unwrap();
        let shielded = read_environment(&root);
        assert_eq!(shielded.shield_system_cpus, Reading::Value(vec![0]));
        let ws = shielded.warnings(&plan);
        assert!(
            ws.iter()
                .any(|l| l.contains("RT core 1 is shielded, not isolated")
                    && l.contains("CPUs [0] (cpuset nanotrack-system)")),
            "{ws:#?}"
        );
        assert!(!ws.iter().any(|l| l.contains("is not isolated")), "{ws:#?}");
        assert!(shielded.to_string().contains("shield (other CPUs) : [0]"));
        fs::remove_file(root.join(paths::SHIELD_SYSTEM_CPUS)).unwrap();
        assert!(has("nohz_full"));
        assert!(has("PREEMPT_DYNAMIC"));
        assert!(has("kernel 6.18 has the fair deadline server"), "{w:#?}");
        // Without a FIFO spin, throttling is not a warning.
        let w2 = r.warnings(&Plan {
            fifo_spin: false,
            ..plan
        });
        assert!(!w2.iter().any(|l| l.contains("RT throttling")));
        let text = r.to_string();
        assert!(text.contains("sched_rt_runtime_us : 950000"));
        assert!(text.contains("default: no request held"));
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn report_from_tuned_rt_tree_has_no_warnings() {
        let root = fake_root("rt");
        write_fake(&root, paths::RT_RUNTIME, b"-1\n").unwrap();
        write_fake(&root, paths::RT_PERIOD, b"1000000\n").unwrap();
        write_fake(&root, paths::CPU_DMA_LATENCY, &0i32.to_ne_bytes()).unwrap();
        write_fake(&root, paths::ISOLATED, b"2-3\n").unwrap();
        write_fake(&root, paths::NOHZ_FULL, b"2-3\n").unwrap();
        write_fake(&root, paths::ONLINE, b"0-3\n").unwrap();
        write_fake(
            &root,
            paths::PROC_VERSION,
            b"Linux version 6.12.1-rt #1 SMP PREEMPT_RT x\n",
        )
        .unwrap();
        for c in 0..4 {
            let rt: &[u8] = if c == 2 { b"0\n" } else { b"50000000\n" };
            write_fake(&root, &format!("{}/cpu{c}/runtime", paths::FAIR_SERVER), rt).unwrap();
        }
        for c in 0..4 {
            write_fake(
                &root,
                &format!("{}/cpu{c}/cpufreq/scaling_governor", paths::CPU_DIR),
                b"performance\n",
            )
            .unwrap();
        }
        let r = read_environment(&root);
        let w = r.warnings(&Plan {
            fifo_spin: true,
            sleeps: true,
            rt_core: Some(2),
        });
        assert!(w.is_empty(), "{w:#?}");
        assert_eq!(r.governors.len(), 4);
        assert_eq!(r.fair_server_runtime_ns.value().unwrap().len(), 4);
        // The fair server is active on core 3.
        let w = r.warnings(&Plan {
            fifo_spin: true,
            sleeps: true,
            rt_core: Some(3),
        });
        assert!(
            w.iter()
                .any(|l| l.contains("fair deadline server active (cpu3=50 ms)")),
            "{w:#?}"
        );
        // A powersave governor is flagged.
        write_fake(
            &root,
            &format!("{}/cpu1/cpufreq/scaling_governor", paths::CPU_DIR),
            b"powersave\n",
        )
        .unwrap();
        let w = read_environment(&root).warnings(&Plan::default());
        assert!(w.iter().any(|l| l.contains("cpu1=powersave")), "{w:#?}");
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn preemption_sources() {
        let root = fake_root("pre");
        write_fake(&root, paths::PROC_VERSION, b"#1 SMP PREEMPT_DYNAMIC\n").unwrap();
        write_fake(&root, paths::CMDLINE, b"preempt=full\n").unwrap();
        let p = read_preemption(&root);
        assert_eq!(p.value().unwrap().model, PreemptModel::Full);
        write_fake(
            &root,
            paths::PREEMPT_DEBUGFS,
            b"none (voluntary) full lazy\n",
        )
        .unwrap();
        let p = read_preemption(&root);
        assert_eq!(p.value().unwrap().model, PreemptModel::Voluntary);
        assert!(p.value().unwrap().source.contains("debug"));
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn missing_everything_is_reported_not_panicking() {
        let root = fake_root("empty");
        let r = read_environment(&root);
        assert_eq!(r.rt_runtime_us, Reading::Absent);
        let w = r.warnings(&Plan {
            fifo_spin: true,
            sleeps: true,
            rt_core: Some(0),
        });
        assert!(w.iter().any(|l| l.contains("throttling state unknown")));
        let _ = r.to_string();
        fs::remove_dir_all(root).unwrap();
    }

    #[test]
    fn real_system_report_matches_what_the_kernel_says() {
        let r = EnvReport::read();
        let text = r.to_string();
        let _ = r.warnings(&Plan::default());
        // RT throttling, read here with plain std
        let runtime: i64 = fs::read_to_string("/proc/sys/kernel/sched_rt_runtime_us")
            .expect("sched_rt_runtime_us")
            .trim()
            .parse()
            .unwrap();
        assert_eq!(r.rt_runtime_us, Reading::Value(runtime), "{text}");
        assert!(
            text.contains(&format!("sched_rt_runtime_us : {runtime}\n")),
            "{text}"
        );
        // online CPUs: as many as sysconf counts, and printed as a list
        // SAFETY: sysconf only reads a system value.
        let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
        let Reading::Value(cpus) = &r.online else {
            panic!("online CPUs not read: {text}");
        };
        assert_eq!(cpus.len() as i64, online, "{text}");
        assert!(
            text.contains(&format!("online CPUs         : {}\n", cpus_to_string(cpus))),
            "{text}"
        );
        // kernel release: uname's major.minor
        // SAFETY: uname fills the zeroed struct it is given.
        let mut u: libc::utsname = unsafe { std::mem::zeroed() };
        assert_eq!(unsafe { libc::uname(&mut u) }, 0);
        // SAFETY: uname NUL-terminates release.
        let release = unsafe { std::ffi::CStr::from_ptr(u.release.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        let mut parts = release.split(['.', '-']).map(|p| p.parse::<u32>());
        let want = (
            parts.next().unwrap().unwrap(),
            parts.next().unwrap().unwrap(),
        );
        assert_eq!(r.kernel_release, Reading::Value(want), "uname {release}");
    }
}
