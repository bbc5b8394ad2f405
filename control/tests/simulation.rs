//! The in-process closed loop (plant simulator + disturbance model + a
//! controller cascade) against the paper's four rms figures, and the
//! properties of the simulator, the disturbance model and the excitations.
//!
//! Run with `--nocapture` to see the measured and predicted figures.

use control::analysis::DiscreteLoop;
use control::config::Settings;
use control::disturbance::{DisturbanceModel, DisturbanceSample};
use control::excitation::{
    BandNoise, BandNoiseSpec, Chirp, ChirpSpec, Excitation, Multisine, MultisineSpec, Phases, Sweep,
};
use control::plant_sim::PlantSimulator;
use control::{Complex64, DiscreteController};
use testkit::alloc::{CountingAllocator, count_allocations, start_counting, stop_counting};

// Every allocation this thread makes while counting is on is counted.
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator::new();

// ---------------------------------------------------------------------------
// The closed loop.

const SETTLE_S: f64 = 1.0;
const MEASURE_S: f64 = 10.0;

#[derive(Clone, Copy, Debug)]
struct CaseResult {
    rms_nm: f64,
    rms_command_a: f64,
    max_command_a: f64,
    out_of_range: u64,
}

/// e = −measured, u = C(e) fed to the next step; rms of the measured signal
/// over `MEASURE_S` after `SETTLE_S`.
fn run_case(settings: &Settings, controller: &DiscreteController, servo: bool) -> CaseResult {
    let fs = settings.sampling.fs_hz;
    let settle = (SETTLE_S * fs).round() as usize;
    let measure = (MEASURE_S * fs).round() as usize;
    let mut sim = PlantSimulator::new(settings).unwrap();
    sim.set_servo(servo);
    let cascade = &controller.cascade;
    let mut state = cascade.new_state();
    let mut u = 0.0;
    let (mut sum_sq, mut sum_u2, mut max_u, mut oor) = (0.0, 0.0, 0.0f64, 0);
    for k in 0..settle + measure {
        let r = sim.step(u);
        u = cascade.step(&mut state, -r.measured_um);
        if k >= settle {
            sum_sq += r.measured_um * r.measured_um;
            sum_u2 += u * u;
            max_u = max_u.max(u.abs());
            oor += u64::from(r.out_of_range);
        }
    }
    CaseResult {
        rms_nm: (sum_sq / measure as f64).sqrt() * 1e3,
        rms_command_a: (sum_u2 / measure as f64).sqrt(),
        max_command_a: max_u,
        out_of_range: oor,
    }
}

/// The four cases of the notes' table: (name, controller, servo, paper nm).
fn cases(settings: &Settings) -> Vec<(&'static str, DiscreteController, bool, f64)> {
    let c = settings.discrete_controllers().unwrap();
    vec![
        ("C_30 servo off", c.c_30.clone(), false, 58.0),
        ("C_30 servo on", c.c_30, true, 83.0),
        ("C_m servo on", c.c_m, true, 28.0),
        ("C_mp servo on", c.c_mp, true, 15.0),
    ]
}

fn with_seed(seed: u64) -> Settings {
    let mut s = Settings::paper();
    s.disturbance.seed = seed;
    s
}

