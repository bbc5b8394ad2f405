//! The launcher and the processes it starts (issue 13, items 2, 10 and 12),
//! untuned: nothing here changes the machine's tuning.
//!
//! * A SIGKILLed `run.sh` takes its whole set with it: every process it
//!   started ends within seconds (parent-death signal), nothing of the
//!   instance is left in shared memory.
//! * Two runs never share an `--out` directory: the second is refused and
//!   the files of the first stay as they are; a run that died no longer
//!   holds it.
//! * A process started under `nice` keeps its nice value (run.sh starts
//!   the analyzer and the supervisor at nice 19): `Policy::Other` used to
//!   reset it to 0 as root.

use std::path::Path;
use std::time::Duration;

use testkit::machine::{
    HEADLESS_SET, ProcInfo, descendants, has_ended, headless_set_came_up, kill_leftovers,
    run_sh_on, thread_nices,
};
use testkit::set::{RT_LOOP_STARTED, rt_loop_args};
use testkit::{CleanOnDrop, Scratch, clean_up_instance, read_log, serial, temp_dir, wait_for};

/// run.sh's options in these tests: the headless set in lockstep, untuned.
const HEADLESS: [&str; 3] = ["--headless", "--lockstep", "--no-tune"];

/// Waits until the headless set runs below `launcher` on `instance`
/// (panics with the launcher's log `label` in `dir` if not) and returns it.
fn wait_for_set(launcher: u32, instance: &str, dir: &Path, label: &str) -> Vec<ProcInfo> {
    assert!(
        headless_set_came_up(launcher, instance),
        "the set of {label} never came up: {:?}\n{}",
        descendants(launcher),
        read_log(dir, label)
    );
    descendants(launcher)
        .into_iter()
        .filter(|p| HEADLESS_SET.contains(&p.comm.as_str()))
        .collect()
}

/// Waits up to 5 s for every process of `set` to end and SIGKILLs those
/// that did not: (whether all ended, those it SIGKILLed).
fn wait_5_s_then_kill_leftovers(set: &[ProcInfo]) -> (bool, Vec<ProcInfo>) {
    let ended = wait_for(Duration::from_secs(5), || set.iter().all(has_ended));
    (ended, kill_leftovers(set))
}

#[test]
fn a_sigkilled_run_sh_takes_its_whole_set_with_it() {
    let _serial = serial();
    let scratch = Scratch::new("rkill");
    let (instance, dir) = (&scratch.instance, &scratch.dir);
    let mut run = run_sh_on("run.sh", &HEADLESS, instance, &dir.join("out"), dir);
    let set = wait_for_set(run.pid(), instance, dir, "run.sh");
    run.kill_now();
    let (ended, left) = wait_5_s_then_kill_leftovers(&set);
    assert!(
        ended && left.is_empty(),
        "5 s after run.sh was SIGKILLed these still ran (now SIGKILLed): {left:?}"
    );
    assert!(
        wait_for(Duration::from_secs(5), || clean_up_instance(instance)
            .is_empty()),
        "instance {instance} left in shared memory: {:?}",
        clean_up_instance(instance)
    );
}

