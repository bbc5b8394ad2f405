//! `bench/rate-scan.sh` end to end, small (issue 19: "how fast the loop can go"): one
//! round of 1 s stages at 20 kHz, beside a rate the settings refuse (5 kHz puts the
//! paper's 2.55 kHz notch above Nyquist). The scan must refuse that rate with the reason,
//! run the process set and the bare loop at the other, and write the JSON the table and
//! the plot are made from, with every figure of the list. No timing is asserted:
//! the figures are the machine's (BENCHMARKS.md).

use std::process::Command;
use testkit::{bin_dir, serial, temp_dir, workspace};

#[test]
fn the_scan_refuses_a_rate_with_its_reason_and_reports_every_figure_of_the_other() {
    let _serial = serial();
    let dir = temp_dir("ratescan");
    let out = dir.join("scan");
    let json = dir.join("scan.json");
    let run = Command::new(workspace().join("bench/rate-scan.sh"))
        .args(["--seconds", "1", "--rounds", "1", "--rates", "5000,20000"])
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .current_dir(workspace())
        .env("NANOTRACK_BIN_DIR", bin_dir())
        .output()
        .expect("running bench/rate-scan.sh");
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        run.status.success(),
        "bench/rate-scan.sh: {:?}\n{stderr}",
        run.status
    );
    assert!(
        !stderr.contains("warning: no plot"),
        "the plot was not made:\n{stderr}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("the scan's JSON"))
            .expect("JSON");

    // The refused rate, with the settings' reason.
    let refused = report["refused"].as_array().expect("refused");
    assert_eq!(refused.len(), 1, "{refused:?}");
    let why = refused[0].as_str().unwrap();
    assert!(
        why.starts_with("rate 5000 Hz: refused:") && why.contains("Nyquist"),
        "{why}"
    );

    // The accepted rate, every figure there.
    let rates = report["rates"].as_array().expect("rates");
    assert_eq!(rates.len(), 1, "{rates:?}");
    let row = &rates[0];
    assert_eq!(row["rate_hz"], 20000);
    assert_eq!(row["rounds"], 1);
    for key in [
        "tick_lateness_p50_us",
        "tick_lateness_p99_us",
        "tick_lateness_p999_us",
        "bare_lateness_p99_us",
        "ratio_p50",
        "ratio_p99",
        "ratio_p999",
        "rt_loop_period_p99_us",
        "rt_loop_lateness_p99_us",
        "rt_loop_lateness_ratio_p99",
        "misses",
        "misses_percent",
        "sample_to_command_p50_us",
        "sample_to_command_p99_us",
        "sample_to_command_p999_us",
        "cpu_percent[plant-sim]",
        "cpu_percent[rt-loop]",
        "cpu_percent[bare pacing loop]",
        "cpu_percent[bare loop's busy core]",
    ] {
        let figure = &row[key];
        let median = figure["median"].as_f64();
        assert!(
            median.is_some_and(|m| m.is_finite() && m >= 0.0),
            "{key}: {figure}"
        );
        assert_eq!(figure["rounds"].as_array().map(Vec::len), Some(1), "{key}");
    }
    // The ratios are the percentiles over the floored denominator, as the report says.
    let median = |key: &str| row[key]["median"].as_f64().unwrap();
    let floored = median("bare_lateness_p99_us").max(1.0);
    assert!((median("ratio_p99") - median("tick_lateness_p99_us") / floored).abs() < 1e-9);
    assert!(
        (median("rt_loop_lateness_ratio_p99") - median("rt_loop_lateness_p99_us") / floored).abs()
            < 1e-9
    );
    assert_eq!(
        row["rt_loop_lateness_target_met"].as_bool(),
        Some(median("rt_loop_lateness_ratio_p99") <= 1.2)
    );
    // rt-loop answered samples in the second it ran: its cycles are counted. The bound is
    // a tenth of the nominal 20 000: the scan runs rt-loop SCHED_OTHER untuned, and beside
    // two builds on this 2-core class it answered 7 369 in the second (BENCHMARKS.md has
    // the machine's figures; this only proves the loop ran and was counted).
    let cycles: u64 = std::fs::read_to_string(out.join("20000/round-1/set/process_set.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["counters"]["rt_loop_cycles"].as_u64())
        .expect("the set's stage summary");
    assert!(cycles >= 2_000, "rt-loop ran {cycles} cycles in 1 s");
    for file in ["rate-scan.png", "rate-scan.svg"] {
        let plot = out.join(file);
        assert!(
            std::fs::metadata(&plot).is_ok_and(|m| m.len() > 1000),
            "{}",
            plot.display()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
