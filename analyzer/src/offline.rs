//! The offline commands on recorded data: `analyzer psd` (Welch PSD, CPSD,
//! rms and the largest lines of one column) and `analyzer frf` (T and S of
//! an identification recording with coherence, and the plant estimate
//! against the model).
//!
//! Every function here returns an [`OfflineError`] for bad input (the
//! command exits 2); a report that is computed but must not be trusted (a
//! saturated identification run) says so in [`FrfReport::refusal`] (exit 1).

use control::analysis::DiscreteLoop;
use control::loop_controller::Mode;
use control::{Complex64, DiscreteController, Settings};
use plot::{self, Figure, Panel, Scale, Series};
use recfile::recording::{FLAG_OUT_OF_RANGE, FLAG_SATURATED, FLAG_TRIPPED};
use recfile::{Column, Recording};
use serde::Serialize;
use spectra::frf::{self, Frf};
use spectra::{self, Psd, SpectralLine, WelchConfig, Window};
use std::path::{Path, PathBuf};

/// Bad input of an offline command (exit status 2).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct OfflineError(pub String);

fn bad(message: impl Into<String>) -> OfflineError {
    OfflineError(message.into())
}

impl From<recfile::RecfileError> for OfflineError {
    fn from(e: recfile::RecfileError) -> Self {
        bad(e.to_string())
    }
}

/// The unit of a column from its name's suffix (`_um` → µm, `_a` → A,
/// `_s` → s), or "unit".
pub fn unit_of(column: &str) -> &'static str {
    if column.ends_with("_um") {
        "µm"
    } else if column.ends_with("_a") {
        "A"
    } else if column.ends_with("_s") {
        "s"
    } else {
        "unit"
    }
}

/// The default segment length: the largest power of two that gives at
/// least 8 segments at the chosen overlap and a resolution no finer than
/// 1 Hz (nperseg ≤ f_s), at least 16 samples and at most the signal.
pub fn default_nperseg(len: usize, fs_hz: f64, overlap: f64) -> usize {
    let by_segments = len as f64 / (1.0 + 7.0 * (1.0 - overlap));
    let limit = by_segments.min(fs_hz).max(16.0).min(len as f64);
    let mut n = 1usize;
    while ((n * 2) as f64) <= limit {
        n *= 2;
    }
    n.max(2)
}

/// What `analyzer psd` is asked.
#[derive(Clone, Debug, PartialEq)]
pub struct PsdRequest {
    /// The file.
    pub input: PathBuf,
    /// Sample rate (Hz).
    pub fs_hz: f64,
    /// Column name; `None` for the file's default.
    pub column: Option<String>,
    /// Segment length; `None` for [`default_nperseg`].
    pub nperseg: Option<usize>,
    /// Segment window.
    pub window: Window,
    /// Overlap as a fraction of a segment, in [0, 1).
    pub overlap: f64,
}

/// The result of `analyzer psd`.
#[derive(Clone, Debug, PartialEq)]
pub struct PsdReport {
    /// The file.
    pub input: PathBuf,
    /// The column analysed.
    pub column: String,
    /// Its unit.
    pub unit: &'static str,
    /// Samples in the column.
    pub samples: usize,
    /// The Welch estimate.
    pub psd: Psd,
    /// `cumsum(psd) · Δf` (unit²).
    pub cpsd: Vec<f64>,
    /// √ of the integrated PSD (unit).
    pub rms: f64,
    /// rms of the mean-removed samples (unit), for comparison.
    pub time_rms: f64,
    /// The largest lines (≥ 10 dB above the local floor).
    pub lines: Vec<SpectralLine>,
}

/// `analyzer psd --json`: exactly these keys.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PsdJson<'a> {
    /// f_s (Hz).
    pub fs_hz: f64,
    /// Segment length.
    pub nperseg: usize,
    /// Window name (scipy's).
    pub window: &'static str,
    /// Bin frequencies (Hz).
    pub f: &'a [f64],
    /// PSD (unit²/Hz).
    pub psd: &'a [f64],
    /// Cumulative PSD (unit²).
    pub cpsd: &'a [f64],
    /// rms (unit).
    pub rms: f64,
}

