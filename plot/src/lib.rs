//! # nanotrack `plot`: publication-style figures (SVG + PNG)
//!
//! The plotting layer every tool draws with (analyzer, the supervisor's report, the
//! benchmarks), and the paper's figures computed from the model ([`figures`]).
//!
//! * Rendering uses `plotters` without its system-font path: the PNG text is
//!   rasterised from an embedded DejaVu Sans (registered through the
//!   `ab_glyph` feature), so nothing is needed from the host (no fontconfig,
//!   no freetype, no downloads).
//! * The PNG is rendered at twice its size and box-filtered down, which gives
//!   anti-aliased lines and text (plotters' bitmap rasteriser has no
//!   anti-aliasing of its own).
//! * Axes are drawn in "transformed" coordinates (log10 for [`Scale::Log`]),
//!   with tick positions, labels and grid chosen here: decade labels
//!   (`1, 10, 100, 1k, 10k` or `10⁻⁹` …), minor grid lines on log axes,
//!   phase ticks on multiples of 45°/90° for [`Scale::Degrees`].
//! * Series are split at non-finite points (and at values `<= 0` on log axes),
//!   clipped to the axes and decimated to a few points per pixel column, so
//!   100k-point series draw quickly and keep the SVG small.

pub mod figures;
pub mod identification;

use std::f64::consts::{PI, TAU};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use num_complex::Complex64;
use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::element::{Drawable, PointCollection};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};
use plotters_backend::{BackendColor, BackendCoord, DrawingErrorKind};

// ---------------------------------------------------------------------------
// Public API
// ---------------------------------------------------------------------------

/// Axis scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scale {
    /// Linear axis with 1-2-5 ticks.
    #[default]
    Linear,
    /// Base-10 logarithmic axis with decade ticks and minor grid lines.
    /// Values `<= 0` are not drawn.
    Log,
    /// Linear axis for angles in degrees: ticks on multiples of
    /// 15°/30°/45°/90°/180°… (used for Bode phase plots).
    Degrees,
}

/// One curve of a panel.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    /// Legend text; an empty label keeps the series out of the legend.
    pub label: String,
    /// `(x, y)` data points, drawn as a polyline in the given order
    /// (or as separate points, see `style`). Non-finite points break the
    /// line.
    pub points: Vec<(f64, f64)>,
    /// RGB colour; `None` takes the next colour of the fixed palette.
    pub color: Option<(u8, u8, u8)>,
    /// Draw with dashes (lines only).
    pub dashed: bool,
    /// A line through the points, or the points alone.
    pub style: SeriesStyle,
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SeriesStyle {
    /// A polyline through the points (split at gaps, clipped, decimated).
    #[default]
    Line,
    /// Every point on its own, as this shape, nothing between them:
    /// measurements at discrete frequencies, where a segment would claim
    /// values that were not measured. Points outside the axes are left out;
    /// none is decimated.
    Points(PointShape),
}

/// The shape of a point of a [`SeriesStyle::Points`] series.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointShape {
    /// A filled circle.
    Circle,
    /// A circle outline (e.g. a line of poor coherence).
    OpenCircle,
    /// A filled square.
    Square,
}

/// A shaded region between two curves over the same x values (e.g. a ±2σ
/// band around measured points), drawn behind the series. It does not
/// take part in the automatic axis ranges (a line of poor coherence has a
/// band of tens of dB), and is clipped to the axes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Band {
    /// Legend text; empty keeps the band out of the legend.
    pub label: String,
    /// The x values, in order.
    pub x: Vec<f64>,
    /// The lower edge at each x.
    pub lower: Vec<f64>,
    /// The upper edge at each x.
    pub upper: Vec<f64>,
    /// RGB colour of the fill.
    pub color: (u8, u8, u8),
    /// Opacity of the fill, 0 to 1.
    pub opacity: f64,
}

impl Series {
    /// A solid series with a palette colour.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self {
            label: label.into(),
            points,
            color: None,
            dashed: false,
            style: SeriesStyle::Line,
        }
    }

    /// Draws the points alone, as `shape`.
    #[must_use]
    pub fn with_points(mut self, shape: PointShape) -> Self {
        self.style = SeriesStyle::Points(shape);
        self
    }

    /// Sets an explicit colour.
    #[must_use]
    pub fn with_color(mut self, rgb: (u8, u8, u8)) -> Self {
        self.color = Some(rgb);
        self
    }

    /// Makes the series dashed.
    #[must_use]
    pub fn with_dashes(mut self) -> Self {
        self.dashed = true;
        self
    }
}

/// A labelled point, e.g. the −1 point of a Nyquist plot or a crossover.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Marker {
    pub x: f64,
    pub y: f64,
    pub label: String,
}

impl Marker {
    pub fn new(x: f64, y: f64, label: impl Into<String>) -> Self {
        Self {
            x,
            y,
            label: label.into(),
        }
    }
}

/// One set of axes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    /// Title above the axes (may be empty).
    pub title: String,
    /// Axis descriptions, with units, e.g. `"Frequency (Hz)"`.
    pub x_label: String,
    pub y_label: String,
    pub x_scale: Scale,
    pub y_scale: Scale,
    /// `None` = automatic from the data (non-finite values are skipped, and
    /// values `<= 0` on log axes). A range that is unusable for its scale
    /// (non-finite, or `<= 0` on a log axis) is treated as `None`.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
    pub markers: Vec<Marker>,
    /// Shaded regions, drawn behind the series.
    pub bands: Vec<Band>,
    /// Same data units per pixel on both axes (Nyquist plots). The ranges are
    /// widened, never narrowed, to achieve it.
    pub equal_aspect: bool,
}

impl Panel {
    /// An empty panel with linear axes.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            ..Self::default()
        }
    }
}

/// A figure: a title and a grid of panels, filled row by row.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub title: String,
    pub panels: Vec<Panel>,
    /// Number of panel columns; 1 = panels stacked vertically (0 acts as 1).
    pub columns: usize,
    /// Size in pixels of the PNG (and of the SVG canvas). 0 = the default for
    /// the grid, see [`default_size`].
    pub width: u32,
    pub height: u32,
}

impl Figure {
    /// A figure with the default size for its grid.
    pub fn new(title: impl Into<String>, panels: Vec<Panel>, columns: usize) -> Self {
        let (width, height) = default_size(panels.len(), columns);
        Self {
            title: title.into(),
            panels,
            columns,
            width,
            height,
        }
    }
}

/// Default figure size for `n_panels` panels in `columns` columns:
/// 1200 px wide for one column (+700 px per extra column), at least 800 px
/// high (420 px per row beyond that).
pub fn default_size(n_panels: usize, columns: usize) -> (u32, u32) {
    let cols = columns.clamp(1, n_panels.max(1));
    let rows = n_panels.max(1).div_ceil(cols);
    let width = 1200 + 700 * (cols as u32 - 1);
    let height = (60 + 420 * rows as u32).max(800);
    (width, height)
}

/// Error of [`write_figure`].
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// Creating the directory or writing a file failed.
    #[error("cannot write {path}: {0}", path = .1.display())]
    Io(#[source] std::io::Error, PathBuf),
    /// The plotting backend failed (or the figure is unusable, e.g. too large).
    #[error("drawing failed: {0}")]
    Draw(String),
    /// Nothing to draw: no panels, or no finite data point in any series.
    #[error("empty figure: {0}")]
    EmptyFigure(String),
}

/// Writes `DIR/STEM.svg` and `DIR/STEM.png` (creating `DIR`), returns both
/// paths (SVG first).
pub fn write_figure(figure: &Figure, dir: &Path, stem: &str) -> Result<Vec<PathBuf>, PlotError> {
    validate(figure)?;
    ensure_font()?;
    let (w, h) = figure_size(figure)?;
    std::fs::create_dir_all(dir).map_err(|e| PlotError::Io(e, dir.to_path_buf()))?;
    let svg_path = dir.join(format!("{stem}.svg"));
    let png_path = dir.join(format!("{stem}.png"));

    // Each file is written under a temporary name and renamed, as every
    // output file of the set (`recfile::files`): a figure under its own name
    // is always a whole one, whenever the process stops.
    let svg = render_svg(figure, w, h)?;
    recfile::files::write_atomically(&svg_path, svg)
        .map_err(|e| PlotError::Io(e, svg_path.clone()))?;

    let rgb = render_rgb(figure, w, h)?;
    recfile::files::write_atomically_with(&png_path, |out| encode_png(out, &rgb, w, h))
        .map_err(|e| PlotError::Io(e, png_path.clone()))?;
    Ok(vec![svg_path, png_path])
}

