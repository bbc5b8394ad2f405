//! The benchmarks take the machine lock (`bench/prelude.sh`): a benchmark started
//! while another run holds `/tmp/nanotrack-machine.lock` waits for it, so two timing runs
//! never measure each other; one started under a lock that is already its own (a
//! `flock LOCK bench/…` wrapper, or a benchmark run by another) does not wait for itself.
//!
//! `bench/latency.sh --no-such-option` stands in for a benchmark: it takes the lock, then
//! refuses the option with exit status 2 before it builds or runs anything. Each one runs
//! as a [`Proc`], killed on drop: a benchmark stuck on the lock fails the test, and leaves
//! nothing waiting behind it.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use testkit::machine::{MACHINE_LOCK, machine_lock};
use testkit::{Proc, temp_dir, workspace};

/// `bench/latency.sh --no-such-option`, started by `program` with `args` before it, with
/// `NANOTRACK_MACHINE_LOCK_HELD` set as given (logs as `label` in `dir`).
fn refused_benchmark(
    label: &str,
    dir: &Path,
    program: &str,
    args: &[&str],
    lock_held: bool,
) -> Proc {
    let mut command = Command::new(program);
    command
        .args(args)
        .arg(workspace().join("bench/latency.sh"))
        .arg("--no-such-option")
        .current_dir(workspace())
        .env_remove("NANOTRACK_MACHINE_LOCK_HELD");
    if lock_held {
        command.env("NANOTRACK_MACHINE_LOCK_HELD", "1");
    }
    Proc::spawn_command(label, command, dir)
}

#[test]
fn a_benchmark_waits_for_the_machine_lock_and_runs_once_it_is_free() {
    let dir = temp_dir("benchlock-wait");
    let held = machine_lock();
    let mut benchmark = refused_benchmark("waiting", &dir, "bash", &[], false);
    assert_eq!(
        benchmark.exit_code_within(Duration::from_secs(2)),
        None,
        "bench/latency.sh ran while {MACHINE_LOCK} was held by another run:\n{}",
        benchmark.stderr()
    );
    drop(held);
    let stderr = benchmark.assert_exits(Duration::from_secs(30), 2, "once the lock was free");
    assert!(
        stderr.contains("waiting for the machine lock"),
        "it did not say why it waited:\n{stderr}"
    );
    assert!(
        stderr.contains("unknown argument '--no-such-option'"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_benchmark_under_a_lock_of_its_own_does_not_wait_for_itself() {
    let dir = temp_dir("benchlock-own");
    // Started as `flock LOCK bench/latency.sh …`: the lock's descriptor is inherited.
    let mut wrapped = refused_benchmark("wrapped", &dir, "flock", &[MACHINE_LOCK], false);
    let stderr = wrapped.assert_exits(Duration::from_secs(30), 2, "under flock(1)");
    assert!(!stderr.contains("waiting for the machine lock"), "{stderr}");

    // Run by another benchmark that holds the lock (wait-strategies.sh runs latency.sh).
    let held = machine_lock();
    let mut nested = refused_benchmark("nested", &dir, "bash", &[], true);
    nested.assert_exits(
        Duration::from_secs(30),
        2,
        "run by a benchmark that holds the lock",
    );
    drop(held);
    let _ = std::fs::remove_dir_all(&dir);
}
