//! Designs made from a measured lock record, judged on the simulated plant in one process
//! (the supervisor sees the same telemetry from the processes):
//!
//! * issue 22's third target: for any set of up to four lines between 40 and 300 Hz, the
//!   automatic design (lines found in 0.5 s of C_m's error, designed by the paper's rule)
//!   gives within 10 % of the rms that filters placed by hand at the true frequencies give.
//!   Seeded sets of one to four lines (at least 10 Hz apart, 10-50 nm rms each, the
//!   paper's floor and broadband disturbance kept): C_m runs 1 s, its next 0.5 s are the
//!   lock record `design_from_record` sees; then the automatic C_mp and the hand-placed
//!   one (the same rule at the true frequencies and amplitudes) each run 11 s over the
//!   same disturbance, the last 10 s counted;
//! * issue 20's second target: with lines the configuration does not name (120/180 Hz),
//!   the autotuned controller gives at most 0.92 × the rms of the paper's controller with
//!   peak filters placed by hand on the true lines.

use control::Settings;
use control::auto_peaks::{
    AutoPeakDesign, AutoPeakRules, DisturbanceSpectrum, LineSpec, design_auto_peaks,
};
use control::autotune::{AutotuneRules, autotune};
use control::config::{LineSettings, PeakSettings};
use control::loop_controller::Mode;
use control::simulation::ClosedLoop;
use supervisor::auto_peaks::{FloorRecord, design_from_record, measure_disturbance};
use supervisor::capture::Record;

const FS: f64 = 20_000.0;

/// A seeded line set: 1-4 lines in 40-300 Hz, at least 10 Hz apart, 10-50 nm rms.
fn line_set(seed: u64) -> Vec<LineSettings> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut uniform = move || {
        // xorshift64*
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let count = 1 + (uniform() * 4.0) as usize % 4;
    let mut freqs: Vec<f64> = Vec::new();
    while freqs.len() < count {
        let f = 40.0 + 260.0 * uniform();
        if freqs.iter().all(|g| (f - g).abs() >= 10.0) {
            freqs.push((f * 100.0).round() / 100.0);
        }
    }
    freqs
        .into_iter()
        .map(|freq_hz| LineSettings {
            freq_hz,
            rms_um: 0.010 + 0.040 * uniform(),
            sweep_to_hz: None,
            sweep_s: None,
            sweep_start_s: None,
        })
        .collect()
}

/// The loop with `peak_filters` in track-peaks (none: C_m), robot servo on.
fn closed_loop(settings: &Settings, peak_filters: &[PeakSettings]) -> ClosedLoop {
    let mut settings = settings.clone();
    settings.tracking.peak_filters = peak_filters.to_vec();
    ClosedLoop::new(&settings, Mode::TrackPeaks, true).unwrap()
}

/// rms of y (nm) over 10 s after 1 s with `peak_filters`; the loop must not trip.
fn rms_nm(settings: &Settings, peak_filters: &[PeakSettings]) -> f64 {
    let mut closed = closed_loop(settings, peak_filters);
    let nm = closed.rms_nm(FS as usize, 10 * FS as usize);
    assert_eq!(closed.controller.mode(), Mode::TrackPeaks, "tripped");
    nm
}

/// Filters placed by the paper's rule at the configured (true) lines' frequencies and
/// amplitudes, over the measured floor `floor`.
fn by_hand(settings: &Settings, floor: &DisturbanceSpectrum) -> AutoPeakDesign {
    let specs: Vec<LineSpec> = settings
        .disturbance
        .robot_lines
        .iter()
        .map(|l| LineSpec::steady(l.freq_hz, l.rms_um))
        .collect();
    design_auto_peaks(
        settings,
        &specs,
        floor,
        &AutoPeakRules::from_settings(settings),
    )
    .unwrap()
}

/// 0.5 s of C_m's telemetry after 1 s, as the supervisor records it.
fn lock_record(settings: &Settings) -> Record {
    let mut cm = closed_loop(settings, &[]);
    for _ in 0..FS as usize {
        cm.step();
    }
    record_of(&mut cm, (FS / 2.0) as u64)
}

/// The next `samples` of `closed`'s telemetry, as the supervisor records it.
fn record_of(closed: &mut ClosedLoop, samples: u64) -> Record {
    let mut record = Record::default();
    for _ in 0..samples {
        let step = closed.step();
        assert!(!step.tripped);
        record.seq.push(step.record.seq);
        record.measurement.push(step.record.measured_um);
        record.excitation.push(0.0);
        record.command.push(step.record.command_a);
    }
    record
}

