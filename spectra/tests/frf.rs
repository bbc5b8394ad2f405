//! Frequency-response estimates on synthetic data.
//!
//! * Open loop: white noise through known biquads, H1 and the coherence
//!   against the cascade's response and the coherence theory.
//! * Closed loop, in process: the plant simulator (exact ZOH plant, the
//!   notes' disturbance model and 2 nm sensor) and the loop controller in
//!   identify mode (C_60) with a sparse multisine on the reference; H1 of
//!   `T = y/r` at the lines, the exact inversion `P̂ = T / (C (1 − T))`
//!   against the model's ZOH plant.

use control::analysis::DiscreteLoop;
use control::blocks::{notch, second_order_low_pass};
use control::discretise::discretise;
use control::excitation::{Excitation, Multisine, MultisineSpec, Phases};
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use control::{Cascade, Method, Settings};
use spectra::frf::{self, FrfPoint};
use spectra::{WelchConfig, Window};
use testkit::noise::Gaussian;

const FS: f64 = 20_000.0;

#[test]
fn h1_of_filtered_white_noise_matches_the_biquads_and_the_coherence_theory() {
    let t = 1.0 / FS;
    let cascade = Cascade::new(vec![
        discretise(&notch(2550.0, 0.2, 0.05), t, Method::PoleZeroMatching).unwrap(),
        discretise(
            &second_order_low_pass(1000.0, 0.3),
            t,
            Method::PoleZeroMatching,
        )
        .unwrap(),
    ])
    .unwrap();
    let mut state = cascade.new_state();
    let mut g = Gaussian(42);
    let n = 400_000;
    let noise_rms = 0.05;
    let x: Vec<f64> = (0..n).map(|_| g.next()).collect();
    let clean: Vec<f64> = x.iter().map(|&v| cascade.step(&mut state, v)).collect();
    let y: Vec<f64> = clean.iter().map(|v| v + noise_rms * g.next()).collect();
    let cfg = WelchConfig::new(FS, 4096, Window::Hann);
    let est = frf::h1(&x, &y, &cfg).unwrap();
    assert_eq!(est.spectra.segments, 194);
    let mut worst_db = 0.0f64;
    let mut worst_deg = 0.0f64;
    for f in [50.0, 200.0, 500.0, 900.0, 1000.0, 1500.0, 2550.0, 4000.0] {
        let p = est.at_frequencies(&[f])[0];
        let model = cascade.response(p.f_hz, t);
        let (ddb, ddeg) = frf::deviation(p.h, model);
        // Coherence: |H|² σ_x² / (|H|² σ_x² + σ_n²) for white input and
        // white output noise of the same bandwidth.
        let expected = model.norm_sqr() / (model.norm_sqr() + noise_rms * noise_rms);
        assert!(
            (p.coherence - expected).abs() < 0.05,
            "{f} Hz: γ² {} expected {expected}",
            p.coherence
        );
        // The deviation is within a few normalised random errors.
        let bound = 4.0 * p.random_error() + 2e-3;
        assert!(
            (ddb / 8.686).abs() < bound && ddeg.to_radians().abs() < bound,
            "{f} Hz: {ddb} dB {ddeg}° (random error {})",
            p.random_error()
        );
        worst_db = worst_db.max(ddb.abs());
        worst_deg = worst_deg.max(ddeg.abs());
    }
    println!("filtered noise: worst {worst_db:.3} dB, {worst_deg:.2}°");
}

// The output noise density of the notes' model is
// `control::disturbance::output_noise_density` (rt-loop sizes its
// identification multisine with it too).
use control::disturbance::output_noise_density;

struct Run {
    r: Vec<f64>,
    y: Vec<f64>,
    period: usize,
    lines_hz: Vec<f64>,
    max_command_a: f64,
    max_abs_y_um: f64,
    saturations: u64,
    trips: u64,
}