/// Runs `analyzer psd`.
pub fn psd(request: &PsdRequest) -> Result<PsdReport, OfflineError> {
    if !(request.fs_hz.is_finite() && request.fs_hz > 0.0) {
        return Err(bad(format!(
            "--fs: the sample rate must be a finite number > 0 Hz (got {})",
            request.fs_hz
        )));
    }
    if !(request.overlap.is_finite() && (0.0..1.0).contains(&request.overlap)) {
        return Err(bad(format!(
            "--overlap: the overlap is a fraction of a segment in [0, 1) (got {})",
            request.overlap
        )));
    }
    let table = recfile::read(&request.input)?;
    let Some(column) = request
        .column
        .clone()
        .or_else(|| table.default_column().map(str::to_owned))
    else {
        return Err(bad(format!(
            "{}: which column? the file has {}: name one with --column",
            request.input.display(),
            table.value_names().join(", ")
        )));
    };
    let x = table
        .values(&column)
        .map_err(|e| bad(format!("--column: {e}")))?;
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "{}: row {} of column `{column}` is not a finite number ({})",
            request.input.display(),
            i + 1,
            x[i]
        )));
    }
    let nperseg = match request.nperseg {
        Some(n) if n < 2 => {
            return Err(bad(format!(
                "--nperseg: a segment needs at least 2 samples (got {n})"
            )));
        }
        Some(n) if n > x.len() => {
            return Err(bad(format!(
                "--nperseg: {n} samples is longer than the signal ({} samples in column `{column}` of {})",
                x.len(),
                request.input.display()
            )));
        }
        Some(n) => n,
        None if x.len() < 2 => {
            return Err(bad(format!(
                "{}: column `{column}` has {} sample(s), too few for a spectrum",
                request.input.display(),
                x.len()
            )));
        }
        None => default_nperseg(x.len(), request.fs_hz, request.overlap),
    };
    let config = WelchConfig::new(request.fs_hz, nperseg, request.window)
        .with_overlap_fraction(request.overlap);
    let psd = spectra::welch(&x, &config).map_err(|e| bad(e.to_string()))?;
    let cpsd = psd.cumulative();
    let rms = cpsd.last().copied().unwrap_or(0.0).sqrt();
    let lines = psd.largest_lines(5, 10.0);
    Ok(PsdReport {
        input: request.input.clone(),
        unit: unit_of(&column),
        column,
        samples: x.len(),
        time_rms: spectra::rms_detrended(&x),
        psd,
        cpsd,
        rms,
        lines,
    })
}

impl PsdReport {
    /// The `--json` object.
    pub fn json(&self) -> PsdJson<'_> {
        PsdJson {
            fs_hz: self.psd.config.fs_hz,
            nperseg: self.psd.config.nperseg,
            window: self.psd.config.window.name(),
            f: &self.psd.f_hz,
            psd: &self.psd.psd,
            cpsd: &self.cpsd,
            rms: self.rms,
        }
    }

    /// The text summary.
    pub fn render_text(&self) -> String {
        use std::fmt::Write as _;
        let c = &self.psd.config;
        let u = self.unit;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: column {}, {} samples ({:.3} s at {} Hz)",
            self.input.display(),
            self.column,
            self.samples,
            self.samples as f64 / c.fs_hz,
            c.fs_hz
        );
        let _ = writeln!(
            s,
            "Welch: {} window, nperseg {} (Δf {:.4} Hz), overlap {}, {} segments",
            c.window,
            c.nperseg,
            c.df_hz(),
            c.noverlap,
            self.psd.segments
        );
        let _ = writeln!(
            s,
            "rms {} {u} (integrated PSD); {} {u} in the time domain (mean removed)",
            sig(self.rms),
            sig(self.time_rms)
        );
        if self.lines.is_empty() {
            let _ = writeln!(s, "no line stands 10 dB above the local floor");
        } else {
            let _ = writeln!(s, "largest lines:");
            let _ = writeln!(
                s,
                "  {:>10}  {:>14}  {:>12}  {:>9}",
                "f (Hz)",
                format!("PSD ({u}²/Hz)"),
                format!("rms ({u})"),
                "above floor"
            );
            for l in &self.lines {
                let _ = writeln!(
                    s,
                    "  {:>10.2}  {:>14.4e}  {:>12}  {:>6.1} dB",
                    l.f_hz,
                    l.psd,
                    sig(l.rms),
                    l.prominence_db
                );
            }
        }
        s
    }

    /// PSD and CPSD panels on log axes (as Fig. 5c/d and 10c/d).
    pub fn figure(&self) -> Figure {
        let u = self.unit;
        let points = |values: &[f64]| -> Vec<(f64, f64)> {
            self.psd
                .f_hz
                .iter()
                .zip(values)
                .skip(1)
                .map(|(&f, &v)| (f, v))
                .collect()
        };
        let mut psd_panel = Panel::new(
            "(c) power spectral density",
            "Frequency (Hz)",
            format!("PSD ({u}²/Hz)"),
        );
        psd_panel.x_scale = Scale::Log;
        psd_panel.y_scale = Scale::Log;
        psd_panel.series.push(
            Series::new(self.column.clone(), points(&self.psd.psd)).with_color((31, 119, 180)),
        );
        let mut cpsd_panel = Panel::new(
            format!(
                "(d) cumulative power spectral density — rms {} {u}",
                sig(self.rms)
            ),
            "Frequency (Hz)",
            format!("CPSD ({u}²)"),
        );
        cpsd_panel.x_scale = Scale::Log;
        cpsd_panel.y_scale = Scale::Log;
        cpsd_panel.series.push(
            Series::new(
                format!("{} (rms {} {u})", self.column, sig(self.rms)),
                points(&self.cpsd),
            )
            .with_color((31, 119, 180)),
        );
        let c = &self.psd.config;
        Figure::new(
            format!(
                "{} — {}, Welch {} {} / {}",
                self.input
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                self.column,
                c.window,
                c.nperseg,
                c.noverlap
            ),
            vec![psd_panel, cpsd_panel],
            1,
        )
    }
}

