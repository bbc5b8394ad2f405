//! Writes sample figures into `target/tmp/analyzer-plots/` and checks the
//! files (PNG header and size, SVG text content).

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use num_complex::Complex64;
use plot::{
    Figure, Marker, Panel, PlotError, Scale, Series, bode_figure, nyquist_panel, write_figure,
};

fn out_dir(test: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("analyzer-plots")
        .join(test)
}

fn logspace(a: f64, b: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| 10f64.powf(a + (b - a) * k as f64 / (n - 1) as f64))
        .collect()
}

/// `h(s)` at s = j 2 pi f for each of `freqs`.
fn frequency_response(freqs: &[f64], h: impl Fn(Complex64) -> Complex64) -> Vec<Complex64> {
    freqs
        .iter()
        .map(|f| h(Complex64::new(0.0, 2.0 * PI * f)))
        .collect()
}

/// wn^2 / (s^2 + 2 zeta wn s + wn^2) at s = j 2 pi f.
fn second_order(freqs: &[f64], fn_hz: f64, zeta: f64) -> Vec<Complex64> {
    let wn = 2.0 * PI * fn_hz;
    frequency_response(freqs, |s| wn * wn / (s * s + 2.0 * zeta * wn * s + wn * wn))
}

/// Loop gain of a PI-controlled double-lag plant, with a delay.
fn loop_gain(freqs: &[f64]) -> Vec<Complex64> {
    frequency_response(freqs, |s| {
        let w0 = 2.0 * PI * 200.0;
        let c = 0.8 * (1.0 + w0 / s);
        let p = 1.0 / ((1.0 + s / w0) * (1.0 + s / (5.0 * w0)));
        let delay = (-s * 1e-4).exp();
        c * p * delay
    })
}

/// Type-0 loop: gain over a triple lag, with a small delay (crosses the
/// negative real axis at about -0.5).
fn type0_loop(freqs: &[f64]) -> Vec<Complex64> {
    frequency_response(freqs, |s| {
        let w = 2.0 * PI * 100.0;
        let lag = Complex64::new(1.0, 0.0) + s / w;
        4.0 / (lag * lag * lag) * (-s * 2e-4).exp()
    })
}

/// Checks the PNG signature and the IHDR size, returns (width, height).
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert!(bytes.len() > 10_000, "PNG too small: {} bytes", bytes.len());
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
    (w, h)
}

/// Contents of the SVG `<text>` elements.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let start = t.find('>')? + 1;
            let end = t[start..].find('<')? + start;
            Some(t[start..end].trim().to_string())
        })
        .collect()
}

/// Writes `fig` as `<stem>.svg` and `<stem>.png` into the test's directory `stem` and checks
/// both files ([`check_outputs`]).
fn write_and_check(fig: &Figure, stem: &str, texts: &[&str]) {
    let dir = out_dir(stem);
    let paths = write_figure(fig, &dir, stem).unwrap();
    check_outputs(&paths, &dir, stem, (fig.width, fig.height), texts);
}

fn check_outputs(paths: &[PathBuf], dir: &Path, stem: &str, size: (u32, u32), texts: &[&str]) {
    assert_eq!(
        paths,
        &[
            dir.join(format!("{stem}.svg")),
            dir.join(format!("{stem}.png"))
        ]
    );
    assert_eq!(png_size(&paths[1]), size);
    let svg = std::fs::read_to_string(&paths[0]).unwrap();
    assert!(svg.starts_with("<svg"), "not an SVG");
    assert!(svg.contains("<text"), "SVG has no text");
    let found = svg_texts(&svg);
    for t in texts {
        let esc = t
            .replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;");
        assert!(
            found.iter().any(|f| f.contains(&esc)),
            "SVG lacks text {t:?}; has {found:?}"
        );
    }
}

#[test]
fn bode_of_second_order_system() {
    let f = logspace(0.0, 4.0, 800);
    let fig = bode_figure(
        "Second-order system, f_n = 100 Hz",
        &f,
        &[
            ("ζ = 0.05".to_string(), second_order(&f, 100.0, 0.05)),
            ("ζ = 0.3".to_string(), second_order(&f, 100.0, 0.3)),
            ("ζ = 1".to_string(), second_order(&f, 100.0, 1.0)),
        ],
    );
    assert_eq!(fig.panels.len(), 2);
    assert!(fig.width >= 1200 && fig.height >= 800);
    // Phase is unwrapped and ends near -180 deg.
    let last = fig.panels[1].series[0].points.last().unwrap().1;
    assert!((last + 180.0).abs() < 5.0, "{last}");
    write_and_check(
        &fig,
        "bode",
        &[
            "Frequency (Hz)",
            "Magnitude (dB)",
            "Phase (deg)",
            "ζ = 0.05",
            "ζ = 0.3",
            "1k",
            "10k",
            "Second-order system",
        ],
    );
}

