//! Fig. 4 of an identification (`plot::identification::figure_4`) and the
//! two drawing styles it brought (point series, bands), written to a
//! temporary directory and read back: every measured line is a point (an
//! SVG circle; the lines of poor coherence open ones) in both panels, each
//! pass's ±2σ band a filled polygon in both, and the figures drawn before
//! (lines only) have neither.

use control::{Complex64, Settings};
use ident::estimate::LinePoint;
use ident::fit::{Deviation, FitData, fit};
use ident::model::paper_model;
use ident::{IdentConfig, IdentReport};
use plot::{Band, Figure, Panel, PointShape, Scale, Series, bode_figure, write_figure};
use std::f64::consts::TAU;
use std::path::{Path, PathBuf};

fn out_dir(test: &str) -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("identification-plots")
        .join(test)
}

/// Lines as an identification measures them on the paper's plant, without
/// the loop: P̂ the model (ZOH, computation delay removed) times a small
/// deterministic error, T̂ the sampled loop's with C_60. Pass 0 log-spaced
/// on 5 Hz bins, pass 1 on 1 Hz bins around the modes; `poor` lines of
/// pass 0 with a coherence of 0.3 and a large σ.
fn lines(settings: &Settings, poor: &[usize]) -> Vec<LinePoint> {
    let c60 = settings.discrete_controllers().unwrap().c_60;
    let ts = settings.sample_period_s();
    let model = paper_model();
    let mut f: Vec<(usize, f64)> = (0..40)
        .map(|i| (0, (200.0 * 25f64.powf(i as f64 / 39.0) / 5.0).round() * 5.0))
        .collect();
    for m in &model.modes {
        let hw = (m.zeta * m.freq_hz).max(3.0);
        f.extend((-6..=6).map(|k| (1, (m.freq_hz + k as f64 * hw / 3.0).round())));
    }
    f.dedup();
    f.iter()
        .enumerate()
        .map(|(k, &(pass, f_hz))| {
            let p = model.response_exact(&[f_hz], ts)[0];
            let wobble = Complex64::from_polar(
                1.0 + 0.004 * (k as f64 * 1.3).sin(),
                0.004 * (k as f64 * 0.7).cos(),
            );
            let p_hat = p * wobble;
            let l = c60.response(f_hz) * p_hat * Complex64::from_polar(1.0, -TAU * f_hz * ts);
            let t = l / (1.0 + l);
            let is_poor = pass == 0 && poor.contains(&k);
            let t_rel_sigma = if is_poor { 0.2 } else { 0.005 };
            LinePoint {
                pass,
                f_hz,
                t,
                coherence: if is_poor { 0.3 } else { 0.999 },
                periods: 40,
                t_rel_sigma,
                p_hat,
                p_rel_sigma: t_rel_sigma / (1.0 - t).norm(),
                poor_coherence: is_poor,
            }
        })
        .collect()
}

/// The report of those lines: the fit of eq. (1)-(2) on all of them.
fn report(settings: &Settings, points: Vec<LinePoint>) -> IdentReport {
    let config = IdentConfig::default();
    let ts = settings.sample_period_s();
    let fit = fit(
        &points,
        ts,
        &settings.plant.low_pass_hz,
        config.band_hz,
        &config.fit,
        None,
    )
    .unwrap();
    let last: Vec<LinePoint> = points.iter().filter(|p| p.pass == 1).copied().collect();
    IdentReport {
        plans: Vec::new(),
        sample_time_s: 0.0,
        total_samples: 0,
        band_hz: config.band_hz,
        deviation_last_pass: Deviation::of(
            &fit.model,
            &FitData::from_points(&last),
            config.band_hz,
            ts,
        ),
        points,
        preliminary: Vec::new(),
        fit,
        coverage_met: true,
    }
}

fn count(text: &str, needle: &str) -> usize {
    text.matches(needle).count()
}

fn circles(svg: &str) -> Vec<&str> {
    svg.split("<circle").skip(1).collect()
}

