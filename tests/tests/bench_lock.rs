//! The benchmarks take the machine lock (`bench/prelude.sh`): a benchmark started
//! while another run holds `/tmp/nanotrack-machine.lock` waits for it, so two timing runs
//! never measure each other; one started under a lock that is already its own (a
//! `flock LOCK bench/…` wrapper, or a benchmark run by another) does not wait for itself.
//!
//! `bench/latency.sh --no-such-option` stands in for a benchmark: it takes the lock, then
//! refuses the option with exit status 2 before it builds or runs anything.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use testkit::machine::{MACHINE_LOCK, machine_lock};
use testkit::workspace;

/// `bench/latency.sh --no-such-option`, started by `program` with `args` before it.
fn refused_benchmark(program: &str, args: &[&str]) -> Child {
    Command::new(program)
        .args(args)
        .arg(workspace().join("bench/latency.sh"))
        .arg("--no-such-option")
        .current_dir(workspace())
        .env_remove("NANOTRACK_MACHINE_LOCK_HELD")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting bench/latency.sh")
}

/// Waits up to `limit` for `child` to end: its exit code, or `None` if it still runs.
fn ended_within(child: &mut Child, limit: Duration) -> Option<i32> {
    let start = Instant::now();
    while start.elapsed() < limit {
        if let Some(status) = child.try_wait().expect("waiting for the benchmark") {
            return Some(status.code().unwrap_or(-1));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    None
}

fn stderr_of(child: Child) -> String {
    let out = child.wait_with_output().expect("the benchmark's output");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_benchmark_waits_for_the_machine_lock_and_runs_once_it_is_free() {
    let held = machine_lock();
    let mut benchmark = refused_benchmark("bash", &[]);
    assert_eq!(
        ended_within(&mut benchmark, Duration::from_secs(2)),
        None,
        "bench/latency.sh ran while {MACHINE_LOCK} was held by another run"
    );
    drop(held);
    let code = ended_within(&mut benchmark, Duration::from_secs(30));
    let stderr = stderr_of(benchmark);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("waiting for the machine lock"),
        "it did not say why it waited:\n{stderr}"
    );
    assert!(
        stderr.contains("unknown argument '--no-such-option'"),
        "{stderr}"
    );
}

#[test]
fn a_benchmark_under_a_lock_of_its_own_does_not_wait_for_itself() {
    // Started as `flock LOCK bench/latency.sh …`: the lock's descriptor is inherited.
    let mut wrapped = refused_benchmark("flock", &[MACHINE_LOCK]);
    let code = ended_within(&mut wrapped, Duration::from_secs(30));
    let stderr = stderr_of(wrapped);
    assert_eq!(code, Some(2), "under flock(1):\n{stderr}");
    assert!(!stderr.contains("waiting for the machine lock"), "{stderr}");

    // Run by another benchmark that holds the lock (wait-strategies.sh runs latency.sh).
    let held = machine_lock();
    let mut nested = Command::new("bash")
        .arg(workspace().join("bench/latency.sh"))
        .arg("--no-such-option")
        .current_dir(workspace())
        .env("NANOTRACK_MACHINE_LOCK_HELD", "1")
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting bench/latency.sh");
    let code = ended_within(&mut nested, Duration::from_secs(30));
    drop(held);
    let stderr = stderr_of(nested);
    assert_eq!(code, Some(2), "nested:\n{stderr}");
}
