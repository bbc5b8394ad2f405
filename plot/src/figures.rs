//! The design figures of the paper, computed from the model: Fig. 4 (plant
//! and T_rz), Fig. 6 (peak filters), Fig. 7 (Nyquist with peak filters),
//! Fig. 8 (|δS|), Fig. 9 (C_m and C_mp), Fig. 10a (|S|).

use crate::{self as plot, Figure, Marker, Panel, PlotError, Scale, Series};
use control::analysis::{self, DiscreteLoop, analysis_grid};
use control::blocks::{PeakZeros, peak_filter};
use control::{Complex64, ControllerDesign, Section, Settings};
use std::path::{Path, PathBuf};

const BLUE: (u8, u8, u8) = (31, 119, 180);
const BLACK: (u8, u8, u8) = (0, 0, 0);
const RED: (u8, u8, u8) = (214, 39, 40);
const ORANGE: (u8, u8, u8) = (255, 127, 14);
const GREEN: (u8, u8, u8) = (44, 160, 44);
const PURPLE: (u8, u8, u8) = (148, 103, 189);

/// A log grid from 1 Hz to just below Nyquist, dense near `features`.
fn grid(settings: &Settings, features: &[f64]) -> Vec<f64> {
    // Fewer points than the analysis: a figure needs ~10k, not 60k.
    let mut g = analysis_grid(1.0, 0.49 * settings.sampling.fs_hz, features);
    let keep = g.len().div_ceil(12_000).max(1);
    let features_kept: Vec<f64> = g
        .iter()
        .copied()
        .filter(|f| features.iter().any(|x| (f / x - 1.0).abs() < 0.05))
        .collect();
    g = g.into_iter().step_by(keep).chain(features_kept).collect();
    g.sort_by(f64::total_cmp);
    g.dedup();
    g
}

fn db(points: &[f64], values: impl Fn(f64) -> Complex64) -> Vec<(f64, f64)> {
    points
        .iter()
        .map(|&f| (f, 20.0 * values(f).norm().log10()))
        .collect()
}

fn peak_features(design: &ControllerDesign) -> Vec<f64> {
    design
        .sections()
        .iter()
        .filter_map(Section::characteristic_frequency)
        .map(|w| w / std::f64::consts::TAU)
        .collect()
}

/// Shifts each unwrapped phase curve by a multiple of 360° so that it starts
/// in (−270°, 90°], the way control papers draw it (a double integrator at
/// −180°, not +180°).
fn normalise_phase(figure: &mut Figure) {
    if let Some(panel) = figure.panels.get_mut(1) {
        for series in &mut panel.series {
            if let Some(&(_, first)) = series.points.iter().find(|p| p.1.is_finite()) {
                let shift = 360.0 * ((first - 90.0) / 360.0).ceil();
                for p in &mut series.points {
                    p.1 -= shift;
                }
            }
        }
    }
}

