//! Fig. 4 of an identification (issue 15): what was measured, as it was
//! measured. The paper's Fig. 4 joins 24 lines by straight segments, which
//! draws a curve through the resonances that no line saw; here every line
//! is a point, with its uncertainty as a band, and the curves are models
//! evaluated on a dense grid:
//!
//! * P̂ = z·T̂/(C_60(1 − T̂)) at every line (`ident::estimate`), one point
//!   series per pass, the lines of poor coherence as open circles (marked,
//!   not hidden: the fit keeps them with their weight);
//! * its ±2σ band per pass, from the line's ε_P (`LinePoint::p_sigma_db`,
//!   `p_sigma_deg`: the coherence and the periods averaged);
//! * T̂_rz at every line (squares);
//! * the configured plant (Table I on the paper's settings) and the fitted
//!   one as the measurement sees them: the ZOH plant with the computation
//!   delay removed, `P_zoh(e^{jωT})·e^{−jω(τ−T)}`
//!   (`ident::model::ModelParams::response_exact`), and the fitted loop's
//!   T_rz = L/(1 + L) with L = C_60·z⁻¹·that plant (the sampled loop).
//!
//! The phases of the points are drawn on the fitted model's branch: each is
//! the model's unwrapped phase at its frequency plus its own deviation
//! from the model, wrapped to ±180°. Unwrapping the points among
//! themselves would be guesswork: a mode of ζ = 0.003 turns the phase by
//! 180° between two lines of the first pass.

use crate::{Band, Figure, Panel, PlotError, PointShape, Scale, Series};
use control::{Complex64, Settings};
use ident::IdentReport;
use ident::estimate::LinePoint;
use ident::model::ModelParams;
use std::f64::consts::TAU;

const BLACK: (u8, u8, u8) = (0, 0, 0);
const RED: (u8, u8, u8) = (214, 39, 40);
const GREY: (u8, u8, u8) = (110, 110, 110);
/// One colour per pass (points and their band), repeating after four.
const PASS_COLORS: [(u8, u8, u8); 4] = [
    (31, 119, 180), // blue
    (44, 160, 44),  // green
    (148, 103, 189),
    (255, 127, 14),
];
const BAND_OPACITY: f64 = 0.25;
/// The band's half-width in standard deviations.
const BAND_SIGMAS: f64 = 2.0;

/// The dense grid of the model curves: log-spaced over the measured band
/// (a little beyond), 400 more points within ±5 % of every configured and
/// fitted mode (a ζ = 0.003 mode is 0.6 % wide), and the lines' own
/// frequencies (the points' phase branch is read there).
fn model_grid(f_lo: f64, f_hi: f64, modes_hz: &[f64], lines_hz: &[f64]) -> Vec<f64> {
    let n = 2000;
    let mut f: Vec<f64> = (0..n)
        .map(|i| f_lo * (f_hi / f_lo).powf(i as f64 / (n - 1) as f64))
        .collect();
    for &m in modes_hz {
        f.extend((0..400).map(|i| m * (0.95 + 0.1 * i as f64 / 399.0)));
    }
    f.extend_from_slice(lines_hz);
    f.retain(|x| (f_lo..=f_hi).contains(x));
    f.sort_by(f64::total_cmp);
    f.dedup();
    f
}

/// Shifts an unwrapped phase curve by a multiple of 360° so that it starts
/// in (−270°, 90°], as the other Bode figures (a mass line at −180°).
fn normalised(mut phase: Vec<f64>) -> Vec<f64> {
    if let Some(&first) = phase.iter().find(|p| p.is_finite()) {
        let shift = 360.0 * ((first - 90.0) / 360.0).ceil();
        for p in &mut phase {
            *p -= shift;
        }
    }
    phase
}

/// A measured value's phase (degrees) on the branch of a model whose
/// unwrapped phase there is `model_deg`: the model's phase plus the
/// measurement's deviation from it, wrapped to (−180°, 180°].
fn on_branch(measured: Complex64, model: Complex64, model_deg: f64) -> f64 {
    model_deg + (measured / model).arg().to_degrees()
}