/// Four significant digits.
fn sig(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
    if digits > 8 {
        format!("{v:.4e}")
    } else {
        format!("{v:.digits$}")
    }
}

/// Writes `figure` as `FILE.png` and `FILE.svg` for `--plot FILE.png`.
pub fn write_plot(figure: &Figure, path: &Path) -> Result<Vec<PathBuf>, OfflineError> {
    let is_png = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    let stem = path.file_stem().and_then(|s| s.to_str());
    let (true, Some(stem)) = (is_png, stem) else {
        return Err(bad(format!(
            "--plot {}: expected a file name ending in .png (an .svg is written beside it)",
            path.display()
        )));
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    plot::write_figure(figure, &dir, stem).map_err(|e| bad(format!("--plot: {e}")))
}

// ---------------------------------------------------------------------------
// analyzer frf
// ---------------------------------------------------------------------------

/// The four controllers by the names users type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum ControllerName {
    /// Identification PID (f_c = 60 Hz).
    #[serde(rename = "C_60")]
    C60,
    /// Vibration-analysis PID (f_c = 30 Hz).
    #[serde(rename = "C_30")]
    C30,
    /// Tracking, PID with notches.
    #[serde(rename = "C_m")]
    Cm,
    /// Tracking with peak filters.
    #[serde(rename = "C_mp")]
    Cmp,
}

impl ControllerName {
    /// Every controller.
    pub const ALL: [Self; 4] = [Self::C60, Self::C30, Self::Cm, Self::Cmp];

    /// The name (`C_60`, `C_30`, `C_m`, `C_mp`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::C60 => "C_60",
            Self::C30 => "C_30",
            Self::Cm => "C_m",
            Self::Cmp => "C_mp",
        }
    }

    /// Parses a name (case-insensitive, `C60` accepted for `C_60`).
    pub fn parse(name: &str) -> Option<Self> {
        let n = name.to_ascii_lowercase().replace('_', "");
        Self::ALL
            .into_iter()
            .find(|c| c.as_str().to_ascii_lowercase().replace('_', "") == n)
    }

    /// The controller a loop mode runs.
    pub fn of_mode(mode: Mode) -> Option<Self> {
        match mode {
            Mode::Off => None,
            Mode::Identify => Some(Self::C60),
            Mode::Analyze => Some(Self::C30),
            Mode::Track => Some(Self::Cm),
            Mode::TrackPeaks => Some(Self::Cmp),
        }
    }

    fn discrete(
        self,
        set: &control::config::ControllerSet<DiscreteController>,
    ) -> &DiscreteController {
        match self {
            Self::C60 => &set.c_60,
            Self::C30 => &set.c_30,
            Self::Cm => &set.c_m,
            Self::Cmp => &set.c_mp,
        }
    }
}

/// The band over which P̂ is compared with the model (Hz), Sec. III-B's
/// "plant dynamics above 200 Hz" up to the top of the paper's Fig. 4 lines.
pub const PLANT_BAND_HZ: (f64, f64) = (200.0, 5000.0);

/// What `analyzer frf` is asked.
#[derive(Clone, Debug, PartialEq)]
pub struct FrfRequest {
    /// The recording.
    pub input: PathBuf,
    /// Sample rate; `None` to take it from the `time_s` column.
    pub fs_hz: Option<f64>,
    /// Controller; `None` to take it from the recording's mode.
    pub controller: Option<ControllerName>,
    /// Segment length for a non-periodic excitation (`None`: 4096 or the
    /// largest power of two giving 8 segments).
    pub nperseg: Option<usize>,
    /// Samples to drop at the start of the analysed run (`None`: one
    /// period of a periodic excitation, else none).
    pub skip: Option<usize>,
}

