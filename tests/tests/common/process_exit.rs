//! How these tests expect a process they started to end: with one exit
//! code, within a bound, its log shown when it does not.
//! (Included by path, `#[path = "common/process_exit.rs"] mod process_exit;`,
//! by the test files that use it.)

use std::path::Path;
use std::time::Duration;

use testkit::{Proc, read_log};

/// Waits up to `within` for `p`, which logs as `label` in `dir`, to exit;
/// prints its status and the last line of its log, asserts that it exited
/// with `code` (the failure names `what` and shows the log) and returns the
/// log.
pub fn assert_exits(
    p: &mut Proc,
    dir: &Path,
    label: &str,
    within: Duration,
    code: i32,
    what: &str,
) -> String {
    let status = p.wait_timeout(within);
    let log = read_log(dir, label);
    println!(
        "{what}: {label} {status:?}: {}",
        log.trim().lines().last().unwrap_or("")
    );
    assert_eq!(
        status.and_then(|s| s.code()),
        Some(code),
        "{what}: {label} {status:?} within {within:?}, not exit {code}\n{log}"
    );
    log
}
