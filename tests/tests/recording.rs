//! Recordings of a running set (issue 16): an MCAP recording of a lockstep run read back
//! by Python's `mcap` package and replayed bit for bit by `analyzer replay` (and a
//! divergence found where the test plants one), and the flight recorder's event file
//! around a forced trip; both carry rt-loop's HDR interval histograms of their time.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use bus::{Bus, ExcitationKind, ExcitationSettings, Mode, ModeRequest, Role};
use recfile::mcap::{HistogramRecord, SampleRecord, read_mcap};
use testkit::io_peer::{IoPeer, lockstep_sample as sample};
use testkit::outside::python_module;
use testkit::set::{ProcessSet, args_on, wait_until_rt_loop_started};
use testkit::{Proc, read_log, run, serial, wait_for, workspace};

/// Samples recorded of the lockstep run (30 s of loop time; the lockstep runs at several
/// times real time, so the mode changes the test makes 0.35 s apart land in them).
const SAMPLES: u64 = 600_000;

/// An identification pass: C_60 with a multisine (the excited mode whose end has the quiet).
const IDENTIFY: &[&str] = &[
    "mode",
    "identify",
    "--excitation",
    "multisine",
    "--amplitude-um",
    "0.02",
    "--band",
    "20,2000",
];

fn config() -> String {
    workspace()
        .join("config/paper.toml")
        .to_str()
        .expect("utf-8 path")
        .to_owned()
}

/// rt-loop's histograms.
const HISTOGRAM_NAMES: [&str; 4] = ["period", "transport", "compute", "sample_to_command"];

/// Samples of `samples` whose time lies in the interval `(start_ns, end_ns]` and that
/// rt-loop answered (not caught up after a stall: those it ran without a command and
/// without timing them), and whether their `seq` runs without a gap (nothing lost).
fn samples_in(samples: &[SampleRecord], h: &HistogramRecord) -> (u64, bool) {
    let caught_up = bus::CommandFlags::CAUGHT_UP.bits() << bus::TelemetryFlags::COMMAND_SHIFT;
    let within: Vec<_> = samples
        .iter()
        .filter(|s| s.time_ns > h.start_ns && s.time_ns <= h.end_ns)
        .collect();
    let contiguous = within.windows(2).all(|w| w[1].seq == w[0].seq + 1);
    let answered = within.iter().filter(|s| s.flags & caught_up == 0).count();
    (answered as u64, contiguous)
}

/// The intervals of `name`, in order.
fn intervals_of<'a>(histograms: &'a [HistogramRecord], name: &str) -> Vec<&'a HistogramRecord> {
    let mut of: Vec<_> = histograms.iter().filter(|h| h.name == name).collect();
    of.sort_by_key(|h| h.interval_seq);
    of
}

/// rt-loop counts one `compute` value per sample it answers, when it has answered it (a
/// few µs after the sample's time in lockstep, later after a stall): an interval's count
/// is the answered samples of its time, give or take the few at its edges. Checked for
/// every interval that lies within the recorded samples and lost none of them (the others
/// hold samples from before or after the recording too); returns how many there were.
fn assert_counts_are_the_samples_of_each_interval(
    samples: &[SampleRecord],
    histograms: &[HistogramRecord],
) -> usize {
    let (first, last) = (samples[0].time_ns, samples.last().unwrap().time_ns);
    let mut inside = 0;
    for h in intervals_of(histograms, "compute") {
        let (n, contiguous) = samples_in(samples, h);
        println!(
            "interval {} [{}, {}] ns: compute counts {}, {n} recorded samples in it",
            h.interval_seq, h.start_ns, h.end_ns, h.total_count
        );
        assert!(
            n <= h.total_count + 10,
            "interval {}: {n} samples but {} values",
            h.interval_seq,
            h.total_count
        );
        if h.start_ns >= first && h.end_ns <= last && contiguous {
            inside += 1;
            assert!(
                h.total_count.abs_diff(n) <= 10 + n / 1000,
                "interval {}: {} values for {n} samples",
                h.interval_seq,
                h.total_count
            );
        }
    }
    inside
}