/// Bode diagram: magnitude (dB) and unwrapped phase (deg) panels over a
/// log-frequency axis "Frequency (Hz)". Each response is sampled at
/// `freqs_hz` (extra samples on either side are ignored). The legend is
/// shown on the magnitude panel only.
pub fn bode_figure(
    title: &str,
    freqs_hz: &[f64],
    responses: &[(String, Vec<Complex64>)],
) -> Figure {
    let mut mag = Panel {
        x_label: "Frequency (Hz)".into(),
        y_label: "Magnitude (dB)".into(),
        x_scale: Scale::Log,
        ..Panel::default()
    };
    let mut phase = Panel {
        x_label: "Frequency (Hz)".into(),
        y_label: "Phase (deg)".into(),
        x_scale: Scale::Log,
        y_scale: Scale::Degrees,
        ..Panel::default()
    };
    for (name, h) in responses {
        let n = freqs_hz.len().min(h.len());
        let f = &freqs_hz[..n];
        let db = h[..n].iter().map(|z| 20.0 * z.norm().log10());
        mag.series.push(Series::new(
            name.clone(),
            f.iter().copied().zip(db).collect(),
        ));
        let ph = unwrap_phase_deg(&h[..n]);
        // Same colour order as the magnitude panel; no second legend.
        phase
            .series
            .push(Series::new("", f.iter().copied().zip(ph).collect()));
    }
    Figure::new(title, vec![mag, phase], 1)
}

/// Nyquist panel: the curves `(Re, Im)`, the unit circle dashed, the −1
/// point marked, equal aspect ratio. `None` ranges are automatic.
pub fn nyquist_panel(
    title: &str,
    curves: &[(String, Vec<Complex64>)],
    x_range: Option<(f64, f64)>,
    y_range: Option<(f64, f64)>,
) -> Panel {
    let mut series: Vec<Series> = curves
        .iter()
        .map(|(name, h)| Series::new(name.clone(), h.iter().map(|z| (z.re, z.im)).collect()))
        .collect();
    let circle = (0..=360)
        .map(|k| {
            let t = f64::from(k).to_radians();
            (t.cos(), t.sin())
        })
        .collect();
    series.push(
        Series::new("unit circle", circle)
            .with_color((120, 120, 120))
            .with_dashes(),
    );
    Panel {
        title: title.into(),
        x_label: "Real axis".into(),
        y_label: "Imaginary axis".into(),
        x_scale: Scale::Linear,
        y_scale: Scale::Linear,
        x_range,
        y_range,
        series,
        markers: vec![Marker::new(-1.0, 0.0, "−1")],
        bands: Vec::new(),
        equal_aspect: true,
    }
}

/// Unwrapped phase in degrees: successive samples never jump by more than
/// 180°. Non-finite samples give NaN and do not disturb the unwrapping.
pub fn unwrap_phase_deg(h: &[Complex64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(h.len());
    let mut prev: Option<f64> = None;
    let mut offset = 0.0;
    for z in h {
        if !(z.re.is_finite() && z.im.is_finite()) {
            out.push(f64::NAN);
            continue;
        }
        let mut p = z.arg() + offset;
        if let Some(q) = prev {
            let k = ((p - q) / TAU).round();
            if k != 0.0 {
                offset -= k * TAU;
                p -= k * TAU;
            }
            // `round` leaves |p - q| <= pi up to rounding; keep it strict.
            if p - q > PI {
                offset -= TAU;
                p -= TAU;
            } else if p - q < -PI {
                offset += TAU;
                p += TAU;
            }
        }
        prev = Some(p);
        out.push(p.to_degrees());
    }
    out
}

// ---------------------------------------------------------------------------
// Style constants (pixels at 1x; the PNG is drawn at 2x then reduced)
// ---------------------------------------------------------------------------

const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
const FONT_FAMILY: &str = "sans-serif";

const FIG_TITLE_PT: f64 = 26.0;
const PANEL_TITLE_PT: f64 = 21.0;
const DESC_PT: f64 = 19.0;
const TICK_PT: f64 = 16.0;
const LEGEND_PT: f64 = 16.0;
const MARKER_PT: f64 = 16.0;
const LINE_W: f64 = 2.0;
const TICK_LEN: f64 = 5.0;
const DASH: f64 = 9.0;
const DASH_GAP: f64 = 6.0;
/// Supersampling factor of the PNG (1 above `SUPERSAMPLE_MAX_PIXELS`).
const SUPERSAMPLE: u32 = 2;
const SUPERSAMPLE_MAX_PIXELS: u64 = 4096 * 4096;
/// Largest accepted figure side.
const MAX_SIDE: u32 = 10_000;

const PALETTE: [(u8, u8, u8); 8] = [
    (0, 90, 200),   // blue
    (0, 0, 0),      // black
    (210, 30, 30),  // red
    (20, 140, 50),  // green
    (240, 130, 0),  // orange
    (130, 60, 170), // purple
    (0, 160, 170),  // teal
    (140, 90, 40),  // brown
];
const GRID_MAJOR: RGBColor = RGBColor(208, 208, 208);
const GRID_MINOR: RGBColor = RGBColor(234, 234, 234);
const MARKER_COLOR: RGBColor = RGBColor(200, 0, 0);

/// A linear plotters coordinate (in transformed units) whose bold and light
/// key points (major ticks / minor grid) are chosen by [`plan_axis`].
#[derive(Debug, Clone)]
struct Axis {
    lo: f64,
    hi: f64,
    major: Vec<f64>,
    minor: Vec<f64>,
}

impl Ranged for Axis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let t = (v - self.lo) / (self.hi - self.lo);
        let len = f64::from(limit.1 - limit.0);
        // Clipped data stays within [0, 1]; clamp anything else far outside.
        let off = (len * t.clamp(-16.0, 17.0)).round();
        if off.is_finite() {
            limit.0 + off as i32
        } else {
            limit.0
        }
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.minor.clone()
        } else {
            self.major.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

// ---------------------------------------------------------------------------
// Validation, font, output
// ---------------------------------------------------------------------------

fn validate(fig: &Figure) -> Result<(), PlotError> {
    if fig.panels.is_empty() {
        return Err(PlotError::EmptyFigure(format!(
            "figure \"{}\" has no panels",
            fig.title
        )));
    }
    let any_point = fig.panels.iter().any(|p| {
        p.series.iter().any(|s| {
            s.points
                .iter()
                .any(|&(x, y)| tf(p.x_scale, x).is_some() && tf(p.y_scale, y).is_some())
        })
    });
    if !any_point {
        return Err(PlotError::EmptyFigure(format!(
            "figure \"{}\" has no finite data point",
            fig.title
        )));
    }
    Ok(())
}

fn figure_size(fig: &Figure) -> Result<(u32, u32), PlotError> {
    let (dw, dh) = default_size(fig.panels.len(), fig.columns);
    let w = if fig.width == 0 { dw } else { fig.width };
    let h = if fig.height == 0 { dh } else { fig.height };
    if w > MAX_SIDE || h > MAX_SIDE || w < 100 || h < 100 {
        return Err(PlotError::Draw(format!(
            "figure size {w}x{h} outside 100..={MAX_SIDE} px"
        )));
    }
    Ok((w, h))
}

fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED
        .get_or_init(|| register_font(FONT_FAMILY, FontStyle::Normal, FONT_BYTES).is_ok());
    if ok {
        Ok(())
    } else {
        Err(PlotError::Draw("the embedded font cannot be parsed".into()))
    }
}

