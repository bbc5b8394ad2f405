//! A real-time run of a few seconds: both processes at 20 kHz, timing
//! histograms and percentile tables written, every deadline miss that the
//! processes count is visible in their histograms (and the other way round),
//! and the loop tracks.

use bus::SensorFlags;
use std::time::Duration;
use testkit::{Proc, number_after, read_log, temp_dir, unique_instance};

fn count_line(log: &str, key: &str) -> u64 {
    // "..., deadline misses 12, ..." → 12
    assert!(log.contains(key), "`{key}` not in log:\n{log}");
    number_after(log, key).unwrap_or_else(|| panic!("no number after `{key}`"))
}

/// Runs of the pair the test may take: the host of this VM takes the cores for
/// milliseconds at a time, and some 4 s runs keep fewer than 5 clean blocks (the run's
/// other checks, the machine's evidence included, hold on every run). CI once saw three
/// runs in a row at 0-3 clean blocks of 30 (58-100 stalls at 0 A each, every one a
/// safe-state entry of the I/O side: the host, for ~15 s); six runs are at most ~30 s.
const ATTEMPTS: usize = 6;

#[test]
fn realtime_run_writes_histograms_and_counts_every_miss() {
    for attempt in 1..=ATTEMPTS {
        match run_once() {
            Some(()) => return,
            None => eprintln!("realtime: attempt {attempt} of {ATTEMPTS}: too few clean blocks"),
        }
    }
    panic!(
        "the machine left fewer than 5 clean blocks in each of {ATTEMPTS} runs: nothing to judge the loop on"
    );
}

/// One run with every check; `None` when the machine left too few clean blocks to judge
/// the tracking (after the evidence that it was the machine was checked).
fn run_once() -> Option<()> {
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

    // The run tracked, judged as the experiment judges it (issue 12): the
    // figure itself is checked bit-exactly in lockstep; in real time on a
    // shared 2-vCPU VM, untuned as here, the host or the scheduler stops a
    // process for milliseconds now and then, the I/O side drives 0 A after
    // 4 periods without a command, and a stall at the wrong moment can even
    // push the mover out of range (a trip). That is the machine. So: the
    // rms over the clean 100 ms blocks (no 0 A sample, no out-of-range
    // sample, none in the 150 ms of settling before the block, none after
    // a trip) must be a tracking loop's; at least half the blocks after the
    // first second must be clean; and a trip must be one the machine
    // explains (out of range, within 150 ms after the I/O side drove 0 A).
    let t = recfile::read(&record).unwrap();
    let rows = t.rows();
    assert_eq!(rows, 80_000);
    let (flag_column, measured) = (
        t.require("flags").unwrap(),
        t.require("measured_um").unwrap(),
    );
    let flags = |r: usize| SensorFlags::from_bits_retain(flag_column[r] as u32);
    let dirty = |r: usize| flags(r).intersects(SensorFlags::SAFE_STATE | SensorFlags::OUT_OF_RANGE);
    const TRIP: &str = "safe state (0 A, mode off) at sample ";
    let trip_sample = rt_log.find(TRIP).map(|at| {
        let digits: String = rt_log[at + TRIP.len()..]
            .chars()
            .take_while(char::is_ascii_digit)
            .collect();
        digits.parse::<usize>().expect("trip sample number")
    });
    if let Some(trip) = trip_sample {
        assert!(
            rt_log.contains("sensor out of range: safe state"),
            "a trip other than out of range:\n{rt_log}"
        );
        let zero_a_before = (trip.saturating_sub(3_000)..trip.min(rows)).any(|r| {
            SensorFlags::from_bits_retain(flags(r).bits()).intersects(SensorFlags::SAFE_STATE)
        });
        assert!(
            zero_a_before,
            "the loop tripped at sample {trip} with no 0 A stall of the I/O side before it\n{rt_log}"
        );
    }
    const BLOCK: usize = 2_000;
    const SETTLING: usize = 3_000;
    let (mut clean_blocks, mut blocks, mut sum_sq, mut n) = (0, 0, 0.0, 0usize);
    for start in (20_000..rows - BLOCK + 1).step_by(BLOCK) {
        blocks += 1;
        let end = start + BLOCK;
        let after_trip = trip_sample.is_some_and(|t| end > t);
        if after_trip || (start - SETTLING..end).any(dirty) {
            continue;
        }
        clean_blocks += 1;
        for y in &measured[start..end] {
            sum_sq += y * y;
            n += 1;
        }
    }
    // Untuned, this VM often leaves fewer than half the blocks clean (the
    // experiment's verdict would be "the machine", exit 3). Then the machine
    // must be the one to blame, with evidence: the I/O side's 0 A episodes,
    // counted by both processes. Whatever the machine left clean (at least
    // 5 blocks, 0.5 s) must track.
    if 2 * clean_blocks < blocks {
        let zero_a_stalls = count_line(&rt_log, "the I/O side drove 0 A in");
        let safe_entries = count_line(&io_log, "safe-state entries");
        assert!(
            zero_a_stalls > 0 && safe_entries > 0,
            "only {clean_blocks} of {blocks} blocks clean but no 0 A stall reported\n{io_log}\n{rt_log}"
        );
        eprintln!(
            "realtime: the machine left {clean_blocks} of {blocks} blocks clean \
             ({zero_a_stalls} stalls at 0 A, {safe_entries} safe-state entries)"
        );
    }
    if clean_blocks < 5 {
        eprintln!(
            "realtime: only {clean_blocks} of {blocks} blocks clean: nothing to judge the loop on"
        );
        let _ = std::fs::remove_dir_all(&dir);
        return None;
    }
    let rms_nm = (sum_sq / n as f64).sqrt() * 1e3;
    eprintln!(
        "realtime C_mp tracking error: {rms_nm:.2} nm rms over {clean_blocks} of {blocks} clean blocks; \
         rt-loop misses {misses}"
    );
    assert!(
        rms_nm < 20.0,
        "tracking error {rms_nm} nm rms on the clean blocks\n{io_log}\n{rt_log}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    Some(())
}