fn lines_text(n: usize) -> String {
    if n == 1 {
        "1 line".into()
    } else {
        format!("{n} lines")
    }
}

fn db(z: Complex64) -> f64 {
    20.0 * z.norm().log10()
}

/// The model curves on `grid`: magnitude (dB) and unwrapped, normalised
/// phase (degrees).
struct Curve {
    values: Vec<Complex64>,
    phase_deg: Vec<f64>,
}

impl Curve {
    fn new(values: Vec<Complex64>) -> Self {
        let phase_deg = normalised(crate::unwrap_phase_deg(&values));
        Self { values, phase_deg }
    }

    fn magnitude(&self, grid: &[f64]) -> Vec<(f64, f64)> {
        grid.iter()
            .zip(&self.values)
            .map(|(&f, &z)| (f, db(z)))
            .collect()
    }

    fn phase(&self, grid: &[f64]) -> Vec<(f64, f64)> {
        grid.iter()
            .copied()
            .zip(self.phase_deg.iter().copied())
            .collect()
    }

    /// The value and the unwrapped phase at `f`, a frequency of the grid.
    fn at(&self, grid: &[f64], f: f64) -> (Complex64, f64) {
        let i = grid
            .binary_search_by(|x| x.total_cmp(&f))
            .unwrap_or_else(|i| i.min(grid.len() - 1));
        (self.values[i], self.phase_deg[i])
    }
}