fn replay_json(file: &Path, extra: &[&str]) -> (i32, serde_json::Value, String) {
    let mut args = vec!["replay", file.to_str().unwrap(), "--json"];
    args.extend_from_slice(extra);
    let (code, out, err) = run("analyzer", &args);
    let value = serde_json::from_str(out.trim()).unwrap_or(serde_json::Value::Null);
    (code, value, format!("{out}{err}"))
}

#[test]
fn a_lockstep_recording_reads_back_in_python_replays_identically_and_a_planted_change_diverges() {
    let _serial = serial();
    let mut set = ProcessSet::new("rec");
    let rt = set.spawn(
        "rt-loop",
        "rt-loop",
        &args_on(
            &set.instance.clone(),
            &["--mode", "off", "--sched", "other", "--no-mlock"],
            &["--config", &config(), "--out", set.dir.to_str().unwrap()],
        ),
    );
    wait_until_rt_loop_started(set.proc(rt));
    let (mcap, npy) = (set.path("run.mcap"), set.path("run.npy"));
    let samples = SAMPLES.to_string();
    let io_samples = (10 * SAMPLES).to_string();
    let record_args = [
        "record",
        "--instance",
        &set.instance,
        "--samples",
        &samples,
        "--config",
        &config(),
        "--out",
        mcap.to_str().unwrap(),
        "--out",
        npy.to_str().unwrap(),
        "--hlog-dir",
        set.dir.to_str().unwrap(),
    ]
    .map(str::to_owned);
    let record = set.spawn("record", "analyzer", &record_args);
    std::thread::sleep(Duration::from_millis(500));
    let io = set.spawn(
        "plant-sim",
        "plant-sim",
        &args_on(
            &set.instance.clone(),
            &[
                "--pace",
                "lockstep",
                "--samples",
                &io_samples,
                "--servo",
                "on",
            ],
            &["--sched", "other", "--quiet", "--config", &config()],
        ),
    );
    // Mode changes at given samples of the loop (a lockstep runs at 0.2 to 1 M samples/s
    // here, so they are sent from this process as the telemetry passes each sample, not
    // from supervisor processes at wall-clock times): analyze, identification with an
    // excitation, analyze again (the quiet after an excited mode), track, track-peaks,
    // analyze. Straight to rt-loop: the supervisor's settling guard is not under test.
    let tool = Bus::open(&set.instance, Role::Tool).expect("tool node");
    let client = tool.mode_client().expect("mode client");
    let telemetry = tool.telemetry_subscriber().expect("telemetry subscriber");
    let mut excitation =
        ExcitationSettings::new(ExcitationKind::Multisine, 0.02, (20.0, 2000.0), 1);
    excitation.lines = 40;
    let schedule = [
        (50_000, ModeRequest::new(1).with_mode(Mode::Analyze)),
        (
            150_000,
            ModeRequest::new(2)
                .with_mode(Mode::Identify)
                .with_excitation(excitation),
        ),
        (300_000, ModeRequest::new(3).with_mode(Mode::Analyze)),
        (380_000, ModeRequest::new(4).with_mode(Mode::Track)),
        (460_000, ModeRequest::new(5).with_mode(Mode::TrackPeaks)),
        (530_000, ModeRequest::new(6).with_mode(Mode::Analyze)),
    ];
    let mut accepted = Vec::new();
    let mut newest = 0u64;
    for (at, request) in schedule {
        assert!(
            wait_for(Duration::from_secs(120), || {
                while let Ok(Some(batch)) = telemetry.receive() {
                    newest = newest.max(batch.first_seq + u64::from(batch.count));
                }
                newest >= at
            }),
            "the loop never reached sample {at}\n{}",
            set.logs()
        );
        let pending = client.send_copy(request).expect("send a mode request");
        let mut answer = None;
        assert!(
            wait_for(Duration::from_secs(5), || {
                answer = pending.receive().ok().flatten().map(|r| *r.payload());
                answer.is_some()
            }),
            "no answer to request {}",
            request.request_id
        );
        let answer = answer.unwrap();
        println!(
            "at sample {newest}: request {} {}: {} from sample {}",
            request.request_id,
            if answer.is_accepted() {
                "accepted"
            } else {
                "refused"
            },
            answer.message(),
            answer.effective_seq
        );
        assert!(answer.is_accepted(), "{}", answer.message());
        accepted.push(request.request_id);
    }
    drop((telemetry, client, tool));
    let status = set.proc_mut(record).wait_timeout(Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "record {status:?}\n{}",
        set.logs()
    );
    let recorded = read_log(&set.dir, "record");
    println!("{recorded}");
    assert!(
        set.proc_mut(io).wait_timeout(Duration::ZERO).is_none(),
        "plant-sim ran past the recording\n{}",
        set.logs()
    );

    // Read back by this project's reader: every stream there.
    let rec = read_mcap(&mcap).unwrap();
    assert_eq!(rec.samples.len() as u64, SAMPLES);
    assert_eq!(rec.samples[0].seq, 1);
    assert!(!rec.header.settings_toml.is_empty());
    assert!(!rec.timing.is_empty(), "timing snapshots");
    // rt-loop's interval histograms, from its bus service (without --hlog-dir as well): every
    // name, consecutive intervals from before the first sample to after the last, whose
    // counts are the samples answered in each.
    for name in HISTOGRAM_NAMES {
        let of = intervals_of(&rec.timing_histograms, name);
        assert!(!of.is_empty(), "no {name} histogram: {:?}", rec.messages);
        assert!(
            of.windows(2)
                .all(|w| w[1].interval_seq == w[0].interval_seq + 1),
            "{name}: intervals missing"
        );
        assert!(
            of[0].start_ns <= rec.samples[0].time_ns
                && of.last().unwrap().end_ns >= rec.samples.last().unwrap().time_ns,
            "{name}: the intervals do not cover the recording"
        );
        assert!(
            of.iter().all(|h| !h.too_large && h.histogram.is_some()),
            "{name}"
        );
    }
    let compute = intervals_of(&rec.timing_histograms, "compute");
    let counted: u64 = compute.iter().map(|h| h.total_count).sum();
    assert!(counted >= SAMPLES, "{counted} values for {SAMPLES} samples");
    let inside =
        assert_counts_are_the_samples_of_each_interval(&rec.samples, &rec.timing_histograms);
    println!(
        "{} intervals of compute, {inside} within the recording",
        compute.len()
    );
    // rt-loop's HDR interval logs, attached (flushed after every interval while it runs).
    for name in ["period", "transport", "compute", "sample_to_command"] {
        let hlog = format!("rt-loop-{name}.hlog");
        assert!(
            rec.attachments.contains(&hlog),
            "{hlog}: {:?}",
            rec.attachments
        );
    }
    let changes: Vec<_> = rec
        .events
        .iter()
        .filter(|e| e.kind == "mode_change")
        .collect();
    println!("accepted: {accepted:?}; recorded mode changes: {changes:?}");
    assert_eq!(changes.len(), accepted.len(), "{:?}", rec.events);
    let identify = changes
        .iter()
        .find(|e| e.mode == "identify")
        .expect("the identification's mode change");
    assert!(identify.excited, "{identify:?}");
    let after_identify = changes
        .iter()
        .find(|e| e.first_seq > identify.first_seq)
        .expect("the switch after the identification");
    assert_eq!(
        after_identify.periods, 400,
        "the 20 ms quiet after an excited mode: {after_identify:?}"
    );

    // Replayed bit for bit with the settings the file carries.
    let (code, report, text) = replay_json(&mcap, &[]);
    println!("{text}");
    assert_eq!(code, 0, "{text}");
    assert_eq!(report["identical"], true, "{text}");
    assert_eq!(report["compared"], SAMPLES, "{text}");
    assert_eq!(report["mode_changes"], changes.len(), "{text}");

    // One coefficient changed: the identification's C_60 (its crossover) diverges at the
    // first sample it computes, and not before.
    let text = std::fs::read_to_string(config()).unwrap();
    let planted = text.replacen("crossover_hz = 60.0 ", "crossover_hz = 60.0001 ", 1);
    assert_ne!(
        planted, text,
        "the identification's crossover is in the config"
    );
    let planted_path = set.path("planted.toml");
    std::fs::write(&planted_path, planted).unwrap();
    let (code, report, text) = replay_json(&mcap, &["--config", planted_path.to_str().unwrap()]);
    println!("{text}");
    assert_eq!(code, 1, "{text}");
    assert_eq!(report["identical"], false, "{text}");
    assert_eq!(report["divergence_seq"], identify.first_seq, "{text}");

    // Python's mcap package, without this project: every channel, the sample count, and the
    // values of the NPY recording of the same run.
    if python_module(
        "mcap.reader",
        "NANOTRACK_SKIP_PYTHON_MCAP",
        "pip install mcap",
    ) {
        let out = Command::new("python3")
            .arg(workspace().join("tools/mcap_readback.py"))
            .arg(&mcap)
            .arg("--npy")
            .arg(&npy)
            .arg("--json")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        println!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "{stdout}");
        let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
        assert_eq!(v["samples"], SAMPLES);
        assert_eq!(v["npy_rows_compared"], SAMPLES);
        for topic in ["telemetry", "sensor", "command"] {
            assert_eq!(
                v["messages"][format!("/nanotrack/{topic}")],
                SAMPLES / bus::TELEMETRY_BATCH_LEN as u64,
                "{topic}: one message per telemetry batch"
            );
        }
        assert!(v["messages"]["/nanotrack/events"].as_u64() >= Some(3));
        assert!(v["messages"]["/nanotrack/timing"].as_u64() >= Some(1));
        assert_eq!(v["attachments"].as_array().map(Vec::len), Some(4), "{v}");
        // Every interval histogram decoded by hand from its base64 V2 deflate bytes to the
        // count and the largest value its message states (the script checks both).
        assert_eq!(v["timing_histograms"], rec.timing_histograms.len(), "{v}");
        assert_eq!(v["histograms_decoded"], rec.timing_histograms.len(), "{v}");
        assert_eq!(
            v["histogram_names"],
            serde_json::json!(["compute", "period", "sample_to_command", "transport"])
        );
    }
    set.finish();
}

