//! The transition table, every (from mode, action) pair: the rule itself (against a second,
//! independent listing), and what `guard::check` does with it when every guard holds and
//! when each guard fails in turn.

use core::time::Duration;

use bus::{ExcitationKind, ExcitationSettings, Mode, SensorFlags};
use supervisor::guard::{self, Action, Conditions, Guard, Rule};
use supervisor::{RefusalCode, Request};

/// The expected row of identify and of analyze: the two measuring modes allow the same
/// actions under the same guards (tracking only on a settled loop in range).
const FROM_A_MEASURING_MODE: [&str; 9] = [
    "ok",
    "io exc",
    "io",
    "io settled range",
    "io settled range",
    "-",
    "-",
    "io",
    "ok",
];

/// The expected table, written out independently of `guard::TABLE`: "-" refused, otherwise
/// the guards (`io`, `settled`, `range`, `exc`), "ok" for none.
const EXPECTED: [(Mode, [&str; 9]); 5] = [
    //            off   identify  analyze track                 track-peaks           peaks on    peaks off   excitation servo
    (
        Mode::Off,
        ["ok", "io exc", "io", "-", "-", "-", "-", "-", "ok"],
    ),
    (Mode::Identify, FROM_A_MEASURING_MODE),
    (Mode::Analyze, FROM_A_MEASURING_MODE),
    (
        Mode::Track,
        [
            "ok", "io exc", "io", "io range", "io range", "io range", "io", "io", "ok",
        ],
    ),
    (
        Mode::TrackPeaks,
        [
            "ok", "io exc", "io", "io range", "io range", "io range", "io range", "io", "ok",
        ],
    ),
];

