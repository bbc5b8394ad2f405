//! The records of the machine tuning that `rt-tune hold` changed, written
//! **before** each change, so that a holder killed by SIGKILL leaves enough
//! behind for the next start (or `rt-tune restore`) to put the machine back
//! instead of taking the damaged values for the original ones.
//!
//! Layout, below the root (`/` in production, a fake tree in tests), in
//! [`RECORDS_DIR`] = `run/nanotrack` (a tmpfs: the records go with a reboot,
//! as does the tuning they describe):
//!
//! * `lock` — `flock`ed for every read-modify-write of the records and the
//!   change that goes with it (apply, release, restore), so holders never
//!   interleave;
//! * `machine.json` — the machine-level part, shared by every holder: the
//!   original `sched_rt_runtime_us` (saved by the first holder that changed
//!   it, written back when the last holder that needs it is gone) and the
//!   shield ([`crate::shield::ShieldRecord`]: hierarchy, shielded cores, the
//!   IRQs' old affinities);
//! * `tune-<instance>.json` — one per holder ([`Holder`]): its pid and start
//!   time (a reused pid is not taken for the holder), its guardian, and what
//!   it needs (RT throttling off, which core shielded).
//!
//! A holder is alive while a process with its pid and start time exists
//! and is not a zombie ([`alive`]). Whatever only dead holders needed is put
//! back by `realtime::tune` the next time the records are locked.
//! `cpu_dma_latency` needs no record: the kernel drops the request when the
//! holder's fd is closed, also when it is killed.

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::shield::ShieldRecord;

/// The records' directory, relative to the root.
pub const RECORDS_DIR: &str = "run/nanotrack";
/// Format version of the records.
pub const VERSION: u32 = 1;

/// One holder of the tuning (`tune-<instance>.json`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holder {
    /// Format version.
    pub version: u32,
    /// The instance name (one holder per instance).
    pub instance: String,
    /// The holder's pid (`rt-tune hold`).
    pub pid: u32,
    /// Its start time (clock ticks after boot, `/proc/PID/stat` field 22).
    pub start_time: u64,
    /// The pid of its guardian (restores if the holder is killed), if any.
    pub guardian_pid: Option<u32>,
    /// It needs RT throttling off.
    pub unthrottle_rt: bool,
    /// It needs this core shielded.
    pub shield_core: Option<usize>,
}

impl Holder {
    /// `instance X (pid P)`.
    pub fn describe(&self) -> String {
        format!("instance {} (pid {})", self.instance, self.pid)
    }
}

/// The machine-level record (`machine.json`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MachineRecord {
    /// Format version.
    pub version: u32,
    /// `sched_rt_runtime_us` before nanotrack wrote -1 (`None`: nanotrack has
    /// not changed it).
    pub rt_runtime_us: Option<i64>,
    /// The shield, while one is up.
    pub shield: Option<ShieldRecord>,
}

impl MachineRecord {
    /// Nothing is changed.
    pub fn is_empty(&self) -> bool {
        self.rt_runtime_us.is_none() && self.shield.is_none()
    }

    /// Every file the record would have written lies below `root`'s cgroup
    /// hierarchies or `proc/irq`, without `..`: a record is never a way to
    /// make rt-tune write elsewhere.
    pub fn check_paths(&self, root: &Path) -> Result<(), String> {
        use crate::shield::Hierarchy;
        let Some(s) = &self.shield else {
            return Ok(());
        };
        let mut paths: Vec<&Path> = s.irqs.iter().map(|i| i.path.as_path()).collect();
        match &s.hierarchy {
            Hierarchy::V1 { cpuset, system } => paths.extend([cpuset.as_path(), system.as_path()]),
            Hierarchy::V2 {
                root: cg,
                partitions,
                ..
            } => {
                paths.push(cg);
                paths.extend(partitions.iter().map(|p| p.path.as_path()));
            }
        }
        let allowed = [
            root.join("sys/fs/cgroup"),
            root.join(crate::shield::PROC_IRQ),
        ];
        for p in paths {
            let inside = allowed.iter().any(|a| p.starts_with(a));
            let dotdot = p
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir));
            if !inside || dotdot {
                return Err(format!(
                    "the record names {} (outside {} and {}): not used",
                    p.display(),
                    allowed[0].display(),
                    allowed[1].display()
                ));
            }
        }
        Ok(())
    }
}

