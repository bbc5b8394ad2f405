//! Issue 13, item 6: a stop must never lose outputs. A Ctrl-C on run.sh
//! gives plant-sim and the analyzer a second signal milliseconds after the
//! first; they used to `_exit` on it (truncated .hlog files, no timing
//! table, an NPY whose header said 0 rows). SIGHUP and SIGQUIT were not
//! handled at all, so a driver killed by a hang-up never drove 0 A. Now
//! every binary of the set stops cleanly on SIGINT, SIGTERM, SIGHUP and
//! SIGQUIT, a second signal waits for the files, and every file is complete
//! afterwards: one-shot files are written under a temporary name and
//! renamed, the analyzer's NPY header is rewritten on every flush, the hlogs
//! are flushed after every interval. A streamed file (hlog, recording) is
//! written as `.NAME.partial` and renamed when it is finished; what a
//! SIGKILL leaves under that name is still readable (whole hlog intervals,
//! an NPY header that counts the rows on disk).

use std::path::{Path, PathBuf};
use std::time::Duration;

use testkit::set::{plant_sim_args, rt_loop_args};
use testkit::{
    CleanOnDrop, Proc, clean_up_instance, read_log, serial, status_json, temp_dir, wait_for,
};

struct Set {
    dir: PathBuf,
    rt: Proc,
    io: Proc,
    an: Proc,
    /// Last, so that it is cleaned up after the processes are killed.
    instance: CleanOnDrop,
}

fn start(tag: &str) -> Set {
    let clean = CleanOnDrop::unique(tag);
    let instance = clean.name();
    let dir = temp_dir(tag);
    for d in ["rt", "io"] {
        std::fs::create_dir_all(dir.join(d)).unwrap();
    }
    let p = |rel: &str| dir.join(rel).to_str().unwrap().to_owned();
    let rt = Proc::spawn(
        "rt-loop",
        &rt_loop_args(instance, &["--mode", "analyze", "--out", &p("rt")]),
        &dir,
    );
    let io = Proc::spawn(
        "plant-sim",
        &plant_sim_args(
            instance,
            &[
                "--duration",
                "60",
                "--record",
                &p("io/record.npy"),
                "--out",
                &p("io"),
            ],
        ),
        &dir,
    );
    let an = Proc::spawn(
        "analyzer",
        &[
            "record",
            "--instance",
            instance,
            "--out",
            &p("analyzer.npy"),
            "--duration",
            "60",
        ],
        &dir,
    );
    let set = Set {
        dir,
        rt,
        io,
        an,
        instance: clean,
    };
    assert!(
        wait_for(Duration::from_secs(30), || {
            status_json(set.instance.name()).1["rt_loop"]["last_seq"].as_u64() > Some(40_000)
        }),
        "the set did not run\n{}",
        read_log(&set.dir, "rt-loop")
    );
    set
}

/// Every file of the set is there, complete and parseable; no partial file
/// is left.
fn assert_outputs_complete(set: &Set, what: &str) {
    let dir = &set.dir;
    assert_recorded(
        &dir.join("io/record.npy"),
        &recfile::IO_RECORD,
        40_000,
        "plant-sim",
        what,
    );
    assert_recorded(
        &dir.join("analyzer.npy"),
        &recfile::RECORDING,
        20_000,
        "the analyzer",
        what,
    );
    for (sub, program, names) in [
        (
            "rt",
            "rt-loop",
            &["period", "transport", "compute", "sample_to_command"][..],
        ),
        ("io", "plant-sim", &["period", "round_trip", "latency"][..]),
    ] {
        for name in names {
            let path = dir.join(sub).join(format!("{program}-{name}.hlog"));
            let text = std::fs::read_to_string(&path)
                .unwrap_or_else(|e| panic!("{what}: {}: {e}", path.display()));
            assert!(text.ends_with('\n'), "{what}: {} cut short", path.display());
            let h = realtime::timing::read_hlog(&path, None)
                .unwrap_or_else(|e| panic!("{what}: {}: {e}", path.display()));
            assert!(!h.is_empty(), "{what}: {} is empty", path.display());
        }
        let table = dir.join(sub).join(format!("{program}-timing.txt"));
        let text = std::fs::read_to_string(&table)
            .unwrap_or_else(|e| panic!("{what}: {}: {e}", table.display()));
        assert!(
            text.contains("p50") || text.contains("p99"),
            "{what}: {text}"
        );
    }
    let partial: Vec<_> = walk(dir)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(".partial"))
        .collect();
    assert!(partial.is_empty(), "{what}: left {partial:?}");
}