#[test]
fn a_forced_trip_leaves_one_event_file_whose_window_holds_the_trip_sample() {
    let _serial = serial();
    let mut io = IoPeer::start("flight", &[]);
    let events = io.dir.join("events");
    let analyzer = Proc::spawn(
        "analyzer",
        &[
            "live",
            "--instance",
            &io.instance,
            "--no-tui",
            "--flight-dir",
            events.to_str().unwrap(),
            "--flight-seconds",
            "2",
            "--flight-after",
            "0.25",
            "--config",
            &config(),
        ],
        &io.dir,
    );
    let mut analyzer = analyzer;
    assert!(
        wait_for(Duration::from_secs(10), || read_log(&io.dir, "analyzer")
            .contains("flight recorder: the last 2 s")),
        "{}",
        read_log(&io.dir, "analyzer")
    );
    std::thread::sleep(Duration::from_millis(300));
    let tool = Bus::open(&io.instance, Role::Tool).expect("tool node");
    let histograms = tool
        .timing_histogram_subscriber()
        .expect("histogram subscriber");
    // The loop trips on the reading out of range; then 0.5 s more (the after-window is
    // 0.25 s).
    let exchange = |io: &mut IoPeer, y: f64| {
        let seq = io.next_seq();
        io.exchange(sample(seq, y), Duration::from_secs(2), |c| {
            c.answers_seq == seq
        })
        .unwrap_or_else(|| panic!("sample {seq} not answered\n{}", io.log()));
        seq
    };
    // 2.5 s of a small disturbance in analyze (the ring of 2 s wraps), then a reading
    // beyond the ±1.25 µm range.
    for k in 0..50_000u64 {
        exchange(&mut io, 0.05 * (k as f64 * 0.01).sin());
    }
    // rt-loop's RT thread ends an interval of its histograms with the first sample after
    // each second, and its control thread publishes it: once the first has come (to this
    // test's subscriber, and so to the analyzer's), the event file waits for the interval
    // covering its window.
    let mut published = Vec::new();
    let mut k = 50_000u64;
    while published.is_empty() {
        for _ in 0..1_000 {
            exchange(&mut io, 0.05 * (k as f64 * 0.01).sin());
            k += 1;
        }
        let _ = histograms.drain(|h| published.push((h.interval_seq, h.name().to_owned())));
        assert!(
            k < 5_000_000,
            "no interval histogram from rt-loop\n{}",
            io.log()
        );
    }
    std::thread::sleep(Duration::from_millis(20));
    println!("rt-loop's histograms after {k} samples: {published:?}");
    let trip_seq = exchange(&mut io, 1.4);
    for _ in 0..10_000 {
        exchange(&mut io, 0.0);
    }
    assert!(
        wait_for(Duration::from_secs(10), || read_log(&io.dir, "analyzer")
            .contains("flight recorder: trip")),
        "{}",
        read_log(&io.dir, "analyzer")
    );
    let files: Vec<_> = std::fs::read_dir(&events)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "one event file: {files:?}");
    let name = files[0].file_name().unwrap().to_str().unwrap().to_owned();
    assert!(name.ends_with("-trip.mcap"), "{name}");
    let rec = read_mcap(&files[0]).unwrap();
    let (first, last) = (rec.samples[0].seq, rec.samples.last().unwrap().seq);
    println!(
        "{name}: seq {first}..={last} ({} samples), trip at {trip_seq}; {}",
        rec.samples.len(),
        rec.header.cause
    );
    assert!((first..=last).contains(&trip_seq));
    let at_trip = rec.samples.iter().find(|s| s.seq == trip_seq).unwrap();
    assert_eq!(at_trip.mode, Mode::Off.as_u32(), "{at_trip:?}");
    assert_eq!(at_trip.command_a, 0.0);
    assert!(
        last >= trip_seq + 5_000,
        "the window holds the 0.25 s after the trip"
    );
    // The ring's 2 s, of which at least the 0.25 s after the trip: more when the trip's
    // event came later than its telemetry (rt-loop's control thread hands events on every
    // 10 ms; this test's lockstep runs at about 100 samples per ms, and sends 0.5 s of
    // samples after the trip), so at least 1.5 s before it.
    assert_eq!(last - first, 39_999, "the 2 s the ring holds");
    assert!(
        trip_seq - first >= 30_000,
        "the seconds before the trip: {first}..={last}, trip at {trip_seq}"
    );
    let trips: Vec<_> = rec.events.iter().filter(|e| e.kind == "trip").collect();
    assert_eq!(trips.len(), 1, "{:?}", rec.events);
    assert_eq!(trips[0].first_seq, trip_seq);
    assert_eq!(trips[0].reason.as_deref(), Some("out-of-range"));
    assert!(rec.header.settings_toml.contains("[sampling]"));
    // The interval histograms of the window's time: each overlaps it, and for every name
    // the interval of the trip's sample time is there (the file waited for it); the
    // counts hold the window's samples of their time.
    let (t_first, t_last) = (rec.samples[0].time_ns, rec.samples.last().unwrap().time_ns);
    let trip_time = at_trip.time_ns;
    println!(
        "{} interval histograms in the event file: {:?}",
        rec.timing_histograms.len(),
        rec.timing_histograms
            .iter()
            .map(|h| (h.interval_seq, h.name.as_str(), h.total_count))
            .collect::<Vec<_>>()
    );
    for h in &rec.timing_histograms {
        assert!(
            h.end_ns >= t_first && h.start_ns <= t_last,
            "outside the window: {h:?}"
        );
        assert!(h.histogram.is_some(), "{h:?}");
    }
    for name in HISTOGRAM_NAMES {
        assert!(
            intervals_of(&rec.timing_histograms, name)
                .iter()
                .any(|h| h.start_ns <= trip_time && trip_time <= h.end_ns),
            "no {name} interval holds the trip's time {trip_time}"
        );
    }
    assert_counts_are_the_samples_of_each_interval(&rec.samples, &rec.timing_histograms);
    drop((histograms, tool));

    // `supervisor snapshot` asks for the window around now: a second file.
    let (code, out, err) = run("supervisor", &["--instance", &io.instance, "snapshot"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("-snapshot.mcap"), "{out}");
    for _ in 0..10_000 {
        exchange(&mut io, 0.0);
    }
    assert!(
        wait_for(Duration::from_secs(10), || std::fs::read_dir(&events)
            .unwrap()
            .count()
            == 2),
        "{}",
        read_log(&io.dir, "analyzer")
    );
    analyzer.terminate(Duration::from_secs(5));
    io.finish();
}

