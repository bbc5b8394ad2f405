//! The web view (issue 17) through the real processes: `./run.sh --headless --lockstep
//! --web ADDR --allow-control` starts the set and `analyzer serve`; headless Chromium
//! (Debian's `chromium`, which `.ci/run` installs) loads the page and runs its script, and
//! the DOM it leaves must show the rms and the mode `/api/status` gives for the very
//! generation the page shows. A screenshot is kept (`target/test-output/web.png`). Control
//! requests without the token, or with a wrong one, are refused and change nothing; with
//! it a mode change is acknowledged with its sample number. Twenty clients poll at once and
//! every one is answered; the generations a client skipped are counted.
//! `NANOTRACK_SKIP_CHROMIUM=1` skips the browser part where no Chromium can be installed.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use testkit::http::{get, request};
use testkit::machine::run_sh_on;
use testkit::outside::free_port;
use testkit::{Scratch, serial, wait_for, workspace};

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            let found = Command::new("sh")
                .args(["-c", &format!("command -v {name}")])
                .output()
                .ok()?;
            let path = String::from_utf8(found.stdout).ok()?.trim().to_owned();
            (found.status.success() && !path.is_empty()).then(|| PathBuf::from(path))
        })
}

/// Headless Chromium on `url` with `extra` options; its stdout.
fn run_chromium(browser: &Path, url: &str, extra: &[&str]) -> String {
    let profile = testkit::temp_dir("chromium-profile");
    let output = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--hide-scrollbars",
            // Virtual time: the page's 250 ms polls run while the fetches are answered.
            "--virtual-time-budget=6000",
            &format!("--user-data-dir={}", profile.display()),
        ])
        .args(extra)
        .arg(url)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", browser.display()));
    let _ = std::fs::remove_dir_all(&profile);
    assert!(
        output.status.success(),
        "chromium {extra:?}: {:?}\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// The text of the element with `id` in `dom`.
fn element_text<'a>(dom: &'a str, id: &str) -> &'a str {
    let open = format!("id=\"{id}\"");
    let at = dom
        .find(&open)
        .unwrap_or_else(|| panic!("no #{id} in the DOM"));
    let start = at + dom[at..].find('>').unwrap() + 1;
    let end = start + dom[start..].find('<').unwrap();
    &dom[start..end]
}

fn status(addr: SocketAddr) -> serde_json::Value {
    let answer = get(addr, "/api/status").unwrap();
    assert_eq!(answer.status, 200, "{}", answer.body);
    answer.json()
}