/// Identify mode with `multisine` on the reference for `skip + periods`
/// periods; the first `skip` periods (the loop's transient) are dropped.
fn identify(settings: &Settings, multisine: Multisine, periods: usize, skip: usize) -> Run {
    let period = multisine.period();
    let lines_hz = multisine.lines().iter().map(|l| l.freq_hz).collect();
    let mut plant = PlantSimulator::new(settings).unwrap();
    plant.set_servo(false);
    let mut controller = LoopController::new(settings).unwrap();
    controller.change_mode(ModeChange {
        mode: Mode::Identify,
        excitation: Excitation::from(multisine),
    });
    let total = period * (periods + skip);
    let (mut r, mut y) = (Vec::with_capacity(total), Vec::with_capacity(total));
    let (mut command, mut max_command_a, mut max_abs_y_um, mut trips) = (0.0, 0.0f64, 0.0f64, 0);
    for _ in 0..total {
        let reading = plant.step(command);
        let out = controller.step(reading.reading());
        command = out.command_a;
        max_command_a = max_command_a.max(command.abs());
        max_abs_y_um = max_abs_y_um.max(reading.measured_um.abs());
        trips += u64::from(out.tripped.is_some());
        r.push(out.excitation_um);
        y.push(reading.measured_um);
    }
    r.drain(..period * skip);
    y.drain(..period * skip);
    Run {
        r,
        y,
        period,
        lines_hz,
        max_command_a,
        max_abs_y_um,
        saturations: controller.saturations(),
        trips,
    }
}

