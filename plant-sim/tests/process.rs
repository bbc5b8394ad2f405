//! Process-level tests: the real `plant-sim` binary, the test as controller
//! over the bus, a unique instance per test.

mod common;

use std::time::{Duration, Instant};

use bus::{CommandFlags, SensorFlags};
use common::{Controller, PlantSim, Scratch, turn};

const T: Duration = Duration::from_secs(10);

/// Lockstep: sequence numbers from 1 without gaps; every sample carries the
/// command that answered the previous one.
#[test]
fn lockstep_echoes_each_command_one_sample_later() {
    let _turn = turn();
    let s = Scratch::new("echo");
    let n = 3000u64;
    let mut child = PlantSim::spawn(
        &s,
        &["--pace", "lockstep", "--samples", &n.to_string(), "--quiet"],
    );
    let ctl = Controller::open(&s.instance);
    let current = |seq: u64| 0.001 * (seq % 17) as f64 - 0.008;
    for expected in 1..=n {
        let sample = ctl.next_sample(T).expect("sample");
        assert_eq!(sample.seq, expected, "no gaps, starting at 1");
        assert!(sample.flags.intersects(SensorFlags::SIMULATED));
        assert!(sample.flags.intersects(SensorFlags::LOCKSTEP));
        assert!(!sample.flags.intersects(SensorFlags::COMMAND_LATE));
        if expected == 1 {
            assert_eq!(sample.applied_command_seq, 0);
            assert_eq!(sample.applied_current_a, 0.0);
        } else {
            assert_eq!(sample.applied_command_seq, expected - 1);
            assert_eq!(sample.applied_current_a, current(expected - 1));
        }
        ctl.answer(&sample, current(sample.seq), CommandFlags::empty());
        if expected == 2500 {
            // Connect the status subscriber while plant-sim is alive (see the SIGTERM test).
            assert!(!ctl.statuses().is_empty());
        }
    }
    let status = child.wait(T);
    assert!(status.success(), "{status:?}: {}", child.stderr());
    let st = ctl.statuses();
    let last = st.last().expect("heartbeats");
    assert_eq!(last.last_seq, n);
    assert_eq!(last.samples_published, n);
    assert_eq!(last.commands_missing, 0);
    assert_eq!(last.actuator_current_a, 0.0, "0 A at exit");
    assert!(last.flags.intersects(SensorFlags::SAFE_STATE));
}

