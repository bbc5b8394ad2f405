//! # nanotrack `spectra`: power spectra and frequency responses of sampled signals
//!
//! Welch PSD, CPSD, coherence and rms (this module) and H1 frequency responses, the
//! closed-loop plant estimate P̂ = T/(C(1 − T)) ([`frf`]); pure functions, no I/O, used by
//! the analyzer (offline and live), the supervisor's experiment and the benchmarks.
//!
//! Power spectral densities: Welch's method exactly as
//! `scipy.signal.welch(x, fs, window, nperseg, noverlap, detrend='constant',
//! scaling='density', return_onesided=True, average='mean')` computes it,
//! the cumulative PSD and the rms, and a streaming [`WelchAccumulator`] for
//! live use.
//!
//! # What scipy computes (and this module reproduces)
//!
//! * Segments of `nperseg` samples start at `0, step, 2·step, …` with
//!   `step = nperseg − noverlap`; there are `(len − noverlap) / step` of them
//!   (integer division): trailing samples that do not fill a segment are
//!   dropped (scipy's `padded=False, boundary=None`).
//! * Each segment has its own mean removed (`detrend='constant'`), is
//!   multiplied by the window and transformed by a real FFT of length
//!   `nperseg` (`nfft = nperseg`).
//! * Density scaling: `|X_k|² / (f_s Σ w²)`; one-sided: every bin except DC
//!   (and, for even `nperseg`, Nyquist) is doubled.
//! * The segments' periodograms are averaged with the arithmetic mean.
//! * Frequencies `f_k = k f_s / nperseg`, `k = 0 … nperseg/2`.
//!
//! Windows are scipy's `get_window(name, nperseg)` defaults, i.e. the
//! *periodic* (`sym=False`, "DFT-even") variants: a general cosine window
//! `w[n] = Σ_k (−1)^k a_k cos(2π k n / N)`.
//!
//! The cumulative PSD is `cumsum(psd) · Δf` (unit²) and the rms is
//! `√(Σ psd · Δf)`: the last value of the cumulative PSD, square-rooted.

pub mod frf;
pub mod lines;

use num_complex::Complex64;
use realfft::{RealFftPlanner, RealToComplex};
use std::fmt;
use std::sync::Arc;

/// A spectral analysis that cannot be done as asked.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SpectraError {
    /// A configuration value is out of range.
    #[error("{field}: {reason}")]
    Config {
        /// The offending field.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// The signal is shorter than one segment.
    #[error("the signal has {len} samples, fewer than one segment (nperseg = {nperseg})")]
    TooShort {
        /// Samples available.
        len: usize,
        /// Samples one segment needs.
        nperseg: usize,
    },
    /// A sample is NaN or infinite.
    #[error("sample {index} is not a finite number")]
    NonFinite {
        /// Its index.
        index: usize,
    },
    /// Input and output of a cross-spectrum differ in length.
    #[error("the two signals differ in length ({first} and {second} samples)")]
    LengthMismatch {
        /// Length of the first signal.
        first: usize,
        /// Length of the second signal.
        second: usize,
    },
}

fn config_error(field: &'static str, reason: impl Into<String>) -> SpectraError {
    SpectraError::Config {
        field,
        reason: reason.into(),
    }
}

/// Segment windows, scipy's periodic (`sym=False`) variants.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Window {
    /// `0.5 − 0.5 cos(2πn/N)`.
    Hann,
    /// All ones (rectangular).
    Boxcar,
    /// `0.54 − 0.46 cos(2πn/N)`.
    Hamming,
    /// `0.42 − 0.5 cos(2πn/N) + 0.08 cos(4πn/N)`.
    Blackman,
    /// scipy's flat top (five cosine terms), for amplitude accuracy of lines.
    FlatTop,
}

impl Window {
    /// Every window.
    pub const ALL: [Window; 5] = [
        Window::Hann,
        Window::Boxcar,
        Window::Hamming,
        Window::Blackman,
        Window::FlatTop,
    ];

