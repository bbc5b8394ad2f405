//! Cross-check: HdrHistogram's own Java `HistogramLogProcessor` reads our `.hlog`.
//! Needs `java` and Debian's `libhdrhistogram-java` (`/usr/share/java/hdrhistogram.jar`;
//! `.ci/run` installs both). Where they are missing the test fails, unless
//! `NANOTRACK_SKIP_JAVA=1` is set: then it is skipped with a note.

use realtime::timing::{HlogWriter, TimingSet};
use std::path::Path;
use std::process::Command;
use std::time::SystemTime;

const JAR: &str = "/usr/share/java/hdrhistogram.jar";
/// The opt-out where java or the jar cannot be installed.
const SKIP_JAVA: &str = "NANOTRACK_SKIP_JAVA";

#[test]
fn java_histogram_log_processor_reads_our_hlog() {
    let java_ok = Command::new("java")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !java_ok || !Path::new(JAR).exists() {
        assert_eq!(
            std::env::var(SKIP_JAVA).as_deref(),
            Ok("1"),
            "java or {JAR} missing: apt-get install libhdrhistogram-java default-jre-headless \
             (.ci/run does), or set {SKIP_JAVA}=1 to skip this cross-check"
        );
        eprintln!("note: java or {JAR} missing, {SKIP_JAVA}=1: not checked");
        return;
    }
    let dir = std::env::temp_dir().join(format!("hlog-java-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let hlog = dir.join("t.hlog");
    let mut set = TimingSet::from_names(&["lateness", "other"]).unwrap();
    let id = set.id("lateness").unwrap();
    for v in 1..=1000u64 {
        set.record(id, v * 1000); // 1 µs .. 1 ms
    }
    let t0 = realtime::monotonic_ns();
    {
        let f = std::io::BufWriter::new(std::fs::File::create(&hlog).unwrap());
        let mut w = HlogWriter::new(f, t0, SystemTime::now(), Some("java check")).unwrap();
        w.write_set(&set, t0, t0 + 1_000_000_000).unwrap();
        set.reset();
        set.record(id, 2_000_000);
        w.write_set(&set, t0 + 1_000_000_000, t0 + 2_000_000_000)
            .unwrap();
        w.into_inner().unwrap();
    }
    let out = Command::new("java")
        .args(["-cp", JAR, "org.HdrHistogram.HistogramLogProcessor", "-i"])
        .arg(&hlog)
        .args(["-tag", "lateness", "-outputValueUnitRatio", "1000", "-csv"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Last CSV row: the max value (µs) and the total count.
    let last = stdout.lines().rfind(|l| !l.starts_with('#')).unwrap();
    let cols: Vec<&str> = last.split(',').collect();
    let max_us: f64 = cols[0].parse().unwrap();
    let total: u64 = cols[2].parse().unwrap();
    assert_eq!(total, 1001, "{stdout}");
    assert!((max_us - 2000.0).abs() < 2.0, "{stdout}");
    std::fs::remove_dir_all(dir).unwrap();
}