#[test]
fn nyquist_figure() {
    let f = logspace(-1.0, 4.0, 2000);
    let l0 = type0_loop(&f);
    let auto = nyquist_panel(
        "Type-0 loop (auto range)",
        &[
            ("L(jω), K = 4".into(), l0.clone()),
            ("K = 8".into(), l0.iter().map(|z| z * 2.0).collect()),
        ],
        None,
        None,
    );
    let l = loop_gain(&f);
    assert!(auto.equal_aspect);
    assert!(auto.markers.iter().any(|m| m.x == -1.0 && m.y == 0.0));
    assert!(auto.series.iter().any(|s| s.dashed));
    let zoom = nyquist_panel(
        "Zoom near −1",
        &[
            ("L(jω)".into(), l.clone()),
            ("0.5 L(jω)".into(), l.iter().map(|z| z * 0.5).collect()),
        ],
        Some((-2.0, 1.0)),
        Some((-2.0, 1.0)),
    );
    let fig = Figure::new("Nyquist diagrams", vec![auto, zoom], 2);
    write_and_check(
        &fig,
        "nyquist",
        &[
            "Real axis",
            "Imaginary axis",
            "L(jω), K = 4",
            "0.5 L(jω)",
            "unit circle",
            "−1",
        ],
    );
}

/// Deterministic pseudo-random numbers in [-1, 1).
fn noise(n: usize) -> impl Iterator<Item = f64> {
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    (0..n).map(move |_| {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    })
}

fn psd_panel(n: usize) -> Panel {
    // 100k-point noisy PSD: 1/f^2 below 50 Hz, flat floor, resonance at 2 kHz.
    let f: Vec<f64> = (1..=n).map(|k| k as f64 * 0.1).collect();
    let psd: Vec<(f64, f64)> = f
        .iter()
        .zip(noise(n))
        .map(|(&f, e)| {
            let r = 1.0 / ((1.0 - (f / 2000.0).powi(2)).powi(2) + (0.02 * f / 2000.0).powi(2));
            let v = 1e-18 * (1.0 + (50.0 / f).powi(2)) * (1.0 + 0.1 * r);
            (f, v * (1.0 + 0.8 * e))
        })
        .collect();
    let model: Vec<(f64, f64)> = f
        .iter()
        .step_by(50)
        .map(|&f| (f, 1e-18 * (1.0 + (50.0 / f).powi(2))))
        .collect();
    let mut bad = vec![
        (0.0, 1e-18),
        (f64::NAN, 1.0),
        (5.0, f64::INFINITY),
        (10.0, -1.0),
    ];
    bad.extend([(20.0, 2e-18), (30.0, 3e-18)]);
    Panel {
        title: "Position noise PSD".into(),
        x_label: "Frequency (Hz)".into(),
        y_label: "PSD (m²/Hz)".into(),
        x_scale: Scale::Log,
        y_scale: Scale::Log,
        series: vec![
            Series::new("measured (100k points)", psd),
            Series::new("model", model)
                .with_color((210, 30, 30))
                .with_dashes(),
            // Non-finite / non-positive points must be skipped, not crash.
            Series::new("", bad).with_color((20, 140, 50)),
        ],
        markers: vec![Marker::new(2000.0, 2e-16, "resonance 2 kHz")],
        ..Panel::default()
    }
}

#[test]
fn log_log_psd_with_100k_points() {
    let panel = psd_panel(100_000);
    assert_eq!(panel.series[0].points.len(), 100_000);
    let fig = Figure::new("Sensor noise", vec![panel], 1);
    let dir = out_dir("psd");
    let t = std::time::Instant::now();
    let paths = write_figure(&fig, &dir, "psd").unwrap();
    let elapsed = t.elapsed();
    check_outputs(
        &paths,
        &dir,
        "psd",
        (fig.width, fig.height),
        &[
            "Frequency (Hz)",
            "PSD (m²/Hz)",
            "measured (100k points)",
            "model",
            "10⁻¹⁸",
            "resonance 2 kHz",
        ],
    );
    // Decimation keeps the SVG small.
    let svg_len = std::fs::metadata(&paths[0]).unwrap().len();
    assert!(svg_len < 2_000_000, "SVG is {svg_len} bytes");
    assert!(elapsed.as_secs() < 60, "took {elapsed:?}");
}