    /// scipy's name of the window.
    pub fn name(self) -> &'static str {
        match self {
            Self::Hann => "hann",
            Self::Boxcar => "boxcar",
            Self::Hamming => "hamming",
            Self::Blackman => "blackman",
            Self::FlatTop => "flattop",
        }
    }

    /// Parses scipy's name (case-insensitive).
    pub fn parse(name: &str) -> Option<Self> {
        let lower = name.to_ascii_lowercase();
        Self::ALL.into_iter().find(|w| w.name() == lower)
    }

    /// The cosine-series coefficients `a_k` (scipy's `general_cosine`).
    fn cosine_terms(self) -> &'static [f64] {
        match self {
            Self::Hann => &[0.5, 0.5],
            Self::Boxcar => &[1.0],
            Self::Hamming => &[0.54, 0.46],
            Self::Blackman => &[0.42, 0.50, 0.08],
            Self::FlatTop => &[
                0.215_578_95,
                0.416_631_58,
                0.277_263_158,
                0.083_578_947,
                0.006_947_368,
            ],
        }
    }

    /// Half-width of the main lobe in bins (boxcar 1, Hann and Hamming 2,
    /// Blackman 3, flat top 5): how far a pure line spreads.
    pub fn main_lobe_half_width_bins(self) -> usize {
        match self {
            Self::Boxcar => 1,
            Self::Hann | Self::Hamming => 2,
            Self::Blackman => 3,
            Self::FlatTop => 5,
        }
    }

    /// The `n` periodic window values (scipy `get_window(name, n)`).
    pub fn coefficients(self, n: usize) -> Vec<f64> {
        let terms = self.cosine_terms();
        (0..n)
            .map(|i| {
                let theta = std::f64::consts::TAU * i as f64 / n as f64;
                terms
                    .iter()
                    .enumerate()
                    .map(|(k, a)| {
                        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                        sign * a * (k as f64 * theta).cos()
                    })
                    .sum()
            })
            .collect()
    }
}

impl fmt::Display for Window {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The parameters of a Welch estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WelchConfig {
    /// Sample rate f_s (Hz).
    pub fs_hz: f64,
    /// Segment length (also the FFT length).
    pub nperseg: usize,
    /// Samples shared by consecutive segments, `< nperseg`.
    pub noverlap: usize,
    /// Segment window.
    pub window: Window,
}

impl WelchConfig {
    /// A config with scipy's default overlap `nperseg / 2`.
    pub fn new(fs_hz: f64, nperseg: usize, window: Window) -> Self {
        Self {
            fs_hz,
            nperseg,
            noverlap: nperseg / 2,
            window,
        }
    }

    /// Sets the overlap to `floor(fraction · nperseg)` samples; `fraction`
    /// must be in `[0, 1)` (checked by [`validate`](Self::validate), which a
    /// NaN fails too).
    #[must_use]
    pub fn with_overlap_fraction(mut self, fraction: f64) -> Self {
        self.noverlap = if fraction.is_finite() && (0.0..1.0).contains(&fraction) {
            (fraction * self.nperseg as f64).floor() as usize
        } else {
            usize::MAX
        };
        self
    }

    /// Checks f_s > 0, nperseg ≥ 2 and noverlap < nperseg.
    pub fn validate(&self) -> Result<(), SpectraError> {
        if !(self.fs_hz.is_finite() && self.fs_hz > 0.0) {
            return Err(config_error(
                "fs",
                format!(
                    "the sample rate must be finite and > 0 (got {})",
                    self.fs_hz
                ),
            ));
        }
        if self.nperseg < 2 {
            return Err(config_error(
                "nperseg",
                format!("a segment needs at least 2 samples (got {})", self.nperseg),
            ));
        }
        if self.noverlap >= self.nperseg {
            let shown = if self.noverlap == usize::MAX {
                "not in [0, 1)".to_owned()
            } else {
                format!("{} samples", self.noverlap)
            };
            return Err(config_error(
                "overlap",
                format!(
                    "the overlap must be less than one segment ({} samples; got {shown})",
                    self.nperseg
                ),
            ));
        }
        Ok(())
    }