/// Realtime: without commands the samples keep coming every ~50 µs, and from
/// the 4th period without a command on they carry SAFE_STATE at 0 A;
/// answering clears it, stopping again sets it.
#[test]
fn realtime_times_out_to_safe_state_and_recovers() {
    let _turn = turn();
    let s = Scratch::new("rt");
    let mut child = PlantSim::spawn(&s, &["--pace", "realtime", "--duration", "10", "--quiet"]);
    let ctl = Controller::open(&s.instance);

    // The windows below end early on an idle machine and wait longer on a busy
    // one (2 cores, plant-sim and the test both spinning); the timing checks use
    // plant-sim's own seq and sample times, so samples the test misses do not matter.

    // Phase 1: no answers, until 4000 samples were seen (0.2 s) or 3 s passed.
    let mut seen = Vec::new();
    let t0 = Instant::now();
    while seen.len() < 4000 && t0.elapsed() < Duration::from_secs(3) {
        if let Some(x) = ctl.next_sample(T) {
            seen.push(x);
        }
    }
    assert!(seen.len() > 100, "only {} samples seen in 3 s", seen.len());
    assert!(
        seen.iter()
            .all(|x| !x.flags.intersects(SensorFlags::LOCKSTEP))
    );
    for x in &seen {
        if x.seq >= 5 {
            assert!(x.flags.intersects(SensorFlags::SAFE_STATE), "{x:?}");
            assert_eq!(x.applied_current_a, 0.0);
            assert_eq!(x.applied_command_seq, 0);
        } else if x.seq > 1 {
            assert!(!x.flags.intersects(SensorFlags::SAFE_STATE), "{x:?}");
            assert!(x.flags.intersects(SensorFlags::COMMAND_LATE), "{x:?}");
        }
    }
    let mut periods: Vec<u64> = seen
        .windows(2)
        .filter(|w| w[1].seq == w[0].seq + 1)
        .map(|w| w[1].sample_time_ns - w[0].sample_time_ns)
        .collect();
    periods.sort_unstable();
    let median = periods[periods.len() / 2];
    assert!(
        (40_000..=60_000).contains(&median),
        "median sample period {median} ns"
    );
    let first = seen.first().unwrap();
    let last = seen.last().unwrap();
    let mean = (last.sample_time_ns - first.sample_time_ns) / (last.seq - first.seq);
    // Never faster than the grid; deadlines skipped while plant-sim is starved
    // (other processes spinning on both cores) make the mean longer.
    assert!((49_000..=500_000).contains(&mean), "mean period {mean} ns");

    // Phase 2: answer every sample, until 2000 had their command applied in time
    // or 10 s passed. An answer published before the next sample's time was
    // there when plant-sim polled for that tick (it polls at or after the
    // tick's time): it must be applied to that sample, exactly, whatever the
    // load. How many answers are timely is the machine's (a test behind
    // its queue answers late), so that is only counted.
    let mut recovered = 0;
    let mut answered = 0;
    let mut timely = 0;
    let mut last_answer: Option<(u64, u64)> = None;
    let t0 = Instant::now();
    while recovered < 2000 && t0.elapsed() < Duration::from_secs(10) {
        let Some(x) = ctl.next_sample(T) else {
            continue;
        };
        if let Some((seq, published_ns)) = last_answer
            && x.seq == seq + 1
            && published_ns < x.sample_time_ns
        {
            timely += 1;
            assert_eq!(
                x.applied_command_seq, seq,
                "a timely answer not applied: {x:?}"
            );
            assert!(!x.flags.intersects(SensorFlags::SAFE_STATE), "{x:?}");
        }
        if !x.flags.intersects(SensorFlags::SAFE_STATE) {
            // Whatever was applied is one of ours (answers never pass the limit).
            assert_eq!(x.applied_current_a, 0.02, "{x:?}");
            assert_eq!(
                !x.flags.intersects(SensorFlags::SERVO_ON),
                x.applied_command_seq % 2 == 1
            );
            if x.applied_command_seq == x.seq - 1 {
                recovered += 1;
            }
        }
        let servo = if x.seq % 2 == 0 {
            CommandFlags::SERVO_ON
        } else {
            CommandFlags::empty()
        };
        ctl.answer(&x, 0.02, servo);
        // taken after the publish: later than it, so never flatters it
        last_answer = Some((x.seq, bus::monotonic_ns()));
        answered += 1;
    }
    println!("phase 2: {answered} answered, {timely} timely, {recovered} applied in time");
    assert!(
        timely > 0 && recovered >= timely,
        "{timely} timely answers, {recovered} of {answered} applied in time"
    );

    // Phase 3: stop answering: safe state again within a few periods.
    let t0 = Instant::now();
    let mut back_in_safe_state = false;
    while t0.elapsed() < Duration::from_secs(2) {
        if let Some(x) = ctl.next_sample(T)
            && x.flags.intersects(SensorFlags::SAFE_STATE)
        {
            assert_eq!(x.applied_current_a, 0.0);
            back_in_safe_state = true;
            break;
        }
    }
    assert!(back_in_safe_state);
    child.signal(libc::SIGINT);
    let status = child.wait(T);
    assert!(status.success(), "{status:?}: {}", child.stderr());
    let err = child.stderr();
    assert!(
        err.contains("no command for 4 periods: actuator current forced to 0 A"),
        "{err}"
    );
    assert!(err.contains("commands are back"), "{err}");
}

/// A large constant current pushes the plant out of the ±1.25 µm range.
#[test]
fn large_current_drives_the_plant_out_of_range() {
    let _turn = turn();
    let s = Scratch::new("oor");
    let mut child = PlantSim::spawn(&s, &["--pace", "lockstep", "--samples", "2000", "--quiet"]);
    let ctl = Controller::open(&s.instance);
    let mut first_out = None;
    for _ in 0..2000 {
        let x = ctl.next_sample(T).expect("sample");
        assert!(x.distance_um.abs() <= 1.25 + 1e-9, "clamped: {x:?}");
        if x.flags.intersects(SensorFlags::OUT_OF_RANGE) {
            first_out.get_or_insert(x.seq);
            assert_eq!(x.distance_um.abs(), 1.25);
        }
        ctl.answer(&x, 1.0, CommandFlags::empty());
    }
    assert!(child.wait(T).success());
    let first_out = first_out.expect("OUT_OF_RANGE never set");
    // 1 A on 0.21e6 µm/(A s²): about 4 ms (80 samples) to 1.25 µm, plus the filters' delay.
    assert!(
        (20..=400).contains(&first_out),
        "first out of range at {first_out}"
    );
}

