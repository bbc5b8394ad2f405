//! Cost of one `CLOCK_MONOTONIC` read, side by side: glibc's
//! `clock_gettime` (through libc, the reference) against
//! [`realtime::clock::monotonic_ns`] (the one the loops use: rustix's vDSO call).
//!
//! ```text
//! cargo run --release -p realtime --example clock_cost -- [--reads 1000000] [--runs 9]
//! ```
//!
//! Each run times a tight loop of `--reads` reads of each variant (in
//! alternating order, so that neither always goes first) and prints ns per
//! read; the last lines are the medians over the runs.

use realtime::clock::{NS_PER_SEC, monotonic_ns};
use std::hint::black_box;
use std::process::ExitCode;
use std::time::Instant;

/// glibc's `clock_gettime(CLOCK_MONOTONIC)` in ns (its vDSO path).
#[inline]
fn libc_monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64)
        .wrapping_mul(NS_PER_SEC)
        .wrapping_add(ts.tv_nsec as u64)
}

/// A named clock read.
type Variant = (&'static str, fn() -> u64);

/// ns per read of `read` over a loop of `reads` reads.
fn time_loop(reads: u64, read: fn() -> u64) -> f64 {
    let t0 = Instant::now();
    let mut acc = 0u64;
    for _ in 0..reads {
        acc = acc.wrapping_add(black_box(read()));
    }
    black_box(acc);
    t0.elapsed().as_nanos() as f64 / reads as f64
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn main() -> ExitCode {
    let (mut reads, mut runs) = (1_000_000u64, 9usize);
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v = it.next().and_then(|v| v.parse::<u64>().ok());
        match (k.as_str(), v) {
            ("--reads", Some(v)) if v > 0 => reads = v,
            ("--runs", Some(v)) if v > 0 => runs = v as usize,
            _ => {
                eprintln!("usage: clock_cost [--reads N] [--runs N]");
                return ExitCode::from(2);
            }
        }
    }
    let variants: [Variant; 2] = [
        ("libc clock_gettime", libc_monotonic_ns),
        ("realtime::clock::monotonic_ns", monotonic_ns),
    ];
    // Warm-up: the first read resolves the vDSO symbol.
    for (_, read) in variants {
        time_loop(reads / 10 + 1, read);
    }
    let mut results = vec![Vec::with_capacity(runs); variants.len()];
    println!("{reads} reads per loop, {runs} runs (ns per read)");
    for run in 0..runs {
        let mut line = format!("run {run:>2}:");
        for i in 0..variants.len() {
            // Alternate the order from run to run.
            let i = if run % 2 == 0 {
                i
            } else {
                variants.len() - 1 - i
            };
            let ns = time_loop(reads, variants[i].1);
            results[i].push(ns);
            line.push_str(&format!("  {} {ns:.2}", variants[i].0));
        }
        println!("{line}");
    }
    for (i, (name, _)) in variants.iter().enumerate() {
        println!("median {name:<32} {:.2} ns", median(&mut results[i]));
    }
    ExitCode::SUCCESS
}