    /// Samples between the starts of consecutive segments.
    pub fn step(&self) -> usize {
        self.nperseg - self.noverlap
    }

    /// Number of one-sided bins, `nperseg / 2 + 1`.
    pub fn bins(&self) -> usize {
        self.nperseg / 2 + 1
    }

    /// Bin spacing `f_s / nperseg` (Hz).
    pub fn df_hz(&self) -> f64 {
        self.fs_hz / self.nperseg as f64
    }

    /// The bin frequencies `k f_s / nperseg` (Hz).
    pub fn frequencies(&self) -> Vec<f64> {
        let df = self.df_hz();
        (0..self.bins()).map(|k| k as f64 * df).collect()
    }

    /// Number of whole segments in `len` samples (0 if fewer than one).
    pub fn segments(&self, len: usize) -> usize {
        if len < self.nperseg {
            0
        } else {
            (len - self.noverlap) / self.step()
        }
    }

    fn check_signal(&self, x: &[f64]) -> Result<(), SpectraError> {
        self.validate()?;
        if x.len() < self.nperseg {
            return Err(SpectraError::TooShort {
                len: x.len(),
                nperseg: self.nperseg,
            });
        }
        if let Some(index) = x.iter().position(|v| !v.is_finite()) {
            return Err(SpectraError::NonFinite { index });
        }
        Ok(())
    }
}

/// One segment's transform: mean removal, window, real FFT, with the plan,
/// the window and every buffer allocated at construction. The weights turn
/// `X̄_k Y_k` into a one-sided density (unit²/Hz).
pub struct SegmentFft {
    fft: Arc<dyn RealToComplex<f64>>,
    window: Vec<f64>,
    input: Vec<f64>,
    scratch: Vec<Complex64>,
    weights: Vec<f64>,
}

impl fmt::Debug for SegmentFft {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SegmentFft")
            .field("len", &self.input.len())
            .finish_non_exhaustive()
    }
}

impl SegmentFft {
    /// Plans the FFT of a (validated) config.
    pub fn new(config: &WelchConfig) -> Result<Self, SpectraError> {
        config.validate()?;
        let n = config.nperseg;
        let fft = RealFftPlanner::<f64>::new().plan_fft_forward(n);
        let window = config.window.coefficients(n);
        let sum_sq: f64 = window.iter().map(|w| w * w).sum();
        let scale = 1.0 / (config.fs_hz * sum_sq);
        let bins = config.bins();
        let weights = (0..bins)
            .map(|k| {
                let nyquist = n.is_multiple_of(2) && k == bins - 1;
                if k == 0 || nyquist {
                    scale
                } else {
                    2.0 * scale
                }
            })
            .collect();
        Ok(Self {
            input: fft.make_input_vec(),
            scratch: fft.make_scratch_vec(),
            fft,
            window,
            weights,
        })
    }

    /// Segment length.
    pub fn len(&self) -> usize {
        self.input.len()
    }

    /// Always false (a segment has at least 2 samples).
    pub fn is_empty(&self) -> bool {
        self.input.is_empty()
    }

    /// Per-bin weights: one-sided factor over `f_s Σ w²`.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// The detrended, windowed spectrum of the segment `first ++ second`
    /// (two parts, so that a ring buffer needs no copy); `out` has
    /// `nperseg/2 + 1` bins. No allocation.
    ///
    /// # Panics
    /// If the parts do not add up to the segment length or `out` is not
    /// one-sided length.
    pub fn transform_parts(&mut self, first: &[f64], second: &[f64], out: &mut [Complex64]) {
        let n = self.input.len();
        assert_eq!(first.len() + second.len(), n, "segment length");
        let mean = (first.iter().sum::<f64>() + second.iter().sum::<f64>()) / n as f64;
        for ((dst, x), w) in self
            .input
            .iter_mut()
            .zip(first.iter().chain(second))
            .zip(&self.window)
        {
            *dst = (x - mean) * w;
        }
        self.fft
            .process_with_scratch(&mut self.input, out, &mut self.scratch)
            .expect("buffer lengths fixed at construction");
    }