fn render_svg(fig: &Figure, w: u32, h: u32) -> Result<String, PlotError> {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (w, h)).into_drawing_area();
        render(
            &root,
            fig,
            Ctx {
                s: 1.0,
                bitmap: false,
            },
        )
        .map_err(PlotError::Draw)?;
    }
    Ok(out)
}

/// Renders at `SUPERSAMPLE`x and box-filters down to `w` x `h` RGB.
fn render_rgb(fig: &Figure, w: u32, h: u32) -> Result<Vec<u8>, PlotError> {
    let ss = if u64::from(w) * u64::from(h) <= SUPERSAMPLE_MAX_PIXELS {
        SUPERSAMPLE
    } else {
        1
    };
    let (hw, hh) = (w * ss, h * ss);
    let mut big = vec![255u8; hw as usize * hh as usize * 3];
    {
        let root = TextBitmap {
            inner: BitMapBackend::with_buffer(&mut big, (hw, hh)),
            font: embedded_font()?,
        }
        .into_drawing_area();
        render(
            &root,
            fig,
            Ctx {
                s: f64::from(ss),
                bitmap: true,
            },
        )
        .map_err(PlotError::Draw)?;
    }
    if ss == 1 {
        return Ok(big);
    }
    let (w, h, ss) = (w as usize, h as usize, ss as usize);
    let hw = hw as usize;
    let mut small = vec![0u8; w * h * 3];
    let norm = (ss * ss) as u32;
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0u32; 3];
            for dy in 0..ss {
                let row = (y * ss + dy) * hw;
                for dx in 0..ss {
                    let i = (row + x * ss + dx) * 3;
                    for c in 0..3 {
                        acc[c] += u32::from(big[i + c]);
                    }
                }
            }
            let o = (y * w + x) * 3;
            for c in 0..3 {
                small[o + c] = ((acc[c] + norm / 2) / norm) as u8;
            }
        }
    }
    Ok(small)
}

fn embedded_font() -> Result<&'static FontRef<'static>, PlotError> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).ok())
        .as_ref()
        .ok_or_else(|| PlotError::Draw("the embedded font cannot be parsed".into()))
}

/// The bitmap backend with its own text rasteriser. plotters' `ab_glyph`
/// path drops the glyphs' side bearings (uneven letter spacing) and centres
/// text on its em box (text sits too high); this draws each glyph at its
/// true position and puts the baseline where the SVG backend puts it. Text
/// widths equal plotters' estimate (same font, scale and advances), so the
/// layout is unchanged.
struct TextBitmap<'a> {
    inner: BitMapBackend<'a>,
    font: &'static FontRef<'static>,
}

impl DrawingBackend for TextBitmap<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }

    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }

    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }

    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }

    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }

    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }

    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_path(path, style)
    }

    fn draw_circle<S: plotters_backend::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }

    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }

    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn draw_text<TStyle: plotters_backend::BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 || text.is_empty() {
            return Ok(());
        }
        let size = style.size() as f32;
        let font = self.font.as_scaled(PxScale::from(size));
        // Em size as the SVG backend sees it (font-size = size / 1.24).
        let em = size / 1.24;
        let mut glyphs = Vec::with_capacity(text.len());
        let mut x = 0.0f32;
        let mut prev = None;
        for c in text.chars() {
            let id = font.glyph_id(c);
            if let Some(p) = prev {
                x += font.kern(p, id);
            }
            glyphs.push(id.with_scale_and_position(size, ab_glyph::point(x, 0.0)));
            x += font.h_advance(id);
            prev = Some(id);
        }
        let anchor = style.anchor();
        let x0 = match anchor.h_pos {
            HPos::Left => 0.0,
            HPos::Center => -0.5 * x,
            HPos::Right => -x,
        };
        // Same baselines as plotters' SVG backend (dy = 0.76em / 0.5ex / -0.5ex),
        // except that "center" centres the cap height, which suits numbers.
        let baseline = match anchor.v_pos {
            VPos::Top => 0.76 * em,
            VPos::Center => 0.36 * em,
            VPos::Bottom => -0.24 * em,
        };
        let trans = style.transform();
        let mut result = Ok(());
        for g in glyphs {
            let Some(outline) = font.outline_glyph(g) else {
                continue;
            };
            let b = outline.px_bounds();
            outline.draw(|gx, gy, cov| {
                if result.is_err() || cov <= 0.0 {
                    return;
                }
                let dx = (x0 + b.min.x + gx as f32).round() as i32;
                let dy = (baseline + b.min.y + gy as f32).round() as i32;
                let (dx, dy) = trans.transform(dx, dy);
                let c = BackendColor {
                    alpha: color.alpha * f64::from(cov.min(1.0)),
                    rgb: color.rgb,
                };
                result = self.inner.draw_pixel((pos.0 + dx, pos.1 + dy), c);
            });
            result
                .as_ref()
                .map_err(|_| DrawingErrorKind::FontError("glyph drawing failed".into()))?;
        }
        result
    }
}

/// Encodes `rgb` (`w` x `h`, 8-bit RGB) as PNG into `out`, with the encoder
/// and settings plotters' `BitMapBackend` saves with (`image`'s PNG
/// encoder), so a figure's PNG is what it was when plotters wrote it.
fn encode_png(out: &mut impl std::io::Write, rgb: &[u8], w: u32, h: u32) -> std::io::Result<()> {
    use image::ImageEncoder;
    image::codecs::png::PngEncoder::new(out)
        .write_image(rgb, w, h, image::ColorType::Rgb8)
        .map_err(std::io::Error::other)
}

// ---------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------

fn err<E: fmt::Display>(e: E) -> String {
    e.to_string()
}

/// `v` pixels at 1x, scaled by `s` and rounded.
fn px(s: f64, v: f64) -> i32 {
    (v * s).round() as i32
}

fn upx(s: f64, v: f64) -> u32 {
    px(s, v).max(0) as u32
}

fn font(s: f64, pt: f64) -> TextStyle<'static> {
    TextStyle::from((FONT_FAMILY, pt * s).into_font()).color(&BLACK)
}

fn rgb(c: (u8, u8, u8)) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

/// Rendering context: pixel scale and whether the target is the bitmap.
#[derive(Debug, Clone, Copy)]
struct Ctx {
    /// Backend pixels per figure pixel.
    s: f64,
    /// Bitmap backend: thick lines are drawn segment by segment with round
    /// joins (plotters fills a whole thick polyline as one polygon, which
    /// breaks on noisy, self-intersecting data).
    bitmap: bool,
}

fn render<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    fig: &Figure,
    ctx: Ctx,
) -> Result<(), String> {
    let s = ctx.s;
    root.fill(&WHITE).map_err(err)?;
    let mut area = root.clone();
    if !fig.title.is_empty() {
        let (w, _) = root.dim_in_pixel();
        let th = upx(s, FIG_TITLE_PT * 2.0);
        let (top, rest) = root.split_vertically(th);
        let style = font(s, FIG_TITLE_PT).pos(Pos::new(HPos::Center, VPos::Center));
        top.draw_text(
            &fig.title,
            &style,
            (w as i32 / 2, th as i32 / 2 + px(s, 4.0)),
        )
        .map_err(err)?;
        area = rest;
    }
    let cols = fig.columns.clamp(1, fig.panels.len().max(1));
    let rows = fig.panels.len().div_ceil(cols);
    let cells = area.split_evenly((rows, cols));
    // Two layout passes so that panels in one column share the y-label
    // width (their plot areas line up).
    let mut col_area = vec![0u32; cols];
    for (k, (panel, cell)) in fig.panels.iter().zip(cells.iter()).enumerate() {
        let lay = layout_panel(cell, panel, s, None)?;
        col_area[k % cols] = col_area[k % cols].max(lay.y_area);
    }
    for (k, (panel, cell)) in fig.panels.iter().zip(cells.iter()).enumerate() {
        let lay = layout_panel(cell, panel, s, Some(col_area[k % cols]))?;
        draw_panel(cell, panel, &lay, ctx)?;
    }
    root.present().map_err(err)
}

