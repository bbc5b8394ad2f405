//! Mode switches on the simulated plant: a fast controller's command holds
//! ~0.4 A rms of fast content; switching to the slow C_30 must not hold it
//! (the mover would leave the ±1.25 µm range before C_30 could react), and
//! the command must not step.

use control::Settings;
use control::excitation::{Excitation, Multisine, MultisineSpec, Phases};
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;

fn run(from: Mode, excitation: Excitation) -> (f64, f64, bool) {
    let settings = Settings::paper();
    let mut plant = PlantSimulator::new(&settings).unwrap();
    plant.set_servo(true);
    let mut controller = LoopController::new(&settings).unwrap();
    controller.change_mode(ModeChange {
        mode: Mode::Analyze,
        excitation: Excitation::Off,
    });
    let mut u = 0.0;
    let step = |controller: &mut LoopController, plant: &mut PlantSimulator, u: &mut f64| {
        let r = plant.step(*u);
        let out = controller.step(r.reading());
        let jump = (out.command_a - *u).abs();
        *u = out.command_a;
        (r.measured_um, jump, out.tripped.is_some() || r.out_of_range)
    };
    for _ in 0..20_000 {
        step(&mut controller, &mut plant, &mut u);
    }
    controller.change_mode(ModeChange {
        mode: from,
        excitation,
    });
    let mut largest_jump_before = 0.0f64;
    for _ in 0..20_000 {
        let (_, jump, bad) = step(&mut controller, &mut plant, &mut u);
        largest_jump_before = largest_jump_before.max(jump);
        assert!(!bad, "tripped in {from:?}");
    }
    controller.change_mode(ModeChange {
        mode: Mode::Analyze,
        excitation: Excitation::Off,
    });
    let (_, jump_at_switch, _) = step(&mut controller, &mut plant, &mut u);
    let mut peak = 0.0f64;
    let mut tripped = false;
    for _ in 0..40_000 {
        let (y, _, bad) = step(&mut controller, &mut plant, &mut u);
        peak = peak.max(y.abs());
        tripped |= bad;
    }
    (
        peak,
        jump_at_switch / largest_jump_before.max(1e-12),
        tripped,
    )
}

#[test]
fn tracking_to_analyze_stays_in_range_without_a_step() {
    for from in [Mode::Track, Mode::TrackPeaks] {
        let (peak_um, relative_jump, tripped) = run(from, Excitation::Off);
        assert!(
            !tripped && peak_um < 0.6,
            "{from:?} → analyze: peak {peak_um} µm"
        );
        // The switch moves the command by no more than an ordinary sample.
        assert!(
            relative_jump <= 1.0,
            "{from:?}: switch step {relative_jump} of the largest step"
        );
    }
}

#[test]
fn excited_tracking_to_analyze_stays_in_range() {
    let spec = MultisineSpec {
        sample_rate_hz: 20_000.0,
        record_len: 20_000,
        f_lo_hz: 10.0,
        f_hi_hz: 3_000.0,
        lines: 30,
        phases: Phases::Random { seed: 12 },
    };
    let excitation = Multisine::flat(&spec, 0.004).unwrap().into();
    let (peak_um, _, tripped) = run(Mode::TrackPeaks, excitation);
    assert!(!tripped && peak_um < 0.6, "peak {peak_um} µm");
}