    /// [`transform_parts`](Self::transform_parts) of one contiguous segment.
    pub fn transform(&mut self, segment: &[f64], out: &mut [Complex64]) {
        self.transform_parts(segment, &[], out);
    }
}

/// A one-sided power spectral density.
#[derive(Clone, Debug, PartialEq)]
pub struct Psd {
    /// The estimate's parameters.
    pub config: WelchConfig,
    /// Segments averaged.
    pub segments: usize,
    /// Bin frequencies (Hz).
    pub f_hz: Vec<f64>,
    /// Density (unit²/Hz).
    pub psd: Vec<f64>,
}

/// A spectral line found by [`Psd::largest_lines`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpectralLine {
    /// Frequency of the peak bin (Hz).
    pub f_hz: f64,
    /// PSD at the peak bin (unit²/Hz).
    pub psd: f64,
    /// rms of the line: the PSD over its main lobe above the local floor,
    /// integrated and square-rooted (unit).
    pub rms: f64,
    /// Peak over local floor (dB).
    pub prominence_db: f64,
}

impl Psd {
    /// Bin spacing (Hz).
    pub fn df_hz(&self) -> f64 {
        self.config.df_hz()
    }

    /// `cumsum(psd) · Δf` (unit²).
    pub fn cumulative(&self) -> Vec<f64> {
        cumulative_psd(&self.psd, self.df_hz())
    }

    /// `√(Σ psd · Δf)` (unit).
    pub fn rms(&self) -> f64 {
        rms_from_psd(&self.psd, self.df_hz())
    }

    /// rms of the bins with `lo ≤ f ≤ hi`.
    pub fn band_rms(&self, lo_hz: f64, hi_hz: f64) -> f64 {
        let sum: f64 = self
            .f_hz
            .iter()
            .zip(&self.psd)
            .filter(|(f, _)| (lo_hz..=hi_hz).contains(*f))
            .map(|(_, p)| p)
            .sum();
        (sum * self.df_hz()).sqrt()
    }

    /// Up to `count` lines that stand at least `min_prominence_db` above the
    /// local floor (median PSD of the neighbourhood outside the main lobe),
    /// largest rms first. DC is never a line, nor is a peak more than 200 dB
    /// below the largest PSD value (rounding, not signal).
    pub fn largest_lines(&self, count: usize, min_prominence_db: f64) -> Vec<SpectralLine> {
        let h = self.config.window.main_lobe_half_width_bins();
        let n = self.psd.len();
        let df = self.df_hz();
        let max = self.psd.iter().fold(0.0f64, |m, &v| m.max(v));
        let mut lines: Vec<(usize, SpectralLine)> = Vec::new();
        for k in 1..n {
            let p = self.psd[k];
            let left = self.psd[k - 1];
            let right = self.psd.get(k + 1).copied().unwrap_or(f64::NEG_INFINITY);
            if !(p > left && p >= right && p > 1e-20 * max) {
                continue;
            }
            let reach = 8 * h + 1;
            let mut around: Vec<f64> = (k.saturating_sub(reach)..(k + reach + 1).min(n))
                .filter(|&j| j.abs_diff(k) > h)
                .map(|j| self.psd[j])
                .collect();
            if around.is_empty() {
                continue;
            }
            around.sort_by(f64::total_cmp);
            let floor = around[around.len() / 2];
            let prominence_db = 10.0 * (p / floor).log10();
            if prominence_db.is_nan() || prominence_db < min_prominence_db {
                continue;
            }
            let lobe: f64 = (k.saturating_sub(h)..(k + h + 1).min(n))
                .map(|j| (self.psd[j] - floor).max(0.0))
                .sum();
            lines.push((
                k,
                SpectralLine {
                    f_hz: self.f_hz[k],
                    psd: p,
                    rms: (lobe * df).sqrt(),
                    prominence_db,
                },
            ));
        }
        lines.sort_by(|a, b| b.1.rms.total_cmp(&a.1.rms));
        let mut kept: Vec<(usize, SpectralLine)> = Vec::new();
        for (k, line) in lines {
            if kept.iter().all(|(j, _)| j.abs_diff(k) > 2 * h) {
                kept.push((k, line));
            }
            if kept.len() == count {
                break;
            }
        }
        kept.into_iter().map(|(_, l)| l).collect()
    }
}

