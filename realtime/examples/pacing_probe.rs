//! Pacing probe: runs an absolute-deadline pacer (default 50 µs) for a number of
//! seconds and prints the lateness percentiles and the CPU time the loop used.
//!
//! ```text
//! cargo run --release -p realtime --example pacing_probe -- \
//!     [--seconds 5] [--period-us 50] [--strategy spin|sleep-spin] [--margin-us 20] \
//!     [--policy other|fifo:80] [--core 1] [--no-mlock] [--hlog out.hlog] [--json out.json]
//! ```
//!
//! Recorded per tick: `lateness` (wake-up minus deadline) and `interval` (time
//! between consecutive wake-ups). Missed periods are ticks skipped after an
//! overrun of more than one period. CPU time is the loop thread's
//! `getrusage(RUSAGE_THREAD)` user + system time over the run.

use realtime::environment::{EnvReport, Plan};
use realtime::pacing::{Pacer, WaitStrategy};
use realtime::setup::{Policy, RtSetup};
use realtime::timing::{HlogWriter, TimingSet, interval_channel, spawn_hlog_logger};
use realtime::{clock::NS_PER_SEC, monotonic_ns};
use std::process::ExitCode;
use std::time::{Duration, SystemTime};

#[derive(Debug)]
struct Args {
    seconds: f64,
    period_us: u64,
    strategy: String,
    margin_us: u64,
    policy: Policy,
    core: Option<usize>,
    mlock: bool,
    hlog: Option<String>,
    json: Option<String>,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        seconds: 5.0,
        period_us: 50,
        strategy: "spin".into(),
        margin_us: 20,
        policy: Policy::Other,
        core: None,
        mlock: true,
        hlog: None,
        json: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut val = || it.next().ok_or(format!("{k} needs a value"));
        match k.as_str() {
            "--seconds" => a.seconds = val()?.parse().map_err(|e| format!("--seconds: {e}"))?,
            "--period-us" => {
                a.period_us = val()?.parse().map_err(|e| format!("--period-us: {e}"))?
            }
            "--strategy" => a.strategy = val()?,
            "--margin-us" => {
                a.margin_us = val()?.parse().map_err(|e| format!("--margin-us: {e}"))?
            }
            "--policy" => {
                let v = val()?;
                a.policy = match v.as_str() {
                    "other" => Policy::Other,
                    f if f.starts_with("fifo") => Policy::Fifo(
                        f.strip_prefix("fifo:")
                            .unwrap_or("80")
                            .parse()
                            .map_err(|e| format!("--policy fifo:P: {e}"))?,
                    ),
                    _ => return Err(format!("--policy: other or fifo:P, not {v:?}")),
                }
            }
            "--core" => a.core = Some(val()?.parse().map_err(|e| format!("--core: {e}"))?),
            "--no-mlock" => a.mlock = false,
            "--hlog" => a.hlog = Some(val()?),
            "--json" => a.json = Some(val()?),
            "-h" | "--help" => return Err("help".into()),
            _ => return Err(format!("unknown argument {k:?}")),
        }
    }
    if a.period_us == 0 {
        return Err("--period-us must be > 0".into());
    }
    Ok(a)
}

fn thread_rusage() -> libc::rusage {
    // SAFETY: an all-zero rusage is a valid value; getrusage fills the valid
    // out-pointer for the calling thread.
    unsafe {
        let mut ru: libc::rusage = core::mem::zeroed();
        libc::getrusage(libc::RUSAGE_THREAD, &mut ru);
        ru
    }
}

fn tv_ns(tv: libc::timeval) -> u64 {
    tv.tv_sec as u64 * NS_PER_SEC + tv.tv_usec as u64 * 1000
}