/// Writes every design figure into `dir` (SVG and PNG); returns the paths.
pub fn write_design_figures(settings: &Settings, dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    let mut written = Vec::new();
    let plant = settings.plant();
    let designs = settings.controller_designs();
    let discrete = settings
        .discrete_controllers()
        .map_err(|e| PlotError::Draw(e.to_string()))?;

    // Fig. 9: C_m and C_mp.
    let f = grid(settings, &peak_features(&designs.c_mp));
    let responses = vec![
        (
            "C_m(s)".to_owned(),
            f.iter().map(|&x| designs.c_m.response(x)).collect(),
        ),
        (
            "C_mp(s)".to_owned(),
            f.iter().map(|&x| designs.c_mp.response(x)).collect(),
        ),
        (
            "C_mp(z), sampled".to_owned(),
            f.iter().map(|&x| discrete.c_mp.response(x)).collect(),
        ),
    ];
    let mut fig = plot::bode_figure("Fig. 9 — controllers C_m and C_mp", &f, &responses);
    fig.panels[0].y_label = "Magnitude (dB, A/µm)".into();
    normalise_phase(&mut fig);
    written.extend(plot::write_figure(&fig, dir, "fig9_controllers")?);

    // Fig. 6: peak filters with LHP and RHP zeros, several ζ_p.
    let template = settings.tracking.peak_filters.first();
    let f_p = template.map_or(100.0, |p| p.freq_hz);
    let d_p = template.map_or(10.0, |p| p.d_p);
    let f: Vec<f64> = (0..4000)
        .map(|i| f_p * 10f64.powf(-1.0 + 2.0 * i as f64 / 3999.0))
        .collect();
    for (zeros, stem, label) in [
        (PeakZeros::Lhp, "fig6a_peak_filter_lhp", "LHP zeros"),
        (PeakZeros::Rhp, "fig6b_peak_filter_rhp", "RHP zeros"),
    ] {
        let responses: Vec<(String, Vec<Complex64>)> = [0.005, 0.02, 0.05, 0.1]
            .iter()
            .map(|&zeta| {
                let s = peak_filter(f_p, zeta, d_p, zeros);
                (
                    format!("ζ_p = {zeta}"),
                    f.iter().map(|&x| s.response(x)).collect(),
                )
            })
            .collect();
        let mut fig = plot::bode_figure(
            &format!("Fig. 6 — peak filter, {label}, d_p = {d_p}, f_p = {f_p} Hz"),
            &f,
            &responses,
        );
        normalise_phase(&mut fig);
        written.extend(plot::write_figure(&fig, dir, stem)?);
    }

    // Fig. 7: Nyquist of L_ez = C_pid · C_pf · G_p/s² (higher-order plant
    // dynamics neglected, as in Sec. IV-B), for several ω_p.
    let pid = designs.c_m.blocks[0].section;
    let mass = Section {
        num: [0.0, 0.0, plant.gain],
        den: [1.0, 0.0, 0.0],
    };
    let l_pid = |x: f64| pid.response(x) * mass.response(x);
    let base_grid = analysis_grid(1.0, 1e4, &[]);
    let f_c = plot_crossover(&l_pid, &base_grid);
    let mut panels = Vec::new();
    for (zeros, ratios) in [
        (PeakZeros::Lhp, [0.2, 0.4, 0.6, 0.8]),
        (PeakZeros::Rhp, [1.5, 2.0, 3.0, 5.0]),
    ] {
        let mut curves = vec![(
            "C_pid · P (no peak filter)".to_owned(),
            base_grid.iter().map(|&x| l_pid(x)).collect(),
        )];
        for r in ratios {
            let fp = r * f_c;
            let s = peak_filter(fp, 0.005, d_p, zeros);
            let g = analysis_grid(1.0, 1e4, &[fp]);
            curves.push((
                format!("f_p = {r} f_c"),
                g.iter().map(|&x| l_pid(x) * s.response(x)).collect(),
            ));
        }
        let mut panel = plot::nyquist_panel(
            &format!(
                "{} zeros (f_c = {f_c:.0} Hz, d_p = {d_p}, ζ_p = 0.005)",
                zeros.as_str().to_uppercase()
            ),
            &curves,
            Some((-6.0, 3.0)),
            Some((-6.0, 3.0)),
        );
        for (series, color) in panel
            .series
            .iter_mut()
            .zip([BLUE, RED, ORANGE, GREEN, PURPLE])
        {
            series.color = Some(color);
        }
        panels.push(panel);
    }
    let fig = Figure::new(
        "Fig. 7 — Nyquist plots of L_ez = C_pid · C_pf · G_p/s²",
        panels,
        2,
    );
    written.extend(plot::write_figure(&fig, dir, "fig7_nyquist")?);

    // Fig. 8: |δS| for several ω_p relative to ω_c, on the full loop C_m·P.
    let l_m = |x: f64| designs.c_m.response(x) * plant.response(x);
    let f_cm = plot_crossover(&l_m, &base_grid);
    let mut panels = Vec::new();
    for (zeros, ratios) in [
        (PeakZeros::Lhp, [0.2, 0.35, 0.5, 0.75]),
        (PeakZeros::Rhp, [2.0, 3.0, 5.0, 8.0]),
    ] {
        let mut panel = Panel::new(
            format!(
                "{} zeros (f_c = {f_cm:.0} Hz)",
                zeros.as_str().to_uppercase()
            ),
            "Frequency (Hz)",
            "|δS| (dB)",
        );
        panel.x_scale = Scale::Log;
        for r in ratios {
            let fp = r * f_cm;
            let s = peak_filter(fp, 0.005, d_p, zeros);
            let g = grid(settings, &[fp]);
            panel.series.push(Series::new(
                format!("f_p = {r} f_c"),
                db(&g, |x| {
                    let l = l_m(x);
                    Complex64::new(analysis::delta_s(l, l * s.response(x)), 0.0)
                }),
            ));
        }
        panels.push(panel);
    }
    let fig = Figure::new(
        "Fig. 8 — |δS| = |S_wp / S_np| of a peak filter on C_m·P",
        panels,
        2,
    );
    written.extend(plot::write_figure(&fig, dir, "fig8_delta_s")?);

    // Fig. 10a: |S| of the sampled loop with C_m and C_mp.
    let loop_m = DiscreteLoop::new(&discrete.c_m, &plant);
    let loop_mp = DiscreteLoop::new(&discrete.c_mp, &plant);
    let f = grid(settings, &peak_features(&designs.c_mp));
    let mut panel = Panel::new("", "Frequency (Hz)", "|S| (dB)");
    panel.x_scale = Scale::Log;
    panel.series.push(
        Series::new(
            "C_m (model, sampled loop)",
            db(&f, |x| 1.0 / (1.0 + loop_m.response(x))),
        )
        .with_color(BLUE),
    );
    panel.series.push(
        Series::new(
            "C_mp (model, sampled loop)",
            db(&f, |x| 1.0 / (1.0 + loop_mp.response(x))),
        )
        .with_color(BLACK),
    );
    for (hz, label) in [(100.0, "100 Hz"), (150.0, "150 Hz")] {
        let s = 20.0 * (1.0 / (1.0 + loop_mp.response(hz))).norm().log10();
        panel.markers.push(Marker::new(hz, s, label));
    }
    let fig = Figure::new("Fig. 10a — sensitivity S = 1/(1 + C P)", vec![panel], 1);
    written.extend(plot::write_figure(&fig, dir, "fig10a_sensitivity")?);

    // Fig. 4: the plant model and the closed-loop T_rz of identification.
    let f = grid(settings, &[2250.0, 2350.0, 2750.0, 4500.0]);
    let c60 = &designs.c_60;
    let gains_hf = {
        let pid = c60.blocks[0].section;
        pid.num[0] / pid.den[0]
    };
    let t_rz = |x: f64| {
        let l = c60.response(x) * plant.response(x);
        l / (1.0 + l)
    };
    let mut abs_settings = settings.clone();
    abs_settings.plant.mode_sign = control::config::ModeSign::Abs;
    let plant_abs = abs_settings.plant();
    let responses = vec![
        (
            "T_rz with C_60 (model)".to_owned(),
            f.iter().map(|&x| t_rz(x)).collect(),
        ),
        (
            "(K_p + K_d/K_t) · P, eq. (9)".to_owned(),
            f.iter().map(|&x| plant.response(x) * gains_hf).collect(),
        ),
        (
            "P(s) (µm/A)".to_owned(),
            f.iter().map(|&x| plant.response(x)).collect(),
        ),
        (
            "P(s), |ω_s,2| (\"abs\")".to_owned(),
            f.iter().map(|&x| plant_abs.response(x)).collect(),
        ),
    ];
    let mut fig = plot::bode_figure(
        "Fig. 4 — plant model P(s) and closed-loop T_rz (C_60)",
        &f,
        &responses,
    );
    fig.panels[0].series[3].dashed = true;
    fig.panels[1].series[3].dashed = true;
    fig.panels[0].series[0].color = Some(BLACK);
    fig.panels[1].series[0].color = Some(BLACK);
    fig.panels[0].series[2].color = Some(RED);
    fig.panels[1].series[2].color = Some(RED);
    normalise_phase(&mut fig);
    written.extend(plot::write_figure(&fig, dir, "fig4_plant")?);
    Ok(written)
}

/// The first gain crossover of `l` on `grid` (Hz), for figure captions.
fn plot_crossover(l: &impl Fn(f64) -> Complex64, grid: &[f64]) -> f64 {
    grid.windows(2)
        .find(|w| (l(w[0]).norm() - 1.0) * (l(w[1]).norm() - 1.0) < 0.0)
        .map_or(f64::NAN, |w| (w[0] * w[1]).sqrt())
}