fn guard_names(guards: &[Guard]) -> String {
    if guards.is_empty() {
        return "ok".to_owned();
    }
    guards
        .iter()
        .map(|g| match g {
            Guard::IoRunning => "io",
            Guard::Settled => "settled",
            Guard::SensorInRange => "range",
            Guard::ExcitationRequired => "exc",
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn excitation() -> ExcitationSettings {
    ExcitationSettings::new(ExcitationKind::Multisine, 0.05, (10.0, 2000.0), 7)
}

/// The request that exercises exactly one column.
fn request_for(action: Action, with_excitation: bool) -> Request {
    let r = match action {
        Action::Mode(m) => Request::mode(m),
        Action::PeakFilters(on) => Request::peak_filters(on),
        Action::Excitation => Request::excitation(excitation()),
        Action::RobotServo => Request::robot_servo(true),
    };
    if with_excitation && matches!(action, Action::Mode(Mode::Identify)) {
        r.with_excitation(excitation())
    } else {
        r
    }
}

/// Conditions under which every guard holds.
fn good(mode: Mode) -> Conditions {
    Conditions {
        mode,
        in_mode_for: Duration::from_secs(5),
        in_mode_samples: Some(100_000),
        io_heartbeat_age: Some(Duration::from_millis(50)),
        io_flags: SensorFlags::SIMULATED,
    }
}

#[test]
fn every_cell_matches_the_expected_table() {
    let mut cells = 0;
    for (from, row) in EXPECTED {
        for (action, expected) in Action::ALL.into_iter().zip(row) {
            let got = match guard::rule(from, action) {
                Rule::Refuse(why) => {
                    assert!(
                        !why.is_empty(),
                        "{from:?} {action:?}: a refusal needs a reason"
                    );
                    "-".to_owned()
                }
                Rule::Allow(guards) => guard_names(guards),
            };
            assert_eq!(got, expected, "from {from:?}, action {action:?}");
            cells += 1;
        }
    }
    assert_eq!(cells, 5 * 9);
    assert_eq!(Mode::ALL.len(), 5, "a new mode needs a row");
}

#[test]
fn every_pair_with_all_guards_satisfied() {
    for from in Mode::ALL {
        for action in Action::ALL {
            let request = request_for(action, true);
            let outcome = guard::check(&request, &good(from));
            match guard::rule(from, action) {
                Rule::Refuse(why) => {
                    let r = outcome.expect_err("refused cell must refuse");
                    assert_eq!(r.code, RefusalCode::NotAllowed, "{from:?} {action:?}");
                    assert!(r.code.by_supervisor());
                    assert!(r.message.contains(why), "{}", r.message);
                    assert!(
                        r.message.contains(from.as_str()),
                        "the reason names the current mode: {}",
                        r.message
                    );
                }
                Rule::Allow(_) => {
                    let to = outcome.unwrap_or_else(|r| panic!("{from:?} {action:?}: {r}"));
                    assert_eq!(to, action.target(from), "{from:?} {action:?}");
                }
            }
        }
    }
}

#[test]
fn every_pair_fails_on_each_of_its_guards() {
    for from in Mode::ALL {
        for action in Action::ALL {
            let Rule::Allow(guards) = guard::rule(from, action) else {
                continue;
            };
            for &g in guards {
                let mut c = good(from);
                let mut request = request_for(action, true);
                let expected = match g {
                    Guard::IoRunning => {
                        c.io_heartbeat_age = None;
                        RefusalCode::IoNotRunning
                    }
                    Guard::Settled => {
                        c.in_mode_for = Duration::from_millis(999);
                        let r = guard::check(&request, &c).unwrap_err();
                        assert_eq!(r.code, RefusalCode::NotSettled, "{r}");
                        // enough time, too few samples (loop time behind wall time)
                        c.in_mode_for = Duration::from_secs(5);
                        c.in_mode_samples = Some(guard::SETTLE_SAMPLES - 1);
                        RefusalCode::NotSettled
                    }
                    Guard::SensorInRange => {
                        c.io_flags |= SensorFlags::OUT_OF_RANGE;
                        RefusalCode::SensorNotInRange
                    }
                    Guard::ExcitationRequired => {
                        request = request_for(action, false);
                        RefusalCode::ExcitationRequired
                    }
                };
                let r = guard::check(&request, &c)
                    .expect_err(&format!("{from:?} {action:?} without {g:?}"));
                assert_eq!(r.code, expected, "{from:?} {action:?} without {g:?}: {r}");
                assert!(r.code.by_supervisor());
                assert_eq!(r.code.exit(), app::Exit::Failed);
            }
        }
    }
}

#[test]
fn sensor_in_range_also_refuses_safe_state_and_a_stale_io_status() {
    let mut c = good(Mode::Track);
    c.io_flags |= SensorFlags::SAFE_STATE;
    let r = guard::check(&Request::peak_filters(true), &c).unwrap_err();
    assert_eq!(r.code, RefusalCode::SensorNotInRange);
    assert!(r.message.contains("SAFE_STATE"), "{}", r.message);

    let mut c = good(Mode::Analyze);
    c.io_flags |= SensorFlags::OUT_OF_RANGE | SensorFlags::SAFE_STATE;
    let r = guard::check(&Request::mode(Mode::Track), &c).unwrap_err();
    assert!(
        r.message.contains("OUT_OF_RANGE and SAFE_STATE"),
        "{}",
        r.message
    );

    let mut c = good(Mode::Analyze);
    c.io_heartbeat_age = Some(guard::IO_FRESH + Duration::from_millis(1));
    let r = guard::check(&Request::mode(Mode::Track), &c).unwrap_err();
    assert_eq!(r.code, RefusalCode::IoNotRunning, "{r}");
}

#[test]
fn settled_means_one_second_in_analyze_or_identify() {
    for (mode, settled) in [
        (Mode::Off, false),
        (Mode::Identify, true),
        (Mode::Analyze, true),
        (Mode::Track, false),
        (Mode::TrackPeaks, false),
    ] {
        let mut c = good(mode);
        c.in_mode_for = guard::SETTLE_TIME;
        assert_eq!(c.settled(), settled, "{mode:?}");
        c.in_mode_samples = Some(guard::SETTLE_SAMPLES);
        assert_eq!(c.settled(), settled, "{mode:?}");
        c.in_mode_samples = None; // unknown: time alone decides
        assert_eq!(c.settled(), settled, "{mode:?}");
        c.in_mode_samples = Some(guard::SETTLE_SAMPLES - 1);
        assert!(!c.settled(), "{mode:?}");
        c.in_mode_samples = Some(guard::SETTLE_SAMPLES);
        c.in_mode_for = guard::SETTLE_TIME - Duration::from_nanos(1);
        assert!(!c.settled(), "{mode:?}");
    }
    let mut c = good(Mode::Analyze);
    c.in_mode_for = Duration::from_millis(400);
    let r = guard::check(&Request::mode(Mode::TrackPeaks), &c).unwrap_err();
    assert_eq!(r.code, RefusalCode::NotSettled);
    assert!(r.message.contains("0.40 s"), "{}", r.message);
}

#[test]
fn combined_requests_need_every_part_allowed() {
    // mode and peaks in one request: track from a settled analyze, then peaks from track
    let r = Request::mode(Mode::Track).with_peak_filters(true);
    assert_eq!(guard::check(&r, &good(Mode::Analyze)), Ok(Mode::TrackPeaks));
    // analyze with peaks on: the peaks part is refused
    let r = Request::mode(Mode::Analyze).with_peak_filters(true);
    assert_eq!(
        guard::check(&r, &good(Mode::Track)).unwrap_err().code,
        RefusalCode::NotAllowed
    );
    // off with an excitation: refused (an excitation needs a running controller)
    let r = Request::mode(Mode::Off).with_excitation(excitation());
    let e = guard::check(&r, &good(Mode::Analyze)).unwrap_err();
    assert_eq!(e.code, RefusalCode::NotAllowed);
    assert!(e.message.contains("excitation"), "{}", e.message);
    // off with "no excitation" is fine
    let none = ExcitationSettings::new(ExcitationKind::None, 0.0, (0.0, 0.0), 0);
    assert_eq!(
        guard::check(
            &Request::mode(Mode::Off).with_excitation(none),
            &good(Mode::Track)
        ),
        Ok(Mode::Off)
    );
    // identify with "no excitation" is not an excitation
    let e = guard::check(
        &Request::mode(Mode::Identify).with_excitation(none),
        &good(Mode::Off),
    )
    .unwrap_err();
    assert_eq!(e.code, RefusalCode::ExcitationRequired);
    // the servo rides along anywhere
    let r = Request::mode(Mode::Analyze).with_robot_servo(true);
    assert_eq!(guard::check(&r, &good(Mode::Off)), Ok(Mode::Analyze));
    // an empty request changes nothing and is allowed
    assert_eq!(
        guard::check(&Request::default(), &good(Mode::Off)),
        Ok(Mode::Off)
    );
}

#[test]
fn undecodable_raw_requests_are_invalid_input() {
    let mut raw = bus::ModeRequest::new(1).with_mode(Mode::Analyze);
    raw.mode = 42;
    let e = guard::check(&Request::from(raw), &good(Mode::Off)).unwrap_err();
    assert_eq!(e.code, RefusalCode::InvalidValue);
    assert_eq!(e.code.exit(), app::Exit::BadInput);
    assert!(e.message.contains("42"), "{}", e.message);

    let mut exc = excitation();
    exc.kind = 9;
    let e = guard::check(
        &Request::mode(Mode::Identify).with_excitation(exc),
        &good(Mode::Off),
    )
    .unwrap_err();
    assert_eq!(e.code, RefusalCode::InvalidValue);

    // a well-formed raw request converts losslessly
    let raw = bus::ModeRequest::new(5)
        .with_mode(Mode::Identify)
        .with_robot_servo(false)
        .with_excitation(excitation());
    let r = Request::from(raw);
    assert_eq!(r.mode, Some(Mode::Identify));
    assert_eq!(r.robot_servo, Some(false));
    assert_eq!(r.excitation, Some(excitation()));
    assert_eq!(r.to_mode_request(5), raw);
}