/// One lockstep run with a closed loop (the test is a P controller) recorded to NPY.
fn recorded_run(s: &Scratch, name: &str, seed: &str) -> Vec<u8> {
    let path = s.path(name);
    let n = 4000u64;
    let mut child = PlantSim::spawn(
        s,
        &[
            "--pace",
            "lockstep",
            "--samples",
            &n.to_string(),
            "--seed",
            seed,
            "--record",
            path.to_str().unwrap(),
            "--quiet",
        ],
    );
    let ctl = Controller::open(&s.instance);
    for _ in 0..n {
        let x = ctl.next_sample(T).expect("sample");
        let current = (-0.3 * x.distance_um).clamp(-1.0, 1.0);
        let servo = if x.seq >= 1000 {
            CommandFlags::SERVO_ON
        } else {
            CommandFlags::empty()
        };
        ctl.answer(&x, current, servo);
    }
    let status = child.wait(T);
    assert!(status.success(), "{status:?}: {}", child.stderr());
    std::fs::read(&path).unwrap()
}

/// `--record` in lockstep: the same seed gives the same bytes, another seed not.
#[test]
fn lockstep_record_is_bit_identical_for_a_seed() {
    let _turn = turn();
    let s = Scratch::new("rec");
    let a = recorded_run(&s, "a.npy", "7");
    let b = recorded_run(&s, "b.npy", "7");
    let c = recorded_run(&s, "c.npy", "8");
    assert_eq!(a, b, "same seed, same commands: identical files");
    assert_ne!(a, c);
    let t = recfile::read(&s.path("a.npy")).unwrap();
    assert_eq!((t.rows(), t.schema()), (4000, Some(&recfile::IO_RECORD)));
    let rows = t.rows();
    let col = |name| t.require(name).unwrap();
    let (seqs, flags_c) = (col("seq"), col("flags"));
    let (measured_c, z_c, disturbance_c) = (col("measured_um"), col("z_um"), col("disturbance_um"));
    // config/paper.toml: white sensor noise 2 nm rms, 2 nm quantisation step
    const NOISE_UM: f64 = 0.002;
    const STEP_UM: f64 = 0.002;
    let mut reading_error_sq = 0.0;
    for i in 0..rows {
        let seq = i as u64 + 1;
        assert_eq!(seqs[i], seq as f64);
        let flags = SensorFlags::from_bits_retain(flags_c[i] as u32);
        assert!(flags.contains(SensorFlags::SIMULATED | SensorFlags::LOCKSTEP));
        // The servo switch answered sample 1000, so it acts from sample 1001.
        assert_eq!(
            flags.contains(SensorFlags::SERVO_ON),
            seq > 1000,
            "seq {seq}"
        );
        let (measured, z, disturbance) = (measured_c[i], z_c[i], disturbance_c[i]);
        assert!(z.is_finite() && disturbance.is_finite(), "row {i}");
        // The reading is z plus the sensor noise, quantised: within 6 σ of
        // the noise and half a step of z on every sample (the P loop keeps
        // it in range)
        assert!(
            !SensorFlags::from_bits_retain(flags.bits()).intersects(SensorFlags::OUT_OF_RANGE),
            "seq {seq}"
        );
        assert!(
            (measured - z).abs() <= 6.0 * NOISE_UM + STEP_UM / 2.0,
            "seq {seq}: measured {measured} against z {z}"
        );
        reading_error_sq += (measured - z).powi(2);
        // The disturbance at the sensor is z without the plant's response,
        // plus the noise: on the first two samples the plant is at rest
        // exactly (nothing applied yet, then the first command acting through
        // a strictly proper plant), so it is z within the noise, and the
        // reading is it quantised.
        if seq <= 2 {
            assert!(
                (disturbance - z).abs() <= 6.0 * NOISE_UM,
                "seq {seq}: disturbance {disturbance} against z {z}"
            );
            assert!(
                (measured - disturbance).abs() <= STEP_UM / 2.0 + 1e-12,
                "seq {seq}: measured {measured} against disturbance {disturbance}"
            );
        }
    }
    // and the noise has its rms: sqrt(σ² + step²/12) = 2.08 nm, ±10 % (the
    // estimate over 4000 samples has a relative spread of about 1.1 %)
    let rms = (reading_error_sq / rows as f64).sqrt();
    let want = (NOISE_UM.powi(2) + STEP_UM.powi(2) / 12.0).sqrt();
    assert!(
        (rms / want - 1.0).abs() < 0.1,
        "reading - z: {rms} µm rms, want {want}"
    );
}