#[test]
fn grid_2x2() {
    let t: Vec<f64> = (0..2000).map(|k| k as f64 * 1e-4).collect();
    let step: Vec<(f64, f64)> = t
        .iter()
        .map(|&t| {
            let w = 2.0 * PI * 50.0;
            (t * 1e3, 1.0 - (-0.4 * w * t).exp() * (w * t).cos())
        })
        .collect();
    let reference: Vec<(f64, f64)> = vec![(0.0, 1.0), (200.0, 1.0)];
    let error: Vec<(f64, f64)> = t
        .iter()
        .zip(noise(t.len()))
        .map(|(&t, e)| (t * 1e3, 2.5e-9 * e + 1e-9 * (2.0 * PI * 30.0 * t).sin()))
        .collect();
    let f = logspace(0.0, 4.0, 400);
    let sens: Vec<(f64, f64)> = f
        .iter()
        .zip(loop_gain(&f))
        .map(|(&f, l)| (f, 20.0 * (1.0 / (1.0 + l)).norm().log10()))
        .collect();
    let panels = vec![
        Panel {
            title: "Step response".into(),
            x_label: "Time (ms)".into(),
            y_label: "Position (µm)".into(),
            series: vec![
                Series::new("measured", step),
                Series::new("reference", reference).with_dashes(),
            ],
            ..Panel::default()
        },
        Panel {
            title: "Tracking error".into(),
            x_label: "Time (ms)".into(),
            y_label: "Error (m)".into(),
            series: vec![Series::new("e(t)", error)],
            ..Panel::default()
        },
        Panel {
            title: "Sensitivity".into(),
            x_label: "Frequency (Hz)".into(),
            y_label: "|S| (dB)".into(),
            x_scale: Scale::Log,
            markers: sens
                .windows(2)
                .find(|w| w[0].1 < 0.0 && w[1].1 >= 0.0)
                .map(|w| Marker::new(w[1].0, w[1].1, "0 dB crossing"))
                .into_iter()
                .collect(),
            series: vec![Series::new("S(jω)", sens)],
            ..Panel::default()
        },
        nyquist_panel(
            "Nyquist",
            &[("L(jω)".into(), type0_loop(&logspace(-1.0, 4.0, 600)))],
            None,
            None,
        ),
    ];
    let fig = Figure::new("Closed-loop overview", panels, 2);
    write_and_check(
        &fig,
        "grid",
        &[
            "Time (ms)",
            "Position (µm)",
            "Error (m)",
            "|S| (dB)",
            "measured",
            "reference",
            "×10⁻⁹",
        ],
    );
}

#[test]
fn empty_figures_are_errors() {
    let dir = out_dir("empty");
    let fig = Figure::new("nothing", vec![], 1);
    assert!(matches!(
        write_figure(&fig, &dir, "none"),
        Err(PlotError::EmptyFigure(_))
    ));
    let only_nan = Panel {
        series: vec![Series::new(
            "nan",
            vec![(f64::NAN, 1.0), (1.0, f64::INFINITY)],
        )],
        ..Panel::default()
    };
    let fig = Figure::new("nan", vec![only_nan, Panel::default()], 1);
    let e = write_figure(&fig, &dir, "nan").unwrap_err();
    assert!(matches!(e, PlotError::EmptyFigure(_)), "{e}");
    assert!(e.to_string().contains("empty figure"));
    assert!(!dir.join("nan.png").exists());
}

#[test]
fn io_errors_carry_the_path() {
    let base = out_dir("io");
    std::fs::create_dir_all(&base).unwrap();
    let file = base.join("not-a-dir");
    std::fs::write(&file, b"x").unwrap();
    let fig = bode_figure(
        "x",
        &[1.0, 10.0],
        &[("a".into(), vec![Complex64::new(1.0, 0.0); 2])],
    );
    match write_figure(&fig, &file.join("sub"), "x") {
        Err(PlotError::Io(_, p)) => assert!(p.starts_with(&file)),
        other => panic!("expected Io error, got {other:?}"),
    }
}

#[test]
fn zero_size_means_default_and_ranges_are_respected() {
    let mut panel = Panel::new("Linear", "x (s)", "y (V)");
    panel
        .series
        .push(Series::new("a", vec![(0.0, 0.0), (1.0, 1.0)]));
    // An unusable log range falls back to auto; a reversed one is sorted.
    panel.x_range = Some((1.0, 0.0));
    let mut log = Panel::new("Log", "f (Hz)", "|G|");
    log.x_scale = Scale::Log;
    log.y_scale = Scale::Log;
    log.y_range = Some((-1.0, 10.0));
    log.series
        .push(Series::new("g", vec![(1.0, 1.0), (100.0, 0.01)]));
    let mut fig = Figure::new("", vec![panel, log], 2);
    fig.width = 0;
    fig.height = 0;
    let dir = out_dir("default-size");
    let paths = write_figure(&fig, &dir, "default").unwrap();
    assert_eq!(png_size(&paths[1]), plot::default_size(2, 2));
}