/// The estimate at one excited line.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FrfLine {
    /// Frequency (Hz).
    pub f_hz: f64,
    /// |T̂| (dB), T = y/r.
    pub t_db: f64,
    /// ∠T̂ (deg).
    pub t_deg: f64,
    /// |Ŝ| (dB), S = e/r = 1 − T.
    pub s_db: f64,
    /// ∠Ŝ (deg).
    pub s_deg: f64,
    /// Magnitude-squared coherence r → y.
    pub coherence: f64,
    /// Normalised random error of |T̂| (relative; also the phase's, rad).
    pub random_error: f64,
    /// The model's T of the sampled loop (dB), when the controller is known.
    pub t_model_db: Option<f64>,
    /// The model's ∠T (deg).
    pub t_model_deg: Option<f64>,
    /// |P̂| = |z T / (C (1 − T))| (dB, µm/A), the plant without the
    /// computation delay.
    pub p_db: Option<f64>,
    /// ∠P̂ (deg).
    pub p_deg: Option<f64>,
    /// The model's |P_zoh| (dB, µm/A).
    pub p_model_db: Option<f64>,
    /// The model's ∠P_zoh (deg).
    pub p_model_deg: Option<f64>,
    /// 20 log10 |P̂ / P_zoh| (dB).
    pub p_dev_db: Option<f64>,
    /// ∠(P̂ / P_zoh) (deg).
    pub p_dev_deg: Option<f64>,
}

/// The largest deviation of P̂ from the model over [`PLANT_BAND_HZ`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PlantDeviation {
    /// The band (Hz).
    pub band_hz: (f64, f64),
    /// Lines in the band.
    pub lines: usize,
    /// max |20 log10 |P̂/P|| (dB).
    pub max_abs_db: f64,
    /// Where.
    pub max_abs_db_at_hz: f64,
    /// max |∠(P̂/P)| (deg).
    pub max_abs_deg: f64,
    /// Where.
    pub max_abs_deg_at_hz: f64,
}

/// The result of `analyzer frf`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrfReport {
    /// The recording.
    pub input: PathBuf,
    /// Sample rate used (Hz).
    pub fs_hz: f64,
    /// Where it came from: `--fs` or `time_s`.
    pub fs_source: &'static str,
    /// The mode of the analysed run (name), if the recording has one.
    pub mode: Option<&'static str>,
    /// The controller used for P̂ and the model.
    pub controller: Option<ControllerName>,
    /// First and one-past-last row analysed (0-based, after the skip).
    pub rows: (usize, usize),
    /// Rows skipped at the start of the run (transient).
    pub skip: usize,
    /// The excitation's period (samples) when periodic.
    pub period: Option<usize>,
    /// Segment length.
    pub nperseg: usize,
    /// Overlap (samples).
    pub noverlap: usize,
    /// Window.
    pub window: &'static str,
    /// Segments averaged.
    pub segments: usize,
    /// The estimate at every excited line.
    pub lines: Vec<FrfLine>,
    /// P̂ against the model, when the controller is known and lines fall in
    /// the band.
    pub plant_deviation: Option<PlantDeviation>,
    /// Rows of the analysed run with the saturated or out-of-range flag.
    pub flagged_rows: usize,
    /// Why the estimate must not be trusted (exit 1), if so.
    pub refusal: Option<String>,
    /// Notes for the user.
    pub warnings: Vec<String>,
}

/// The sample rate from a `time_s` column: 1 / (median spacing), rounded to
/// a whole number of mHz when it is one to 1e-9.
fn fs_from_time(time: &[f64]) -> Option<f64> {
    let mut dt: Vec<f64> = time.windows(2).map(|w| w[1] - w[0]).collect();
    if dt.is_empty() {
        return None;
    }
    dt.sort_by(f64::total_cmp);
    let median = dt[dt.len() / 2];
    if !(median.is_finite() && median > 0.0) {
        return None;
    }
    let fs = 1.0 / median;
    let rounded = (fs * 1e3).round() / 1e3;
    Some(if (fs / rounded - 1.0).abs() < 1e-9 {
        rounded
    } else {
        fs
    })
}

/// The longest run of consecutive rows in one closed-loop mode:
/// `(start, end, mode)`.
fn longest_mode_run(modes: &[f64]) -> Option<(usize, usize, f64)> {
    let mut best: Option<(usize, usize, f64)> = None;
    let mut start = 0;
    for i in 1..=modes.len() {
        if i == modes.len() || modes[i] != modes[start] {
            let m = modes[start];
            if m != f64::from(Mode::Off.as_u32()) && best.is_none_or(|(s, e, _)| i - start > e - s)
            {
                best = Some((start, i, m));
            }
            start = i;
        }
    }
    best
}

