//! `rt-tune`: apply the real-time tuning for the duration of a command, put
//! back what a killed holder left, or report the real-time environment.
//!
//! See [`USAGE`] (`rt-tune --help`) and `realtime::tune` for the rules.

use realtime::environment::{Plan, read_environment};
use realtime::tune::{TuneGuard, TuneOptions, restore_at};
use realtime::{Outcome, StepOutcome};
use std::io::Read;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

const USAGE: &str = "\
usage:
  rt-tune report  [--root DIR] [--fifo-spin] [--sleeps] [--core N]
  rt-tune hold    [--root DIR] [--instance NAME] [--keep-throttling] [--no-dma-latency]
                  [--shield-core N] [--quiet] -- CMD [ARGS...]
  rt-tune restore [--root DIR] [--quiet]

hold     writes -1 to sched_rt_runtime_us and holds /dev/cpu_dma_latency at 0; with
         --shield-core N it also keeps every other task and movable IRQ off core N
         (cgroup-v1 cpuset, or a cgroup-v2 isolated cpuset partition) and gives CMD the
         cgroup its RT process must join in NANOTRACK_RT_CPUSET (unset when refused).
         Then it runs CMD, forwards SIGINT/SIGTERM/SIGHUP/SIGQUIT to it, and when CMD
         exits ends whatever CMD left running (SIGTERM, SIGKILL after 3 s), restores
         the tuning and exits with CMD's status (128 + signal if CMD was killed by a
         signal; 127 if CMD could not be started). CMD gets SIGTERM if rt-tune dies.
         A refused tuning step is a warning: CMD runs untuned.
restore  puts back what holders that are gone (killed by SIGKILL) left changed, and
         a shield left without a record; says what it did and what live holders
         still hold. Idempotent.
report   prints the real-time environment and a warning for each setting that
         costs jitter.

Records: every change is recorded before it is made in /run/nanotrack (ROOT/run/
nanotrack with --root): machine.json (the original values, shared by all holders)
and tune-<instance>.json per holder (pid, start time, what it needs). The first
holder records the originals; the last one to end restores them. Holders share RT
throttling and cpu_dma_latency; a second holder of the same --instance or of an
already shielded core is refused (exit 3, nothing changed). A holder that dies
without restoring (SIGKILL) is put back by its guardian (a second rt-tune process
that waits for its death), else by the next hold or by `rt-tune restore`. Without a
writable /run/nanotrack only cpu_dma_latency is held (the other steps are refused,
since a killed holder could not be restored).

--instance NAME  the holder's name (default pid<PID>; run.sh passes its instance)
--root DIR       a fake root tree instead of / (tests)

exit status (hold): CMD's status; 2 bad usage; 3 refused (another holder); 127 CMD
not started.";

const FORWARDED: [libc::c_int; 4] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP, libc::SIGQUIT];

