//! What iceoryx2 0.10.0 (without its `dev_permissions` feature) creates on disk and in
//! `/dev/shm`, checked even with `umask 000`: shared memory and files are owner-only,
//! directories are at most group-readable (0750: owner rwx, group r-x, others nothing),
//! except the one global management segment which iceoryx2 deliberately makes world
//! read-write (0666, a 16-byte node counter).
//!
//! Its own test binary, because it changes the process-wide umask.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::Path;
use std::time::SystemTime;

use bus::*;
use testkit::unique_instance;

fn created_since(dir: &Path, since: SystemTime, out: &mut Vec<(std::path::PathBuf, u32, bool)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let Ok(md) = e.metadata() else { continue };
        let uid = unsafe { libc::geteuid() };
        if md.uid() != uid {
            continue;
        }
        let recent = md.modified().map(|m| m >= since).unwrap_or(false);
        if md.is_dir() {
            if recent {
                out.push((e.path(), md.permissions().mode() & 0o777, true));
            }
            created_since(&e.path(), since, out);
        } else if recent {
            out.push((e.path(), md.permissions().mode() & 0o777, false));
        }
    }
}

#[test]
fn shared_memory_and_files_are_owner_only_even_with_umask_000() {
    // mtime granularity: step back a little
    let since = SystemTime::now() - std::time::Duration::from_millis(20);
    let old_umask = unsafe { libc::umask(0) };

    let instance = unique_instance("pm");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let io = Bus::open(&instance, Role::Io).unwrap();
    let _ports = (
        io.sensor_publisher().unwrap(),
        rt.sensor_subscriber().unwrap(),
        rt.command_publisher().unwrap(),
        io.command_subscriber().unwrap(),
        rt.telemetry_publisher().unwrap(),
        rt.rt_status_publisher().unwrap(),
        io.io_status_publisher().unwrap(),
        rt.mode_server().unwrap(),
        io.mode_client().unwrap(),
    );
    let sub = rt.sensor_subscriber().unwrap();
    let _ = sub.receive().unwrap();
    unsafe { libc::umask(old_umask) };

    let config = rt.node().config();
    let prefix = config.global.prefix.to_string();
    let root = config.global.root_path().to_string();

    let mut found = Vec::new();
    for entry in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with(&prefix) {
            continue;
        }
        let md = entry.metadata().unwrap();
        if md.modified().unwrap() >= since {
            found.push((entry.path(), md.permissions().mode() & 0o777, false));
        }
    }
    let shm_count = found.len();
    created_since(Path::new(&root), since, &mut found);
    assert!(
        shm_count > 0,
        "no shared memory found under /dev/shm/{prefix}*"
    );
    assert!(found.len() > shm_count, "nothing found under {root}");

    let mut report = String::new();
    for (path, mode, is_dir) in &found {
        report.push_str(&format!("{mode:o} {}\n", path.display()));
        let p = path.to_string_lossy();
        if p.ends_with(".global_mgmt") {
            // iceoryx2 creates this one with `enable_global_access(true)`: the
            // exception is exactly the documented one
            assert_eq!(*mode, 0o666, "global management segment: {mode:o} {p}");
            continue;
        }
        if *is_dir {
            assert_eq!(
                mode & !0o750,
                0,
                "directory more than group-readable: {mode:o} {p}"
            );
        } else {
            assert_eq!(mode & 0o077, 0, "not owner-only: {mode:o} {p}");
        }
    }
    println!("{report}");
}
