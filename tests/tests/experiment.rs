//! The README's main job end to end: `./run.sh --lockstep` runs the paper's
//! experiment through the real processes, prints the table and exits 0, and
//! `paper.json` carries the verdict and every figure within the paper's
//! tolerances. In lockstep there is no sample clock, so the verdict must
//! find no stall and the table must not print a real-time witness.

use std::time::Duration;
use testkit::machine::run_sh_lockstep;
use testkit::serial;

#[test]
fn run_sh_lockstep_reproduces_the_paper_table_and_exits_0() {
    let _serial = serial();
    let (scratch, table) = run_sh_lockstep("paper", &[], Duration::from_secs(600));
    let out = scratch.path("out");

    // The table: every judged row within tolerance, no real-time witness.
    assert!(
        table.contains("C_mp, robot servo on (nm rms)"),
        "no table on stdout:\n{table}"
    );
    let judged: Vec<&str> = table.lines().filter(|l| l.contains('*')).collect();
    assert!(judged.len() >= 10, "judged rows:\n{table}");
    assert!(
        !table.lines().any(|l| l.trim_end().ends_with(" NO")),
        "a row out of tolerance:\n{table}"
    );
    assert!(
        table.contains("lockstep: no sample clock, so no stalls and no real-time witness"),
        "{table}"
    );
    assert!(!table.contains("host steal"), "{table}");
    assert!(table.contains("trips: none"), "{table}");

    // paper.json: the verdict and the figures.
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("paper.json")).expect("out/paper.json"),
    )
    .expect("paper.json is JSON");
    assert_eq!(json["verdict"], "pass", "{json:#}");
    assert_eq!(json["lockstep"], true);
    assert_eq!(json["trips"].as_array().map(Vec::len), Some(0));
    let figure = |key: &str| {
        json[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {json:#}"))
    };
    for (key, paper) in [
        ("c30_off_nm", 58.0),
        ("c30_on_nm", 83.0),
        ("cm_clean_nm", 28.0),
        ("cmp_clean_nm", 15.0),
    ] {
        let v = figure(key);
        assert!(
            (v - paper).abs() <= 0.1 * paper,
            "{key} = {v}, paper {paper} ±10 %"
        );
    }
    for window in ["cm", "cmp"] {
        assert_eq!(figure(&format!("{window}_clean_fraction")), 1.0);
        assert_eq!(json[format!("{window}_stalls")]["count"], 0, "{json:#}");
    }
    assert!(figure("s_drop_100_db") >= 18.0 && figure("s_drop_150_db") >= 18.0);
    assert!(figure("plant_fit_max_db") <= 1.0 && figure("plant_fit_max_deg") <= 5.0);
    assert!(out.join("report.md").is_file(), "out/report.md");
}