/// `(file name, inode)` of every `*.hlog` in `dir`, with those still
/// written (`.NAME.hlog.partial`, renamed when the run ends).
fn hlogs(dir: &Path) -> Vec<(String, u64)> {
    use std::os::unix::fs::MetadataExt as _;
    let mut v: Vec<(String, u64)> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .filter(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    name.ends_with(".hlog") || name.ends_with(".hlog.partial")
                })
                .filter_map(|e| {
                    Some((
                        e.file_name().to_string_lossy().into_owned(),
                        e.metadata().ok()?.ino(),
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_second_run_on_the_same_out_dir_is_refused_and_wipes_nothing() {
    let _serial = serial();
    let (a_instance, b_instance) = (CleanOnDrop::unique("oa"), CleanOnDrop::unique("ob"));
    let dir = temp_dir("outdir");
    let out = dir.join("out");
    let mut a = run_sh_on("a", &HEADLESS, a_instance.name(), &out, &dir);
    let a_set = wait_for_set(a.pid(), a_instance.name(), &dir, "a");
    assert!(
        wait_for(Duration::from_secs(10), || hlogs(&out).len() >= 2),
        "run a wrote no hlog files in {}: {:?}",
        out.display(),
        hlogs(&out)
    );
    let before = hlogs(&out);

    let mut b = run_sh_on("b", &HEADLESS, b_instance.name(), &out, &dir);
    let exit = b.exit_code_within(Duration::from_secs(10));
    // Only while it runs: a reaped pid may be another process's by now.
    let b_set = if b.running() {
        descendants(b.pid())
    } else {
        Vec::new()
    };
    b.kill_now();
    kill_leftovers(&b_set);
    let b_log = read_log(&dir, "b");
    let after = hlogs(&out);
    assert_eq!(
        exit,
        Some(2),
        "a second run on {} must be refused (exit 2); stderr:\n{b_log}",
        out.display()
    );
    assert!(
        b_log.contains(&a.pid().to_string()),
        "the refusal names the run that holds the directory (pid {}):\n{b_log}",
        a.pid()
    );
    assert_eq!(after, before, "run b changed run a's files");

    // A run that died holds nothing: the next one may use the directory.
    a.kill_now();
    let (a_ended, a_left) = wait_5_s_then_kill_leftovers(&a_set);
    assert!(a_ended, "run a's set outlived it: {a_left:?}");
    let mut c = run_sh_on("c", &HEADLESS, b_instance.name(), &out, &dir);
    let c_set = wait_for_set(c.pid(), b_instance.name(), &dir, "c");
    c.terminate(Duration::from_secs(10));
    let (c_ended, c_left) = wait_5_s_then_kill_leftovers(&c_set);
    assert!(c_ended, "run c's set outlived it: {c_left:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Spawns `name ARGS` at nice `nice`, waits until `ready` holds on its
/// stderr log, returns the nice value of each of its threads.
fn nices_under<S: AsRef<std::ffi::OsStr>>(
    nice: i32,
    name: &str,
    args: &[S],
    ready: &str,
) -> Vec<(String, i32)> {
    let dir = temp_dir("nice");
    let mut p = testkit::Proc::spawn_niced(name, name, args, &dir, nice);
    let up = wait_for(Duration::from_secs(20), || {
        read_log(&dir, name).contains(ready)
    });
    // The set-up runs before that line; give threads spawned after it a moment.
    std::thread::sleep(Duration::from_millis(300));
    let nices = thread_nices(p.pid());
    p.terminate(Duration::from_secs(5));
    assert!(
        up,
        "{name} never printed {ready:?}: {}",
        read_log(&dir, name)
    );
    let _ = std::fs::remove_dir_all(&dir);
    nices
}

/// [`nices_under`], asserting that every thread of `name` (there is one at
/// least) runs at `nice`: the nice value of each.
fn assert_keeps_nice<S: AsRef<std::ffi::OsStr>>(
    nice: i32,
    name: &str,
    args: &[S],
    ready: &str,
) -> Vec<(String, i32)> {
    let nices = nices_under(nice, name, args, ready);
    assert!(!nices.is_empty(), "{name}: no threads seen");
    assert!(
        nices.iter().all(|(_, n)| *n == nice),
        "{name} started at nice {nice}: {nices:?}"
    );
    nices
}

#[test]
fn an_io_process_started_under_nice_keeps_it() {
    let _serial = serial();
    let instance = CleanOnDrop::unique("nio");
    // `--sched other` is plant-sim's default: the RT set-up applies SCHED_OTHER.
    assert_keeps_nice(
        10,
        "plant-sim",
        &[
            "--instance",
            instance.name(),
            "--pace",
            "realtime",
            "--wait",
            "sleep-spin",
            "--duration",
            "20",
        ],
        "pid ",
    );
}

#[test]
fn rt_loop_with_sched_other_started_under_nice_keeps_it() {
    let _serial = serial();
    let instance = CleanOnDrop::unique("nrt");
    let nices = assert_keeps_nice(
        10,
        "rt-loop",
        &rt_loop_args(instance.name(), &[]),
        RT_LOOP_STARTED,
    );
    assert!(
        nices.iter().any(|(t, _)| t == "rt-loop-rt"),
        "no RT thread among {nices:?}"
    );
}

/// The reading "run.sh's nice 19 for the analyzer and the supervisor is
/// reset" is wrong for those two: neither sets a scheduling policy.
#[test]
fn the_analyzer_and_the_supervisor_started_at_nice_19_keep_it() {
    let _serial = serial();
    let instance = CleanOnDrop::unique("nan");
    assert_keeps_nice(
        19,
        "analyzer",
        &["live", "--instance", instance.name(), "--no-tui"],
        "",
    );
    assert_keeps_nice(
        19,
        "supervisor",
        &["--instance", instance.name(), "watch"],
        "",
    );
}

/// What the I/O process does when its launcher's signals come fast: run.sh's
/// clean-up SIGTERMs a process that a Ctrl-C (SIGINT to the whole group)
/// already asked to stop. The second signal used to exit at once, skipping
/// the 0 A that a hardware driver must write to its DAC; now only a signal
/// after the 0 A is driven exits early.
#[test]
fn a_second_stop_signal_does_not_skip_the_io_process_zero_current() {
    let _serial = serial();
    let scratch = Scratch::new("zero");
    let dir = &scratch.dir;
    let mut io = testkit::Proc::spawn(
        "io-driver-template",
        &[
            "--instance",
            &scratch.instance,
            "--pace",
            "realtime",
            "--wait",
            "sleep-spin",
        ],
        dir,
    );
    assert!(
        wait_for(Duration::from_secs(20), || read_log(
            dir,
            "io-driver-template"
        )
        .contains("pid ")),
        "{}",
        read_log(dir, "io-driver-template")
    );
    std::thread::sleep(Duration::from_millis(200));
    // Both pending when it runs again: it sees them back to back, however
    // this test thread is scheduled.
    io.signal(libc::SIGSTOP);
    io.signal(libc::SIGINT);
    io.signal(libc::SIGTERM);
    io.signal(libc::SIGCONT);
    let log = io.assert_exits(
        Duration::from_secs(10),
        0,
        "SIGINT then SIGTERM: a clean stop with 0 A driven",
    );
    assert!(log.contains("actuator 0 A"), "{log}");
}