/// A rectangle in transformed coordinates.
#[derive(Debug, Clone, Copy)]
struct Rect {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

/// Everything about a panel that is decided before drawing.
#[derive(Debug)]
struct Layout {
    title_h: u32,
    margins: [u32; 4], // top, right, bottom, left
    x_area: u32,
    y_area: u32,
    rect: Rect,
    /// Data units per backend pixel.
    unit: (f64, f64),
    xplan: AxisPlan,
    yplan: AxisPlan,
    /// Transformed points per series (`None` = gap).
    data: Vec<Vec<Option<(f64, f64)>>>,
    /// Transformed marker positions (`None` = not drawable).
    markers: Vec<Option<(f64, f64)>>,
}

fn layout_panel<DB: DrawingBackend>(
    cell: &DrawingArea<DB, Shift>,
    panel: &Panel,
    s: f64,
    fixed_y_area: Option<u32>,
) -> Result<Layout, String> {
    let tick_font = font(s, TICK_PT);
    let desc_font = font(s, DESC_PT);
    let desc_h = f64::from(cell.estimate_text_size("Ag", &desc_font).map_err(err)?.1);
    let tick_h = f64::from(cell.estimate_text_size("0", &tick_font).map_err(err)?.1);

    let title_h = if panel.title.is_empty() {
        0
    } else {
        upx(s, PANEL_TITLE_PT * 1.8)
    };
    let margins = [
        upx(s, if panel.title.is_empty() { 16.0 } else { 6.0 }),
        upx(s, 30.0),
        upx(s, 6.0),
        upx(s, 6.0),
    ];
    let label_dist = 2.0 * TICK_LEN * s;
    let x_area = (label_dist
        + tick_h
        + if panel.x_label.is_empty() {
            6.0 * s
        } else {
            12.0 * s + desc_h
        })
    .ceil() as u32;

    let data: Vec<Vec<Option<(f64, f64)>>> = panel
        .series
        .iter()
        .map(|ser| {
            ser.points
                .iter()
                .map(|&(x, y)| Some((tf(panel.x_scale, x)?, tf(panel.y_scale, y)?)))
                .collect()
        })
        .collect();
    let markers: Vec<Option<(f64, f64)>> = panel
        .markers
        .iter()
        .map(|m| Some((tf(panel.x_scale, m.x)?, tf(panel.y_scale, m.y)?)))
        .collect();
    let all = || {
        data.iter()
            .flat_map(|d| d.iter().flatten().copied())
            .chain(markers.iter().flatten().copied())
    };
    let pad_x = if panel.equal_aspect { 0.05 } else { 0.0 };
    let mut xr = axis_range(panel.x_scale, panel.x_range, all().map(|p| p.0), pad_x);
    let mut yr = axis_range(panel.y_scale, panel.y_range, all().map(|p| p.1), 0.05);

    let (aw, ah) = cell.dim_in_pixel();
    let ah = ah.saturating_sub(title_h);
    let [m_top, m_right, m_bottom, m_left] = margins;
    let mut y_area = fixed_y_area.unwrap_or(upx(s, 60.0));
    let mut plot = (1.0, 1.0);
    let mut plans = (AxisPlan::default(), AxisPlan::default());
    for _ in 0..4 {
        let pw = f64::from(aw.saturating_sub(m_left + m_right + y_area).max(20));
        let ph = f64::from(ah.saturating_sub(m_top + m_bottom + x_area).max(20));
        plot = (pw, ph);
        if panel.equal_aspect {
            equalize(&mut xr, &mut yr, pw, ph);
        }
        let nx = ((pw / (105.0 * s)) as usize).clamp(3, 10);
        let ny = ((ph / (42.0 * s)) as usize).clamp(3, 9);
        plans = (
            plan_axis(panel.x_scale, xr.0, xr.1, nx),
            plan_axis(panel.y_scale, yr.0, yr.1, ny),
        );
        if fixed_y_area.is_some() {
            break;
        }
        let mut lw = 0.0f64;
        for l in &plans.1.labels {
            lw = lw.max(f64::from(
                cell.estimate_text_size(l, &tick_font).map_err(err)?.0,
            ));
        }
        let desc = if panel.y_label.is_empty() {
            0.0
        } else {
            desc_h + 10.0 * s
        };
        let new_area = (label_dist + lw + desc + 4.0 * s).ceil() as u32;
        if new_area == y_area {
            break;
        }
        y_area = new_area;
    }
    let (xplan, yplan) = plans;
    Ok(Layout {
        title_h,
        margins,
        x_area,
        y_area,
        rect: Rect {
            x0: xr.0,
            x1: xr.1,
            y0: yr.0,
            y1: yr.1,
        },
        unit: ((xr.1 - xr.0) / plot.0, (yr.1 - yr.0) / plot.1),
        xplan,
        yplan,
        data,
        markers,
    })
}

fn draw_panel<DB: DrawingBackend>(
    cell: &DrawingArea<DB, Shift>,
    panel: &Panel,
    lay: &Layout,
    ctx: Ctx,
) -> Result<(), String> {
    let s = ctx.s;
    let mut area = cell.clone();
    if lay.title_h > 0 {
        let (w, _) = cell.dim_in_pixel();
        let (top, rest) = cell.split_vertically(lay.title_h);
        let style = font(s, PANEL_TITLE_PT).pos(Pos::new(HPos::Center, VPos::Center));
        top.draw_text(
            &panel.title,
            &style,
            (w as i32 / 2, lay.title_h as i32 / 2 + px(s, 5.0)),
        )
        .map_err(err)?;
        area = rest;
    }
    let rect = lay.rect;
    let unit = lay.unit;
    let x_spec = Axis {
        lo: rect.x0,
        hi: rect.x1,
        major: lay.xplan.major.clone(),
        minor: lay.xplan.minor.clone(),
    };
    let y_spec = Axis {
        lo: rect.y0,
        hi: rect.y1,
        major: lay.yplan.major.clone(),
        minor: lay.yplan.minor.clone(),
    };
    let [m_top, m_right, m_bottom, m_left] = lay.margins;
    let mut chart = ChartBuilder::on(&area)
        .margin_top(m_top)
        .margin_right(m_right)
        .margin_bottom(m_bottom)
        .margin_left(m_left)
        .x_label_area_size(lay.x_area)
        .y_label_area_size(lay.y_area)
        .build_cartesian_2d(x_spec, y_spec)
        .map_err(err)?;

    let fmt_x = |v: &f64| lay.xplan.label(*v);
    let fmt_y = |v: &f64| lay.yplan.label(*v);
    let thin = upx(s, 1.0);
    chart
        .configure_mesh()
        .x_label_formatter(&fmt_x)
        .y_label_formatter(&fmt_y)
        .x_desc(with_suffix(&panel.x_label, &lay.xplan.suffix))
        .y_desc(with_suffix(&panel.y_label, &lay.yplan.suffix))
        .label_style(font(s, TICK_PT))
        .axis_desc_style(font(s, DESC_PT))
        .bold_line_style(GRID_MAJOR.stroke_width(thin))
        .light_line_style(GRID_MINOR.stroke_width(thin))
        .axis_style(BLACK.stroke_width(thin))
        .set_all_tick_mark_size(px(s, TICK_LEN))
        .draw()
        .map_err(err)?;

    // Series.
    let labelled = panel.series.iter().filter(|x| !x.label.is_empty()).count()
        + panel.bands.iter().filter(|b| !b.label.is_empty()).count();
    let show_legend = labelled >= 1 && panel.series.len() + panel.bands.len() > 1;
    let line_w = upx(s, LINE_W);
    let dash = (DASH * s, DASH_GAP * s);
    let sample_len = px(s, 30.0);

    // Bands, behind everything else.
    for band in &panel.bands {
        let polygon = band_polygon(panel, band, rect);
        if polygon.len() < 3 {
            continue;
        }
        let opacity = band.opacity.clamp(0.0, 1.0);
        let fill = rgb(band.color).mix(opacity).filled();
        let anno = chart
            .draw_series(std::iter::once(Polygon::new(polygon, fill)))
            .map_err(err)?;
        if show_legend && !band.label.is_empty() {
            let half = px(s, 6.0);
            anno.label(band.label.as_str()).legend(move |(x, y)| {
                Rectangle::new([(x, y - half), (x + sample_len, y + half)], fill)
            });
        }
    }

    let mut auto_color = 0usize;
    let mut all_runs: Vec<Vec<(f64, f64)>> = Vec::new();
    for (ser, pts) in panel.series.iter().zip(&lay.data) {
        let color = match ser.color {
            Some(c) => c,
            None => {
                auto_color += 1;
                PALETTE[(auto_color - 1) % PALETTE.len()]
            }
        };
        if let SeriesStyle::Points(shape) = ser.style {
            let inside: Vec<(f64, f64)> = pts
                .iter()
                .flatten()
                .copied()
                .filter(|&(u, v)| {
                    (rect.x0..=rect.x1).contains(&u) && (rect.y0..=rect.y1).contains(&v)
                })
                .collect();
            let point = PointStyle::new(shape, rgb(color), s);
            let anno = chart
                .draw_series(inside.iter().map(|&at| point.at(at)))
                .map_err(err)?;
            if show_legend && !ser.label.is_empty() {
                let centre = sample_len / 2;
                anno.label(ser.label.as_str())
                    .legend(move |(x, y)| point.at((x + centre, y)));
            }
            all_runs.extend(inside.into_iter().map(|p| vec![p]));
            continue;
        }
        let style = rgb(color).stroke_width(line_w);
        let dashes = ser.dashed.then_some(dash);
        let runs = build_runs(pts, rect, unit);
        let anno = chart
            .draw_series(runs.iter().map(|r| Polyline {
                points: r.clone(),
                style,
                dashes,
                segmented: ctx.bitmap,
            }))
            .map_err(err)?;
        if show_legend && !ser.label.is_empty() {
            let bitmap = ctx.bitmap;
            anno.label(ser.label.as_str())
                .legend(move |(x, y)| Polyline {
                    points: vec![(x, y), (x + sample_len, y)],
                    style,
                    dashes,
                    segmented: bitmap,
                });
        }
        all_runs.extend(runs);
    }

    // Markers.
    let arm = px(s, 8.0);
    let marker_style = MARKER_COLOR.stroke_width(upx(s, 2.0));
    let marker_font = font(s, MARKER_PT);
    for (m, pos) in panel.markers.iter().zip(&lay.markers) {
        let Some((u, v)) = *pos else {
            continue;
        };
        if !(rect.x0..=rect.x1).contains(&u) || !(rect.y0..=rect.y1).contains(&v) {
            continue;
        }
        let right_side = (u - rect.x0) / (rect.x1 - rect.x0) > 0.8;
        let (tx, hpos) = if right_side {
            (-arm - px(s, 3.0), HPos::Right)
        } else {
            (arm + px(s, 3.0), HPos::Left)
        };
        let label_style = marker_font.clone().pos(Pos::new(hpos, VPos::Bottom));
        let elem = EmptyElement::at((u, v))
            + PathElement::new(vec![(-arm, 0), (arm, 0)], marker_style)
            + PathElement::new(vec![(0, -arm), (0, arm)], marker_style)
            + Text::new(m.label.clone(), (tx, -px(s, 3.0)), label_style);
        chart.draw_series(std::iter::once(elem)).map_err(err)?;
    }

    // Frame around the plotting area.
    chart
        .plotting_area()
        .draw(&Rectangle::new(
            [(rect.x0, rect.y1), (rect.x1, rect.y0)],
            BLACK.stroke_width(thin),
        ))
        .map_err(err)?;

    if show_legend {
        let legend_font = font(s, LEGEND_PT);
        let mut label_w = 0.0f64;
        let mut n = 0usize;
        let labels = panel
            .series
            .iter()
            .map(|x| &x.label)
            .chain(panel.bands.iter().map(|b| &b.label))
            .filter(|l| !l.is_empty());
        for label in labels {
            n += 1;
            label_w = label_w.max(f64::from(
                area.estimate_text_size(label, &legend_font).map_err(err)?.0,
            ));
        }
        let margin = px(s, 10.0);
        let box_px = (
            label_w + f64::from(sample_len) + 30.0 * s + f64::from(margin),
            n as f64 * LEGEND_PT * 1.4 * s + 16.0 * s + f64::from(margin),
        );
        let points: Vec<(f64, f64)> = lay.markers.iter().flatten().copied().collect();
        let pos = best_legend_corner(&all_runs, &points, rect, unit, box_px);
        chart
            .configure_series_labels()
            .position(pos)
            .margin(margin)
            .legend_area_size(sample_len + px(s, 12.0))
            .label_font(legend_font)
            .background_style(WHITE.mix(0.92))
            .border_style(RGBColor(110, 110, 110).stroke_width(thin))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// The outline of `band` in transformed coordinates: the upper edge
/// forward, the lower edge back, every vertex clamped into `rect` (a band
/// over the x values of its points, so clamping each vertex is its clip
/// but for the slivers where an edge leaves the axes between two x
/// values). Points that are not drawable on the axes' scales are left out.
fn band_polygon(panel: &Panel, band: &Band, rect: Rect) -> Vec<(f64, f64)> {
    let clamp = |u: f64, v: f64| (u.clamp(rect.x0, rect.x1), v.clamp(rect.y0, rect.y1));
    let edge = |ys: &[f64]| -> Vec<(f64, f64)> {
        band.x
            .iter()
            .zip(ys)
            .filter_map(|(&x, &y)| {
                let (u, v) = (tf(panel.x_scale, x)?, tf(panel.y_scale, y)?);
                Some(clamp(u, v))
            })
            .collect()
    };
    let upper = edge(&band.upper);
    let lower = edge(&band.lower);
    if upper.len() != lower.len() {
        // An edge value not drawable (≤ 0 on a log axis): drop the
        // x values where either edge is missing.
        let both: Vec<((f64, f64), (f64, f64))> = band
            .x
            .iter()
            .zip(band.upper.iter().zip(&band.lower))
            .filter_map(|(&x, (&hi, &lo))| {
                let u = tf(panel.x_scale, x)?;
                Some((
                    clamp(u, tf(panel.y_scale, hi)?),
                    clamp(u, tf(panel.y_scale, lo)?),
                ))
            })
            .collect();
        let mut out: Vec<(f64, f64)> = both.iter().map(|p| p.0).collect();
        out.extend(both.iter().rev().map(|p| p.1));
        return out;
    }
    let mut out = upper;
    out.extend(lower.into_iter().rev());
    out
}

/// How a point of a [`SeriesStyle::Points`] series is drawn: its shape,
/// colour and size in backend pixels.
#[derive(Debug, Clone, Copy)]
struct PointStyle {
    shape: PointShape,
    color: RGBColor,
    radius: i32,
    stroke: u32,
}

impl PointStyle {
    /// Radius 4 px at 1x, outlines 1.5 px.
    fn new(shape: PointShape, color: RGBColor, s: f64) -> Self {
        Self {
            shape,
            color,
            radius: px(s, 4.0).max(1),
            stroke: upx(s, 1.5).max(1),
        }
    }

    /// The point at `at` (in the coordinate system it is drawn in).
    fn at<C>(self, at: C) -> PointMark<C> {
        PointMark { at, style: self }
    }
}

/// One point of a [`SeriesStyle::Points`] series, an element of its own
/// (one `<circle>` or `<rect>` in the SVG).
struct PointMark<C> {
    at: C,
    style: PointStyle,
}

impl<'a, C: 'a> PointCollection<'a, C> for &'a PointMark<C> {
    type Point = &'a C;
    type IntoIter = std::iter::Once<&'a C>;
    fn point_iter(self) -> Self::IntoIter {
        std::iter::once(&self.at)
    }
}

impl<C, DB: DrawingBackend> Drawable<DB> for PointMark<C> {
    fn draw<I: Iterator<Item = BackendCoord>>(
        &self,
        mut points: I,
        backend: &mut DB,
        _parent_dim: (u32, u32),
    ) -> Result<(), DrawingErrorKind<DB::ErrorType>> {
        let Some((x, y)) = points.next() else {
            return Ok(());
        };
        let PointStyle {
            shape,
            color,
            radius: r,
            stroke,
        } = self.style;
        match shape {
            PointShape::Circle => backend.draw_circle((x, y), r as u32, &color.filled(), true),
            PointShape::OpenCircle => {
                backend.draw_circle((x, y), r as u32, &color.stroke_width(stroke), false)
            }
            PointShape::Square => {
                backend.draw_rect((x - r, y - r), (x + r, y + r), &color.filled(), true)
            }
        }
    }
}

/// A polyline in any coordinate system, optionally dashed. On the bitmap it
/// is drawn as separate segments with round joins.
struct Polyline<C> {
    points: Vec<C>,
    style: ShapeStyle,
    /// (dash length, gap) in backend pixels.
    dashes: Option<(f64, f64)>,
    segmented: bool,
}

impl<'a, C: 'a> PointCollection<'a, C> for &'a Polyline<C> {
    type Point = &'a C;
    type IntoIter = &'a [C];
    fn point_iter(self) -> &'a [C] {
        &self.points
    }
}

impl<C, DB: DrawingBackend> Drawable<DB> for Polyline<C> {
    fn draw<I: Iterator<Item = BackendCoord>>(
        &self,
        points: I,
        backend: &mut DB,
        _parent_dim: (u32, u32),
    ) -> Result<(), DrawingErrorKind<DB::ErrorType>> {
        let mut pts: Vec<BackendCoord> = points.collect();
        pts.dedup();
        if pts.len() < 2 {
            return Ok(());
        }
        match self.dashes {
            None => self.stroke(&pts, backend),
            Some((on, off)) => {
                for piece in dash_polyline(&pts, on, off) {
                    self.stroke(&piece, backend)?;
                }
                Ok(())
            }
        }
    }
}

impl<C> Polyline<C> {
    fn stroke<DB: DrawingBackend>(
        &self,
        pts: &[BackendCoord],
        backend: &mut DB,
    ) -> Result<(), DrawingErrorKind<DB::ErrorType>> {
        let w = self.style.stroke_width;
        if !self.segmented || w <= 1 {
            return backend.draw_path(pts.iter().copied(), &self.style);
        }
        for seg in pts.windows(2) {
            backend.draw_path(seg.iter().copied(), &self.style)?;
        }
        // Round joins (and caps) hide the notches between segments.
        let r = w / 2;
        if r >= 1 {
            for &p in pts {
                backend.draw_circle(p, r, &self.style, true)?;
            }
        }
        Ok(())
    }
}

/// Cuts a pixel polyline into dashes of length `on` separated by `off`,
/// the pattern running on across vertices.
fn dash_polyline(pts: &[BackendCoord], on: f64, off: f64) -> Vec<Vec<BackendCoord>> {
    let mut out = Vec::new();
    if on <= 0.0 {
        return out;
    }
    let to_i = |p: (f64, f64)| (p.0.round() as i32, p.1.round() as i32);
    let mut drawing = true;
    let mut left = on;
    let mut cur: Vec<BackendCoord> = vec![pts[0]];
    for w in pts.windows(2) {
        let a = (f64::from(w[0].0), f64::from(w[0].1));
        let b = (f64::from(w[1].0), f64::from(w[1].1));
        let len = (b.0 - a.0).hypot(b.1 - a.1);
        let mut t = 0.0;
        while len - t > left {
            t += left;
            let p = to_i((a.0 + (b.0 - a.0) * t / len, a.1 + (b.1 - a.1) * t / len));
            if drawing {
                cur.push(p);
                out.push(std::mem::take(&mut cur));
                left = off.max(0.0);
            } else {
                cur = vec![p];
                left = on;
            }
            drawing = !drawing;
            if left <= 0.0 {
                // No gap: continue drawing.
                drawing = true;
                left = on;
                cur = vec![p];
            }
        }
        left -= len - t;
        if drawing {
            cur.push(w[1]);
        }
    }
    if drawing && cur.len() >= 2 {
        out.push(cur);
    }
    out.retain(|d| d.len() >= 2);
    out
}

fn with_suffix(desc: &str, suffix: &str) -> String {
    if suffix.is_empty() || desc.is_empty() {
        desc.to_string()
    } else {
        format!("{desc}  {suffix}")
    }
}

// ---------------------------------------------------------------------------
// Ranges and ticks
// ---------------------------------------------------------------------------

/// Value -> axis coordinate (log10 for log axes); `None` if not drawable.
fn tf(scale: Scale, v: f64) -> Option<f64> {
    if !v.is_finite() {
        return None;
    }
    match scale {
        Scale::Log => (v > 0.0).then(|| v.log10()),
        Scale::Linear | Scale::Degrees => Some(v),
    }
}

/// Axis range in transformed coordinates.
fn axis_range(
    scale: Scale,
    user: Option<(f64, f64)>,
    values: impl Iterator<Item = f64>,
    pad: f64,
) -> (f64, f64) {
    if let Some((a, b)) = user
        && let (Some(a), Some(b)) = (tf(scale, a), tf(scale, b))
    {
        let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
        return widen_degenerate(scale, lo, hi);
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        return (0.0, 1.0);
    }
    let (lo, hi) = widen_degenerate(scale, lo, hi);
    let span = hi - lo;
    let (mut lo, mut hi) = (lo - pad * span, hi + pad * span);
    if scale != Scale::Log {
        // Ends just short of a round number snap to it (0..199.9 -> 0..200).
        let step = nice_step((hi - lo) / 8.0);
        let (a, b) = ((lo / step).floor() * step, (hi / step).ceil() * step);
        if lo - a <= 0.03 * span {
            lo = a;
        }
        if b - hi <= 0.03 * span {
            hi = b;
        }
    }
    (lo, hi)
}

fn widen_degenerate(scale: Scale, lo: f64, hi: f64) -> (f64, f64) {
    let tol = 1e-12 * lo.abs().max(hi.abs()).max(1e-300);
    if hi - lo > tol {
        return (lo, hi);
    }
    let d = match scale {
        Scale::Log => 0.5,
        _ => {
            if lo.abs() > 0.0 {
                0.1 * lo.abs()
            } else {
                1.0
            }
        }
    };
    (lo - d, hi + d)
}

/// Widens one of the ranges so both axes have the same units per pixel.
fn equalize(xr: &mut (f64, f64), yr: &mut (f64, f64), pw: f64, ph: f64) {
    let ux = (xr.1 - xr.0) / pw;
    let uy = (yr.1 - yr.0) / ph;
    if ux > uy {
        let c = 0.5 * (yr.0 + yr.1);
        let half = 0.5 * ux * ph;
        *yr = (c - half, c + half);
    } else if uy > ux {
        let c = 0.5 * (xr.0 + xr.1);
        let half = 0.5 * uy * pw;
        *xr = (c - half, c + half);
    }
}

/// Ticks of one axis (transformed coordinates) and their labels.
#[derive(Debug, Default, Clone)]
struct AxisPlan {
    major: Vec<f64>,
    minor: Vec<f64>,
    labels: Vec<String>,
    /// Appended to the axis description, e.g. `×10⁻⁹`.
    suffix: String,
}

impl AxisPlan {
    fn label(&self, u: f64) -> String {
        let mut best = None;
        let mut best_d = f64::INFINITY;
        for (m, l) in self.major.iter().zip(&self.labels) {
            let d = (m - u).abs();
            if d < best_d {
                best_d = d;
                best = Some(l);
            }
        }
        best.cloned().unwrap_or_default()
    }
}

fn plan_axis(scale: Scale, lo: f64, hi: f64, max_major: usize) -> AxisPlan {
    match scale {
        Scale::Log => plan_log(lo, hi, max_major),
        Scale::Linear => plan_linear(lo, hi, max_major, false),
        Scale::Degrees => plan_linear(lo, hi, max_major, true),
    }
}

fn nice_step(raw: f64) -> f64 {
    let mag = 10f64.powf(raw.log10().floor());
    let r = raw / mag;
    let m = if r <= 1.0 + 1e-9 {
        1.0
    } else if r <= 2.0 + 1e-9 {
        2.0
    } else if r <= 5.0 + 1e-9 {
        5.0
    } else {
        10.0
    };
    m * mag
}

fn degree_step(raw: f64) -> f64 {
    const STEPS: [f64; 11] = [
        1.0, 2.0, 5.0, 10.0, 15.0, 30.0, 45.0, 90.0, 180.0, 360.0, 720.0,
    ];
    if raw < 1.0 {
        return nice_step(raw);
    }
    STEPS
        .iter()
        .copied()
        .find(|&c| c >= raw - 1e-9)
        .unwrap_or_else(|| 360.0 * nice_step(raw / 360.0))
}

fn ticks(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last)
        .map(|k| {
            let v = k as f64 * step;
            if v.abs() < step * 1e-9 { 0.0 } else { v }
        })
        .collect()
}

fn plan_linear(lo: f64, hi: f64, max_major: usize, degrees: bool) -> AxisPlan {
    let raw = (hi - lo) / max_major.max(1) as f64;
    let step = if degrees {
        degree_step(raw)
    } else {
        nice_step(raw)
    };
    let major = ticks(lo, hi, step);
    // Engineering exponent for very large / small numbers.
    let m = lo.abs().max(hi.abs());
    let exp = if !degrees && m > 0.0 && !(1e-3..1e5).contains(&m) {
        (3.0 * (m.log10() / 3.0).floor()) as i32
    } else {
        0
    };
    let scale = 10f64.powi(exp);
    let decimals = (-(step / scale).log10().floor()).max(0.0) as usize;
    let labels = major
        .iter()
        .map(|&v| fmt_fixed(v / scale, decimals))
        .collect();
    let suffix = if exp == 0 {
        String::new()
    } else {
        format!("×10{}", superscript(exp))
    };
    AxisPlan {
        major,
        minor: Vec::new(),
        labels,
        suffix,
    }
}

fn plan_log(lo: f64, hi: f64, max_major: usize) -> AxisPlan {
    let eps = 1e-9;
    let d0 = (lo - eps).ceil() as i32;
    let d1 = (hi + eps).floor() as i32;
    let n_dec = d1 - d0 + 1;
    let mut minor = Vec::new();
    let inside = |u: f64| u >= lo - eps && u <= hi + eps;
    if n_dec >= 2 {
        let stride = (n_dec as usize).div_ceil(max_major.max(1)).max(1) as i32;
        let mut decades: Vec<i32> = (d0..=d1).filter(|d| d.rem_euclid(stride) == 0).collect();
        if decades.len() < 2 {
            decades = (d0..=d1).step_by(stride as usize).collect();
        }
        let major = decades.iter().map(|&d| f64::from(d)).collect();
        if stride == 1 {
            if hi - lo <= 40.0 {
                for d in (lo.floor() as i32)..=(hi.ceil() as i32) {
                    for k in 2..=9 {
                        let u = f64::from(d) + f64::from(k).log10();
                        if inside(u) {
                            minor.push(u);
                        }
                    }
                }
            }
        } else {
            minor = (d0..=d1)
                .filter(|d| !decades.contains(d))
                .map(f64::from)
                .collect();
        }
        let compact = decades.iter().all(|d| (-3..=11).contains(d));
        let labels = decades.iter().map(|&d| log_label(1, d, compact)).collect();
        return AxisPlan {
            major,
            minor,
            labels,
            suffix: String::new(),
        };
    }
    // Less than two decades: label mantissas.
    let sets: [&[i32]; 3] = [&[1, 2, 5], &[1, 2, 3, 5], &[1, 2, 3, 4, 5, 6, 7, 8, 9]];
    let mut chosen: Vec<(i32, i32)> = Vec::new();
    for set in sets {
        chosen.clear();
        for d in (lo.floor() as i32)..=(hi.ceil() as i32) {
            for &m in set {
                if inside(f64::from(d) + f64::from(m).log10()) {
                    chosen.push((m, d));
                }
            }
        }
        if chosen.len() >= 3 {
            break;
        }
    }
    if chosen.len() < 2 {
        // Very narrow: fall back to linear ticks of the values.
        let (a, b) = (10f64.powf(lo), 10f64.powf(hi));
        let lin = plan_linear(a, b, max_major.min(5), false);
        let mut p = AxisPlan::default();
        for (v, l) in lin.major.iter().zip(lin.labels) {
            if *v > 0.0 {
                p.major.push(v.log10());
                p.labels.push(l);
            }
        }
        p.suffix = lin.suffix;
        return p;
    }
    let compact = chosen.iter().all(|(_, d)| (-3..=11).contains(d));
    for d in (lo.floor() as i32)..=(hi.ceil() as i32) {
        for k in 1..=9 {
            let u = f64::from(d) + f64::from(k).log10();
            if inside(u) && !chosen.contains(&(k, d)) {
                minor.push(u);
            }
        }
    }
    let labels = chosen
        .iter()
        .map(|&(m, d)| log_label(m, d, compact))
        .collect();
    let major = chosen
        .iter()
        .map(|&(m, d)| f64::from(d) + f64::from(m).log10())
        .collect();
    AxisPlan {
        major,
        minor,
        labels,
        suffix: String::new(),
    }
}

/// Label of `m × 10^d` (m in 1..=9).
fn log_label(m: i32, d: i32, compact: bool) -> String {
    if compact {
        let (unit, e) = match d {
            i32::MIN..=2 => ("", d),
            3..=5 => ("k", d - 3),
            6..=8 => ("M", d - 6),
            _ => ("G", d - 9),
        };
        if e >= 0 {
            format!("{}{unit}", i64::from(m) * 10i64.pow(e as u32))
        } else {
            format!("{:.*}{unit}", (-e) as usize, f64::from(m) * 10f64.powi(e))
        }
    } else if m == 1 {
        format!("10{}", superscript(d))
    } else {
        format!("{m}×10{}", superscript(d))
    }
}

fn superscript(n: i32) -> String {
    n.to_string()
        .chars()
        .map(|c| match c {
            '-' => '⁻',
            '0' => '⁰',
            '1' => '¹',
            '2' => '²',
            '3' => '³',
            '4' => '⁴',
            '5' => '⁵',
            '6' => '⁶',
            '7' => '⁷',
            '8' => '⁸',
            '9' => '⁹',
            other => other,
        })
        .collect()
}

/// Fixed-point number with a typographic minus sign and no "-0".
fn fmt_fixed(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    let is_zero = s
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.');
    if is_zero {
        s.trim_start_matches('-').to_string()
    } else if let Some(rest) = s.strip_prefix('-') {
        format!("−{rest}")
    } else {
        s
    }
}

// ---------------------------------------------------------------------------
// Line preparation: split, clip, decimate
// ---------------------------------------------------------------------------

/// Splits a transformed series at gaps, clips it to `rect` and decimates it
/// to a few points per pixel (`unit` = data units per pixel).
fn build_runs(pts: &[Option<(f64, f64)>], rect: Rect, unit: (f64, f64)) -> Vec<Vec<(f64, f64)>> {
    let mut runs = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    let flush = |cur: &mut Vec<(f64, f64)>, runs: &mut Vec<Vec<(f64, f64)>>| {
        if cur.len() >= 2 {
            runs.push(decimate(std::mem::take(cur), unit));
        } else {
            cur.clear();
        }
    };
    let mut prev: Option<(f64, f64)> = None;
    for p in pts {
        match (prev, *p) {
            (_, None) => {
                flush(&mut cur, &mut runs);
                prev = None;
            }
            (None, Some(q)) => {
                prev = Some(q);
            }
            (Some(a), Some(b)) => {
                match clip_segment(a, b, rect) {
                    None => flush(&mut cur, &mut runs),
                    Some((c, d)) => {
                        if c != a {
                            flush(&mut cur, &mut runs);
                        }
                        if cur.is_empty() {
                            cur.push(c);
                        }
                        cur.push(d);
                        if d != b {
                            flush(&mut cur, &mut runs);
                        }
                    }
                }
                prev = Some(b);
            }
        }
    }
    flush(&mut cur, &mut runs);
    runs
}

/// Liang–Barsky clipping of segment `a`-`b` to `r`.
#[allow(clippy::type_complexity)]
fn clip_segment(a: (f64, f64), b: (f64, f64), r: Rect) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - r.x0),
        (dx, r.x1 - a.0),
        (-dy, a.1 - r.y0),
        (dy, r.y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                if t > t1 {
                    return None;
                }
                t0 = t0.max(t);
            } else {
                if t < t0 {
                    return None;
                }
                t1 = t1.min(t);
            }
        }
    }
    let c = if t0 > 0.0 {
        (a.0 + t0 * dx, a.1 + t0 * dy)
    } else {
        a
    };
    let d = if t1 < 1.0 {
        (a.0 + t1 * dx, a.1 + t1 * dy)
    } else {
        b
    };
    Some((c, d))
}