/// The experiment, sized from the notes' numbers ("Closed-loop
/// identification: what the noise allows"):
///
/// * 24 log-spaced lines from 200 Hz to 5 kHz on the bins of a 4000-sample
///   (0.2 s, 5 Hz) period, random phases; the record is 40 s (200 periods)
///   after 2 periods of transient.
/// * Per line, the error of the H1 estimate at a bin is, per quadrature
///   component and relative to T, `σ = √(G_y / T_rec) / (|T| a)` (G_y the
///   output noise density, T_rec the record length). The amplitude is set
///   for `σ = 1/60` on every line: `a = 60 √(G_y/T_rec) / |T_model|`, i.e.
///   ±0.14 dB and ±0.95° (1σ), so 1 dB / 5° is > 5σ for each of the 48
///   magnitude and phase checks.
/// * That gives a from 0.02 µm (200 Hz, |T| −14 dB, 0.3 nm/√Hz of
///   vibration) to 0.9 µm (5 kHz, |T| −69 dB, 0.02 nm/√Hz of sensor noise):
///   where |T| is small the error, not y, carries the excitation, so the
///   limit is the current (|C_60| ≈ 1.64 A/µm up there), not the 2.5 µm
///   sensor range. The peak command stays near 3 A, under the 5 A limit
///   (a saturation would wind the loop off the working point).
#[test]
fn closed_loop_identification_recovers_the_plant_within_1_db_and_5_deg() {
    let started = std::time::Instant::now();
    let settings = Settings::paper();
    let controllers = settings.discrete_controllers().unwrap();
    let c60 = &controllers.c_60;
    let sampled = DiscreteLoop::new(c60, &settings.plant());
    let t_model = |f: f64| {
        let l = sampled.response(f);
        l / (1.0 + l)
    };
    let record_s = 40.0;
    let target_snr = 60.0;
    let spec = MultisineSpec {
        sample_rate_hz: FS,
        record_len: 4000,
        f_lo_hz: 200.0,
        f_hi_hz: 5000.0,
        lines: 24,
        phases: Phases::Random { seed: 7 },
    };
    let amplitude = |f: f64| {
        let t = t_model(f);
        let noise = output_noise_density(&settings, (1.0 - t).norm(), f);
        target_snr * (noise / record_s).sqrt() / t.norm()
    };
    let multisine = Multisine::new(&spec, amplitude).unwrap();
    let periods = (record_s * FS) as usize / spec.record_len;
    let run = identify(&settings, multisine, periods, 2);
    assert_eq!(run.trips, 0);
    assert_eq!(run.saturations, 0);
    assert!(run.max_command_a < 4.0, "{} A", run.max_command_a);
    assert!(run.max_abs_y_um < 1.0, "{} µm", run.max_abs_y_um);

    let cfg = WelchConfig {
        fs_hz: FS,
        nperseg: run.period,
        noverlap: 0,
        window: Window::Boxcar,
    };
    let est = frf::h1(&run.r, &run.y, &cfg).unwrap();
    assert_eq!(est.spectra.segments, periods);
    // The lines are exactly the excited bins.
    let lines = est.at_frequencies(&run.lines_hz);
    assert_eq!(
        est.excited_bins(1e-9),
        lines.iter().map(|p| p.bin).collect::<Vec<_>>()
    );

    let hf_gain = settings_hf_gain(&settings);
    let mut worst = (0.0f64, 0.0f64);
    let mut worst_eq9_db = 0.0f64;
    for p in &lines {
        let FrfPoint { f_hz, h: t, .. } = *p;
        let c = c60.response(f_hz);
        let p_hat = frf::remove_delay(frf::plant_from_t(t, c), f_hz, FS, 1.0);
        let model = sampled.plant_response(f_hz);
        let (ddb, ddeg) = frf::deviation(p_hat, model);
        assert!(ddb.is_finite() && ddeg.is_finite(), "{f_hz} Hz");
        let eq9 = frf::remove_delay(frf::plant_from_t_eq9(t, hf_gain), f_hz, FS, 1.0);
        let (eq9_db, _) = frf::deviation(eq9, model);
        if p.bin == lines[0].bin {
            // The exact inversion is what makes 200 Hz usable: eq. (9)
            // neglects |L| ≈ 0.25 and C's remaining slope there, a
            // deterministic error the measurement reproduces.
            let exact_t = t_model(f_hz);
            let eq9_model = frf::remove_delay(exact_t / hf_gain, f_hz, FS, 1.0);
            let (eq9_model_db, _) = frf::deviation(eq9_model, model);
            assert!(eq9_model_db.abs() > 1.0, "{eq9_model_db}");
            assert!(
                (eq9_db - eq9_model_db).abs() < 0.5,
                "{eq9_db} {eq9_model_db}"
            );
        }
        worst_eq9_db = worst_eq9_db.max(eq9_db.abs());
        // T itself against the model, and the coherence the SNR implies
        // (per 0.2 s segment: γ² = 1/(1 + 2σ² · segments) ≈ 0.9).
        let (t_db, t_deg) = frf::deviation(t, t_model(f_hz));
        assert!(
            t_db.abs() < 1.0 && t_deg.abs() < 5.0,
            "{f_hz} Hz: T {t_db} dB {t_deg}°"
        );
        assert!(p.coherence > 0.75, "{f_hz} Hz: γ² {}", p.coherence);
        println!(
            "{f_hz:7.1} Hz  |T| {:7.2} dB  γ² {:.3} (±{:.3})  P̂/P {ddb:+.3} dB {ddeg:+.2}°  eq.(9) {eq9_db:+.2} dB",
            frf::db(t),
            p.coherence,
            p.random_error(),
        );
        worst = (worst.0.max(ddb.abs()), worst.1.max(ddeg.abs()));
    }
    println!(
        "P̂ against P_zoh, 200 Hz – 5 kHz: max {:.3} dB, {:.2}° (eq. (9): {worst_eq9_db:.2} dB); \
         peak command {:.2} A; {:.1} s",
        worst.0,
        worst.1,
        run.max_command_a,
        started.elapsed().as_secs_f64()
    );
    assert!(worst.0 < 1.0, "{} dB", worst.0);
    assert!(worst.1 < 5.0, "{}°", worst.1);
}

/// `K_p + K_d/K_t` of C_60, the constant eq. (9) divides by.
fn settings_hf_gain(settings: &Settings) -> f64 {
    control::PidGains::from_crossover(
        settings.m_tilde(),
        settings.identification.crossover_hz,
        settings.pid_design.gamma,
    )
    .high_frequency_gain()
}