#[test]
fn the_page_shows_what_the_api_gives_and_control_needs_the_token() {
    let _serial = serial();
    let scratch = Scratch::new("web");
    let out = scratch.path("out");
    let addr: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let addr_text = addr.to_string();
    let mut run = run_sh_on(
        "run.sh",
        &[
            "--headless",
            "--lockstep",
            "--no-tune",
            "--web",
            &addr_text,
            "--allow-control",
        ],
        &scratch.instance,
        &out,
        &scratch.dir,
    );
    // The set runs and the live PSD has its first segments.
    assert!(
        wait_for(Duration::from_secs(60), || {
            get(addr, "/api/status")
                .ok()
                .filter(|a| a.status == 200)
                .is_some_and(|a| {
                    let v = a.json();
                    v["rms_nm"].is_number() && v["processes"]["rt_loop"] == "running"
                })
        }),
        "no rms and no running rt-loop on /api/status within 60 s:\n{}",
        testkit::read_log(&scratch.dir, "run.sh")
    );
    for path in ["/api/psd", "/api/timing", "/api/sensitivity", "/api/panels"] {
        let answer = get(addr, path).unwrap();
        assert_eq!(answer.status, 200, "{path}: {}", answer.body);
        assert_eq!(answer.header("content-type"), Some("application/json"));
        answer.json();
    }
    let psd = get(addr, "/api/psd").unwrap().json();
    let bins = psd["f_hz"].as_array().unwrap().len();
    assert_eq!(bins, psd["psd_nm2_per_hz"].as_array().unwrap().len());
    assert!(bins > 100, "{bins} bins");
    // The HDR curves of the run's .hlog files, read as they grow.
    assert!(
        wait_for(Duration::from_secs(15), || {
            let timing = get(addr, "/api/timing").unwrap().json();
            timing["hdr"]["rt-loop-period.hlog"]["count"]
                .as_u64()
                .is_some_and(|n| n > 0)
        }),
        "no HDR curve of rt-loop's period: {}",
        get(addr, "/api/timing").unwrap().body
    );
    let before = status(addr);
    assert_eq!(before["mode"], "off", "{before:#}");
    assert_eq!(before["processes"]["rt_loop"], "running", "{before:#}");

    // Control: refused without the token and with a wrong one, and nothing changes.
    let body = r#"{"mode":"analyze"}"#;
    let none = request(addr, "POST", "/api/mode", &[], body).unwrap();
    assert_eq!(none.status, 401, "{}", none.body);
    assert!(none.json()["error"].as_str().unwrap().contains("token"));
    let wrong = request(
        addr,
        "POST",
        "/api/mode",
        &[("X-Nanotrack-Token", "0123456789abcdef0123456789abcdef")],
        body,
    )
    .unwrap();
    assert_eq!(wrong.status, 401, "{}", wrong.body);
    std::thread::sleep(Duration::from_millis(600));
    let after_refusals = status(addr);
    assert_eq!(after_refusals["mode"], "off");
    assert_eq!(
        after_refusals["supervisor"]["rt_loop"]["mode_requests_accepted"],
        before["supervisor"]["rt_loop"]["mode_requests_accepted"],
        "a refused request reached rt-loop"
    );
    assert!(after_refusals["web"]["control_refused"].as_u64().unwrap() >= 2);
    // With the token (0600 in the run's directory): acknowledged with its sample number.
    let token_path = out.join("web-token");
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = std::fs::metadata(&token_path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600);
    }
    let token = std::fs::read_to_string(&token_path).unwrap();
    let bad = request(
        addr,
        "POST",
        "/api/mode",
        &[("X-Nanotrack-Token", token.trim())],
        r#"{"mode":"warp"}"#,
    )
    .unwrap();
    assert_eq!(bad.status, 400, "{}", bad.body);
    assert!(bad.body.contains("mode 'warp'"), "{}", bad.body);
    let ack = request(
        addr,
        "POST",
        "/api/mode",
        &[("X-Nanotrack-Token", token.trim())],
        body,
    )
    .unwrap();
    assert_eq!(ack.status, 200, "{}", ack.body);
    let ack = ack.json();
    assert_eq!(ack["accepted"], true);
    assert_eq!(ack["mode"], "analyze");
    let effective = ack["effective_seq"].as_u64().unwrap();
    assert!(effective > 0, "{ack}");
    assert!(
        wait_for(Duration::from_secs(10), || status(addr)["mode"]
            == "analyze"),
        "the page's status never showed analyze"
    );
    // A request the guarded state machine refuses (track from analyze before it settled,
    // or peak filters from analyze) is answered 409 with the supervisor's reason.
    let refused = request(
        addr,
        "POST",
        "/api/mode",
        &[("X-Nanotrack-Token", token.trim())],
        r#"{"peak_filters":true}"#,
    )
    .unwrap();
    assert_eq!(refused.status, 409, "{}", refused.body);
    assert_eq!(refused.json()["accepted"], false);

    // Twenty clients at once, each polling like the page: every request answered.
    let clients: Vec<_> = (0..20)
        .map(|i| {
            std::thread::spawn(move || {
                let mut since = 0u64;
                let mut answered = 0;
                for _ in 0..12 {
                    let a = get(addr, &format!("/api/panels?since={since}&client=t{i}")).unwrap();
                    assert_eq!(a.status, 200, "{}", a.body);
                    since = a.json()["generation"].as_u64().unwrap();
                    answered += 1;
                    // A slow client: it skips generations, which are counted.
                    std::thread::sleep(Duration::from_millis(if i == 0 { 1000 } else { 200 }));
                }
                answered
            })
        })
        .collect();
    // While they poll, the status counts them (the ids seen in the last 5 s).
    let mut most_clients = 0;
    for _ in 0..8 {
        std::thread::sleep(Duration::from_millis(250));
        most_clients = most_clients.max(status(addr)["web"]["clients"].as_u64().unwrap());
    }
    let answered: u32 = clients.into_iter().map(|c| c.join().unwrap()).sum();
    assert_eq!(answered, 240);
    assert!(most_clients >= 20, "{most_clients} clients counted");
    let web = &status(addr)["web"];
    assert!(web["dropped_updates"].as_u64().unwrap() > 0, "{web}");

    // The page in a real browser: its DOM shows the generation, rms and mode of that
    // generation's /api/status.
    if std::env::var_os("NANOTRACK_SKIP_CHROMIUM").is_some() {
        eprintln!("NANOTRACK_SKIP_CHROMIUM: the browser part is skipped");
    } else {
        let browser = chromium().expect(
            "no chromium: `apt-get install chromium` (.ci/run does; NANOTRACK_SKIP_CHROMIUM=1 opts out)",
        );
        let url = format!("http://{addr}/");
        let dom = run_chromium(&browser, &url, &["--dump-dom"]);
        let generation: u64 = element_text(&dom, "generation")
            .parse()
            .unwrap_or_else(|e| panic!("generation: {e}\n{dom}"));
        assert!(generation > 0, "the page showed no data:\n{dom}");
        let shown = get(addr, &format!("/api/status?generation={generation}"))
            .unwrap()
            .json();
        let rms = shown["rms_nm"].as_f64().unwrap();
        assert_eq!(element_text(&dom, "rms"), format!("{rms:.3}"));
        assert_eq!(element_text(&dom, "mode"), shown["mode"].as_str().unwrap());
        assert_eq!(element_text(&dom, "instance"), scratch.instance);
        let output = workspace().join("target/test-output");
        std::fs::create_dir_all(&output).unwrap();
        let png = output.join("web.png");
        let _ = std::fs::remove_file(&png);
        run_chromium(
            &browser,
            &url,
            &[
                &format!("--screenshot={}", png.display()),
                "--window-size=1400,1400",
            ],
        );
        let size = std::fs::metadata(&png).map(|m| m.len()).unwrap_or(0);
        assert!(size > 20_000, "screenshot {}: {size} bytes", png.display());
        eprintln!(
            "the page showed generation {generation}: rms {rms:.3} nm, mode {}; screenshot {}",
            shown["mode"],
            png.display()
        );
    }
    run.terminate(Duration::from_secs(20));
    let log = std::fs::read_to_string(out.join("web.log")).unwrap();
    assert!(log.contains("web view on"), "{log}");
}