fn usage_error(msg: &str) -> ExitCode {
    eprintln!("rt-tune: {msg}\n{USAGE}");
    ExitCode::from(2)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    // `--help` anywhere before `--` (after it, it belongs to CMD): the usage.
    let own_args = args.iter().take_while(|a| a.as_str() != "--");
    if args.len() > 1 && own_args.into_iter().any(|a| a == "-h" || a == "--help") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    match args.first().map(String::as_str) {
        Some("report") => report(&args[1..]),
        Some("hold") => hold(&args[1..]),
        Some("restore") => restore(&args[1..]),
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

/// Prints restore steps: refused ones always, applied ones unless quiet,
/// skipped ones only when `all`.
fn print_steps(prefix: &str, steps: &[StepOutcome], quiet: bool, all: bool) {
    for s in steps {
        match s.outcome {
            Outcome::Refused { .. } => eprintln!("{prefix}warning: {s}"),
            Outcome::Applied { .. } if !quiet => eprintln!("{prefix}{s}"),
            Outcome::Skipped { .. } if all && !quiet => eprintln!("{prefix}{s}"),
            _ => {}
        }
    }
}

fn restore(args: &[String]) -> ExitCode {
    let mut root = PathBuf::from("/");
    let mut quiet = false;
    let mut guardian: Option<u32> = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--root" => match it.next() {
                Some(r) => root = PathBuf::from(r),
                None => return usage_error("--root needs a directory"),
            },
            "--quiet" | "-q" => quiet = true,
            // Internal: started by `hold`, restores when the holder's pipe
            // on stdin closes (the holder ended or was killed).
            "--guardian-of" => match it.next().and_then(|p| p.parse().ok()) {
                Some(p) => guardian = Some(p),
                None => return usage_error("--guardian-of needs a pid"),
            },
            other => return usage_error(&format!("unknown option {other:?}")),
        }
    }
    if let Some(holder) = guardian {
        let mut buf = [0u8; 64];
        let mut stdin = std::io::stdin();
        // Nothing is ever written: read returns 0 (EOF) when the holder is gone.
        while matches!(stdin.read(&mut buf), Ok(n) if n > 0) {}
        return match restore_at(&root) {
            Ok(steps) => {
                // Only when the holder did not restore itself (it was killed).
                if steps
                    .iter()
                    .any(|s| !matches!(s.outcome, Outcome::Skipped { .. }))
                {
                    print_steps(
                        &format!("rt-tune (guardian of pid {holder}): "),
                        &steps,
                        false,
                        false,
                    );
                }
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("rt-tune (guardian of pid {holder}): {e}");
                ExitCode::from(1)
            }
        };
    }
    match restore_at(&root) {
        Ok(steps) => {
            for s in &steps {
                if s.is_refused() {
                    eprintln!("rt-tune: warning: {s}");
                } else if !quiet {
                    eprintln!("rt-tune: {s}");
                }
            }
            if steps.iter().any(StepOutcome::is_refused) {
                ExitCode::from(1)
            } else {
                ExitCode::SUCCESS
            }
        }
        Err(e) => {
            eprintln!("rt-tune: cannot read the tuning records: {e}");
            ExitCode::from(1)
        }
    }
}

/// Blocks the forwarded signals in the calling thread (and so in every thread
/// spawned after, and in the guardian, which inherits the mask and keeps it:
/// only SIGKILL ends it). CMD's mask is cleared again in a `pre_exec` hook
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

/// Starts the guardian: `rt-tune restore --guardian-of PID` reading the
/// other end of a pipe only this process holds (close-on-exec, so CMD does
/// not), so that its read returns at this process's death, however it dies.
fn start_guardian(root: &PathBuf) -> Option<(std::process::Child, std::io::PipeWriter)> {
    let exe = std::env::current_exe().ok()?;
    let (reader, writer) = std::io::pipe().ok()?;
    let child = Command::new(exe)
        .args([
            "restore",
            "--guardian-of",
            &std::process::id().to_string(),
            "--root",
        ])
        .arg(root)
        .stdin(Stdio::from(reader))
        .stdout(Stdio::null())
        .spawn()
        .ok()?;
    Some((child, writer))
}

/// The pids of this process's children (orphans of CMD reparented to us as
/// the subreaper), `except` one.
fn children(except: Option<u32>) -> Vec<u32> {
    let me = std::process::id();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|&pid| Some(pid) != except)
        .filter(|&pid| {
            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .ok()
                .and_then(|t| {
                    let rest = t[t.rfind(')')? + 1..].to_string();
                    rest.split_whitespace().nth(1)?.parse::<u32>().ok()
                })
                == Some(me)
        })
        .collect()
}

