//! Helpers for the process-level tests: locate the built binaries, give
//! every test its own iceoryx2 instance, and make sure no child outlives
//! its test (a guard kills it on drop, also when an assertion fails).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The workspace root.
pub fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lives in the workspace")
        .to_path_buf()
}

/// A workspace binary of the same profile as this test
/// (`target/<profile>/<name>`). `./test.sh` builds them before the tests.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (./test.sh does: cargo build --workspace --release --bins)",
        path.display()
    );
    path
}

/// An instance name no other test (or run) uses.
pub fn unique_instance(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    format!(
        "t{tag}{}x{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

/// A fresh temporary directory for one test.
pub fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(unique_instance(tag));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A child process that is killed (SIGKILL) and reaped when dropped.
#[derive(Debug)]
pub struct Proc {
    /// What it is, for messages.
    pub name: String,
    child: Option<Child>,
}

impl Proc {
    /// Spawns `bin(name)` with `args` in the workspace root, stderr to a
    /// file under `log_dir` (read it with [`read_log`]).
    pub fn spawn(name: &str, args: &[&str], log_dir: &Path) -> Self {
        Self::spawn_as(name, name, args, log_dir)
    }

    /// As [`Proc::spawn`], logging to `<label>.stderr` and `<label>.stdout`
    /// (e.g. a restarted process gets its own log).
    pub fn spawn_as(label: &str, name: &str, args: &[&str], log_dir: &Path) -> Self {
        Self::spawn_niced(label, name, args, log_dir, 0)
    }

    /// As [`Proc::spawn_as`], at nice level `nice` (run.sh starts the
    /// analyzer and the supervisor at nice 19 beside the two loops).
    pub fn spawn_niced(label: &str, name: &str, args: &[&str], log_dir: &Path, nice: i32) -> Self {
        Self::spawn_in(label, name, args, log_dir, nice, None)
    }

    /// As [`Proc::spawn_niced`], started inside the cgroup-v1 cpuset
    /// `cpuset` when given (the one `rt-tune hold --shield-core` names in
    /// `NANOTRACK_RT_CPUSET`: the only one that still has the RT core), as
    /// run.sh starts rt-loop.
    pub fn spawn_in(
        label: &str,
        name: &str,
        args: &[&str],
        log_dir: &Path,
        nice: i32,
        cpuset: Option<&Path>,
    ) -> Self {
        use std::os::fd::AsRawFd as _;
        use std::os::unix::process::CommandExt as _;
        // Opened here, written by the child before exec ("0" = the writer itself).
        let cpuset_procs = cpuset.map(|c| {
            std::fs::OpenOptions::new()
                .write(true)
                .open(c.join("cgroup.procs"))
                .unwrap_or_else(|e| panic!("{}/cgroup.procs: {e}", c.display()))
        });
        let file = |ext: &str| {
            std::fs::File::create(log_dir.join(format!("{label}.{ext}"))).expect("log file")
        };
        let mut command = Command::new(bin(name));
        command
            .args(args)
            .current_dir(workspace())
            .stdin(Stdio::null())
            .stdout(file("stdout"))
            .stderr(file("stderr"));
        if nice != 0 {
            // SAFETY: nice(2) is async-signal-safe; the closure touches no
            // memory of the parent.
            unsafe {
                command.pre_exec(move || {
                    libc::nice(nice);
                    Ok(())
                });
            }
        }
        if let Some(procs) = &cpuset_procs {
            let fd = procs.as_raw_fd();
            // SAFETY: write(2) on an fd opened before the fork is
            // async-signal-safe; the closure allocates nothing.
            unsafe {
                command.pre_exec(move || {
                    if libc::write(fd, b"0\n".as_ptr().cast(), 2) == 2 {
                        Ok(())
                    } else {
                        Err(std::io::Error::last_os_error())
                    }
                });
            }
        }
        let child = command
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Self {
            name: label.to_owned(),
            child: Some(child),
        }
    }

    /// SIGKILL now and reap: the process gets no chance to clean up.
    pub fn kill_now(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Whether it is still running.
    pub fn running(&mut self) -> bool {
        self.child
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// The pid.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Sends a signal.
    pub fn signal(&self, signal: i32) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on our own child's pid; no memory is touched.
            unsafe {
                libc::kill(c.id() as i32, signal);
            }
        }
    }

    /// Waits for exit up to `timeout`; `None` if still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let end = Instant::now() + timeout;
        let child = self.child.as_mut()?;
        loop {
            if let Ok(Some(status)) = child.try_wait() {
                self.child = None;
                return Some(status);
            }
            if Instant::now() >= end {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// SIGTERM, then wait (SIGKILL after `timeout`).
    pub fn terminate(&mut self, timeout: Duration) -> Option<ExitStatus> {
        self.signal(libc::SIGTERM);
        let status = self.wait_timeout(timeout);
        if status.is_none() {
            self.signal(libc::SIGKILL);
            let _ = self.wait_timeout(Duration::from_secs(5));
        }
        status
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Reads a child's stderr log.
pub fn read_log(log_dir: &Path, name: &str) -> String {
    std::fs::read_to_string(log_dir.join(format!("{name}.stderr"))).unwrap_or_default()
}

/// Reads a child's stdout log.
pub fn read_stdout(log_dir: &Path, name: &str) -> String {
    std::fs::read_to_string(log_dir.join(format!("{name}.stdout"))).unwrap_or_default()
}

/// Polls `f` every 5 ms until it is true or `timeout` passes.
pub fn wait_for(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    f()
}

/// A 2-D float64 NPY array (C order): `(rows, columns, data)`.
pub fn read_npy_f64(path: &Path) -> (usize, usize, Vec<f64>) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{} is not NPY", path.display());
    let (header_len, offset) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
    };
    let header = std::str::from_utf8(&bytes[offset..offset + header_len]).expect("ascii header");
    assert!(header.contains("'descr': '<f8'"), "{header}");
    assert!(header.contains("'fortran_order': False"), "{header}");
    let shape = &header[header.find("'shape': (").expect("shape") + 10..];
    let shape = &shape[..shape.find(')').expect("shape end")];
    let dims: Vec<usize> = shape
        .split(',')
        .filter_map(|d| d.trim().parse().ok())
        .collect();
    let (rows, cols) = match dims.as_slice() {
        [r] => (*r, 1),
        [r, c] => (*r, *c),
        other => panic!("unexpected shape {other:?}"),
    };
    let data: Vec<f64> = bytes[offset + header_len..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    assert_eq!(data.len(), rows * cols, "{}", path.display());
    (rows, cols, data)
}

/// Serialises the process-level tests of one test binary: each spins up to
/// two real-time processes and the machine may have only two cores (a failed
/// test does not block the others).
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Runs `bin(name)` with `args` to completion in the workspace root:
/// (exit code, stdout, stderr); the code is -1 when a signal ended it.
pub fn run(name: &str, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(bin(name))
        .args(args)
        .current_dir(workspace())
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running {name}: {e}"));
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `supervisor --instance INSTANCE status --json`, parsed (`Null` if it did
/// not print one JSON object), and its exit code.
pub fn status_json(instance: &str) -> (i32, serde_json::Value) {
    let (code, out, _) = run("supervisor", &["--instance", instance, "status", "--json"]);
    (
        code,
        serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null),
    )
}

/// What is left of `instance` in shared memory: the iceoryx2 services named
/// `nanotrack/<instance>/...` and the nodes of the instance (alive or dead),
/// as names. iceoryx2 hashes the file names in `/dev/shm` and
/// `/tmp/iceoryx2`, so the instance is found through iceoryx2's own listing
/// of the static service configs and the node directories those files hold.
pub fn leftovers(instance: &str) -> Vec<String> {
    use bus::iceoryx2::node::{NodeState, NodeView};
    use bus::iceoryx2::prelude::*;
    let prefix = format!("nanotrack/{instance}/");
    let config = bus::iceoryx2::config::Config::global_config();
    let mut found = Vec::new();
    // a listing that fails would report nothing left: it must not pass
    bus::service::RtIpc::list(config, |s| {
        let name = s.static_details.name().as_str();
        if name.starts_with(&prefix) {
            found.push(format!("service {name}"));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 services failed: {e:?}"));
    Node::<bus::service::RtIpc>::list(config, |state| {
        let (details, what) = match &state {
            NodeState::Alive(v) => (v.details().clone(), "alive"),
            NodeState::Dead(v) => (v.details().clone(), "dead"),
            _ => (None, ""),
        };
        if let Some(d) = details
            && d.name().as_str().starts_with(&prefix)
        {
            found.push(format!("{what} node {}", d.name().as_str()));
        }
        CallbackProgression::Continue
    })
    .unwrap_or_else(|e| panic!("listing the iceoryx2 nodes failed: {e:?}"));
    found
}

/// Removes what killed processes of `instance` left (iceoryx2 dead-node
/// cleanup, as `supervisor cleanup` does) and returns what is still there
/// afterwards; a test asserts that this is empty once its children are gone.
pub fn clean_up_instance(instance: &str) -> Vec<String> {
    if let Ok(tool) = bus::Bus::open(instance, bus::Role::Tool) {
        let _ = tool.cleanup_dead_nodes();
    }
    leftovers(instance)
}

/// Resident set size of a process (`VmRSS` of `/proc/PID/status`), KiB.
pub fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// The number after the last `key` in `text` (e.g. `"deadline misses 12"`).
pub fn number_after(text: &str, key: &str) -> Option<u64> {
    let at = text.rfind(key)?;
    text[at + key.len()..]
        .trim_start()
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
}

/// Cleans up an instance when dropped (declare it before the children so
/// that it drops after them): a failing test that SIGKILLs its children
/// still leaves no dead node or service behind.
#[derive(Debug)]
pub struct CleanOnDrop(pub String);

impl Drop for CleanOnDrop {
    fn drop(&mut self) {
        let _ = clean_up_instance(&self.0);
    }
}