/// Reduces a polyline without visible change: for x-monotonic data keeps the
/// first/min/max/last point of each pixel column, then drops points closer
/// than half a pixel to the last kept one.
fn decimate(run: Vec<(f64, f64)>, unit: (f64, f64)) -> Vec<(f64, f64)> {
    let (ux, uy) = (unit.0.max(f64::MIN_POSITIVE), unit.1.max(f64::MIN_POSITIVE));
    let monotonic =
        run.windows(2).all(|w| w[1].0 >= w[0].0) || run.windows(2).all(|w| w[1].0 <= w[0].0);
    let run = if monotonic && run.len() > 64 {
        let mut out = Vec::with_capacity(run.len().min(8192));
        let col = |x: f64| (x / ux).floor() as i64;
        let mut i = 0;
        while i < run.len() {
            let c = col(run[i].0);
            let mut j = i;
            let (mut imin, mut imax) = (i, i);
            while j < run.len() && col(run[j].0) == c {
                if run[j].1 < run[imin].1 {
                    imin = j;
                }
                if run[j].1 > run[imax].1 {
                    imax = j;
                }
                j += 1;
            }
            let mut idx = [i, imin, imax, j - 1];
            idx.sort_unstable();
            let mut last = usize::MAX;
            for k in idx {
                if k != last {
                    out.push(run[k]);
                    last = k;
                }
            }
            i = j;
        }
        out
    } else {
        run
    };
    let mut out = Vec::with_capacity(run.len());
    let n = run.len();
    for (k, &p) in run.iter().enumerate() {
        match out.last() {
            Some(&(lx, ly)) if k + 1 < n => {
                let (dx, dy): (f64, f64) = ((p.0 - lx) / ux, (p.1 - ly) / uy);
                if dx.abs() >= 0.5 || dy.abs() >= 0.5 {
                    out.push(p);
                }
            }
            _ => out.push(p),
        }
    }
    out
}