/// `who`'s recording at `path` reads back with `schema` and more than
/// `more_than` rows.
fn assert_recorded(
    path: &Path,
    schema: &'static recfile::Schema,
    more_than: usize,
    who: &str,
    what: &str,
) {
    let t = recfile::read(path).unwrap();
    println!("{what}: {who} record {} rows", t.rows());
    assert_eq!(t.schema(), Some(schema), "{what}");
    assert!(
        t.rows() > more_than,
        "{what}: {who} recorded {} rows",
        t.rows()
    );
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

fn stop_with(tag: &str, signals: &[i32]) {
    let _serial = serial();
    let mut set = start(tag);
    // the analyzer, the I/O process, the controller: each gets the signals
    // a few milliseconds apart, as after a Ctrl-C on run.sh
    for who in ["analyzer", "plant-sim", "rt-loop"] {
        let p = match who {
            "analyzer" => &mut set.an,
            "plant-sim" => &mut set.io,
            _ => &mut set.rt,
        };
        for (i, &sig) in signals.iter().enumerate() {
            if i > 0 {
                std::thread::sleep(Duration::from_millis(3));
            }
            p.signal(sig);
        }
        p.assert_exits(Duration::from_secs(20), 0, tag);
    }
    // the I/O process drove 0 A before it ended
    let io_log = read_log(&set.dir, "plant-sim");
    assert!(io_log.contains("actuator 0 A"), "{tag}\n{io_log}");
    assert_outputs_complete(&set, tag);
    assert!(clean_up_instance(set.instance.name()).is_empty());
    let _ = std::fs::remove_dir_all(&set.dir);
}

#[test]
fn a_second_signal_waits_for_the_files_of_every_binary() {
    stop_with("sig2", &[libc::SIGINT, libc::SIGTERM]);
}

#[test]
fn sighup_stops_every_binary_cleanly() {
    stop_with("sighup", &[libc::SIGHUP]);
}

#[test]
fn sigquit_stops_every_binary_cleanly() {
    stop_with("sigquit", &[libc::SIGQUIT]);
}

/// A SIGKILL cannot be handled: what it leaves must still be readable. The
/// analyzer's recording is `.analyzer.npy.partial` until it is finished, and
/// its header counts rows that are on disk (it is rewritten at every flush,
/// so it is not the `(0, 7)` of the start); rt-loop's hlogs end at a whole
/// interval. Nothing is left under the files' own names.
#[test]
fn a_sigkill_leaves_readable_partial_files() {
    let _serial = serial();
    let mut set = start("sigkill");
    let dir = set.dir.clone();
    // a second beyond the first flush of the recording and of the hlogs
    std::thread::sleep(Duration::from_millis(2500));
    set.an.kill_now();
    set.rt.kill_now();
    assert!(
        !dir.join("analyzer.npy").exists(),
        "a killed recording has its own name"
    );
    // The reader refuses a header that counts rows the file does not hold,
    // and a file of no rows.
    let partial = dir.join(".analyzer.npy.partial");
    let t = recfile::read(&partial).unwrap_or_else(|e| panic!("the killed recording: {e}"));
    println!("sigkill: analyzer partial file {} rows", t.rows());
    assert_eq!(t.schema(), Some(&recfile::RECORDING));
    for name in ["period", "transport", "compute", "sample_to_command"] {
        let own = dir.join(format!("rt/rt-loop-{name}.hlog"));
        assert!(!own.exists(), "{} exists after a SIGKILL", own.display());
        let path = dir.join(format!("rt/.rt-loop-{name}.hlog.partial"));
        let text =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(text.ends_with('\n'), "{} cut in a line", path.display());
        let h = realtime::timing::read_hlog(&path, None)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(!h.is_empty(), "{} holds no interval", path.display());
    }
    set.io.signal(libc::SIGTERM);
    set.io.assert_exits(
        Duration::from_secs(20),
        0,
        "sigkill: the I/O process stopped by SIGTERM",
    );
    let _ = std::fs::remove_dir_all(&dir);
}