/// Ends what CMD left running below us: SIGTERM, SIGKILL after 3 s, and
/// reaps it. Returns how many there were.
fn end_leftovers(guardian: Option<u32>) -> usize {
    let left = children(guardian);
    if left.is_empty() {
        return 0;
    }
    for &pid in &left {
        // SAFETY: kill(2) on our own (reparented) child.
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
    }
    let end = Instant::now() + Duration::from_secs(3);
    let mut waiting = left.clone();
    while !waiting.is_empty() {
        waiting.retain(|&pid| {
            // SAFETY: waitpid on our own child with WNOHANG; status is a local.
            let mut status = 0;
            unsafe { libc::waitpid(pid as libc::pid_t, &mut status, libc::WNOHANG) == 0 }
        });
        if Instant::now() >= end {
            for &pid in &waiting {
                // SAFETY: kill(2) and a blocking waitpid on our own child.
                unsafe {
                    libc::kill(pid as libc::pid_t, libc::SIGKILL);
                    let mut status = 0;
                    libc::waitpid(pid as libc::pid_t, &mut status, 0);
                }
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    left.len()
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
            "--instance" => match it.next() {
                Some(i) if realtime::records::valid_instance(i) => opts.instance = Some(i.clone()),
                _ => {
                    return usage_error(
                        "--instance needs a name (1-64 of A-Z a-z 0-9 _ - ., not starting with .)",
                    );
                }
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
    // The guardian first: from the first change on, our death is seen.
    let guardian = start_guardian(&root);
    if guardian.is_none() {
        eprintln!(
            "rt-tune: warning: no guardian (if this process is killed, the next hold or \
             `rt-tune restore` puts the tuning back)"
        );
    }
    opts.guardian_pid = guardian.as_ref().map(|(c, _)| c.id());
    let guard = match TuneGuard::apply_at(&root, &opts) {
        Ok(g) => g,
        Err(conflict) => {
            eprintln!("rt-tune: refused: {conflict}");
            return ExitCode::from(3);
        }
    };
    for s in guard.steps() {
        if s.is_refused() {
            eprintln!("rt-tune: warning: {s} (running untuned)");
        } else if !quiet {
            eprintln!("rt-tune: {s}");
        }
    }

    // Orphans of CMD (e.g. the processes of a SIGKILLed run.sh) come to us,
    // so that none outlives the tuning.
    // SAFETY: PR_SET_CHILD_SUBREAPER takes an integer; no memory is passed.
    unsafe { libc::prctl(libc::PR_SET_CHILD_SUBREAPER, 1 as libc::c_ulong, 0, 0, 0) };
    let me = std::process::id() as libc::pid_t;
    let mut command = Command::new(&cmd[0]);
    command.args(&cmd[1..]);
    command.env_remove("NANOTRACK_RT_CPUSET");
    if let Some(cpuset) = guard.rt_cpuset() {
        command.env("NANOTRACK_RT_CPUSET", cpuset);
    }
    // SAFETY: the hook runs in the forked child before exec and only calls
    // async-signal-safe functions (sigemptyset, pthread_sigmask, prctl,
    // getppid) on locals: CMD starts with an empty signal mask instead of
    // inheriting ours, and gets SIGTERM when this process dies (checked
    // against a death before the request).
    unsafe {
        command.pre_exec(move || {
            let mut empty: libc::sigset_t = core::mem::zeroed();
            libc::sigemptyset(&mut empty);
            libc::pthread_sigmask(libc::SIG_SETMASK, &empty, core::ptr::null_mut());
            libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGTERM as libc::c_ulong,
                0,
                0,
                0,
            );
            if libc::getppid() != me {
                return Err(std::io::Error::other("rt-tune died before CMD started"));
            }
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
    let left = end_leftovers(opts.guardian_pid);
    if left > 0 {
        eprintln!(
            "rt-tune: {} left {left} process(es) running: ended (SIGTERM, SIGKILL after 3 s)",
            cmd[0]
        );
    }
    report_restore(guard, quiet);
    // The guardian's pipe closes with this process: it finds nothing to do.
    drop(guardian);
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
    print_steps("rt-tune: ", &guard.restore(), quiet, false);
}