/// `experiment auto-peaks` estimates d̂'s floor from the 10 s of C_m it has just recorded,
/// the lines from the 0.5 s lock (`FloorRecord`): the prediction of every lock is then
/// within 5 % of the rms its design gives. From the lock alone the same locks predicted
/// 14.3 to 16.7 nm against 15.2 (CI saw 13.6): 0.5 s of the broadband floor is too few.
#[test]
fn with_the_floor_from_ten_seconds_of_c_m_every_lock_predicts_its_design_within_5_percent() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/scenarios/lines-120-180.toml"
    );
    let settings = Settings::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let controllers = settings.discrete_controllers().unwrap();
    let mut cm = closed_loop(&settings, &[]);
    for _ in 0..FS as usize {
        cm.step();
    }
    for lock_index in 0..6 {
        let floor = record_of(&mut cm, 10 * FS as u64);
        let lock = record_of(&mut cm, (FS / 2.0) as u64);
        let designed = design_from_record(
            &settings,
            &lock,
            Some(FloorRecord {
                record: &floor,
                controller: &controllers.c_m,
            }),
        )
        .unwrap();
        assert_eq!(designed.floor_s, 10.0);
        assert_eq!(designed.lock_s, 0.5);
        let measured = rms_nm(&settings, &designed.design.filters);
        let predicted = designed.design.predicted_nm;
        println!("lock {lock_index}: predicted {predicted:.2} nm, measured {measured:.2} nm");
        assert!(
            (predicted / measured - 1.0).abs() <= 0.05,
            "lock {lock_index}: predicted {predicted} vs measured {measured}"
        );
    }
}

#[test]
fn for_any_set_of_up_to_four_lines_the_automatic_design_is_within_10_percent_of_hand_placed_filters()
 {
    let mut worst: f64 = 0.0;
    for seed in 1..=8u64 {
        let mut settings = Settings::paper();
        settings.disturbance.seed = seed;
        settings.disturbance.robot_lines = line_set(seed);
        let truth: Vec<f64> = settings
            .disturbance
            .robot_lines
            .iter()
            .map(|l| l.freq_hz)
            .collect();
        let record = lock_record(&settings);
        let auto = design_from_record(&settings, &record, None).unwrap();
        // Every line is found (within 0.2 Hz, issue 22's first target).
        for f in &truth {
            assert!(
                auto.lines.iter().any(|l| (l.f_hz - f).abs() <= 0.2),
                "seed {seed}: {f} Hz in {:?}",
                auto.lines.iter().map(|l| l.f_hz).collect::<Vec<_>>()
            );
        }
        // By hand: the same rule, at the true frequencies and amplitudes.
        let floor = measure_disturbance(&settings, &record, None)
            .unwrap()
            .spectrum;
        let hand = by_hand(&settings, &floor);
        let auto_nm = rms_nm(&settings, &auto.design.filters);
        let hand_nm = rms_nm(&settings, &hand.filters);
        let cm_nm = rms_nm(&settings, &[]);
        let ratio = auto_nm / hand_nm;
        println!(
            "seed {seed}: lines {truth:?} Hz: C_m {cm_nm:.2} nm, by hand {hand_nm:.2} nm ({} filters), automatic {auto_nm:.2} nm ({} filters, predicted {:.2}), ratio {ratio:.3}",
            hand.filters.len(),
            auto.design.filters.len(),
            auto.design.predicted_nm
        );
        worst = worst.max(ratio);
        assert!(
            ratio <= 1.10,
            "seed {seed}: automatic {auto_nm} vs by hand {hand_nm}"
        );
    }
    println!("worst automatic / by hand: {worst:.3}");
}

#[test]
fn with_lines_the_configuration_does_not_name_autotuning_beats_hand_placed_filters_by_8_percent() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/scenarios/lines-120-180.toml"
    );
    let settings = Settings::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let record = lock_record(&settings);
    let measured = measure_disturbance(&settings, &record, None).unwrap();
    let tuned = autotune(
        &settings,
        &measured.specs,
        &measured.spectrum,
        &AutotuneRules::default(),
    )
    .unwrap();
    // By hand: the paper's controller with the rule's filters on the true lines.
    let hand = by_hand(&settings, &measured.spectrum);
    let hand_nm = rms_nm(&settings, &hand.filters);
    let tuned_nm = rms_nm(&tuned.settings, &tuned.chosen.peak_filters);
    println!(
        "lines at 120/180 Hz: the paper's controller with filters by hand {hand_nm:.2} nm; autotuned (f_c {:.0} Hz, γ {:.1}, modulus margin {:.2}) {tuned_nm:.2} nm, predicted {:.2}; ratio {:.3}",
        tuned.chosen.crossover_hz,
        tuned.chosen.gamma,
        tuned.gate.modulus_margin,
        tuned.chosen.predicted_nm,
        tuned_nm / hand_nm
    );
    assert!(tuned_nm <= 0.92 * hand_nm, "{tuned_nm} vs {hand_nm}");
    assert!((tuned.chosen.predicted_nm / tuned_nm - 1.0).abs() <= 0.1);
}