/// The stationary rms of the measured signal from the frequency domain:
/// measured = S (d + n + q), S = 1/(1 + C z⁻¹ P_zoh), each white or shaped
/// component integrated over (0, f_s/2), each line at |S(f_line)|, the
/// quantisation as white noise of variance Δ²/12. Per component (nm):
/// `[floor, broadband, lines, noise + quantisation, total]`.
fn predicted_nm(settings: &Settings, controller: &DiscreteController, servo: bool) -> [f64; 5] {
    let t = settings.sample_period_s();
    let model = DisturbanceModel::new(settings).unwrap();
    // The loop the simulation closes: the controller around the simulated
    // plant (the design model with the mover's suspension).
    let lp = DiscreteLoop::new(controller, &settings.simulated_plant());
    let sens = |f: f64| 1.0 / (1.0 + lp.response(f));
    let points = 40_000;
    let df = settings.sampling.fs_hz / 2.0 / points as f64;
    let (mut floor, mut broadband, mut white) = (0.0, 0.0, 0.0);
    for i in 0..points {
        let f = (i as f64 + 0.5) * df;
        let s2 = sens(f).norm_sqr();
        let shape = |sections: &[control::Biquad]| -> f64 {
            sections
                .iter()
                .map(|q| q.response(f, t))
                .product::<Complex64>()
                .norm_sqr()
        };
        floor += s2 * shape(model.floor().sections());
        broadband += s2 * shape(model.broadband().sections());
        white += s2;
    }
    let floor = floor / points as f64 * model.floor().gain().powi(2);
    let broadband = broadband / points as f64 * model.broadband().gain().powi(2);
    let white_var =
        settings.sensor.noise_rms_um.powi(2) + settings.sensor.resolution_um.powi(2) / 12.0;
    let white = white / points as f64 * white_var;
    let lines = if servo {
        settings
            .disturbance
            .robot_lines
            .iter()
            .map(|l| l.rms_um.powi(2) * sens(l.freq_hz).norm_sqr())
            .sum()
    } else {
        0.0
    };
    let nm = |v: f64| v.sqrt() * 1e3;
    [
        nm(floor),
        nm(broadband),
        nm(lines),
        nm(white),
        nm(floor + broadband + lines + white),
    ]
}

