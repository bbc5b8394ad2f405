//! An explicit line table in a mode request (`ExcitationKind::Lines`, issue 15): rt-loop
//! plays exactly the lines it was sent, and refuses a table that is malformed, beyond its
//! bounds, or would saturate the current in the mode it is for, naming what is wrong.

use bus::{ExcitationLine, ExcitationSettings, LineTable, ModeRequest, ReasonCode};
use control::Settings;
use control::excitation::Excitation;
use control::loop_controller::Mode;
use rt_loop::control_thread::RequestValidator;

/// 40 lines log-spaced over 200 Hz .. 5 kHz on the 5 Hz bins of a 4000-sample period.
fn lines(amplitude_um: f64) -> Vec<ExcitationLine> {
    let mut bins: Vec<u32> = (0..40)
        .map(|i| (40.0 * 25f64.powf(f64::from(i) / 39.0)).round() as u32)
        .collect();
    bins.dedup();
    bins.iter()
        .enumerate()
        .map(|(i, &bin)| ExcitationLine {
            bin,
            _reserved: 0,
            amplitude_um,
            phase_rad: 0.37 * i as f64,
        })
        .collect()
}

fn validator() -> (Settings, RequestValidator) {
    let settings = Settings::paper();
    let built = settings.build().expect("the paper's loops build");
    let validator = RequestValidator::new(&settings, &built);
    (settings, validator)
}

fn identify_with(table: LineTable) -> ModeRequest {
    ModeRequest::new(1)
        .with_mode(bus::Mode::Identify)
        .with_excitation(ExcitationSettings::from_table(table))
}

fn refusal(validator: &RequestValidator, request: &ModeRequest) -> (ReasonCode, String) {
    let refusal = validator
        .validate(request, Mode::Analyze)
        .expect_err("refused");
    (refusal.code, refusal.message)
}

#[test]
fn the_loop_plays_exactly_the_lines_it_was_sent() {
    let (_, validator) = validator();
    let sent = lines(0.002);
    let request = identify_with(LineTable::new(4000, &sent).unwrap());
    let change = validator
        .validate(&request, Mode::Analyze)
        .expect("accepted")
        .expect("a change");
    assert_eq!(change.mode, Mode::Identify);
    let Excitation::Multisine(multisine) = &change.excitation else {
        panic!("a multisine: {:?}", change.excitation);
    };
    assert_eq!(multisine.period(), 4000);
    assert_eq!(multisine.lines().len(), sent.len());
    for (played, line) in multisine.lines().iter().zip(&sent) {
        assert_eq!(played.bin, line.bin as usize);
        assert_eq!(played.amplitude, line.amplitude_um);
        assert_eq!(played.phase_rad, line.phase_rad);
        assert_eq!(played.freq_hz, f64::from(line.bin) * 5.0);
    }
}

#[test]
fn a_malformed_table_is_refused_with_what_is_wrong() {
    let (_, validator) = validator();
    let mut unordered = lines(0.002);
    unordered.swap(3, 4);
    let mut beyond_nyquist = lines(0.002);
    beyond_nyquist.last_mut().unwrap().bin = 2000;
    let mut not_a_number = lines(0.002);
    not_a_number[7].amplitude_um = f64::NAN;
    for (what, table, expected) in [
        (
            "bins out of order",
            LineTable::new(4000, &unordered).unwrap(),
            "strictly increasing",
        ),
        (
            "a bin at Nyquist",
            LineTable::new(4000, &beyond_nyquist).unwrap(),
            "bin 2000",
        ),
        (
            "a NaN amplitude",
            LineTable::new(4000, &not_a_number).unwrap(),
            "amplitude",
        ),
        ("no lines", LineTable::new(4000, &[]).unwrap(), "line"),
    ] {
        let (code, message) = refusal(&validator, &identify_with(table));
        assert_eq!(code, ReasonCode::InvalidExcitation, "{what}: {message}");
        assert!(
            message.contains("line table") && message.contains(expected),
            "{what}: {message}"
        );
    }
}

#[test]
fn a_table_beyond_its_bounds_is_refused_before_anything_is_built() {
    let (_, validator) = validator();
    let mut table = LineTable::new(4000, &lines(0.002)).unwrap();
    table.count = 300; // a peer's bytes: more than the array holds
    let (code, message) = refusal(&validator, &identify_with(table));
    assert_eq!(code, ReasonCode::InvalidExcitation);
    assert!(message.contains("line_table.count"), "{message}");
    let mut table = LineTable::new(4000, &lines(0.002)).unwrap();
    table.period = 10_000_000;
    let (_, message) = refusal(&validator, &identify_with(table));
    assert!(message.contains("line_table.period"), "{message}");
}

#[test]
fn a_table_that_would_saturate_the_current_is_refused() {
    let (settings, validator) = validator();
    let request = identify_with(LineTable::new(4000, &lines(5.0)).unwrap());
    let (code, message) = refusal(&validator, &request);
    assert_eq!(code, ReasonCode::InvalidExcitation);
    assert!(
        message.contains("saturate the current")
            && message.contains(&format!("{} A limit", settings.actuator.current_limit_a)),
        "{message}"
    );
}