#[test]
fn a_real_time_recording_replays_identically() {
    // In real time the loop stalls at times (SCHED_OTHER here, beside the other tests); the
    // RT thread then runs the controller over every sample it missed (catch-up): the
    // controller's sequence of steps is still that of every sample, so the replay of the
    // recording is still bit for bit (BENCHMARKS.md: the machine, not the software).
    let _serial = serial();
    let mut set = ProcessSet::new("rrt");
    let rt = set.rt_loop("rt-loop", &["--mode", "off", "--config", &config()]);
    wait_until_rt_loop_started(set.proc(rt));
    let mcap = set.path("rt.mcap");
    let record_args = [
        "record",
        "--instance",
        &set.instance,
        "--duration",
        "3",
        "--config",
        &config(),
        "--out",
        mcap.to_str().unwrap(),
    ]
    .map(str::to_owned);
    let record = set.spawn("record", "analyzer", &record_args);
    std::thread::sleep(Duration::from_millis(300));
    set.plant_sim("plant-sim", &["--servo", "on", "--config", &config()]);
    for args in [&["mode", "analyze"][..], IDENTIFY, &["mode", "analyze"]] {
        std::thread::sleep(Duration::from_millis(600));
        let (code, out) = set.supervisor(args);
        println!("supervisor {}: {code}: {}", args.join(" "), out.trim());
    }
    let status = set.proc_mut(record).wait_timeout(Duration::from_secs(30));
    assert!(
        status.is_some_and(|s| s.success()),
        "record {status:?}\n{}",
        set.logs()
    );
    println!("{}", read_log(&set.dir, "record"));
    let rec = read_mcap(&mcap).unwrap();
    let stalls = rec.events.iter().filter(|e| e.kind == "stall").count();
    let caught_up: u64 = rec
        .events
        .iter()
        .filter(|e| e.kind == "stall")
        .map(|e| e.caught_up)
        .sum();
    let changes = rec
        .events
        .iter()
        .filter(|e| e.kind == "mode_change")
        .count();
    println!(
        "{} samples, {changes} mode changes, {stalls} stalls ({caught_up} samples caught up)",
        rec.samples.len()
    );
    assert!(changes >= 2, "{:?}", rec.events);
    // In real time the intervals are seconds of the sample clock too: of the 2.7 s of
    // samples, at least one whole interval lies within the recording.
    let inside =
        assert_counts_are_the_samples_of_each_interval(&rec.samples, &rec.timing_histograms);
    assert!(inside >= 1, "no whole interval in the recording");
    let (code, report, text) = replay_json(&mcap, &[]);
    println!("{text}");
    assert_eq!(code, 0, "{text}");
    assert_eq!(report["identical"], true, "{text}");
    assert!(
        report["compared"].as_u64() >= Some(20_000),
        "at least 1 s compared: {text}"
    );
    set.finish();
}