/// The paper's four figures for the configured seed and two more: each
/// within ±10 % of the paper, and each within 8 % of the frequency-domain
/// prediction (a 10 s record of the narrow floor band scatters by a few per
/// cent from seed to seed; the prediction does not depend on the seed).
#[test]
fn closed_loop_reproduces_the_papers_four_rms_figures() {
    let paper_settings = Settings::paper();
    let configured = paper_settings.disturbance.seed;
    let seeds = [configured, configured + 1, configured + 2];
    let cases = cases(&paper_settings);
    let predictions: Vec<[f64; 5]> = cases
        .iter()
        .map(|(_, controller, servo, _)| predicted_nm(&paper_settings, controller, *servo))
        .collect();
    println!(
        "case | predicted nm rms (floor, broadband, lines, noise+quantisation → total) | paper"
    );
    for ((name, controller, _, paper), p) in cases.iter().zip(&predictions) {
        println!(
            "{name:>15} | {:5.2} {:5.2} {:5.2} {:5.2} → {:6.2} | {paper}   (|C| at 1 kHz {:.1} A/µm)",
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            controller.response(1000.0).norm()
        );
    }
    let mut failures = Vec::new();
    for seed in seeds {
        let settings = with_seed(seed);
        for ((name, controller, servo, paper), p) in cases.iter().zip(&predictions) {
            let r = run_case(&settings, controller, *servo);
            println!(
                "seed {seed} {name:>15}: {:6.2} nm rms (paper {paper}, predicted {:.2}); u {:.3} A rms, max {:.3} A; {} out of range",
                r.rms_nm, p[4], r.rms_command_a, r.max_command_a, r.out_of_range
            );
            if r.out_of_range != 0 {
                failures.push(format!(
                    "seed {seed} {name}: {} readings out of range",
                    r.out_of_range
                ));
            }
            if (r.rms_nm / paper - 1.0).abs() > 0.10 {
                failures.push(format!(
                    "seed {seed} {name}: {:.2} nm vs paper {paper} nm",
                    r.rms_nm
                ));
            }
            if (r.rms_nm / p[4] - 1.0).abs() > 0.08 {
                failures.push(format!(
                    "seed {seed} {name}: {:.2} nm vs predicted {:.2} nm",
                    r.rms_nm, p[4]
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

// ---------------------------------------------------------------------------
// Determinism and streams.

fn record(settings: &Settings, samples: usize) -> Vec<u64> {
    let controller = settings.discrete_controllers().unwrap().c_m;
    let mut sim = PlantSimulator::new(settings).unwrap();
    sim.set_servo(true);
    let mut state = controller.cascade.new_state();
    let mut u = 0.0;
    let mut bits = Vec::with_capacity(samples * 3);
    for _ in 0..samples {
        let r = sim.step(u);
        u = controller.cascade.step(&mut state, -r.measured_um);
        bits.extend([r.measured_um.to_bits(), r.z_um.to_bits(), u.to_bits()]);
    }
    bits
}

#[test]
fn one_seed_gives_bit_identical_runs() {
    let s = Settings::paper();
    assert_eq!(record(&s, 20_000), record(&s, 20_000));
}

#[test]
fn different_seeds_differ() {
    let a = record(&with_seed(1), 2_000);
    let b = record(&with_seed(2), 2_000);
    let differing = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    assert!(differing > a.len() * 9 / 10, "{differing} of {}", a.len());
    let (mut m1, mut m2) = (
        DisturbanceModel::new(&with_seed(1)).unwrap(),
        DisturbanceModel::new(&with_seed(2)).unwrap(),
    );
    assert_ne!(m1.line_phases_rad(), m2.line_phases_rad());
    let (x, y) = (m1.next(), m2.next());
    assert_ne!(x.floor_um, y.floor_um);
    assert_ne!(x.broadband_um, y.broadband_um);
    assert_ne!(x.noise_um, y.noise_um);
}

#[test]
fn servo_switch_and_other_components_leave_the_random_streams_alone() {
    let settings = Settings::paper();
    let mut off = DisturbanceModel::new(&settings).unwrap();
    let mut toggled = DisturbanceModel::new(&settings).unwrap();
    // A model with the broadband component and the lines removed: the floor
    // and noise samples must not change either.
    let mut reduced_settings = settings.clone();
    reduced_settings.disturbance.broadband.rms_um = 0.0;
    reduced_settings.disturbance.robot_lines.clear();
    let mut reduced = DisturbanceModel::new(&reduced_settings).unwrap();
    let bits = |s: &DisturbanceSample| {
        [
            s.floor_um.to_bits(),
            s.broadband_um.to_bits(),
            s.noise_um.to_bits(),
        ]
    };
    let mut saw_lines = false;
    for k in 0..60_000 {
        toggled.set_servo((k / 7_000) % 2 == 1);
        let a = off.next();
        let b = toggled.next();
        let c = reduced.next();
        assert_eq!(bits(&a), bits(&b), "sample {k}");
        assert_eq!(a.floor_um.to_bits(), c.floor_um.to_bits(), "sample {k}");
        assert_eq!(a.noise_um.to_bits(), c.noise_um.to_bits(), "sample {k}");
        assert_eq!(c.broadband_um, 0.0);
        assert_eq!(a.lines_um, 0.0);
        if toggled.servo() {
            saw_lines |= b.lines_um != 0.0;
            assert_eq!(b.d_um, b.floor_um + b.broadband_um + b.lines_um);
        } else {
            assert_eq!(b.lines_um, 0.0);
        }
    }
    assert!(saw_lines);
}

/// A servo switched on at sample k shows the lines at the phase they would
/// have had had it been on from the start.
#[test]
fn lines_keep_their_phase_while_the_servo_is_off() {
    let settings = Settings::paper();
    let mut always = DisturbanceModel::new(&settings).unwrap();
    always.set_servo(true);
    let mut late = DisturbanceModel::new(&settings).unwrap();
    for k in 0..10_000 {
        if k == 4_321 {
            late.set_servo(true);
        }
        let (a, b) = (always.next(), late.next());
        if k >= 4_321 {
            assert_eq!(a.lines_um.to_bits(), b.lines_um.to_bits(), "sample {k}");
        }
    }
    // And the lines have the configured amplitude and random phases.
    let phases = always.line_phases_rad();
    assert_eq!(phases.len(), 3);
    assert!(
        phases
            .iter()
            .all(|p| (0.0..std::f64::consts::TAU).contains(p))
    );
}

// ---------------------------------------------------------------------------
// Component statistics.

#[test]
fn long_record_rms_of_each_component_matches_its_configuration() {
    let settings = Settings::paper();
    let mut model = DisturbanceModel::new(&settings).unwrap();
    model.set_servo(true);
    let n = (100.0 * settings.sampling.fs_hz) as usize; // 100 s
    let mut sums = [0.0f64; 4];
    for _ in 0..n {
        let s = model.next();
        for (acc, v) in sums
            .iter_mut()
            .zip([s.floor_um, s.broadband_um, s.lines_um, s.noise_um])
        {
            *acc += v * v;
        }
    }
    let d = &settings.disturbance;
    let lines_rms = d
        .robot_lines
        .iter()
        .map(|l| l.rms_um * l.rms_um)
        .sum::<f64>()
        .sqrt();
    let want = [
        ("floor", d.floor.rms_um, 0.03),
        ("broadband", d.broadband.rms_um, 0.02),
        ("lines", lines_rms, 0.002),
        ("sensor noise", settings.sensor.noise_rms_um, 0.01),
    ];
    for (sum, (name, rms, tol)) in sums.iter().zip(want) {
        let got = (sum / n as f64).sqrt();
        println!(
            "{name}: {:.3} nm rms (configured {:.3})",
            got * 1e3,
            rms * 1e3
        );
        assert!(
            (got / rms - 1.0).abs() < tol,
            "{name}: {got} vs configured {rms}"
        );
    }
}

/// The shaping filters start in their stationary state: over an ensemble of
/// seeds the very first samples already have the configured rms (from a
/// zero state the 1 Hz high-pass would need about a second).
#[test]
fn components_start_stationary() {
    let seeds = 3_000;
    let mut sums = [0.0f64; 2];
    for seed in 0..seeds {
        let mut model = DisturbanceModel::new(&with_seed(seed)).unwrap();
        let s = model.next();
        sums[0] += s.floor_um * s.floor_um;
        sums[1] += s.broadband_um * s.broadband_um;
    }
    let d = Settings::paper().disturbance;
    for (sum, rms) in sums.iter().zip([d.floor.rms_um, d.broadband.rms_um]) {
        let got = (sum / seeds as f64).sqrt();
        // 3000 samples: the rms estimate scatters by about 1.3 %.
        assert!((got / rms - 1.0).abs() < 0.06, "{got} vs {rms}");
    }
}

// ---------------------------------------------------------------------------
// The simulator.

fn quiet_settings() -> Settings {
    let mut s = Settings::paper();
    s.disturbance.floor.rms_um = 0.0;
    s.disturbance.broadband.rms_um = 0.0;
    s.disturbance.robot_lines.clear();
    s.sensor.noise_rms_um = 0.0;
    s
}

/// The command that answers reading k is passed to call k + 1 and first
/// shows in reading k + 2: y = z⁻¹ P_zoh u, the loop of `DiscreteLoop`.
#[test]
fn command_acts_one_sample_later_through_the_zoh_plant() {
    let settings = quiet_settings();
    let zoh = settings.simulated_plant().zoh(settings.sample_period_s());
    let mut sim = PlantSimulator::new(&settings).unwrap();
    let u0 = 1e-3;
    // Reading 0, then the answer to it (u0) passed to call 1, then zero.
    let z: Vec<f64> = (0..40)
        .map(|k| sim.step(if k == 1 { u0 } else { 0.0 }).z_um)
        .collect();
    assert_eq!(z[0], 0.0);
    assert_eq!(z[1], 0.0);
    // Impulse response of z⁻¹ P_zoh: h[k] = C A^{k−2} B for k ≥ 2.
    let mut x = zoh.b.clone() * u0;
    for (k, &zk) in z.iter().enumerate().skip(2) {
        let want = zoh.c.dot(&x);
        assert!(
            (zk - want).abs() <= 1e-12 * want.abs().max(1e-9),
            "sample {k}: {zk} vs {want}"
        );
        x = &zoh.a * &x;
    }
    assert!(z[2] != 0.0);
}

#[test]
fn readings_are_quantised_clamped_and_flagged() {
    let settings = quiet_settings();
    let res = settings.sensor.resolution_um;
    let half = settings.sensor.range_um / 2.0;
    // The free mass line of the design model (no suspension), open loop, a
    // constant current: the mass runs away quadratically.
    let mut sim = PlantSimulator::from_parts(
        &settings.plant().zoh(settings.sample_period_s()),
        DisturbanceModel::new(&settings).unwrap(),
        control::disturbance::Sensor::new(&settings.sensor),
    )
    .unwrap();
    let mut first_oor = None;
    for k in 0..40_000u64 {
        let r = sim.step(1e-3);
        assert_eq!(r.seq, k);
        let steps = r.measured_um / res;
        assert!(
            (steps - steps.round()).abs() < 1e-9,
            "{} is not a multiple of {res}",
            r.measured_um
        );
        assert!(r.measured_um.abs() <= half + 1e-12);
        let beyond = (r.z_um + r.disturbance.noise_um).abs() > half;
        assert_eq!(r.out_of_range, beyond, "sample {k}");
        if r.out_of_range {
            first_oor.get_or_insert(k);
            assert!((r.measured_um.abs() - half).abs() < 1e-12);
        } else {
            assert!((r.measured_um - r.z_um).abs() <= res / 2.0 + 1e-15);
        }
    }
    // 1 mA on 0.21e6 µm/(A s²): z = G u t²/2 reaches 1.25 µm after ~0.11 s.
    let k = first_oor.expect("the reading must leave the range");
    assert!((2_000..2_400).contains(&k), "{k}");
}

/// The simulated plant carries the mover's 5 Hz suspension: at 0 A a mover
/// displaced to the edge of the range and moving settles back to rest (the
/// physical safe state after a trip), where the free mass line would drift
/// away for ever.
#[test]
fn at_zero_amperes_the_suspended_mover_comes_back_to_rest() {
    let settings = quiet_settings();
    let mut sim = PlantSimulator::new(&settings).unwrap();
    // Kick the mover (1 A for 1 ms: 210 µm/s, a 6.7 µm swing on the 5 Hz
    // suspension, far beyond the range), then 0 A.
    for _ in 0..20 {
        sim.step(1.0);
    }
    let mut last_out_of_range = None;
    let mut tail_max: f64 = 0.0;
    for k in 0..40_000u64 {
        let r = sim.step(0.0);
        if r.out_of_range {
            last_out_of_range = Some(k);
        }
        if k >= 30_000 {
            tail_max = tail_max.max(r.z_um.abs());
        }
    }
    // Back in range within a second, and after 1.5 s within 0.1 µm of rest
    // (the swing decays as e^(−ζ ω_s t), a time constant of 0.32 s).
    let last = last_out_of_range.expect("the kick must take the mover out of range");
    assert!(last < 20_000, "still out of range at sample {last}");
    assert!(tail_max < 0.1, "still moving: {tail_max} µm");
}

// ---------------------------------------------------------------------------
// Excitations and allocation.

fn excitations(fs: f64) -> Vec<Excitation> {
    vec![
        Multisine::new(
            &MultisineSpec {
                sample_rate_hz: fs,
                record_len: 20_000,
                f_lo_hz: 5.0,
                f_hi_hz: 5_000.0,
                lines: 30,
                phases: Phases::Schroeder,
            },
            // More amplitude at high frequency, where |T| is small.
            |f| 0.01 * (1.0 + f / 500.0),
        )
        .unwrap()
        .into(),
        Chirp::new(ChirpSpec {
            sample_rate_hz: fs,
            f0_hz: 10.0,
            f1_hz: 4_000.0,
            duration_s: 0.7,
            amplitude: 0.05,
            sweep: Sweep::Logarithmic,
            repeating: true,
        })
        .unwrap()
        .into(),
        BandNoise::new(&BandNoiseSpec {
            sample_rate_hz: fs,
            lo_hz: 50.0,
            hi_hz: 3_000.0,
            rms: 0.02,
            seed: 5,
            crest_factor: 4.0,
        })
        .unwrap()
        .into(),
        Excitation::Off,
    ]
}

#[test]
fn excitations_stay_within_their_peak_bound() {
    for mut e in excitations(20_000.0) {
        let bound = e.peak_amplitude();
        let mut max = 0.0f64;
        for _ in 0..60_000 {
            max = max.max(e.next().abs());
        }
        assert!(max <= bound, "{max} > {bound}");
        if bound > 0.0 {
            assert!(max > 0.5 * bound, "{max} far below {bound}");
        }
    }
}

#[test]
fn no_allocation_per_step() {
    let settings = Settings::paper();
    let controller = settings.discrete_controllers().unwrap().c_mp;
    let mut sim = PlantSimulator::new(&settings).unwrap();
    sim.set_servo(true);
    let mut model = DisturbanceModel::new(&settings).unwrap();
    model.set_servo(true);
    let mut exc = excitations(settings.sampling.fs_hz);
    let mut state = controller.cascade.new_state();
    let mut u = 0.0;
    let mut checksum = 0.0;
    start_counting();
    for k in 0..100_000 {
        let d = model.next();
        let r = sim.step(u);
        let mut x = 0.0;
        for e in exc.iter_mut() {
            x += e.next();
        }
        u = controller.cascade.step(&mut state, -r.measured_um);
        checksum += d.d_um + x;
        if k == 50_000 {
            sim.set_servo(false);
            model.set_servo(false);
        }
    }
    let during = stop_counting();
    assert!(checksum.is_finite());
    assert_eq!(during.allocations, 0, "allocations in 100 000 steps");
    // The counter works.
    let (v, counted) = count_allocations(|| std::hint::black_box(vec![1u8; 3]));
    assert!(counted.allocations > 0, "{v:?}");
}

/// `step_with` given the model's own draws is `step`; given an external
/// disturbance it adds exactly that at the plant output (the replay driver's
/// use: `quantise(clamp(P u + d_recorded))`) and does not advance the model.
#[test]
fn step_with_an_external_disturbance_matches_step() {
    let settings = Settings::from_toml_str(include_str!("../../config/paper.toml")).unwrap();
    let mut a = PlantSimulator::new(&settings).unwrap();
    let mut b = a.clone();
    let mut model = b.disturbance().clone();
    for k in 0..2000u64 {
        let u = 1e-3 * ((k % 7) as f64 - 3.0);
        let ra = a.step(u);
        let rb = b.step_with(u, model.next());
        assert_eq!(ra, rb, "sample {k}");
    }
    // The model inside `b` was never drawn from: it still starts at sample 0.
    let mut fresh = PlantSimulator::new(&settings).unwrap();
    assert_eq!(
        b.disturbance().clone().next(),
        fresh.disturbance_mut().next()
    );
    let mut c = PlantSimulator::new(&settings).unwrap();
    let d = DisturbanceSample {
        d_um: 0.4,
        ..DisturbanceSample::default()
    };
    let r = c.step_with(0.0, d);
    assert_eq!(r.z_um, 0.4);
    let res = settings.sensor.resolution_um;
    assert!((r.measured_um - (0.4 / res).round() * res).abs() < 1e-12);
}
