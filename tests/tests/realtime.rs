//! A real-time run of a few seconds: both processes at 20 kHz, timing
//! histograms and percentile tables written, every deadline miss that the
//! processes count is visible in their histograms (and the other way round),
//! and the loop tracks.

use std::time::Duration;
use testkit::{Proc, number_after, read_log, read_npy_f64, temp_dir, unique_instance};

fn count_line(log: &str, key: &str) -> u64 {
    // "..., deadline misses 12, ..." → 12
    assert!(log.contains(key), "`{key}` not in log:\n{log}");
    number_after(log, key).unwrap_or_else(|| panic!("no number after `{key}`"))
}

#[test]
fn realtime_run_writes_histograms_and_counts_every_miss() {
    let dir = temp_dir("rt");
    let instance = unique_instance("rt");
    let out = dir.join("out");
    let out_s = out.to_str().unwrap().to_owned();
    let record = dir.join("record.npy");
    let mut rt = Proc::spawn(
        "rt-loop",
        &[
            "--instance",
            &instance,
            "--mode",
            "track-peaks",
            "--sched",
            "other",
            "--core",
            "1",
            "--out",
            &out_s,
        ],
        &dir,
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut io = Proc::spawn(
        "plant-sim",
        &[
            "--instance",
            &instance,
            "--pace",
            "realtime",
            "--duration",
            "4",
            "--servo",
            "on",
            "--sched",
            "other",
            "--core",
            "0",
            "--out",
            &out_s,
            "--record",
            record.to_str().unwrap(),
        ],
        &dir,
    );
    let io_status = io.wait_timeout(Duration::from_secs(60));
    let rt_status = rt.terminate(Duration::from_secs(10));
    let (io_log, rt_log) = (read_log(&dir, "plant-sim"), read_log(&dir, "rt-loop"));
    assert!(
        io_status.is_some_and(|s| s.success()),
        "plant-sim {io_status:?}\n{io_log}"
    );
    assert!(
        rt_status.is_some_and(|s| s.success()),
        "rt-loop {rt_status:?}\n{rt_log}"
    );

    for name in [
        "rt-loop-period.hlog",
        "rt-loop-transport.hlog",
        "rt-loop-compute.hlog",
        "rt-loop-sample_to_command.hlog",
        "rt-loop-timing.txt",
        "plant-sim-round_trip.hlog",
        "plant-sim-period.hlog",
    ] {
        let path = out.join(name);
        assert!(
            path.exists(),
            "{} missing; files: {:?}",
            path.display(),
            std::fs::read_dir(&out).map(|d| d
                .filter_map(|e| e.ok())
                .map(|e| e.file_name())
                .collect::<Vec<_>>())
        );
    }
    let table = std::fs::read_to_string(out.join("rt-loop-timing.txt")).unwrap();
    for column in ["p50", "p90", "p99", "p99.9", "p99.99", "max"] {
        assert!(table.contains(column), "{table}");
    }

    // rt-loop counts a miss when its command is published more than one
    // period after the sample's time (the sample_to_command histogram holds
    // exactly that interval for every answered cycle), and for every sample it
    // could only catch up on after a stall (no command of its own).
    let misses = count_line(&rt_log, "deadline misses");
    let caught_up = count_line(&rt_log, "caught up after a stall");
    assert!(caught_up <= misses, "{rt_log}");
    let h = realtime::timing::read_hlog(
        &out.join("rt-loop-sample_to_command.hlog"),
        Some("sample_to_command"),
    )
    .expect("readable hlog");
    let cycles = count_line(&rt_log, "stopped after");
    assert_eq!(h.len(), cycles, "one histogram value per cycle");
    let above = |ns: u64| {
        h.iter_recorded()
            .filter(|v| v.value_iterated_to() > ns)
            .map(|v| v.count_at_value())
            .sum::<u64>()
    };
    // HDR buckets are 0.1 % wide: allow the bucket around 50 µs either way.
    let (hi, lo) = (above(50_000 + 64), above(50_000 - 64));
    let late_answers = misses - caught_up;
    assert!(
        late_answers >= hi && late_answers <= lo,
        "late answers {late_answers} ({misses} misses, {caught_up} caught up), \
         histogram above 50 µs: {hi}..{lo}"
    );

    // The run tracked. The figure itself is checked bit-exactly in lockstep;
    // in real time on a shared 2-vCPU VM, untuned as here, about 1 % of the
    // periods go without a timely command (scheduler stalls; BENCHMARKS.md).
    // Here it must stay a tracking loop, far from the ±1.25 µm range.
    let (rows, cols, data) = read_npy_f64(&record);
    assert_eq!(rows, 80_000);
    let tail: Vec<f64> = (20_000..rows).map(|r| data[r * cols + 1]).collect();
    let rms_nm = (tail.iter().map(|x| x * x).sum::<f64>() / tail.len() as f64).sqrt() * 1e3;
    eprintln!("realtime C_mp tracking error: {rms_nm:.2} nm rms; rt-loop misses {misses}");
    assert!(
        rms_nm < 60.0,
        "tracking error {rms_nm} nm rms\n{io_log}\n{rt_log}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