/// Runs `analyzer frf` on a recording with the settings of `--config`.
pub fn frf(request: &FrfRequest, settings: &Settings) -> Result<FrfReport, OfflineError> {
    let input = &request.input;
    let rec = Recording::from_table(recfile::read(input)?)
        .map_err(|e| bad(format!("{e}; frf needs a recording")))?;
    let mut warnings = Vec::new();

    // The run to analyse.
    let modes = rec.column(Column::Mode);
    let (start, end, mode) = match longest_mode_run(modes) {
        Some((s, e, m)) => {
            let mode = Mode::from_u32(m as u32).filter(|md| f64::from(md.as_u32()) == m);
            if mode.is_none() {
                return Err(bad(format!(
                    "{}: mode value {m} is not a loop mode (0 off, 1 identify, 2 analyze, 3 track, 4 track-peaks)",
                    input.display()
                )));
            }
            if s > 0 || e < rec.len() {
                warnings.push(format!(
                    "analysing rows {s}..{e}, the longest run in one mode ({})",
                    mode.map_or("?", Mode::as_str)
                ));
            }
            (s, e, mode)
        }
        None if request.controller.is_some() => {
            warnings.push("every row is in mode off; analysing all rows".into());
            (0, rec.len(), None)
        }
        None => {
            return Err(bad(format!(
                "{}: every row is in mode off (no closed loop to identify); give --controller to analyse anyway",
                input.display()
            )));
        }
    };
    let controller = request
        .controller
        .or_else(|| mode.and_then(ControllerName::of_mode));
    if let (Some(given), Some(m)) = (request.controller, mode)
        && ControllerName::of_mode(m) != Some(given)
    {
        warnings.push(format!(
            "--controller {} overrides mode {}, which runs {}",
            given.as_str(),
            m.as_str(),
            ControllerName::of_mode(m).map_or("no controller", ControllerName::as_str)
        ));
    }

    // The sample rate.
    let time = &rec.column(Column::TimeS)[start..end];
    let from_time = fs_from_time(time);
    let (fs_hz, fs_source) = match (request.fs_hz, from_time) {
        (Some(fs), _) if !(fs.is_finite() && fs > 0.0) => {
            return Err(bad(format!(
                "--fs: the sample rate must be a finite number > 0 Hz (got {fs})"
            )));
        }
        (Some(fs), t) => {
            if let Some(t) = t
                && (t / fs - 1.0).abs() > 1e-6
            {
                warnings.push(format!(
                    "--fs {fs} Hz differs from the time_s column's {t} Hz; using --fs"
                ));
            }
            (fs, "--fs")
        }
        (None, Some(t)) => (t, "time_s"),
        (None, None) => {
            return Err(bad(format!(
                "{}: the time_s column does not give a sample rate (not increasing); give --fs",
                input.display()
            )));
        }
    };

    let r_all = &rec.column(Column::ExcitationUm)[start..end];
    let y_all = &rec.column(Column::MeasurementUm)[start..end];
    for (name, values) in [("excitation_um", r_all), ("measurement_um", y_all)] {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "{}: row {} of column `{name}` is not a finite number",
                input.display(),
                start + i + 1
            )));
        }
    }
    if r_all.iter().all(|&v| v == r_all[0]) {
        return Err(bad(format!(
            "{}: the excitation_um column is constant over rows {start}..{end}: nothing excites the loop",
            input.display()
        )));
    }

    // Periodic excitation: segments of one period, boxcar, no overlap.
    let period = frf::detect_period(r_all, 4).filter(|&p| r_all.len() / p >= 3);
    let skip = request.skip.unwrap_or(period.unwrap_or(0));
    if skip >= r_all.len() {
        return Err(bad(format!(
            "--skip: {skip} samples is the whole run ({} samples)",
            r_all.len()
        )));
    }
    let (r, y) = (&r_all[skip..], &y_all[skip..]);
    let config = match (period, request.nperseg) {
        (Some(p), _) => WelchConfig {
            fs_hz,
            nperseg: p,
            noverlap: 0,
            window: Window::Boxcar,
        },
        (None, n) => {
            let nperseg = n.unwrap_or_else(|| default_nperseg(r.len(), fs_hz, 0.5).min(4096));
            if nperseg < 2 || nperseg > r.len() {
                return Err(bad(format!(
                    "--nperseg: {nperseg} must be between 2 and the run's {} samples",
                    r.len()
                )));
            }
            WelchConfig::new(fs_hz, nperseg, Window::Hann)
        }
    };
    if period.is_some() && request.nperseg.is_some() {
        warnings.push(format!(
            "the excitation is periodic ({} samples): --nperseg is ignored, segments are one period",
            config.nperseg
        ));
    }
    // Whole periods only, so that the last segment is not partial.
    let used = match period {
        Some(p) => r.len() / p * p,
        None => r.len(),
    };
    let estimate: Frf = frf::h1(&r[..used], &y[..used], &config).map_err(|e| bad(e.to_string()))?;
    if estimate.spectra.segments < 2 {
        warnings.push("one segment only: the coherence is 1 by construction".into());
    }
    let bins = estimate.excited_bins(if period.is_some() { 1e-9 } else { 1e-3 });

    // The model.
    let model = match controller {
        Some(name) => {
            let set = settings
                .discrete_controllers()
                .map_err(|e| bad(format!("the config's controllers: {e}")))?;
            let discrete = name.discrete(&set).clone();
            if (discrete.sample_period_s * fs_hz - 1.0).abs() > 1e-6 {
                warnings.push(format!(
                    "the recording's {fs_hz} Hz is not the config's {} Hz: the model is evaluated at the config's rate",
                    1.0 / discrete.sample_period_s
                ));
            }
            let sampled = DiscreteLoop::new(&discrete, &settings.plant());
            Some((discrete, sampled))
        }
        None => None,
    };
    let lines: Vec<FrfLine> = estimate
        .at_bins(&bins)
        .iter()
        .map(|p| {
            let t = p.h;
            let s = frf::sensitivity_from_t(t);
            let mut line = FrfLine {
                f_hz: p.f_hz,
                t_db: frf::db(t),
                t_deg: frf::phase_deg(t),
                s_db: frf::db(s),
                s_deg: frf::phase_deg(s),
                coherence: p.coherence,
                random_error: p.random_error(),
                t_model_db: None,
                t_model_deg: None,
                p_db: None,
                p_deg: None,
                p_model_db: None,
                p_model_deg: None,
                p_dev_db: None,
                p_dev_deg: None,
            };
            if let Some((discrete, sampled)) = &model {
                let l = sampled.response(p.f_hz);
                let t_model = l / (1.0 + l);
                let p_hat = frf::remove_delay(
                    frf::plant_from_t(t, discrete.response(p.f_hz)),
                    p.f_hz,
                    fs_hz,
                    1.0,
                );
                let p_model = sampled.plant_response(p.f_hz);
                let (dev_db, dev_deg) = frf::deviation(p_hat, p_model);
                line.t_model_db = Some(frf::db(t_model));
                line.t_model_deg = Some(frf::phase_deg(t_model));
                line.p_db = Some(frf::db(p_hat));
                line.p_deg = Some(frf::phase_deg(p_hat));
                line.p_model_db = Some(frf::db(p_model));
                line.p_model_deg = Some(frf::phase_deg(p_model));
                line.p_dev_db = Some(dev_db);
                line.p_dev_deg = Some(dev_deg);
            }
            line
        })
        .collect();
    let in_band: Vec<&FrfLine> = lines
        .iter()
        .filter(|l| l.f_hz >= PLANT_BAND_HZ.0 - 1e-9 && l.f_hz <= PLANT_BAND_HZ.1 + 1e-9)
        .filter(|l| l.p_dev_db.is_some())
        .collect();
    let plant_deviation = if in_band.is_empty() {
        None
    } else {
        let by_db = in_band
            .iter()
            .max_by(|a, b| {
                a.p_dev_db
                    .unwrap()
                    .abs()
                    .total_cmp(&b.p_dev_db.unwrap().abs())
            })
            .expect("non-empty");
        let by_deg = in_band
            .iter()
            .max_by(|a, b| {
                a.p_dev_deg
                    .unwrap()
                    .abs()
                    .total_cmp(&b.p_dev_deg.unwrap().abs())
            })
            .expect("non-empty");
        Some(PlantDeviation {
            band_hz: PLANT_BAND_HZ,
            lines: in_band.len(),
            max_abs_db: by_db.p_dev_db.unwrap().abs(),
            max_abs_db_at_hz: by_db.f_hz,
            max_abs_deg: by_deg.p_dev_deg.unwrap().abs(),
            max_abs_deg_at_hz: by_deg.f_hz,
        })
    };
    if lines.is_empty() {
        warnings.push("no excited line found".into());
    }
    if controller.is_none() {
        warnings
            .push("no controller known (mode off and no --controller): T and S only, no P̂".into());
    }
    let flags = &rec.column(Column::Flags)[start + skip..start + skip + used];
    let flagged_rows = flags
        .iter()
        .filter(|&&f| (f as u32) & (FLAG_SATURATED | FLAG_OUT_OF_RANGE | FLAG_TRIPPED) != 0)
        .count();
    let refusal = (flagged_rows > 0).then(|| {
        format!(
            "{flagged_rows} analysed rows are saturated, out of range or tripped: the loop was not linear, the estimate is not valid"
        )
    });
    Ok(FrfReport {
        input: input.clone(),
        fs_hz,
        fs_source,
        mode: mode.map(Mode::as_str),
        controller,
        rows: (start + skip, start + skip + used),
        skip,
        period,
        nperseg: config.nperseg,
        noverlap: config.noverlap,
        window: config.window.name(),
        segments: estimate.spectra.segments,
        lines,
        plant_deviation,
        flagged_rows,
        refusal,
        warnings,
    })
}

