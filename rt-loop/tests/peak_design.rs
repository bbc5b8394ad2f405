//! A new peak-filter design in a mode request (`ModeRequest::peak_design`, issue 22):
//! rt-loop builds and proves the candidate C_mp (stable sampled loop, modulus margin at
//! least `peak_design.min_modulus_margin`) before anything changes, and refuses a design
//! it cannot prove or whose values are wrong, naming why.

use bus::{ModeRequest, PeakDesign, PeakFilterSpec, PeakZerosKind, ReasonCode};
use control::Settings;
use control::loop_controller::Mode;
use rt_loop::control_thread::RequestValidator;

fn validator() -> RequestValidator {
    let settings = Settings::paper();
    let built = settings.build().expect("the paper's loops build");
    RequestValidator::new(&settings, &built)
}

fn spec(freq_hz: f64, d_p: f64, zeta_p: f64, zeros: PeakZerosKind) -> PeakFilterSpec {
    PeakFilterSpec::fixed(freq_hz, d_p, zeta_p, zeros)
}

fn request(filters: &[PeakFilterSpec]) -> ModeRequest {
    ModeRequest::new(1).with_peak_design(PeakDesign::new(filters).unwrap())
}

/// The message of `request`'s refusal, which must carry `code` and name `needle`.
fn refusal_naming(
    validator: &RequestValidator,
    request: &ModeRequest,
    code: ReasonCode,
    needle: &str,
) -> String {
    let refusal = validator
        .validate_peak_design(request)
        .expect_err("refused");
    assert_eq!(refusal.code, code, "{}", refusal.message);
    assert!(refusal.message.contains(needle), "{}", refusal.message);
    refusal.message.to_string()
}

/// The refusal of `filters`, which must be refused as a design the loop cannot carry.
fn design_refusal(validator: &RequestValidator, filters: &[PeakFilterSpec]) -> String {
    let refusal = validator
        .validate_peak_design(&request(filters))
        .expect_err("refused");
    assert_eq!(
        refusal.code,
        ReasonCode::DesignRefused,
        "{}",
        refusal.message
    );
    refusal.message.to_string()
}

#[test]
fn a_design_on_the_lines_is_proven_and_carries_the_new_controller() {
    let validator = validator();
    let design = [
        spec(120.0, 10.0, 0.005, PeakZerosKind::Lhp),
        spec(180.0, 10.0, 0.005, PeakZerosKind::Lhp),
    ];
    let proven = validator
        .validate_peak_design(&request(&design))
        .expect("proven")
        .expect("a design");
    let filters = &proven.settings.tracking.peak_filters;
    assert_eq!(filters.len(), 2);
    assert_eq!((filters[0].freq_hz, filters[1].freq_hz), (120.0, 180.0));
    let (margin, _) = proven.modulus_margin();
    assert!(margin >= 0.4, "{margin}");
    // The controller handed to the RT thread is the proven loop's.
    let built = proven.built.for_mode(Mode::TrackPeaks).unwrap();
    let handed = proven.track_peaks_filter();
    assert_eq!(handed.cascade.cascade(), &built.controller.cascade);
    assert!(
        handed.tracking.is_empty(),
        "fixed filters: no tracking bank"
    );
    // A request without a design has none.
    assert!(
        validator
            .validate_peak_design(&ModeRequest::new(2))
            .unwrap()
            .is_none()
    );
}

#[test]
fn a_design_the_loop_cannot_carry_is_refused_with_the_reason() {
    let validator = validator();
    // LHP zeros far above the ~280 Hz crossover, and very high: the rule says RHP there
    // (Sec. IV-C); the sampled loop loses its modulus margin or its stability.
    let wrong = [spec(600.0, 40.0, 0.05, PeakZerosKind::Lhp)];
    let message = design_refusal(&validator, &wrong);
    assert!(
        message.contains("C_mp")
            && (message.contains("modulus margin") || message.contains("unstable")),
        "{message}"
    );
}

#[test]
fn bad_values_are_refused_naming_the_filter() {
    let validator = validator();
    let negative_width = [
        spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp),
        spec(150.0, 10.0, -0.1, PeakZerosKind::Lhp),
    ];
    let refusal = validator
        .validate_peak_design(&request(&negative_width))
        .expect_err("refused");
    assert_eq!(refusal.code, ReasonCode::InvalidValue);
    assert!(
        refusal.message.contains("tracking.peak_filters[1].zeta_p"),
        "{}",
        refusal.message
    );
    let mut unknown_zeros = spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp);
    unknown_zeros.zeros = 9;
    let refusal = validator
        .validate_peak_design(&request(&[unknown_zeros]))
        .expect_err("refused");
    assert!(
        refusal.message.contains("peak_design.filters[0].zeros"),
        "{}",
        refusal.message
    );
    let mut too_many = request(&[]);
    too_many.peak_design.count = 9;
    let refusal = validator
        .validate_peak_design(&too_many)
        .expect_err("refused");
    assert!(
        refusal.message.contains("peak_design.count"),
        "{}",
        refusal.message
    );
}

