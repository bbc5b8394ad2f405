//! `rt-tune`: apply the real-time tuning for the duration of a command, put
//! back what a killed holder left, or report the real-time environment.
//!
//! See [`OVERVIEW`] (`rt-tune --help`) and `realtime::tune` for the rules.

use app::Exit;
use clap::{Parser, Subcommand};
use realtime::environment::{Plan, read_environment};
use realtime::tune::{TuneGuard, TuneOptions, restore_at};
use realtime::{Outcome, StepOutcome};
use rustix::process::{Pid, Signal, WaitOptions, kill_process, waitpid};
use std::io::Read;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

/// The overview every `--help` ends with (`rt-tune --help`, and after a
/// command: `rt-tune hold --help`).
const OVERVIEW: &str = "\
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

--instance NAME  the holder's name (default: pid and the process id, e.g. pid4242; run.sh passes its instance)
--root DIR       a fake root tree instead of / (tests)

exit status (app::Exit): 0 done; 1 restore refused a step or could not read the
records; 2 bad usage; (hold) CMD's status; 3 refused (another holder); 127 CMD
not started.";

const FORWARDED: [libc::c_int; 4] = [libc::SIGINT, libc::SIGTERM, libc::SIGHUP, libc::SIGQUIT];

/// The real-time environment: apply the tuning for the duration of a command,
/// put back what a killed holder left, or report.
#[derive(Debug, Parser)]
#[command(name = "rt-tune", version, after_help = OVERVIEW)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Print the real-time environment and a warning for each setting that costs jitter.
    #[command(after_help = OVERVIEW)]
    Report {
        /// A fake root tree instead of / (tests).
        #[arg(long, value_name = "DIR", default_value = "/")]
        root: PathBuf,
        /// Warn as for a SCHED_FIFO thread that spins.
        #[arg(long)]
        fifo_spin: bool,
        /// Warn as for a thread that sleeps between samples.
        #[arg(long)]
        sleeps: bool,
        /// The RT core.
        #[arg(long, value_name = "N")]
        core: Option<usize>,
    },
    /// Apply the tuning, run CMD, restore the tuning when CMD exits.
    #[command(after_help = OVERVIEW)]
    Hold {
        /// A fake root tree instead of / (tests).
        #[arg(long, value_name = "DIR", default_value = "/")]
        root: PathBuf,
        /// The holder's name (default: pid and the process id, e.g. pid4242; run.sh passes its instance).
        #[arg(long, value_name = "NAME", value_parser = parse_holder)]
        instance: Option<String>,
        /// Leave RT throttling (sched_rt_runtime_us) as it is.
        #[arg(long)]
        keep_throttling: bool,
        /// Do not hold /dev/cpu_dma_latency at 0.
        #[arg(long)]
        no_dma_latency: bool,
        /// Keep every other task and movable IRQ off core N.
        #[arg(long, value_name = "N")]
        shield_core: Option<usize>,
        /// Say only what was refused.
        #[arg(short, long)]
        quiet: bool,
        /// The command to run (after --).
        #[arg(last = true, required = true, value_name = "CMD [ARGS...]")]
        cmd: Vec<String>,
    },
    /// Put back what holders that are gone left changed.
    #[command(after_help = OVERVIEW)]
    Restore {
        /// A fake root tree instead of / (tests).
        #[arg(long, value_name = "DIR", default_value = "/")]
        root: PathBuf,
        /// Say only what was refused.
        #[arg(short, long)]
        quiet: bool,
        /// Internal: started by `hold`, restores when the holder's pipe on
        /// stdin closes (the holder ended or was killed).
        #[arg(long, value_name = "PID", hide = true)]
        guardian_of: Option<u32>,
    },
}