/// Fig. 4 of `report`, measured on the loop of `settings` (its C_60 and
/// sample period; its plant is the configured model drawn): magnitude and
/// phase panels of P̂ and T̂_rz at every line, P̂'s ±2σ band per pass, the
/// configured and the fitted model. Fails only if the settings' C_60
/// cannot be built (then they are not the settings the report was measured
/// with) or the report has no line.
pub fn figure_4(settings: &Settings, report: &IdentReport) -> Result<Figure, PlotError> {
    let points = &report.points;
    if points.is_empty() {
        return Err(PlotError::EmptyFigure(
            "the identification has no measured line".into(),
        ));
    }
    let c60 = settings
        .discrete_controllers()
        .map_err(|e| PlotError::Draw(format!("the settings' C_60: {e}")))?
        .c_60;
    let t = settings.sample_period_s();
    let configured = ModelParams::from_plant(&settings.plant());
    let fitted = &report.fit.model;
    let lines_hz: Vec<f64> = points.iter().map(|p| p.f_hz).collect();
    let (lo, hi) = lines_hz
        .iter()
        .fold((report.band_hz[0], report.band_hz[1]), |(a, b), &f| {
            (a.min(f), b.max(f))
        });
    let modes_hz: Vec<f64> = configured
        .modes
        .iter()
        .chain(&fitted.modes)
        .map(|m| m.freq_hz)
        .collect();
    let grid = model_grid(
        lo / 1.1,
        (hi * 1.05).min(0.49 * settings.sampling.fs_hz),
        &modes_hz,
        &lines_hz,
    );
    let configured_p = Curve::new(configured.response_exact(&grid, t));
    let fitted_values = fitted.response_exact(&grid, t);
    // T_rz of the fitted plant in the sampled loop: L = C_60 · z⁻¹ · P, the
    // inverse of P̂ = z·T/(C(1 − T)).
    let fitted_t = Curve::new(
        grid.iter()
            .zip(&fitted_values)
            .map(|(&f, &p)| {
                let l = c60.response(f) * p * Complex64::from_polar(1.0, -TAU * f * t);
                l / (1.0 + l)
            })
            .collect(),
    );
    let fitted_p = Curve::new(fitted_values);

    let mut magnitude = Panel::new("", "Frequency (Hz)", "Magnitude (dB; P̂ in µm/A)");
    magnitude.x_scale = Scale::Log;
    let mut phase = Panel::new("", "Frequency (Hz)", "Phase (deg)");
    phase.x_scale = Scale::Log;
    phase.y_scale = Scale::Degrees;

    let passes = points.iter().map(|p| p.pass).max().unwrap_or(0) + 1;
    let p_phase = |p: &LinePoint| {
        let (model, deg) = fitted_p.at(&grid, p.f_hz);
        on_branch(p.p_hat, model, deg)
    };
    for pass in 0..passes {
        let lines: Vec<&LinePoint> = points.iter().filter(|p| p.pass == pass).collect();
        if lines.is_empty() {
            continue;
        }
        let color = PASS_COLORS[pass % PASS_COLORS.len()];
        let x: Vec<f64> = lines.iter().map(|p| p.f_hz).collect();
        let mag: Vec<f64> = lines.iter().map(|p| db(p.p_hat)).collect();
        let ph: Vec<f64> = lines.iter().map(|p| p_phase(p)).collect();
        let band = |centre: &[f64], sigma: &dyn Fn(&LinePoint) -> f64, label: String| Band {
            label,
            x: x.clone(),
            lower: centre
                .iter()
                .zip(&lines)
                .map(|(c, p)| c - BAND_SIGMAS * sigma(p))
                .collect(),
            upper: centre
                .iter()
                .zip(&lines)
                .map(|(c, p)| c + BAND_SIGMAS * sigma(p))
                .collect(),
            color,
            opacity: BAND_OPACITY,
        };
        magnitude.bands.push(band(
            &mag,
            &LinePoint::p_sigma_db,
            format!("P̂ ±2σ, pass {pass}"),
        ));
        phase
            .bands
            .push(band(&ph, &LinePoint::p_sigma_deg, String::new()));
        let good = |values: &[f64]| -> Vec<(f64, f64)> {
            lines
                .iter()
                .zip(values)
                .filter(|(p, _)| !p.poor_coherence)
                .map(|(p, &v)| (p.f_hz, v))
                .collect()
        };
        let label = format!("P̂ measured, pass {pass} ({})", lines_text(lines.len()));
        magnitude.series.push(
            Series::new(label, good(&mag))
                .with_color(color)
                .with_points(PointShape::Circle),
        );
        phase.series.push(
            Series::new("", good(&ph))
                .with_color(color)
                .with_points(PointShape::Circle),
        );
    }
    let poor: Vec<&LinePoint> = points.iter().filter(|p| p.poor_coherence).collect();
    if !poor.is_empty() {
        magnitude.series.push(
            Series::new(
                format!("P̂, poor coherence ({})", lines_text(poor.len())),
                poor.iter().map(|p| (p.f_hz, db(p.p_hat))).collect(),
            )
            .with_color(RED)
            .with_points(PointShape::OpenCircle),
        );
        phase.series.push(
            Series::new("", poor.iter().map(|p| (p.f_hz, p_phase(p))).collect())
                .with_color(RED)
                .with_points(PointShape::OpenCircle),
        );
    }
    magnitude.series.push(
        Series::new(
            "T̂_rz measured",
            points.iter().map(|p| (p.f_hz, db(p.t))).collect(),
        )
        .with_color(GREY)
        .with_points(PointShape::Square),
    );
    phase.series.push(
        Series::new(
            "",
            points
                .iter()
                .map(|p| {
                    let (model, deg) = fitted_t.at(&grid, p.f_hz);
                    (p.f_hz, on_branch(p.t, model, deg))
                })
                .collect(),
        )
        .with_color(GREY)
        .with_points(PointShape::Square),
    );
    for (label, curve, color, dashed) in [
        (
            "P configured (ZOH, computation delay removed)",
            &configured_p,
            RED,
            true,
        ),
        ("P fitted, eq. (1)-(2)", &fitted_p, BLACK, false),
        ("T_rz of the fitted plant (C_60)", &fitted_t, GREY, false),
    ] {
        let mut m = Series::new(label, curve.magnitude(&grid)).with_color(color);
        let mut p = Series::new("", curve.phase(&grid)).with_color(color);
        if dashed {
            m = m.with_dashes();
            p = p.with_dashes();
        }
        magnitude.series.push(m);
        phase.series.push(p);
    }
    Ok(Figure::new(
        format!(
            "Fig. 4 — closed-loop identification with C_60: {} lines measured (points, ±2σ), \
             models (curves)",
            points.len()
        ),
        vec![magnitude, phase],
        1,
    ))
}
