//! `rt-tune`: apply the real-time tuning for the duration of a command, or report
//! the real-time environment.
//!
//! ```text
//! rt-tune report [--root DIR] [--fifo-spin] [--sleeps] [--core N]
//! rt-tune hold   [--root DIR] [--keep-throttling] [--no-dma-latency] [--shield-core N]
//!                [--quiet] -- CMD [ARGS...]
//! ```
//!
//! `hold` writes -1 to `sched_rt_runtime_us` and holds `/dev/cpu_dma_latency` at
//! 0, runs CMD, forwards SIGINT/SIGTERM/SIGHUP/SIGQUIT to it, restores the tuning
//! when CMD exits and exits with CMD's status (128 + signal if CMD was killed by
//! a signal; 127 if CMD could not be started). A refused tuning step is a warning,
//! never an error: CMD runs anyway. `--root` points at a fake tree (tests).
//! `--shield-core N` also moves every other task and movable IRQ off core N
//! for the run (`realtime::shield`); CMD gets the cpuset its RT process must
//! join in `NANOTRACK_RT_CPUSET` (unset when the shield was refused).

use realtime::environment::{Plan, read_environment};
use realtime::tune::{TuneGuard, TuneOptions};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Command, ExitCode};

const USAGE: &str = "usage:
  rt-tune report [--root DIR] [--fifo-spin] [--sleeps] [--core N]
  rt-tune hold   [--root DIR] [--keep-throttling] [--no-dma-latency] [--shield-core N]
                 [--quiet] -- CMD [ARGS...]";

const FORWARDED: [libc::c_int; 4] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP, libc::SIGQUIT];

fn usage_error(msg: &str) -> ExitCode {
    eprintln!("rt-tune: {msg}\n{USAGE}");
    ExitCode::from(2)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("report") => report(&args[1..]),
        Some("hold") => hold(&args[1..]),
        Some("-h" | "--help") => {
            println!("{USAGE}");
            ExitCode::SUCCESS
        }
        Some(other) => usage_error(&format!("unknown command {other:?}")),
        None => usage_error("missing command"),
    }
}

fn report(args: &[String]) -> ExitCode {
    let mut root = PathBuf::from("/");
    let mut plan = Plan::default();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--root" => match it.next() {
                Some(r) => root = PathBuf::from(r),
                None => return usage_error("--root needs a directory"),
            },
            "--fifo-spin" => plan.fifo_spin = true,
            "--sleeps" => plan.sleeps = true,
            "--core" => match it.next().and_then(|c| c.parse().ok()) {
                Some(c) => plan.rt_core = Some(c),
                None => return usage_error("--core needs a CPU number"),
            },
            other => return usage_error(&format!("unknown option {other:?}")),
        }
    }
    let env = read_environment(&root);
    print!("{env}");
    for w in env.warnings(&plan) {
        println!("warning: {w}");
    }
    ExitCode::SUCCESS
}

/// Blocks the forwarded signals in the calling thread (and so in every thread
/// spawned after). The child's mask is cleared again in a `pre_exec` hook
/// (`std::process::Command` keeps the parent's mask).
fn block_signals() -> libc::sigset_t {
    // SAFETY: `set` is initialised by sigemptyset before sigaddset/pthread_sigmask
    // read it; all pointers are to valid locals.
    unsafe {
        let mut set: libc::sigset_t = core::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in FORWARDED {
            libc::sigaddset(&mut set, s);
        }
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, core::ptr::null_mut());
        set
    }
}

fn hold(args: &[String]) -> ExitCode {
    let mut root = PathBuf::from("/");
    let mut opts = TuneOptions::default();
    let mut quiet = false;
    let mut it = args.iter();
    let mut cmd: Vec<String> = Vec::new();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--root" => match it.next() {
                Some(r) => root = PathBuf::from(r),
                None => return usage_error("--root needs a directory"),
            },
            "--keep-throttling" => opts.unthrottle_rt = false,
            "--no-dma-latency" => opts.hold_cpu_dma_latency = false,
            "--shield-core" => match it.next().and_then(|c| c.parse().ok()) {
                Some(c) => opts.shield_core = Some(c),
                None => return usage_error("--shield-core needs a CPU number"),
            },
            "--quiet" | "-q" => quiet = true,
            "--" => {
                cmd = it.by_ref().cloned().collect();
                break;
            }
            other => return usage_error(&format!("unknown option {other:?} (CMD goes after --)")),
        }
    }
    if cmd.is_empty() {
        return usage_error("hold needs -- CMD [ARGS...]");
    }

    let set = block_signals();
    let guard = TuneGuard::apply_at(&root, &opts);
    for s in guard.steps() {
        if s.is_refused() {
            eprintln!("rt-tune: warning: {s} (running untuned)");
        } else if !quiet {
            eprintln!("rt-tune: {s}");
        }
    }

    let mut command = Command::new(&cmd[0]);
    command.args(&cmd[1..]);
    command.env_remove("NANOTRACK_RT_CPUSET");
    if let Some(cpuset) = guard.rt_cpuset() {
        command.env("NANOTRACK_RT_CPUSET", cpuset);
    }
    // SAFETY: the hook runs in the forked child before exec and only calls
    // sigemptyset and pthread_sigmask (async-signal-safe) on a local sigset, so
    // CMD starts with an empty signal mask instead of inheriting ours.
    unsafe {
        command.pre_exec(|| {
            let mut empty: libc::sigset_t = core::mem::zeroed();
            libc::sigemptyset(&mut empty);
            libc::pthread_sigmask(libc::SIG_SETMASK, &empty, core::ptr::null_mut());
            Ok(())
        });
    }
    let mut child = match command.spawn() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("rt-tune: cannot run {:?}: {e}", cmd[0]);
            report_restore(guard, quiet);
            return ExitCode::from(127);
        }
    };
    let pid = child.id() as libc::pid_t;

    std::thread::Builder::new()
        .name("rt-tune-signals".into())
        .spawn(move || {
            loop {
                let mut sig: libc::c_int = 0;
                // SAFETY: `set` is a valid initialised sigset and `sig` a valid out
                // pointer; the signals are blocked in this thread (inherited mask).
                let rc = unsafe { libc::sigwait(&set, &mut sig) };
                if rc != 0 {
                    continue;
                }
                // SAFETY: kill has no memory-safety preconditions. The child is not
                // reaped until the main thread's wait returns, so `pid` still names it.
                unsafe { libc::kill(pid, sig) };
            }
        })
        .ok();

    let status = child.wait();
    report_restore(guard, quiet);
    match status {
        Ok(st) => match (st.code(), st.signal()) {
            (Some(code), _) => ExitCode::from(code as u8),
            (None, Some(sig)) => ExitCode::from((128 + sig) as u8),
            _ => ExitCode::from(1),
        },
        Err(e) => {
            eprintln!("rt-tune: waiting for {:?}: {e}", cmd[0]);
            ExitCode::from(1)
        }
    }
}

fn report_restore(guard: TuneGuard, quiet: bool) {
    for s in guard.restore() {
        if s.is_refused() {
            eprintln!("rt-tune: warning: {s}");
        } else if !quiet && s.is_applied() {
            eprintln!("rt-tune: {s}");
        }
    }
}