fn parse_holder(name: &str) -> Result<String, String> {
    if realtime::records::valid_instance(name) {
        Ok(name.to_owned())
    } else {
        Err("a holder name is 1-64 of A-Z a-z 0-9 _ - ., not starting with .".to_owned())
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    app::run("rt-tune", || {
        Ok(match cli.command {
            Cmd::Report {
                root,
                fifo_spin,
                sleeps,
                core,
            } => report(
                &root,
                &Plan {
                    fifo_spin,
                    sleeps,
                    rt_core: core,
                },
            ),
            Cmd::Hold {
                root,
                instance,
                keep_throttling,
                no_dma_latency,
                shield_core,
                quiet,
                cmd,
            } => {
                let opts = TuneOptions {
                    instance,
                    unthrottle_rt: !keep_throttling,
                    hold_cpu_dma_latency: !no_dma_latency,
                    shield_core,
                    ..TuneOptions::default()
                };
                hold(&root, opts, quiet, &cmd)
            }
            Cmd::Restore {
                root,
                quiet,
                guardian_of,
            } => restore(&root, quiet, guardian_of),
        })
    })
}

fn report(root: &Path, plan: &Plan) -> Exit {
    let env = read_environment(root);
    print!("{env}");
    for w in env.warnings(plan) {
        println!("warning: {w}");
    }
    Exit::Ok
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

fn restore(root: &Path, quiet: bool, guardian: Option<u32>) -> Exit {
    if let Some(holder) = guardian {
        let mut buf = [0u8; 64];
        let mut stdin = std::io::stdin();
        // Nothing is ever written: read returns 0 (EOF) when the holder is gone.
        while matches!(stdin.read(&mut buf), Ok(n) if n > 0) {}
        return match restore_at(root) {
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
                Exit::Ok
            }
            Err(e) => {
                eprintln!("rt-tune (guardian of pid {holder}): {e}");
                Exit::Failed
            }
        };
    }
    match restore_at(root) {
        Ok(steps) => {
            for s in &steps {
                if s.is_refused() {
                    eprintln!("rt-tune: warning: {s}");
                } else if !quiet {
                    eprintln!("rt-tune: {s}");
                }
            }
            if steps.iter().any(StepOutcome::is_refused) {
                Exit::Failed
            } else {
                Exit::Ok
            }
        }
        Err(e) => {
            eprintln!("rt-tune: cannot read the tuning records: {e}");
            Exit::Failed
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
fn start_guardian(root: &Path) -> Option<(std::process::Child, std::io::PipeWriter)> {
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

/// Sends `sig` to process `pid` (ignoring a process already gone).
fn signal(pid: u32, sig: Signal) {
    if let Some(pid) = Pid::from_raw(pid as i32) {
        let _ = kill_process(pid, sig);
    }
}

/// Ends what CMD left running below us: SIGTERM, SIGKILL after 3 s, and
/// reaps it. Returns how many there were.
fn end_leftovers(guardian: Option<u32>) -> usize {
    let left = children(guardian);
    if left.is_empty() {
        return 0;
    }
    for &pid in &left {
        // our own (reparented) child
        signal(pid, Signal::TERM);
    }
    let end = Instant::now() + Duration::from_secs(3);
    let mut waiting = left.clone();
    while !waiting.is_empty() {
        // still running: WNOHANG finds nothing to reap
        waiting.retain(|&pid| {
            matches!(
                waitpid(Pid::from_raw(pid as i32), WaitOptions::NOHANG),
                Ok(None)
            )
        });
        if Instant::now() >= end {
            for &pid in &waiting {
                signal(pid, Signal::KILL);
                let _ = waitpid(Pid::from_raw(pid as i32), WaitOptions::empty());
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    left.len()
}

fn hold(root: &Path, mut opts: TuneOptions, quiet: bool, cmd: &[String]) -> Exit {
    let set = block_signals();
    // The guardian first: from the first change on, our death is seen.
    let guardian = start_guardian(root);
    if guardian.is_none() {
        eprintln!(
            "rt-tune: warning: no guardian (if this process is killed, the next hold or \
             `rt-tune restore` puts the tuning back)"
        );
    }
    opts.guardian_pid = guardian.as_ref().map(|(c, _)| c.id());
    let guard = match TuneGuard::apply_at(root, &opts) {
        Ok(g) => g,
        Err(conflict) => {
            eprintln!("rt-tune: refused: {conflict}");
            return Exit::Machine;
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
    let _ = rustix::process::set_child_subreaper(Some(rustix::process::getpid()));
    let me = rustix::process::getpid();
    let mut command = Command::new(&cmd[0]);
    command.args(&cmd[1..]);
    command.env_remove("NANOTRACK_RT_CPUSET");
    if let Some(cpuset) = guard.rt_cpuset() {
        command.env("NANOTRACK_RT_CPUSET", cpuset);
    }
    // SAFETY: the hook runs in the forked child before exec and only calls
    // async-signal-safe functions on locals (sigemptyset, pthread_sigmask,
    // signal, and rustix's raw prctl and getppid syscalls): CMD starts with an
    // empty signal mask instead of inheriting ours, with the default action for
    // the signals this process forwards, and gets SIGTERM when this process
    // dies (checked against a death before the request).
    //
    // The default action matters: a script's background job (`./run.sh &`)
    // starts with SIGINT and SIGQUIT ignored, exec keeps an ignored
    // disposition, and bash cannot trap a signal ignored at its entry, so the
    // SIGINT forwarded to a tuned run.sh was dropped and the set ran on.
    unsafe {
        command.pre_exec(move || {
            let mut empty: libc::sigset_t = core::mem::zeroed();
            libc::sigemptyset(&mut empty);
            libc::pthread_sigmask(libc::SIG_SETMASK, &empty, core::ptr::null_mut());
            for s in FORWARDED {
                libc::signal(s, libc::SIG_DFL);
            }
            let _ = rustix::process::set_parent_process_death_signal(Some(Signal::TERM));
            if rustix::process::getppid() != Some(me) {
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
            return Exit::NotStarted;
        }
    };
    let pid = child.id();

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
                // The child is not reaped until the main thread's wait returns,
                // so `pid` still names it.
                if let Some(sig) = Signal::from_named_raw(sig) {
                    signal(pid, sig);
                }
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
            (Some(code), _) => Exit::Passed(code as u8),
            (None, Some(sig)) => Exit::Passed((128 + sig) as u8),
            _ => Exit::Failed,
        },
        Err(e) => {
            eprintln!("rt-tune: waiting for {:?}: {e}", cmd[0]);
            Exit::Failed
        }
    }
}

fn report_restore(guard: TuneGuard, quiet: bool) {
    print_steps("rt-tune: ", &guard.restore(), quiet, false);
}
