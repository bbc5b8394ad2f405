//! `analyzer serve` at its edges, without a set (issue 17): binding to anything but
//! loopback warns naming what is exposed (and, with --allow-control, that the token
//! switches modes); loopback does not warn; an address it cannot bind is refused with
//! exit 2 naming --listen; the token file is the user's only.

use testkit::{CleanOnDrop, run, temp_dir, unique_instance};

fn serve(extra: &[&str]) -> (i32, String, String) {
    let instance = unique_instance("serve");
    let _clean = CleanOnDrop(instance.clone());
    let dir = temp_dir("serve-cli");
    let token = dir.join("token");
    let mut args = vec![
        "serve",
        "--instance",
        &instance,
        "--duration",
        "0.5",
        "--no-flight",
        "--token-file",
        token.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let out = run("analyzer", &args);
    if extra.contains(&"--allow-control") && out.0 == 0 {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&token).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{}", token.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
    out
}

#[test]
fn not_loopback_warns_naming_what_is_exposed() {
    let (code, _, err) = serve(&["--listen", "0.0.0.0:0"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("WARNING: serving on 0.0.0.0:"), "{err}");
    assert!(
        err.contains("status, error spectra, timing and process health"),
        "{err}"
    );
    assert!(err.contains("(read-only)"), "{err}");
    let (code, _, err) = serve(&["--listen", "0.0.0.0:0", "--allow-control"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("whoever has the token can switch the loop's modes"),
        "{err}"
    );
    let (code, _, err) = serve(&["--listen", "127.0.0.1:0"]);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("WARNING"), "{err}");
    assert!(err.contains("web view on http://127.0.0.1:"), "{err}");
}

#[test]
fn an_address_it_cannot_bind_is_refused_naming_listen() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let (code, _, err) = serve(&["--listen", &addr]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains(&format!("--listen {addr}")), "{err}");
    let (code, _, err) = serve(&["--listen", "not-an-address"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--listen"), "{err}");
}