/// `cumsum(psd) · Δf` (unit²).
pub fn cumulative_psd(psd: &[f64], df_hz: f64) -> Vec<f64> {
    let mut acc = 0.0;
    psd.iter()
        .map(|p| {
            acc += p;
            acc * df_hz
        })
        .collect()
}

/// `√(Σ psd · Δf)` (unit).
pub fn rms_from_psd(psd: &[f64], df_hz: f64) -> f64 {
    (psd.iter().sum::<f64>() * df_hz).sqrt()
}

/// rms of `x` about its mean (`numpy.std`).
pub fn rms_detrended(x: &[f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / x.len() as f64).sqrt()
}

/// Welch's PSD of `x`, as `scipy.signal.welch` (see the module doc).
pub fn welch(x: &[f64], config: &WelchConfig) -> Result<Psd, SpectraError> {
    config.check_signal(x)?;
    let mut fft = SegmentFft::new(config)?;
    let segments = config.segments(x.len());
    let step = config.step();
    let mut spectrum = vec![Complex64::default(); config.bins()];
    let mut sum = vec![0.0; config.bins()];
    for s in 0..segments {
        let start = s * step;
        fft.transform(&x[start..start + config.nperseg], &mut spectrum);
        for ((acc, v), w) in sum.iter_mut().zip(&spectrum).zip(fft.weights()) {
            *acc += v.norm_sqr() * w;
        }
    }
    let psd = sum.into_iter().map(|v| v / segments as f64).collect();
    Ok(Psd {
        config: *config,
        segments,
        f_hz: config.frequencies(),
        psd,
    })
}

/// A streaming Welch estimate over a sliding window of the last
/// `max_segments` segments, for live spectra.
///
/// Samples are pushed one at a time (or in slices). Every `step` samples
/// (after the first full segment) the newest segment is transformed once and
/// its periodogram stored in a ring of `max_segments` slots; a running sum
/// gives the current mean without transforming old segments again (it is
/// recomputed exactly from the stored periodograms each time the ring wraps,
/// so rounding does not drift). The FFT plan and every buffer are allocated
/// by [`new`](Self::new): pushing and reading the PSD never allocate.
///
/// Segments are aligned as `welch` aligns them (the first starts at the first
/// sample pushed), so after pushing a signal of `n` samples with
/// `max_segments ≥ config.segments(n)` the PSD equals [`welch`] of it.
pub struct WelchAccumulator {
    config: WelchConfig,
    fft: SegmentFft,
    history: Vec<f64>,
    write: usize,
    filled: usize,
    since_segment: usize,
    spectrum: Vec<Complex64>,
    periodograms: Vec<f64>,
    max_segments: usize,
    next_slot: usize,
    stored: usize,
    sum: Vec<f64>,
    mean: Vec<f64>,
    f_hz: Vec<f64>,
    total_segments: u64,
}

impl fmt::Debug for WelchAccumulator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("WelchAccumulator")
            .field("config", &self.config)
            .field("max_segments", &self.max_segments)
            .field("stored", &self.stored)
            .field("total_segments", &self.total_segments)
            .finish_non_exhaustive()
    }
}