/// `(x, y)` points of a series.
type Points = Vec<(f64, f64)>;

fn opt(v: Option<f64>, width: usize, precision: usize) -> String {
    v.map_or_else(
        || format!("{:>width$}", "—"),
        |x| format!("{x:>width$.precision$}"),
    )
}

impl FrfReport {
    /// The text report.
    pub fn render_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: rows {}..{} (mode {}, first {} skipped), {} Hz (from {})",
            self.input.display(),
            self.rows.0,
            self.rows.1,
            self.mode.unwrap_or("—"),
            self.skip,
            self.fs_hz,
            self.fs_source
        );
        let excitation = match self.period {
            Some(p) => format!("periodic excitation, period {p} samples: segments of one period"),
            None => "aperiodic excitation".to_owned(),
        };
        let _ = writeln!(
            s,
            "{excitation}; {} window, nperseg {}, overlap {}, {} segments; controller {}",
            self.window,
            self.nperseg,
            self.noverlap,
            self.segments,
            self.controller.map_or("unknown", ControllerName::as_str)
        );
        let _ = writeln!(
            s,
            "{:>9} {:>9} {:>8} {:>8} {:>8} {:>7} {:>7} {:>9} {:>8} {:>9} {:>8} {:>7} {:>7}",
            "f (Hz)",
            "|T| dB",
            "∠T °",
            "|S| dB",
            "∠S °",
            "γ²",
            "±rel",
            "T mod dB",
            "T mod °",
            "|P̂| dB",
            "∠P̂ °",
            "ΔP dB",
            "ΔP °"
        );
        for l in &self.lines {
            let _ = writeln!(
                s,
                "{:>9.1} {:>9.2} {:>8.1} {:>8.2} {:>8.1} {:>7.4} {:>7.4} {} {} {} {} {} {}",
                l.f_hz,
                l.t_db,
                l.t_deg,
                l.s_db,
                l.s_deg,
                l.coherence,
                l.random_error,
                opt(l.t_model_db, 9, 2),
                opt(l.t_model_deg, 8, 1),
                opt(l.p_db, 9, 2),
                opt(l.p_deg, 8, 1),
                opt(l.p_dev_db, 7, 3),
                opt(l.p_dev_deg, 7, 2)
            );
        }
        match &self.plant_deviation {
            Some(d) => {
                let _ = writeln!(
                    s,
                    "P̂ = z·T/(C(1−T)) against the model P_zoh, {}–{} Hz ({} lines): max {:.3} dB (at {} Hz), {:.2}° (at {} Hz)",
                    d.band_hz.0,
                    d.band_hz.1,
                    d.lines,
                    d.max_abs_db,
                    d.max_abs_db_at_hz,
                    d.max_abs_deg,
                    d.max_abs_deg_at_hz
                );
            }
            None => {
                let _ = writeln!(
                    s,
                    "P̂: no line between {} and {} Hz with a known controller",
                    PLANT_BAND_HZ.0, PLANT_BAND_HZ.1
                );
            }
        }
        for w in &self.warnings {
            let _ = writeln!(s, "note: {w}");
        }
        s
    }

    /// T, S, P̂ (with the model where known) and the coherence.
    pub fn figure(&self, settings: &Settings) -> Figure {
        let measured = (214, 39, 40);
        let black = (0, 0, 0);
        let f: Vec<f64> = self.lines.iter().map(|l| l.f_hz).collect();
        let pts = |v: &dyn Fn(&FrfLine) -> Option<f64>| -> Vec<(f64, f64)> {
            self.lines
                .iter()
                .filter_map(|l| v(l).map(|y| (l.f_hz, y)))
                .collect()
        };
        let f_lo = f.first().copied().unwrap_or(1.0).max(1.0) / 2.0;
        let f_hi = 0.49 * self.fs_hz;
        let grid: Vec<f64> = (0..2000)
            .map(|i| f_lo * (f_hi / f_lo).powf(f64::from(i) / 1999.0))
            .collect();
        let model = self.controller.and_then(|name| {
            let set = settings.discrete_controllers().ok()?;
            Some(DiscreteLoop::new(name.discrete(&set), &settings.plant()))
        });
        // Magnitude (dB) and unwrapped phase of a model, the phase shifted
        // by a multiple of 360° to start in (−270°, 90°] as control papers
        // draw it.
        let curve = |h: &dyn Fn(f64) -> Complex64| -> (Points, Points) {
            let values: Vec<Complex64> = grid.iter().map(|&x| h(x)).collect();
            let mut ph = plot::unwrap_phase_deg(&values);
            if let Some(&first) = ph.iter().find(|p| p.is_finite()) {
                let shift = 360.0 * ((first - 90.0) / 360.0).ceil();
                ph.iter_mut().for_each(|p| *p -= shift);
            }
            (
                grid.iter()
                    .zip(&values)
                    .map(|(&x, v)| (x, frf::db(*v)))
                    .collect(),
                grid.iter().copied().zip(ph).collect(),
            )
        };
        // Puts each measured phase on the branch of the model's unwrapped
        // phase at the nearest grid point.
        let align = |measured: Vec<(f64, f64)>, model: &[(f64, f64)]| -> Vec<(f64, f64)> {
            measured
                .into_iter()
                .map(|(x, p)| {
                    let reference = model
                        .iter()
                        .min_by(|a, b| (a.0 - x).abs().total_cmp(&(b.0 - x).abs()))
                        .map_or(p, |m| m.1);
                    (x, p + 360.0 * ((reference - p) / 360.0).round())
                })
                .collect()
        };
        let panel = |title: &str, y_label: &str, y_scale: Scale| {
            let mut p = Panel::new(title, "Frequency (Hz)", y_label);
            p.x_scale = Scale::Log;
            p.y_scale = y_scale;
            p
        };
        let mut t_mag = panel("T = y/r", "|T| (dB)", Scale::Linear);
        let mut t_phase = panel("", "∠T (deg)", Scale::Degrees);
        let mut p_mag = panel("P̂ = z·T/(C(1−T))", "|P| (dB, µm/A)", Scale::Linear);
        let mut p_phase = panel("", "∠P (deg)", Scale::Degrees);
        let mut s_mag = panel("S = e/r = 1 − T", "|S| (dB)", Scale::Linear);
        let mut coherence = panel("coherence r → y", "γ²", Scale::Linear);
        coherence.y_range = Some((0.0, 1.05));
        let mut t_ph = pts(&|l| Some(l.t_deg));
        let mut p_ph = pts(&|l| l.p_deg);
        if let Some(sampled) = &model {
            let (m, p) = curve(&|x| {
                let l = sampled.response(x);
                l / (1.0 + l)
            });
            t_ph = align(t_ph, &p);
            t_mag
                .series
                .push(Series::new("model (sampled loop)", m).with_color(black));
            t_phase.series.push(Series::new("", p).with_color(black));
            let (m, p) = curve(&|x| sampled.plant_response(x));
            p_ph = align(p_ph, &p);
            p_mag
                .series
                .push(Series::new("model P_zoh", m).with_color(black));
            p_phase.series.push(Series::new("", p).with_color(black));
            let (m, _) = curve(&|x| 1.0 / (1.0 + sampled.response(x)));
            s_mag.series.push(Series::new("model", m).with_color(black));
        }
        t_mag
            .series
            .push(Series::new("measured (H1)", pts(&|l| Some(l.t_db))).with_color(measured));
        t_phase
            .series
            .push(Series::new("", t_ph).with_color(measured));
        p_mag
            .series
            .push(Series::new("estimate", pts(&|l| l.p_db)).with_color(measured));
        p_phase
            .series
            .push(Series::new("", p_ph).with_color(measured));
        s_mag
            .series
            .push(Series::new("measured", pts(&|l| Some(l.s_db))).with_color(measured));
        coherence
            .series
            .push(Series::new("γ²", pts(&|l| Some(l.coherence))).with_color(measured));
        // The measured lines as crosses on top of the line through them.
        for panel in [&mut t_mag, &mut t_phase, &mut p_mag, &mut p_phase] {
            if let Some(series) = panel.series.last() {
                let crosses: Vec<plot::Marker> = series
                    .points
                    .iter()
                    .map(|&(x, y)| plot::Marker::new(x, y, ""))
                    .collect();
                panel.markers = crosses;
            }
        }
        let mut panels = vec![t_mag, t_phase];
        if self.controller.is_some() {
            panels.extend([p_mag, p_phase]);
        }
        panels.extend([s_mag, coherence]);
        Figure::new(
            format!(
                "{} — closed-loop identification, {} ({} segments)",
                self.input
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                self.controller
                    .map_or("controller unknown", ControllerName::as_str),
                self.segments
            ),
            panels,
            2,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_segment_lengths() {
        assert_eq!(default_nperseg(20_000, 20_000.0, 0.5), 4096);
        assert_eq!(default_nperseg(200_000, 20_000.0, 0.5), 16_384);
        assert_eq!(default_nperseg(100, 20_000.0, 0.5), 16);
        assert_eq!(default_nperseg(10, 20_000.0, 0.5), 8);
        assert_eq!(default_nperseg(3, 1.0, 0.0), 2);
    }

    #[test]
    fn names_and_units() {
        assert_eq!(ControllerName::parse("c_mp"), Some(ControllerName::Cmp));
        assert_eq!(ControllerName::parse("C60"), Some(ControllerName::C60));
        assert_eq!(ControllerName::parse("C_x"), None);
        assert_eq!(unit_of("measurement_um"), "µm");
        assert_eq!(unit_of("command_a"), "A");
        assert_eq!(unit_of("value"), "unit");
        assert_eq!(sig(0.052006394), "0.05201");
        assert_eq!(sig(1234.4), "1234");
    }

    #[test]
    fn mode_runs_and_time_axis() {
        assert_eq!(
            longest_mode_run(&[0.0, 1.0, 1.0, 3.0, 3.0, 3.0, 0.0]),
            Some((3, 6, 3.0))
        );
        assert_eq!(longest_mode_run(&[0.0, 0.0]), None);
        let t: Vec<f64> = (0..100).map(|k| f64::from(k) / 20_000.0).collect();
        assert_eq!(fs_from_time(&t), Some(20_000.0));
        assert_eq!(fs_from_time(&[0.0, 0.0, 0.0]), None);
    }
}
