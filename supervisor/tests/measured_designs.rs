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
use control::auto_peaks::{AutoPeakRules, LineSpec, design_auto_peaks};
use control::autotune::{AutotuneRules, autotune};
use control::config::{LineSettings, PeakSettings};
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use supervisor::auto_peaks::{design_from_record, measure_disturbance};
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
struct Loop {
    plant: PlantSimulator,
    controller: LoopController,
    command_a: f64,
}

impl Loop {
    fn new(settings: &Settings, peak_filters: &[PeakSettings]) -> Self {
        let mut settings = settings.clone();
        settings.tracking.peak_filters = peak_filters.to_vec();
        let mut plant = PlantSimulator::new(&settings).unwrap();
        plant.set_servo(true);
        let mut controller = LoopController::new(&settings).unwrap();
        controller.change_mode(ModeChange {
            mode: Mode::TrackPeaks,
            excitation: Excitation::Off,
        });
        Self {
            plant,
            controller,
            command_a: 0.0,
        }
    }

    /// One sample: (y in µm, the command in A).
    fn step(&mut self) -> (f64, f64) {
        let reading = self.plant.step(self.command_a);
        let out = self.controller.step(reading.reading());
        assert!(out.tripped.is_none(), "tripped at {}", reading.seq);
        self.command_a = out.command_a;
        (reading.measured_um, out.command_a)
    }

    /// rms of y (nm) over `counted` samples after `skipped`.
    fn rms_nm(&mut self, skipped: usize, counted: usize) -> f64 {
        for _ in 0..skipped {
            self.step();
        }
        let sum: f64 = (0..counted).map(|_| self.step().0.powi(2)).sum();
        (sum / counted as f64).sqrt() * 1e3
    }
}

/// 0.5 s of C_m's telemetry after 1 s, as the supervisor records it.
fn lock_record(settings: &Settings) -> Record {
    let mut cm = Loop::new(settings, &[]);
    for _ in 0..FS as usize {
        cm.step();
    }
    let mut record = Record::default();
    for k in 0..(FS / 2.0) as u64 {
        let (y, u) = cm.step();
        record.seq.push(k);
        record.measurement.push(y);
        record.excitation.push(0.0);
        record.command.push(u);
    }
    record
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
        let auto = design_from_record(&settings, &record).unwrap();
        // Every line is found (within 0.2 Hz, issue 22's first target).
        for f in &truth {
            assert!(
                auto.lines.iter().any(|l| (l.f_hz - f).abs() <= 0.2),
                "seed {seed}: {f} Hz in {:?}",
                auto.lines.iter().map(|l| l.f_hz).collect::<Vec<_>>()
            );
        }
        // By hand: the same rule, at the true frequencies and amplitudes.
        let floor = measure_disturbance(&settings, &record).unwrap().spectrum;
        let specs: Vec<LineSpec> = settings
            .disturbance
            .robot_lines
            .iter()
            .map(|l| LineSpec::steady(l.freq_hz, l.rms_um))
            .collect();
        let hand = design_auto_peaks(
            &settings,
            &specs,
            &floor,
            &AutoPeakRules::from_settings(&settings),
        )
        .unwrap();
        let (skip, count) = (FS as usize, 10 * FS as usize);
        let auto_nm = Loop::new(&settings, &auto.design.filters).rms_nm(skip, count);
        let hand_nm = Loop::new(&settings, &hand.filters).rms_nm(skip, count);
        let cm_nm = Loop::new(&settings, &[]).rms_nm(skip, count);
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
    let measured = measure_disturbance(&settings, &record).unwrap();
    let tuned = autotune(
        &settings,
        &measured.specs,
        &measured.spectrum,
        &AutotuneRules::default(),
    )
    .unwrap();
    // By hand: the paper's controller with the rule's filters on the true lines.
    let specs: Vec<LineSpec> = settings
        .disturbance
        .robot_lines
        .iter()
        .map(|l| LineSpec::steady(l.freq_hz, l.rms_um))
        .collect();
    let hand = design_auto_peaks(
        &settings,
        &specs,
        &measured.spectrum,
        &AutoPeakRules::from_settings(&settings),
    )
    .unwrap();
    let (skip, count) = (FS as usize, 10 * FS as usize);
    let hand_nm = Loop::new(&settings, &hand.filters).rms_nm(skip, count);
    let tuned_nm = Loop::new(&tuned.settings, &tuned.chosen.peak_filters).rms_nm(skip, count);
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