impl WelchAccumulator {
    /// Allocates everything: the plan, a segment of history,
    /// `max_segments` periodograms.
    pub fn new(config: WelchConfig, max_segments: usize) -> Result<Self, SpectraError> {
        let fft = SegmentFft::new(&config)?;
        if max_segments == 0 {
            return Err(config_error(
                "max_segments",
                "the sliding window needs at least one segment",
            ));
        }
        let bins = config.bins();
        Ok(Self {
            config,
            fft,
            history: vec![0.0; config.nperseg],
            write: 0,
            filled: 0,
            since_segment: 0,
            spectrum: vec![Complex64::default(); bins],
            periodograms: vec![0.0; bins * max_segments],
            max_segments,
            next_slot: 0,
            stored: 0,
            sum: vec![0.0; bins],
            mean: vec![0.0; bins],
            f_hz: config.frequencies(),
            total_segments: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &WelchConfig {
        &self.config
    }

    /// The bin frequencies (Hz).
    pub fn frequencies(&self) -> &[f64] {
        &self.f_hz
    }

    /// Segments currently averaged (at most `max_segments`).
    pub fn segments(&self) -> usize {
        self.stored
    }

    /// Segments transformed since construction or [`reset`](Self::reset).
    pub fn total_segments(&self) -> u64 {
        self.total_segments
    }

    /// Forgets every sample and segment (keeps the allocations).
    pub fn reset(&mut self) {
        self.write = 0;
        self.filled = 0;
        self.since_segment = 0;
        self.next_slot = 0;
        self.stored = 0;
        self.sum.fill(0.0);
        self.total_segments = 0;
    }

    /// Pushes one sample; true if it completed a segment (the PSD changed).
    /// A non-finite sample spoils the segments that hold it until they leave
    /// the window. No allocation.
    pub fn push(&mut self, x: f64) -> bool {
        let n = self.config.nperseg;
        self.history[self.write] = x;
        self.write = (self.write + 1) % n;
        if self.filled < n {
            self.filled += 1;
            if self.filled < n {
                return false;
            }
        } else {
            self.since_segment += 1;
            if self.since_segment < self.config.step() {
                return false;
            }
        }
        self.since_segment = 0;
        self.add_segment();
        true
    }

    /// Pushes every sample; returns how many segments were completed.
    pub fn push_slice(&mut self, xs: &[f64]) -> usize {
        xs.iter().filter(|&&x| self.push(x)).count()
    }

    fn add_segment(&mut self) {
        // `write` points at the oldest sample of the full history.
        let (newer, older) = self.history.split_at(self.write);
        self.fft.transform_parts(older, newer, &mut self.spectrum);
        let bins = self.spectrum.len();
        let slot = &mut self.periodograms[self.next_slot * bins..(self.next_slot + 1) * bins];
        let full = self.stored == self.max_segments;
        for (((p, v), w), acc) in slot
            .iter_mut()
            .zip(&self.spectrum)
            .zip(self.fft.weights())
            .zip(self.sum.iter_mut())
        {
            let new = v.norm_sqr() * w;
            if full {
                *acc -= *p;
            }
            *acc += new;
            *p = new;
        }
        if !full {
            self.stored += 1;
        }
        self.total_segments += 1;
        self.next_slot += 1;
        if self.next_slot == self.max_segments {
            self.next_slot = 0;
            // Exact re-summation once per wrap: no drift of the running sum.
            self.sum.fill(0.0);
            for slot in self.periodograms[..self.stored * bins].chunks_exact(bins) {
                for (acc, p) in self.sum.iter_mut().zip(slot) {
                    *acc += p;
                }
            }
        }
    }

    /// The current PSD (mean of the stored periodograms, unit²/Hz), or
    /// `None` before the first segment. No allocation.
    pub fn psd(&mut self) -> Option<&[f64]> {
        if self.stored == 0 {
            return None;
        }
        let count = self.stored as f64;
        for (m, s) in self.mean.iter_mut().zip(&self.sum) {
            *m = s / count;
        }
        Some(&self.mean)
    }

    /// rms of the current PSD, or `None` before the first segment.
    pub fn rms(&mut self) -> Option<f64> {
        let df = self.config.df_hz();
        self.psd().map(|p| rms_from_psd(p, df))
    }

    /// The current PSD as a [`Psd`] (allocates: not for the live path).
    pub fn snapshot(&mut self) -> Option<Psd> {
        let config = self.config;
        let segments = self.stored;
        let f_hz = self.f_hz.clone();
        self.psd().map(|p| Psd {
            config,
            segments,
            f_hz,
            psd: p.to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_are_periodic() {
        let w = Window::Hann.coefficients(8);
        assert_eq!(w[0], 0.0);
        assert!((w[4] - 1.0).abs() < 1e-15);
        assert!((w[2] - 0.5).abs() < 1e-15);
        assert!((w[1] - w[7]).abs() < 1e-15);
        assert!(Window::Boxcar.coefficients(5).iter().all(|&v| v == 1.0));
        let h = Window::Hamming.coefficients(4);
        assert!((h[0] - 0.08).abs() < 1e-15 && (h[2] - 1.0).abs() < 1e-15);
        let b = Window::Blackman.coefficients(4);
        assert!(b[0].abs() < 1e-15 && (b[2] - 1.0).abs() < 1e-15);
        let f = Window::FlatTop.coefficients(4);
        assert!((f[2] - 1.0).abs() < 1e-6, "{f:?}");
        for w in Window::ALL {
            assert_eq!(Window::parse(w.name()), Some(w));
        }
        assert_eq!(Window::parse("HANN"), Some(Window::Hann));
        assert_eq!(Window::parse("kaiser"), None);
    }

    #[test]
    fn segment_count_matches_scipy() {
        let c = WelchConfig::new(20_000.0, 2048, Window::Hann);
        assert_eq!(c.segments(20_000), 18);
        assert_eq!(c.segments(2047), 0);
        assert_eq!(c.segments(2048), 1);
        let c = WelchConfig::new(1.0, 4096, Window::Boxcar);
        assert_eq!(c.segments(20_000), 8);
    }

    #[test]
    fn config_validation_names_the_field() {
        let bad = WelchConfig::new(0.0, 64, Window::Hann);
        assert!(bad.validate().unwrap_err().to_string().starts_with("fs"));
        let bad = WelchConfig::new(1.0, 64, Window::Hann).with_overlap_fraction(1.0);
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .starts_with("overlap")
        );
        let bad = WelchConfig::new(1.0, 64, Window::Hann).with_overlap_fraction(f64::NAN);
        assert!(bad.validate().is_err());
        let ok = WelchConfig::new(1.0, 64, Window::Hann).with_overlap_fraction(0.75);
        assert_eq!(ok.noverlap, 48);
        assert!(matches!(
            welch(&[0.0; 10], &WelchConfig::new(1.0, 64, Window::Hann)),
            Err(SpectraError::TooShort { .. })
        ));
        let mut x = vec![0.0; 100];
        x[7] = f64::NAN;
        assert_eq!(
            welch(&x, &WelchConfig::new(1.0, 64, Window::Hann)),
            Err(SpectraError::NonFinite { index: 7 })
        );
    }

    #[test]
    fn odd_segment_length_doubles_every_bin_but_dc() {
        let c = WelchConfig::new(1.0, 9, Window::Boxcar);
        let f = SegmentFft::new(&c).unwrap();
        let w = f.weights();
        assert_eq!(w.len(), 5);
        assert_eq!(w[0] * 2.0, w[4]);
        let c = WelchConfig::new(1.0, 8, Window::Boxcar);
        let f = SegmentFft::new(&c).unwrap();
        assert_eq!(f.weights()[0], f.weights()[4]);
    }

    #[test]
    fn a_sine_is_one_line_with_its_rms() {
        let fs = 1000.0;
        let x: Vec<f64> = (0..8192)
            .map(|k| 0.3 * (std::f64::consts::TAU * 125.0 * k as f64 / fs).sin())
            .collect();
        let p = welch(&x, &WelchConfig::new(fs, 512, Window::Hann)).unwrap();
        let lines = p.largest_lines(3, 20.0);
        assert_eq!(lines.len(), 1, "{lines:?}");
        assert_eq!(lines[0].f_hz, 125.0);
        assert!((lines[0].rms / (0.3 / 2f64.sqrt()) - 1.0).abs() < 1e-3);
        assert!((p.rms() / (0.3 / 2f64.sqrt()) - 1.0).abs() < 1e-3);
        let cum = p.cumulative();
        assert!((cum.last().unwrap().sqrt() - p.rms()).abs() < 1e-15);
    }
}