/// The legend corner covering the fewest data points.
fn best_legend_corner(
    runs: &[Vec<(f64, f64)>],
    markers: &[(f64, f64)],
    r: Rect,
    unit: (f64, f64),
    box_px: (f64, f64),
) -> SeriesLabelPosition {
    let (bw, bh) = (box_px.0 * unit.0, box_px.1 * unit.1);
    let corners = [
        (
            SeriesLabelPosition::UpperRight,
            r.x1 - bw,
            r.x1,
            r.y1 - bh,
            r.y1,
        ),
        (
            SeriesLabelPosition::UpperLeft,
            r.x0,
            r.x0 + bw,
            r.y1 - bh,
            r.y1,
        ),
        (
            SeriesLabelPosition::LowerRight,
            r.x1 - bw,
            r.x1,
            r.y0,
            r.y0 + bh,
        ),
        (
            SeriesLabelPosition::LowerLeft,
            r.x0,
            r.x0 + bw,
            r.y0,
            r.y0 + bh,
        ),
    ];
    let mut counts = [0usize; 4];
    let mut count = |x: f64, y: f64, w: usize| {
        for (k, c) in corners.iter().enumerate() {
            if x >= c.1 && x <= c.2 && y >= c.3 && y <= c.4 {
                counts[k] += w;
            }
        }
    };
    for run in runs {
        for seg in run.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let len_px = ((b.0 - a.0) / unit.0).hypot((b.1 - a.1) / unit.1);
            let k = (len_px / 8.0).ceil().clamp(1.0, 200.0) as usize;
            for i in 0..k {
                let t = i as f64 / k as f64;
                count(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), 1);
            }
        }
        if let Some(&(x, y)) = run.last() {
            count(x, y, 1);
        }
    }
    for &(x, y) in markers {
        count(x, y, 1000);
    }
    let mut best = 0;
    for k in 1..4 {
        if counts[k] < counts[best] {
            best = k;
        }
    }
    corners[best].0.clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unwraps_phase() {
        // A pure delay: phase decreases linearly past -180 degrees.
        let h: Vec<Complex64> = (0..100)
            .map(|k| Complex64::from_polar(1.0, -0.1 * f64::from(k)))
            .collect();
        let p = unwrap_phase_deg(&h);
        for (k, v) in p.iter().enumerate() {
            assert!((v - (-0.1 * k as f64).to_degrees()).abs() < 1e-9);
        }
    }

    #[test]
    fn log_ticks_are_decades() {
        let p = plan_log(-1.0, 4.0, 10);
        assert_eq!(p.labels, ["0.1", "1", "10", "100", "1k", "10k"]);
        assert_eq!(p.minor.len(), 5 * 8);
        let p = plan_log(-12.0, -6.0, 10);
        assert_eq!(p.labels[0], "10⁻¹²");
        let p = plan_log(-24.0, 0.0, 8);
        assert!(p.major.len() <= 9 && p.major.len() >= 2);
        // Narrow range: mantissa labels.
        let p = plan_log(20f64.log10(), 80f64.log10(), 8);
        assert!(p.labels.contains(&"50".to_string()), "{:?}", p.labels);
    }

    #[test]
    fn linear_ticks() {
        let p = plan_linear(-85.0, 25.0, 7, false);
        assert!(p.labels.contains(&"−80".to_string()), "{:?}", p.labels);
        let p = plan_linear(-190.0, 10.0, 7, true);
        assert!(p.major.contains(&-180.0) && p.major.contains(&-90.0));
        let p = plan_linear(0.0, 3e-9, 6, false);
        assert_eq!(p.suffix, "×10⁻⁹");
        assert_eq!(fmt_fixed(-0.0001, 2), "0.00");
    }

    #[test]
    fn clipping_and_decimation() {
        let r = Rect {
            x0: 0.0,
            x1: 1.0,
            y0: 0.0,
            y1: 1.0,
        };
        assert!(clip_segment((-1.0, 2.0), (-0.5, 3.0), r).is_none());
        let (c, d) = clip_segment((-1.0, 0.5), (2.0, 0.5), r).unwrap();
        assert_eq!((c, d), ((0.0, 0.5), (1.0, 0.5)));
        let pts: Vec<Option<(f64, f64)>> = (0..100_000)
            .map(|k| {
                let x = f64::from(k) / 100_000.0;
                Some((x, 0.5 + 0.4 * (x * 500.0).sin()))
            })
            .collect();
        let runs = build_runs(&pts, r, (1.0 / 1000.0, 1.0 / 500.0));
        let n: usize = runs.iter().map(Vec::len).sum();
        assert!(n < 5000, "{n}");
        // Gaps split runs.
        let gap = vec![
            Some((0.1, 0.1)),
            Some((0.2, 0.2)),
            None,
            Some((0.3, 0.3)),
            Some((0.4, 0.4)),
        ];
        assert_eq!(build_runs(&gap, r, (1e-3, 1e-3)).len(), 2);
    }

    #[test]
    fn font_has_every_glyph_we_emit() {
        let f = embedded_font().unwrap();
        for c in "−×⁰¹²³⁴⁵⁶⁷⁸⁹⁻°ωµ".chars() {
            assert_ne!(f.glyph_id(c).0, 0, "missing glyph {c}");
        }
    }
}
