//! The command line without a process set: bad input is refused with a message naming what is
//! wrong and exit status 2 (nothing sent), a missing rt-loop gives exit status 5 (not running).

mod common;

use common::run_supervisor;
use testkit::unique_instance;

fn bad(args: &[&str], expected: &[&str]) {
    let (code, out, err) = run_supervisor(args);
    assert_eq!(
        code, 2,
        "{args:?}: exit {code}\nstdout: {out}\nstderr: {err}"
    );
    for e in expected {
        assert!(err.contains(e), "{args:?}: {e:?} missing in:\n{err}");
    }
    assert!(out.is_empty(), "{args:?} printed {out}");
}

/// [`bad`] on `instance`: `--instance INSTANCE ARGS...`.
fn bad_on(instance: &str, args: &[&str], expected: &[&str]) {
    let all: Vec<&str> = ["--instance", instance]
        .into_iter()
        .chain(args.iter().copied())
        .collect();
    bad(&all, expected);
}

#[test]
fn bad_input_exits_2_and_names_the_problem() {
    let i = unique_instance("cli");
    bad(
        &["--instance", "a/b", "status"],
        &["--instance", "'/' at byte 1"],
    );
    bad(&["--instance", "", "status"], &["--instance", "empty"]);
    bad(
        &["--instance", &"x".repeat(33), "mode", "off"],
        &["33 bytes long"],
    );
    bad_on(&i, &["mode", "tracking"], &["tracking", "track-peaks"]);
    bad_on(&i, &["mode"], &["<MODE>"]);
    bad_on(&i, &["peaks", "maybe"], &["maybe", "on", "off"]);
    bad_on(&i, &["servo"], &["<STATE>"]);
    // a multisine of amplitude `amp` over `band`
    for (amp, band, expected) in [
        ("-1", "10,2000", ["--amplitude-um", "> 0 µm"]),
        (
            "abc",
            "10,2000",
            ["--amplitude-um", "`abc` is not a number"],
        ),
        ("inf", "10,2000", ["--amplitude-um", "finite"]),
        ("0.1", "2000,10", ["--band", "0 < LO < HI"]),
        ("0.1", "10", ["--band", "LO,HI"]),
        ("0.1", "10,x", ["--band", "upper band edge `x`"]),
        ("0.1", "0,100", ["--band", "0 < LO < HI"]),
    ] {
        let args = [
            "mode",
            "identify",
            "--excitation",
            "multisine",
            "--amplitude-um",
            amp,
            "--band",
            band,
        ];
        bad_on(&i, &args, &expected);
    }
    bad_on(
        &i,
        &["mode", "identify", "--excitation", "sine"],
        &["sine", "multisine"],
    );
    bad_on(
        &i,
        &["mode", "identify", "--excitation", "chirp"],
        &["--amplitude-um", "--band"],
    );
    bad_on(
        &i,
        &["mode", "analyze", "--amplitude-um", "0.1"],
        &["--excitation"],
    );
    bad_on(
        &i,
        &[
            "mode",
            "identify",
            "--excitation",
            "noise",
            "--amplitude-um",
            "0.1",
            "--band",
            "10,100",
            "--seed",
            "-3",
        ],
        &["--seed"],
    );
    bad_on(&i, &["watch", "--interval-ms", "0"], &["--interval-ms"]);
    bad_on(&i, &["watch", "--interval-ms", "x"], &["--interval-ms"]);
    bad_on(&i, &["frobnicate"], &["frobnicate"]);
}

#[test]
fn without_an_rt_loop_nothing_is_sent_and_the_exit_status_is_3() {
    let i = unique_instance("none");
    for args in [
        vec!["mode", "analyze"],
        vec!["mode", "off"],
        vec!["peaks", "on"],
        vec!["servo", "off"],
    ] {
        let mut all = vec!["--instance", i.as_str()];
        all.extend(args.iter().copied());
        let (code, out, err) = run_supervisor(&all);
        assert_eq!(code, 5, "{all:?}: {out}{err}");
        assert!(
            err.contains("rt-loop") && err.contains("not running"),
            "{err}"
        );
        assert!(err.contains("nothing sent"), "{err}");
    }
    let (code, out, err) = run_supervisor(&["--instance", &i, "status", "--json"]);
    assert_eq!(code, 5, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["mode"], serde_json::Value::Null);
    for p in ["rt_loop", "io", "analyzer"] {
        assert_eq!(v["processes"][p]["alive"], false, "{v}");
        assert_eq!(v["processes"][p]["state"], "absent", "{v}");
    }
}

#[test]
fn help_lists_the_exit_statuses_and_the_state_machine() {
    let (code, out, _) = run_supervisor(&["--help"]);
    assert_eq!(code, 0);
    for s in [
        "EXIT STATUS",
        "STATE MACHINE",
        "status",
        "mode",
        "peaks",
        "servo",
        "watch",
    ] {
        assert!(out.contains(s), "{s} missing in --help:\n{out}");
    }
}