#[test]
fn an_autotuned_pid_comes_with_its_peak_design_and_is_proven_with_it() {
    let validator = validator();
    let pid = bus::PidSpec {
        kp: 2.1251,
        ki: 52.606,
        kd: 8.5844e-3,
        kt: 4.0396e-5,
    };
    let design = [
        spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp),
        spec(150.0, 10.0, 0.005, PeakZerosKind::Lhp),
    ];
    let proven = validator
        .validate_peak_design(&request(&design).with_tracking_pid(pid))
        .expect("proven")
        .expect("a design");
    let tracking = &proven.settings.tracking.pid;
    assert_eq!(
        (tracking.kp, tracking.ki, tracking.kd, tracking.kt),
        (pid.kp, pid.ki, pid.kd, pid.kt)
    );
    // Alone, a PID is refused: it is tuned together with its peak filters.
    let refusal = validator
        .validate_peak_design(&ModeRequest::new(3).with_tracking_pid(pid))
        .expect_err("refused");
    assert_eq!(refusal.code, ReasonCode::InvalidValue);
    assert!(
        refusal.message.contains("tracking_pid"),
        "{}",
        refusal.message
    );
    // A PID the loop cannot carry (ten times the gain) is refused by the proof.
    let wild = bus::PidSpec { kp: 56.4, ..pid };
    let refusal = validator
        .validate_peak_design(&request(&design).with_tracking_pid(wild))
        .expect_err("refused");
    assert_eq!(
        refusal.code,
        ReasonCode::DesignRefused,
        "{}",
        refusal.message
    );
}

/// Autotuning on a fitted plant sends the notches eq. (10)'s rule gives for the fitted
/// modes (contract v7): they come with a peak design, are proven with it, and a value the
/// settings refuse is refused naming the field.
#[test]
fn autotuned_notches_come_with_their_peak_design_and_are_proven_with_it() {
    let validator = validator();
    let design = [
        spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp),
        spec(150.0, 10.0, 0.005, PeakZerosKind::Lhp),
    ];
    let notch = |freq_hz: f64, zeta: f64, eta: f64| bus::NotchSpec { freq_hz, zeta, eta };
    let fitted =
        bus::NotchDesign::new(&[notch(2549.8, 0.2, 0.05), notch(5000.1, 0.5, 0.1)]).unwrap();
    let proven = validator
        .validate_peak_design(&request(&design).with_tracking_notches(fitted))
        .expect("proven")
        .expect("a design");
    let notches: Vec<(f64, f64, f64)> = proven
        .settings
        .tracking
        .notches
        .iter()
        .map(|n| (n.freq_hz, n.zeta, n.eta))
        .collect();
    assert_eq!(notches, vec![(2549.8, 0.2, 0.05), (5000.1, 0.5, 0.1)]);
    // The built controller is not the one of the configured notches.
    let configured = validator
        .validate_peak_design(&request(&design))
        .expect("proven")
        .expect("a design");
    assert_ne!(
        format!("{:?}", proven.built),
        format!("{:?}", configured.built)
    );
    // Alone, notches are refused: they are tuned together with the peak filters.
    refusal_naming(
        &validator,
        &ModeRequest::new(3).with_tracking_notches(fitted),
        ReasonCode::InvalidValue,
        "tracking_notches",
    );
    // A notch above Nyquist is refused by the settings' own check, naming it.
    let wild = bus::NotchDesign::new(&[notch(12_000.0, 0.2, 0.05)]).unwrap();
    refusal_naming(
        &validator,
        &request(&design).with_tracking_notches(wild),
        ReasonCode::InvalidValue,
        "tracking.notches",
    );
    // More notches than the contract carries.
    let mut too_many = fitted;
    too_many.count = bus::request_limits::MAX_NOTCHES + 1;
    let refusal = validator
        .validate_peak_design(&request(&design).with_tracking_notches(too_many))
        .expect_err("refused");
    assert!(
        refusal.message.contains("tracking_notches.count"),
        "{}",
        refusal.message
    );
}

#[test]
fn a_tracking_design_is_proven_over_its_range_and_runs_after_c_m() {
    let validator = validator();
    let design = [
        spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp).tracking([80.0, 125.0], 0.02),
        spec(150.0, 10.0, 0.005, PeakZerosKind::Lhp),
    ];
    let started = std::time::Instant::now();
    let proven = validator
        .validate_peak_design(&request(&design))
        .expect("proven")
        .expect("a design");
    println!("proven in {:?}", started.elapsed());
    let handed = proven.track_peaks_filter();
    // One tracked filter, at its start; the cascade is C_mp without it (the PID's two
    // sections, the two notches, the fixed 150 Hz filter).
    let tracked: Vec<_> = handed.tracking.filters().collect();
    assert_eq!(tracked.len(), 1);
    assert_eq!(tracked[0].filter_hz(), 100.0);
    assert_eq!(tracked[0].spec().range_hz, [80.0, 125.0]);
    let full = proven.built.for_mode(Mode::TrackPeaks).unwrap();
    assert_eq!(
        handed.cascade.cascade().sections().len() + 1,
        full.controller.cascade.sections().len()
    );
}

#[test]
fn a_tracking_range_the_loop_cannot_carry_is_refused_naming_where() {
    let validator = validator();
    // From 100 Hz up to 600 Hz, past the ~280 Hz crossover with LHP zeros: the loop at the
    // top of the range is below the margin floor or unstable.
    let design = [spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp).tracking([90.0, 600.0], 0.02)];
    let message = design_refusal(&validator, &design);
    assert!(
        message.contains("peak_design.filters[0]")
            && message.contains("tracking range 90.0-600.0 Hz not proven: at"),
        "{message}"
    );
    // A range that does not hold the start is refused as a bad value.
    let design = [spec(100.0, 10.0, 0.005, PeakZerosKind::Lhp).tracking([110.0, 130.0], 0.02)];
    refusal_naming(
        &validator,
        &request(&design),
        ReasonCode::InvalidValue,
        "range_hz[0]",
    );
}