#[test]
fn fig_4_draws_every_line_as_a_point_with_its_band() {
    let settings = Settings::paper();
    let poor = [3, 17];
    let points = lines(&settings, &poor);
    let n = points.len();
    let report = report(&settings, points);
    let fig = plot::identification::figure_4(&settings, &report).unwrap();
    let paths = write_figure(&fig, &out_dir("fig4"), "fig4_identification").unwrap();
    let svg = std::fs::read_to_string(&paths[0]).unwrap();
    assert!(std::fs::metadata(&paths[1]).unwrap().len() > 10_000);

    // Every line in both panels, one more per P̂ series in the legend (two
    // passes and the poor lines).
    let all = circles(&svg);
    assert_eq!(all.len(), 2 * n + 3, "{} circles for {n} lines", all.len());
    let open = all.iter().filter(|c| c.contains("fill=\"none\"")).count();
    assert_eq!(open, 2 * poor.len() + 1, "open circles");
    // T̂_rz as squares: one per line per panel at least (the frame, legend
    // box and background are rects too).
    assert!(count(&svg, "<rect") >= 2 * n, "{}", count(&svg, "<rect"));
    // One band per pass in each panel, and its two legend samples; drawn
    // translucent.
    let polygons: Vec<&str> = svg.split("<polygon").skip(1).collect();
    assert_eq!(polygons.len(), 4, "polygons");
    assert!(polygons.iter().all(|p| p.contains("opacity=\"0.25\"")));
    // The model curves are lines.
    assert!(count(&svg, "<polyline") >= 6);

    // A report without a line has nothing to draw.
    let mut empty = report.clone();
    empty.points.clear();
    assert!(plot::identification::figure_4(&settings, &empty).is_err());
}

#[test]
fn points_and_bands_are_drawn_as_asked_and_old_figures_have_neither() {
    let f: Vec<f64> = (1..=20).map(|k| 10.0 * k as f64).collect();
    let mut panel = Panel::new("points", "f (Hz)", "y");
    panel.x_scale = Scale::Log;
    panel.series.push(
        Series::new("measured", f.iter().map(|&x| (x, x.ln())).collect())
            .with_points(PointShape::Circle),
    );
    panel.series.push(
        Series::new("", vec![(15.0, 3.0), (f64::NAN, 1.0), (1e9, 1.0)])
            .with_points(PointShape::OpenCircle),
    );
    panel.series.push(
        Series::new("squares", vec![(20.0, 3.5), (40.0, 3.6)]).with_points(PointShape::Square),
    );
    panel.bands.push(Band {
        label: "±1".into(),
        x: f.clone(),
        lower: f.iter().map(|x| x.ln() - 1.0).collect(),
        upper: f.iter().map(|x| x.ln() + 1.0).collect(),
        color: (31, 119, 180),
        opacity: 0.3,
    });
    // The y range set: the band's far edge is clipped to it, a point
    // outside it (and one outside the x range) is left out.
    panel.y_range = Some((2.0, 6.0));
    panel.x_range = Some((10.0, 200.0));
    let fig = Figure::new("points and a band", vec![panel], 1);
    let paths = write_figure(&fig, &out_dir("styles"), "styles").unwrap();
    let svg = std::fs::read_to_string(&paths[0]).unwrap();
    let inside = f.iter().filter(|x| (2.0..=6.0).contains(&x.ln())).count();
    // The points inside, the one open circle, the legend sample of
    // `measured` (the open circles have no label).
    assert_eq!(circles(&svg).len(), inside + 1 + 1, "{svg}");
    assert_eq!(count(&svg, "<polygon"), 1);
    // No line through the points: no polyline in the points' colour (the
    // palette's first, 0 90 200; the grid and ticks are grey polylines).
    let in_point_colour = svg
        .split("<polyline")
        .skip(1)
        .filter(|p| p.split('>').next().unwrap_or("").contains("#005AC8"))
        .count();
    assert!(svg.contains("fill=\"#005AC8\""), "the points' colour");
    assert_eq!(in_point_colour, 0);

    let h: Vec<Complex64> = f.iter().map(|&x| Complex64::new(1.0, x / 100.0)).collect();
    let old = bode_figure("old", &f, &[("h".into(), h)]);
    let paths = write_figure(&old, &out_dir("styles"), "old").unwrap();
    let svg = std::fs::read_to_string(&paths[0]).unwrap();
    assert_eq!(count(&svg, "<circle") + count(&svg, "<polygon"), 0);
    assert!(count(&svg, "<polyline") >= 2);
    // Whole files only: nothing left under a temporary name.
    let names: Vec<String> = std::fs::read_dir(out_dir("styles"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");
}