/// Bad input: exit status 2 and a message naming the problem.
#[test]
fn bad_input_exits_2_with_a_clear_message() {
    let _turn = turn();
    let s = Scratch::new("bad");
    let cases: Vec<(Vec<String>, &str)> = {
        let bad_field = s.path("bad.toml");
        let text = std::fs::read_to_string(common::paper_config()).unwrap();
        let text = text.replace("command_timeout_periods = 4", "command_timeout_periods = 0");
        std::fs::write(&bad_field, text).unwrap();
        let missing = s.path("missing.toml");
        let config = common::paper_config().to_str().unwrap().to_string();
        vec![
            (
                vec!["--config".into(), missing.to_str().unwrap().into()],
                "missing.toml",
            ),
            (
                vec!["--config".into(), bad_field.to_str().unwrap().into()],
                "io.command_timeout_periods",
            ),
            (
                vec![
                    "--config".into(),
                    config.clone(),
                    "--instance".into(),
                    "bad name!".into(),
                ],
                "invalid instance name \"bad name!\"",
            ),
            (
                vec![
                    "--config".into(),
                    config,
                    "--instance".into(),
                    s.instance.clone(),
                    "--record".into(),
                    s.path("x.npy").to_str().unwrap().into(),
                ],
                "needs --samples or --duration",
            ),
        ]
    };
    for (args, needle) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut child = PlantSim::spawn_raw(&s, &args);
        let status = child.wait(T);
        let err = child.stderr();
        assert_eq!(status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected {needle:?} in {err:?}"
        );
    }
}

/// SIGTERM: clean shutdown with status 0, the --out files are written and the
/// last heartbeat reports 0 A.
#[test]
fn sigterm_shuts_down_cleanly_and_writes_the_out_files() {
    let _turn = turn();
    let s = Scratch::new("term");
    let out = s.path("out");
    let mut child = PlantSim::spawn(
        &s,
        &[
            "--pace",
            "realtime",
            "--wait",
            "sleep-spin",
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let ctl = Controller::open(&s.instance);
    // Answer for a while so that every histogram has values.
    let t0 = Instant::now();
    let mut answered = 0;
    while answered < 4000 && t0.elapsed() < Duration::from_secs(3) {
        if let Some(x) = ctl.next_sample(T) {
            ctl.answer(&x, 0.0, CommandFlags::empty());
            answered += 1;
        }
    }
    assert!(answered > 100, "answered {answered}");
    // A subscriber connects to a publisher on its first receive; one that never
    // received while plant-sim was alive cannot read its last heartbeat after exit.
    assert!(!ctl.statuses().is_empty(), "heartbeats while running");
    child.signal(libc::SIGTERM);
    let status = child.wait(T);
    let err = child.stderr();
    assert_eq!(status.code(), Some(0), "{err}");
    assert!(err.contains("stopped by signal"), "{err}");
    for name in ["period", "round_trip", "latency"] {
        let p = out.join(format!("plant-sim-{name}.hlog"));
        let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let tags = realtime::timing::read_hlog_by_tag(&bytes).unwrap();
        let tag = if name == "period" { "lateness" } else { name };
        let (h, _) = tags.get(tag).unwrap_or_else(|| panic!("{name}: {tags:?}"));
        assert!(h.len() > 100, "{name}: {} values", h.len());
    }
    // The reaction against the grid includes the tick's lateness and the
    // controller's answer, so it is never below either.
    let bytes = std::fs::read(out.join("plant-sim-round_trip.hlog")).unwrap();
    let tags = realtime::timing::read_hlog_by_tag(&bytes).unwrap();
    let (reaction, _) = tags.get("reaction").expect("reaction tag");
    assert!(reaction.len() > 100, "reaction: {} values", reaction.len());
    assert!(reaction.min() > 0);
    // The sample's hop inside the I/O process, before it leaves.
    let bytes = std::fs::read(out.join("plant-sim-latency.hlog")).unwrap();
    let tags = realtime::timing::read_hlog_by_tag(&bytes).unwrap();
    let (publish, _) = tags.get("publish").expect("publish tag");
    assert!(publish.len() > 100, "publish: {} values", publish.len());
    let table = std::fs::read_to_string(out.join("plant-sim-timing.txt")).unwrap();
    for row in [
        "lateness",
        "period",
        "round_trip",
        "latency",
        "reaction",
        "publish",
        "p99.99",
    ] {
        assert!(table.contains(row), "{table}");
    }
    let last = *ctl.statuses().last().expect("final heartbeat");
    assert_eq!(last.actuator_current_a, 0.0);
    assert!(last.flags.intersects(SensorFlags::SAFE_STATE));
    assert!(last.samples_published > 1000);
}
