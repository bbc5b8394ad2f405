//! The switch out of identification after its last pass, in process (the order of
//! lockstep): C_30 taking over the mover's motion from C_60 at once drove it out of the
//! sensor's ±1.25 µm range after about 1 in 10 switches (20 of 200 in process; seen in
//! lockstep runs through the processes too). `LoopController` stops the excitation and
//! lets C_60 run on for `EXCITATION_QUIET_S` before switching. Sixty switches at
//! different phases of the multisine: with the switch at once, all sixty would pass with
//! a chance of about 0.2 %.

use control::Settings;
use control::disturbance::{DisturbanceModel, Sensor};
use control::excitation::Excitation;
use control::loop_controller::{LoopController, Mode, ModeChange};
use control::plant_sim::PlantSimulator;
use ident::{IdentConfig, Identification};

#[test]
fn leaving_identify_after_the_last_pass_never_leaves_the_sensor_range() {
    let settings = Settings::paper();
    let plant = settings.simulated_plant();
    let mut identification = Identification::new(&settings, IdentConfig::default()).unwrap();
    let mut closed = ident::simulate::ClosedLoop::new(&settings, &plant).unwrap();
    let mut last = None;
    while let Some(plan) = identification.next_plan().unwrap() {
        let record = closed.run(&plan).unwrap();
        identification
            .add_record(&plan, &record.r, &record.y)
            .unwrap();
        last = Some(plan);
    }
    let last = last.expect("the identification plans passes");
    let zoh = plant.zoh(settings.sample_period_s());
    let half_range_um = settings.sensor.range_um / 2.0;
    let mut worst_um = 0.0f64;
    for trial in 0..60 {
        let disturbance = DisturbanceModel::new(&settings).unwrap();
        let mut sim =
            PlantSimulator::from_parts(&zoh, disturbance, Sensor::new(&settings.sensor)).unwrap();
        let mut controller = LoopController::new(&settings).unwrap();
        controller.change_mode(ModeChange {
            mode: Mode::Identify,
            excitation: Excitation::from(last.multisine().unwrap()),
        });
        let mut command_a = 0.0;
        // The switch lands at a different phase of the multisine on each trial.
        for _ in 0..last.settle_samples() + 2_000 + trial * 331 {
            command_a = controller.step(sim.step(command_a).reading()).command_a;
        }
        controller.change_mode(ModeChange {
            mode: Mode::Analyze,
            excitation: Excitation::Off,
        });
        let mut switched = false;
        for k in 0..6_000 {
            let reading = sim.step(command_a);
            let out = controller.step(reading.reading());
            assert_eq!(
                out.tripped, None,
                "trial {trial}: tripped {k} samples after the switch"
            );
            worst_um = worst_um.max(reading.measured_um.abs());
            switched |= out.mode == Mode::Analyze;
            command_a = out.command_a;
        }
        assert!(switched, "trial {trial}: analyze never ran");
    }
    // In process the largest |y| was 0.42 µm over 200 switches: a third of the half range.
    assert!(
        worst_um < 0.6 * half_range_um,
        "largest |y| after a switch {worst_um:.3} µm (half range {half_range_um} µm)"
    );
}