fn main() -> ExitCode {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!(
                "{e}\nusage: pacing_probe [--seconds S] [--period-us P] [--strategy spin|sleep-spin] \
                 [--margin-us M] [--policy other|fifo:P] [--core N] [--no-mlock] [--hlog F] [--json F]"
            );
            return ExitCode::from(2);
        }
    };
    let strategy = match args.strategy.as_str() {
        "spin" => WaitStrategy::Spin,
        "sleep-spin" => WaitStrategy::SleepSpin {
            spin_margin_ns: args.margin_us * 1000,
        },
        s => {
            eprintln!("--strategy: spin or sleep-spin, not {s:?}");
            return ExitCode::from(2);
        }
    };
    let period_ns = args.period_us * 1000;

    let env = EnvReport::read();
    let plan = Plan {
        fifo_spin: matches!(args.policy, Policy::Fifo(_)),
        sleeps: matches!(strategy, WaitStrategy::SleepSpin { .. }),
        rt_core: args.core,
    };
    println!("== environment");
    print!("{env}");
    for w in env.warnings(&plan) {
        println!("warning: {w}");
    }

    // Histograms and the (optional) logger are created before the RT setup so
    // the logger thread does not inherit the RT core / policy.
    let template = TimingSet::from_names(&["lateness", "interval"]).expect("valid names");
    let lat = template.id("lateness").expect("present");
    let ivl = template.id("interval").expect("present");
    let start_mono = monotonic_ns();
    let (mut rec, col) = interval_channel(&template, NS_PER_SEC, start_mono);
    let logger = match &args.hlog {
        Some(path) => {
            let file = match std::fs::File::create(path) {
                Ok(f) => std::io::BufWriter::new(f),
                Err(e) => {
                    eprintln!("cannot create {path}: {e}");
                    return ExitCode::from(1);
                }
            };
            let comment = format!(
                "pacing_probe period {} µs, {strategy}, {}, core {:?}",
                args.period_us, args.policy, args.core
            );
            let w = match HlogWriter::new(file, start_mono, SystemTime::now(), Some(&comment)) {
                Ok(w) => w,
                Err(e) => {
                    eprintln!("writing {path}: {e}");
                    return ExitCode::from(1);
                }
            };
            Some(spawn_hlog_logger(col, w, Duration::from_millis(50)))
        }
        None => {
            drop(col);
            None
        }
    };
    let mut whole = template.empty_clone();

    let report = RtSetup {
        core: args.core,
        policy: args.policy,
        lock_memory: args.mlock,
        prefault_stack_kib: 256,
    }
    .apply();
    println!("== rt setup");
    print!("{report}");
    for w in report.warnings() {
        eprintln!("{w}");
    }

    let ru0 = thread_rusage();
    let t0 = monotonic_ns();
    let end = t0 + (args.seconds * NS_PER_SEC as f64) as u64;
    let mut pacer = Pacer::new(period_ns, strategy);
    let mut last_woke = None::<u64>;
    loop {
        let tick = pacer.wait_next();
        rec.record(lat, tick.lateness_ns);
        whole.record(lat, tick.lateness_ns);
        if let Some(prev) = last_woke {
            rec.record(ivl, tick.woke_ns - prev);
            whole.record(ivl, tick.woke_ns - prev);
        }
        last_woke = Some(tick.woke_ns);
        if tick.woke_ns >= end {
            break;
        }
        if logger.is_some() {
            rec.maybe_rotate(tick.woke_ns);
        }
    }
    let t1 = monotonic_ns();
    let ru1 = thread_rusage();
    rec.finish(t1);

    let wall = (t1 - t0) as f64 / 1e9;
    let user = (tv_ns(ru1.ru_utime) - tv_ns(ru0.ru_utime)) as f64 / 1e9;
    let sys = (tv_ns(ru1.ru_stime) - tv_ns(ru0.ru_stime)) as f64 / 1e9;
    let table = whole.percentiles();
    println!(
        "== pacing: period {} µs, {strategy}, {}, core {}, {:.2} s",
        args.period_us,
        args.policy,
        args.core.map_or("-".to_string(), |c| c.to_string()),
        wall
    );
    print!("{table}");
    println!(
        "ticks {}  missed periods {} ({:.4} %)",
        pacer.ticks(),
        pacer.missed_total(),
        100.0 * pacer.missed_total() as f64 / (pacer.ticks() + pacer.missed_total()).max(1) as f64
    );
    println!(
        "cpu: user {user:.3} s  sys {sys:.3} s  = {:.1} % of one core; ctx switches: voluntary {} involuntary {}",
        100.0 * (user + sys) / wall,
        ru1.ru_nvcsw - ru0.ru_nvcsw,
        ru1.ru_nivcsw - ru0.ru_nivcsw
    );
    if let Some(h) = logger {
        match h.join() {
            Ok(Ok(_)) => println!("hlog: {}", args.hlog.as_deref().unwrap_or("")),
            Ok(Err(e)) => eprintln!("hlog write failed: {e}"),
            Err(_) => eprintln!("hlog writer thread panicked"),
        }
    }
    if let Some(path) = &args.json {
        #[derive(serde::Serialize)]
        struct Out<'a> {
            period_us: u64,
            strategy: String,
            policy: String,
            core: Option<usize>,
            seconds: f64,
            ticks: u64,
            missed_periods: u64,
            cpu_user_s: f64,
            cpu_sys_s: f64,
            percentiles: &'a realtime::timing::PercentileTable,
        }
        let out = Out {
            period_us: args.period_us,
            strategy: strategy.to_string(),
            policy: args.policy.to_string(),
            core: args.core,
            seconds: wall,
            ticks: pacer.ticks(),
            missed_periods: pacer.missed_total(),
            cpu_user_s: user,
            cpu_sys_s: sys,
            percentiles: &table,
        };
        match serde_json::to_string_pretty(&out) {
            Ok(s) => {
                if let Err(e) = std::fs::write(path, s) {
                    eprintln!("writing {path}: {e}");
                }
            }
            Err(e) => eprintln!("json: {e}"),
        }
    }
    ExitCode::SUCCESS
}