/// The start time of process `pid` and whether it is a zombie, from
/// `/proc/PID/stat` (always the real `/proc`: pids are real also in tests
/// with a fake root).
pub fn process_start(pid: u32) -> Option<(u64, bool)> {
    let text = fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &text[text.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let zombie = matches!(fields.first(), Some(&"Z") | Some(&"X"));
    Some((fields.get(19)?.parse().ok()?, zombie))
}

/// This process's start time.
pub fn own_start_time() -> u64 {
    process_start(std::process::id()).map_or(0, |(t, _)| t)
}

/// Whether the process that had `pid` at `start_time` still runs (a zombie
/// does not: it only waits for its parent to reap it).
pub fn alive(pid: u32, start_time: u64) -> bool {
    matches!(process_start(pid), Some((t, false)) if t == start_time)
}

/// Whether `name` is a valid instance name: 1-64 of `[A-Za-z0-9_.-]`, not
/// starting with `.` (it becomes a file name).
pub fn valid_instance(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

/// The records, locked while this value lives.
#[derive(Debug)]
pub struct Records {
    root: PathBuf,
    dir: PathBuf,
    _lock: File,
}

fn json_err(path: &Path, e: impl std::fmt::Display) -> String {
    format!("{}: {e}", path.display())
}

impl Records {
    /// The records' directory below `root`.
    pub fn dir_at(root: &Path) -> PathBuf {
        root.join(RECORDS_DIR)
    }

    /// Creates the directory if needed and takes its lock (waits for
    /// another holder's apply or release, which take milliseconds). The
    /// directory must be this user's and writable by no one else: what the
    /// records say is written back into the kernel's files by root.
    pub fn lock(root: &Path) -> Result<Self, String> {
        use std::os::unix::fs::MetadataExt as _;
        let dir = Self::dir_at(root);
        fs::create_dir_all(&dir).map_err(|e| json_err(&dir, e))?;
        let meta = fs::metadata(&dir).map_err(|e| json_err(&dir, e))?;
        let me = rustix::process::geteuid().as_raw();
        if !meta.is_dir() || meta.uid() != me || meta.mode() & 0o022 != 0 {
            return Err(format!(
                "{} is not a directory of uid {me} writable by it alone (uid {}, mode {:o}):                  not trusted",
                dir.display(),
                meta.uid(),
                meta.mode() & 0o7777
            ));
        }
        let path = dir.join("lock");
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| json_err(&path, e))?;
        // Blocks until the lock is ours.
        rustix::fs::flock(&file, rustix::fs::FlockOperation::LockExclusive)
            .map_err(|e| json_err(&path, std::io::Error::from(e)))?;
        Ok(Self {
            root: root.to_path_buf(),
            dir,
            _lock: file,
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn holder_path(&self, instance: &str) -> PathBuf {
        self.dir.join(format!("tune-{instance}.json"))
    }

    fn machine_path(&self) -> PathBuf {
        self.dir.join("machine.json")
    }

    /// Writes `value` to `path` atomically (a temporary file renamed over it).
    fn write_json<T: Serialize>(&self, path: &Path, value: &T) -> Result<(), String> {
        let text = serde_json::to_string_pretty(value).map_err(|e| json_err(path, e))?;
        let tmp = path.with_extension("json.tmp");
        let mut f = File::create(&tmp).map_err(|e| json_err(&tmp, e))?;
        f.write_all(text.as_bytes())
            .and_then(|()| f.write_all(b"\n"))
            .and_then(|()| f.sync_all())
            .map_err(|e| json_err(&tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| json_err(path, e))
    }

    /// Every holder record: `Ok` parsed, `Err((file, why))` unreadable.
    pub fn holders(&self) -> Vec<Result<Holder, (PathBuf, String)>> {
        let Ok(dir) = fs::read_dir(&self.dir) else {
            return Vec::new();
        };
        let mut out: Vec<Result<Holder, (PathBuf, String)>> = dir
            .flatten()
            .filter(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.starts_with("tune-") && name.ends_with(".json")
            })
            .map(|e| {
                let path = e.path();
                fs::read_to_string(&path)
                    .map_err(|err| err.to_string())
                    .and_then(|t| serde_json::from_str::<Holder>(&t).map_err(|err| err.to_string()))
                    .map_err(|why| (path, why))
            })
            .collect();
        out.sort_by_key(|h| match h {
            Ok(h) => h.instance.clone(),
            Err((p, _)) => p.display().to_string(),
        });
        out
    }

    /// Writes (or replaces) a holder's record.
    pub fn write_holder(&self, holder: &Holder) -> Result<(), String> {
        self.write_json(&self.holder_path(&holder.instance), holder)
    }

    /// Removes a holder's record (absent is fine).
    pub fn remove_holder(&self, instance: &str) -> Result<(), String> {
        remove(&self.holder_path(instance))
    }

    /// Removes an unreadable record file.
    pub fn remove_file(&self, path: &Path) -> Result<(), String> {
        remove(path)
    }

    /// The machine record (empty when there is none); `Err` when it exists
    /// but cannot be read (then nothing may be changed on its basis).
    pub fn machine(&self) -> Result<MachineRecord, String> {
        let path = self.machine_path();
        match fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str::<MachineRecord>(&text)
                .map_err(|e| json_err(&path, e))
                .and_then(|m| {
                    m.check_paths(&self.root)
                        .map(|()| m)
                        .map_err(|e| json_err(&path, e))
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(MachineRecord {
                version: VERSION,
                ..MachineRecord::default()
            }),
            Err(e) => Err(json_err(&path, e)),
        }
    }

    /// Saves the machine record; an empty one is removed.
    pub fn write_machine(&self, machine: &MachineRecord) -> Result<(), String> {
        if machine.is_empty() {
            remove(&self.machine_path())
        } else {
            self.write_json(&self.machine_path(), machine)
        }
    }
}

fn remove(path: &Path) -> Result<(), String> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(json_err(path, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn liveness_follows_pid_and_start_time() {
        let me = std::process::id();
        let start = own_start_time();
        assert!(start > 0);
        assert!(alive(me, start));
        assert!(!alive(me, start + 1), "a reused pid is not the holder");
        // A zombie: a child that exited and is not reaped yet.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        let (child_start, _) = process_start(pid).unwrap();
        let gone = (0..500).any(|_| {
            std::thread::sleep(std::time::Duration::from_millis(2));
            !alive(pid, child_start)
        });
        assert!(gone, "an exited child (a zombie until reaped) is not alive");
        child.wait().unwrap();
        assert!(!alive(pid, child_start));
    }

    #[test]
    fn instance_names_are_file_names() {
        for ok in ["nanotrack", "wt13-a", "pid1234", "a.b_c"] {
            assert!(valid_instance(ok), "{ok}");
        }
        for bad in ["", ".hidden", "a/b", "a b", &"x".repeat(65)] {
            assert!(!valid_instance(bad), "{bad}");
        }
    }

    #[test]
    fn records_round_trip_and_an_empty_machine_record_is_removed() {
        let root = std::env::temp_dir().join(format!(
            "realtime-records-{}-{}",
            std::process::id(),
            crate::clock::monotonic_ns()
        ));
        let records = Records::lock(&root).unwrap();
        assert!(records.machine().unwrap().is_empty());
        let h = Holder {
            version: VERSION,
            instance: "a".into(),
            pid: 1,
            start_time: 2,
            guardian_pid: Some(3),
            unthrottle_rt: true,
            shield_core: Some(1),
        };
        records.write_holder(&h).unwrap();
        fs::write(records.dir().join("tune-broken.json"), "{").unwrap();
        let all = records.holders();
        assert_eq!(all.len(), 2);
        assert_eq!(
            all.iter()
                .filter_map(|r| r.as_ref().ok())
                .collect::<Vec<_>>(),
            [&h]
        );
        assert_eq!(all.iter().filter(|r| r.is_err()).count(), 1);
        let m = MachineRecord {
            version: VERSION,
            rt_runtime_us: Some(950_000),
            shield: None,
        };
        records.write_machine(&m).unwrap();
        assert_eq!(records.machine().unwrap(), m);
        records.write_machine(&MachineRecord::default()).unwrap();
        assert!(!records.dir().join("machine.json").exists());
        records.remove_holder("a").unwrap();
        records.remove_holder("a").unwrap();

        // A record naming a file elsewhere is not used.
        let evil = format!(
            r#"{{"version":1,"rt_runtime_us":null,"shield":{{"hierarchy":{{"cgroup":"v1",
            "cpuset":"{0}/sys/fs/cgroup/cpuset","system":"{0}/sys/fs/cgroup/cpuset/x"}},
            "cpus":[0,1],"cores":[1],"irqs":[{{"path":"{0}/proc/irq/../../etc/passwd",
            "affinity":"x"}}]}}}}"#,
            root.display()
        );
        fs::write(records.dir().join("machine.json"), evil).unwrap();
        let e = records.machine().unwrap_err();
        assert!(e.contains("not used"), "{e}");
        drop(records);

        // A directory others may write to is not trusted.
        use std::os::unix::fs::PermissionsExt as _;
        fs::set_permissions(Records::dir_at(&root), fs::Permissions::from_mode(0o777)).unwrap();
        let e = Records::lock(&root).unwrap_err();
        assert!(e.contains("not trusted"), "{e}");
        fs::remove_dir_all(&root).unwrap();
    }
}
