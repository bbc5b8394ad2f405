//! Narrow-band lines in a one-sided PSD (issue 22, item 2): where the robot's
//! harmonic vibrations are, how strong and how wide, so that peak filters
//! (eq. (11), Sec. IV-B to IV-D) can be placed on them.
//!
//! Pure: a [`Psd`] (and |S|²) in, lines out; no I/O.
//!
//! # Method
//!
//! * **Floor.** The local floor of bin `k` is a quantile (default the median)
//!   of the bins `h < |j − k| ≤ reach` around it, `h` the window's main-lobe
//!   half-width: the line's own lobe never raises its floor, and a median
//!   ignores the few bins of a neighbouring line. A line must stand
//!   [`LineDetectConfig::min_prominence_db`] above that floor, not above a
//!   fixed level: the disturbance spectrum falls by decades over the band.
//! * **Leakage of stronger lines.** Candidates are taken strongest first; the
//!   known window lobe of every line already accepted is added to the floor
//!   of the next candidate, so the side lobes of a line 60 dB above the floor
//!   are not taken for lines of their own.
//! * **Window kernel.** A periodic cosine-sum window `w = Σ (−1)^k a_k
//!   cos(2πkn/N)` has the line response (in bins ν from the line)
//!   `W(ν) = a₀ sinc ν + Σ_{k≥1} (a_k/2)(sinc(ν − k) + sinc(ν + k))`
//!   (the Dirichlet kernel taken as sinc: relative error ≈ (πν/N)², 1e-6 at
//!   N = 10 000), and a line of power P puts `P W(ν)² / (Δf · mean(w²))`
//!   into a density bin ν away, summing to P over all bins (Parseval).
//! * **Frequency below the bin width.** With `a₀, a₁` the line amplitudes
//!   (√(PSD − floor)) of the peak bin and its larger neighbour, the offset
//!   δ ∈ [0, ½] solves `W(1 − δ)/W(δ) = a₁/a₀`; the ratio is monotone in δ
//!   and this is exact for a pure line in any of the crate's windows (for
//!   Hann it is Grandke's estimator δ = (2r − 1)/(r + 1)). Measured on
//!   synthetic lines (spectra/tests/lines.rs): bias below 1e-6 bin without
//!   noise; with the paper's disturbance, 0.5 s at 20 kHz, one Hann segment,
//!   errors of a few mHz (see the tests for the figures).
//! * **Power.** The PSD above the floor is summed over the main lobe
//!   (`|m − (k + δ)| ≤ h`) and divided by the fraction of the line's power
//!   the kernel puts in those bins at that δ (0.997–0.9995 for Hann), so the
//!   rms does not depend on where the line falls between bins.
//! * **Width.** The −3 dB width of the lobe (linear interpolation of the
//!   half-power crossings) against the width a pure line at the same δ
//!   gives: the excess, √(w² − w_pure²), is the line's own width (0 for a
//!   steady sinusoid; a line narrower than about half a bin cannot be told
//!   from a pure one).
//! * **Harmonic families.** A line within `harmonic_tolerance` (relative) of
//!   k·f₀, k ≥ 2, of a lower detected line f₀ is tagged with the lowest such
//!   f₀ and k (the mains-like family 50/100/150 Hz: 100 and 150 Hz are
//!   harmonics 2 and 3 of 50 Hz, whichever is strongest).
//!
//! Lines must be judged on the disturbance d̂, not on the error e = S d̂:
//! the running loop's |S| shapes e (below crossover it hides the lines it
//! already rejects). [`disturbance_psd`] divides an error PSD by |S(f)|²
//! bin by bin; that is exact where S is smooth over a line's main lobe (a
//! PID-like C_m), not where a running peak filter puts a notch narrower
//! than the lobe into S.

use crate::{Psd, Window};

/// Why lines cannot be detected as asked.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LineDetectError {
    /// A configuration value is out of its domain.
    #[error("line detection: `{field}`: {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong, with the value.
        reason: String,
    },
    /// Two spectra that must share bins do not.
    #[error("line detection: {what} has {got} bins, the PSD has {expected}")]
    Length {
        /// Which input.
        what: &'static str,
        /// Its length.
        got: usize,
        /// The PSD's.
        expected: usize,
    },
    /// |S|² must be finite and positive to divide by it.
    #[error("line detection: |S|² at bin {bin} ({f_hz} Hz) is {value}, not finite and > 0")]
    Sensitivity {
        /// The bin.
        bin: usize,
        /// Its frequency.
        f_hz: f64,
        /// The value.
        value: f64,
    },
}

fn config_error(field: &'static str, reason: String) -> LineDetectError {
    LineDetectError::Config { field, reason }
}

/// What counts as a line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineDetectConfig {
    /// Lowest line frequency reported (Hz); default 40 Hz (issue 22).
    pub band_lo_hz: f64,
    /// Highest line frequency reported (Hz), given by the caller (e.g. the
    /// frequency up to which peak filters are designed).
    pub band_hi_hz: f64,
    /// Peak bin over the local floor (dB). Default 15 dB: in one Hann
    /// segment a noise bin is exponentially distributed (it exceeds a
    /// known median by 15 dB with probability e^{−31.6 ln 2} ≈ 3e-10); the
    /// median itself is estimated from the neighbours, which leaves the
    /// margin measured at [`floor_reach_bins`](Self::floor_reach_bins).
    pub min_prominence_db: f64,
    /// Bins on each side the floor is taken from (beyond the main lobe).
    /// Default 32: in one Hann segment neighbouring bins are correlated, and
    /// a median over ±16 bins is itself so noisy that white noise showed
    /// 17 dB "lines"; over ±32 bins the largest of 300 000 noise bins (60
    /// seeds) stood 13.5 dB above its floor (spectra/tests/lines.rs).
    pub floor_reach_bins: usize,
    /// Quantile of those bins taken as the floor (0.5: the median).
    pub floor_quantile: f64,
    /// Two lines closer than this (Hz) are one (the stronger is kept).
    /// `None`: the window's main-lobe half-width, which no two lines can be
    /// resolved within.
    pub min_separation_hz: Option<f64>,
    /// At most this many lines, the largest rms first.
    pub max_lines: usize,
    /// A line within this relative distance of k·f₀ is harmonic k of f₀.
    pub harmonic_tolerance: f64,
}

impl LineDetectConfig {
    /// The defaults with the upper band edge `band_hi_hz`.
    pub fn new(band_hi_hz: f64) -> Self {
        Self {
            band_lo_hz: 40.0,
            band_hi_hz,
            min_prominence_db: 15.0,
            floor_reach_bins: 32,
            floor_quantile: 0.5,
            min_separation_hz: None,
            max_lines: 8,
            harmonic_tolerance: 0.002,
        }
    }

    /// Checks every field against the PSD it is applied to.
    pub fn validate(&self, psd: &Psd) -> Result<(), LineDetectError> {
        let nyquist = psd.config.fs_hz / 2.0;
        if !(self.band_lo_hz.is_finite() && self.band_lo_hz > 0.0) {
            return Err(config_error(
                "band_lo_hz",
                format!("must be finite and > 0 Hz (got {})", self.band_lo_hz),
            ));
        }
        if !(self.band_hi_hz.is_finite()
            && self.band_hi_hz > self.band_lo_hz
            && self.band_hi_hz <= nyquist)
        {
            return Err(config_error(
                "band_hi_hz",
                format!(
                    "must lie above band_lo_hz ({} Hz) and at most at Nyquist ({nyquist} Hz) \
                     (got {})",
                    self.band_lo_hz, self.band_hi_hz
                ),
            ));
        }
        if !(self.min_prominence_db.is_finite() && self.min_prominence_db > 0.0) {
            return Err(config_error(
                "min_prominence_db",
                format!("must be finite and > 0 dB (got {})", self.min_prominence_db),
            ));
        }
        let h = psd.config.window.main_lobe_half_width_bins();
        if self.floor_reach_bins < 2 * h {
            return Err(config_error(
                "floor_reach_bins",
                format!(
                    "must reach at least {} bins (twice the {} window's main-lobe half-width) \
                     to see floor beyond the lobe (got {})",
                    2 * h,
                    psd.config.window,
                    self.floor_reach_bins
                ),
            ));
        }
        if !(self.floor_quantile > 0.0 && self.floor_quantile < 1.0) {
            return Err(config_error(
                "floor_quantile",
                format!("must lie in (0, 1) (got {})", self.floor_quantile),
            ));
        }
        if let Some(sep) = self.min_separation_hz
            && !(sep.is_finite() && sep >= 0.0)
        {
            return Err(config_error(
                "min_separation_hz",
                format!("must be finite and >= 0 Hz (got {sep})"),
            ));
        }
        if self.max_lines == 0 {
            return Err(config_error("max_lines", "must be at least 1".into()));
        }
        if !(self.harmonic_tolerance >= 0.0 && self.harmonic_tolerance < 0.25) {
            return Err(config_error(
                "harmonic_tolerance",
                format!(
                    "must lie in [0, 0.25) (got {}): beyond, neighbouring orders overlap",
                    self.harmonic_tolerance
                ),
            ));
        }
        if psd.psd.len() != psd.f_hz.len() || psd.psd.len() < 3 {
            return Err(LineDetectError::Length {
                what: "the frequency axis",
                got: psd.f_hz.len(),
                expected: psd.psd.len(),
            });
        }
        Ok(())
    }
}

/// A line's place in a harmonic family.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Harmonic {
    /// The family's fundamental (the lowest detected line it is a multiple
    /// of), Hz.
    pub fundamental_hz: f64,
    /// Index of the fundamental in the returned list.
    pub fundamental_index: usize,
    /// The order k ≥ 2.
    pub order: u32,
}

/// One detected line.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectedLine {
    /// Frequency refined below the bin width (Hz).
    pub f_hz: f64,
    /// Position in bins, `k + δ` (fractional).
    pub bin_position: f64,
    /// 1σ of the frequency from the floor under the line (Hz): the
    /// propagation of the floor's noise through the two-bin ratio. An
    /// estimate, not counting the floor's correlation between bins.
    pub f_sigma_hz: f64,
    /// PSD of the peak bin (unit²/Hz).
    pub peak_psd: f64,
    /// The local floor density (unit²/Hz).
    pub floor_psd: f64,
    /// Peak bin over the floor plus the leakage of stronger lines (dB).
    pub prominence_db: f64,
    /// rms of the line (unit): the main lobe above the floor, corrected for
    /// the fraction of the line's power outside the lobe.
    pub rms: f64,
    /// −3 dB width of the lobe as measured (Hz).
    pub lobe_width_hz: f64,
    /// The line's own −3 dB width beyond what the window gives a pure line
    /// at the same offset (Hz): 0 for a steady sinusoid.
    pub width_hz: f64,
    /// Its harmonic family, if it is a harmonic of a lower line.
    pub harmonic: Option<Harmonic>,
}

/// The window's line kernel W(ν) (see the module doc), W(0) the coherent
/// gain.
pub fn window_kernel(window: Window, nu: f64) -> f64 {
    let sinc = |u: f64| {
        if u.abs() < 1e-12 {
            1.0
        } else {
            (std::f64::consts::PI * u).sin() / (std::f64::consts::PI * u)
        }
    };
    window
        .cosine_terms()
        .iter()
        .enumerate()
        .map(|(k, a)| {
            if k == 0 {
                a * sinc(nu)
            } else {
                0.5 * a * (sinc(nu - k as f64) + sinc(nu + k as f64))
            }
        })
        .sum()
}

/// mean(w²) of the periodic window, `a₀² + Σ a_k²/2`.
pub fn window_mean_square(window: Window) -> f64 {
    window
        .cosine_terms()
        .iter()
        .enumerate()
        .map(|(k, a)| if k == 0 { a * a } else { 0.5 * a * a })
        .sum()
}

/// The density a line of power `power` (unit²) at bin position `x` puts
/// into bin `m`.
fn line_density(window: Window, df: f64, power: f64, x: f64, m: usize) -> f64 {
    let w = window_kernel(window, m as f64 - x);
    power * w * w / (df * window_mean_square(window))
}

/// Solves `W(1 − δ)/W(δ) = r` for δ ∈ [0, ½] (monotone; clamped).
fn offset_from_ratio(window: Window, r: f64) -> f64 {
    let g = |d: f64| window_kernel(window, 1.0 - d) / window_kernel(window, d);
    if r.is_nan() || r <= g(0.0) {
        return 0.0;
    }
    if r >= g(0.5) {
        return 0.5;
    }
    let (mut lo, mut hi) = (0.0, 0.5);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if g(mid) < r {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

fn quantile(mut values: Vec<f64>, q: f64) -> f64 {
    values.sort_by(f64::total_cmp);
    let i = ((values.len() - 1) as f64 * q).round() as usize;
    values[i]
}

/// The half-power crossings of `level(m)` around `k`, interpolated linearly
/// (bins); `None` if the lobe does not fall below half within reach.
fn half_power_width(level: impl Fn(isize) -> Option<f64>, k: isize, half: f64) -> Option<f64> {
    let mut left = None;
    let mut j = k;
    while let (Some(a), Some(b)) = (level(j), level(j - 1)) {
        if b <= half {
            left = Some(j as f64 - (a - half) / (a - b));
            break;
        }
        j -= 1;
        if k - j > 8 {
            break;
        }
    }
    let mut right = None;
    let mut j = k;
    while let (Some(a), Some(b)) = (level(j), level(j + 1)) {
        if b <= half {
            right = Some(j as f64 + (a - half) / (a - b));
            break;
        }
        j += 1;
        if j - k > 8 {
            break;
        }
    }
    Some(right? - left?)
}

/// The lines of `psd` (see the module doc), sorted by frequency, each
/// harmonic tagged with its family's fundamental.
pub fn detect_lines(
    psd: &Psd,
    config: &LineDetectConfig,
) -> Result<Vec<DetectedLine>, LineDetectError> {
    config.validate(psd)?;
    Ok(finish(in_band(find_lines(psd, config), config), config))
}

/// The lines of the disturbance d̂ = e / S, measured on the error's PSD:
/// each line is found and refined on e, where a sinusoid keeps the
/// window's lobe shape (S only scales it), and then taken to d̂ with
/// |S|² at its refined frequency (interpolated between the bins, in log):
/// rms / |S|, floor and peak / |S|². Ranking, `max_lines` and the harmonic
/// families are judged on d̂. Dividing the PSD first ([`disturbance_psd`])
/// skews every lobe by the slope of |S|² across it, which moves the
/// refined frequency (by 0.06 Hz at 100 Hz for an |S|² rising as f⁴, the
/// shape of S below crossover: spectra/tests/lines.rs); the prominence is
/// the same either way where S is smooth.
pub fn detect_disturbance_lines(
    error: &Psd,
    s_mag_sq: &[f64],
    config: &LineDetectConfig,
) -> Result<Vec<DetectedLine>, LineDetectError> {
    config.validate(error)?;
    check_sensitivity(error, s_mag_sq)?;
    let lines = find_lines(error, config)
        .into_iter()
        .map(|mut l| {
            let k = (l.bin_position.floor() as usize).min(s_mag_sq.len() - 2);
            let t = l.bin_position - k as f64;
            let s2 = (s_mag_sq[k].ln() * (1.0 - t) + s_mag_sq[k + 1].ln() * t).exp();
            l.rms /= s2.sqrt();
            l.floor_psd /= s2;
            l.peak_psd /= s2;
            l
        })
        .collect();
    Ok(finish(in_band(lines, config), config))
}

fn in_band(lines: Vec<DetectedLine>, config: &LineDetectConfig) -> Vec<DetectedLine> {
    lines
        .into_iter()
        .filter(|l| (config.band_lo_hz..=config.band_hi_hz).contains(&l.f_hz))
        .collect()
}

/// The `max_lines` largest by rms, sorted by frequency, harmonics tagged.
fn finish(mut lines: Vec<DetectedLine>, config: &LineDetectConfig) -> Vec<DetectedLine> {
    lines.sort_by(|a, b| b.rms.total_cmp(&a.rms));
    lines.truncate(config.max_lines);
    lines.sort_by(|a, b| a.f_hz.total_cmp(&b.f_hz));
    tag_harmonics(&mut lines, config.harmonic_tolerance);
    lines
}

/// Every line of the whole spectrum (validated config), strongest first
/// accepted, untagged.
fn find_lines(psd: &Psd, config: &LineDetectConfig) -> Vec<DetectedLine> {
    let window = psd.config.window;
    let h = window.main_lobe_half_width_bins();
    let n = psd.psd.len();
    let df = psd.df_hz();
    let p = &psd.psd;
    let reach = config.floor_reach_bins;
    let threshold = 10f64.powf(config.min_prominence_db / 10.0);
    let min_sep_bins = config.min_separation_hz.map_or(h as f64, |hz| hz / df);

    // Local maxima (DC excluded) with their floor.
    // Peaks 200 dB below the largest value are rounding, not signal.
    let max = p.iter().fold(0.0f64, |m, &v| m.max(v));
    let mut candidates: Vec<(usize, f64)> = (1..n - 1)
        .filter(|&k| p[k] > 1e-20 * max && p[k] >= p[k - 1] && p[k] > p[k + 1])
        .filter_map(|k| {
            let around: Vec<f64> = (k.saturating_sub(reach)..(k + reach + 1).min(n))
                .filter(|&j| j.abs_diff(k) > h && j > 0)
                .map(|j| p[j])
                .collect();
            if around.len() < reach {
                return None;
            }
            let floor = quantile(around, config.floor_quantile);
            (p[k] >= threshold * floor).then_some((k, floor))
        })
        .collect();
    candidates.sort_by(|a, b| p[b.0].total_cmp(&p[a.0]));

    let mean_square = window_mean_square(window);
    let mut accepted: Vec<DetectedLine> = Vec::new();
    for (k, floor) in candidates {
        let leakage: f64 = accepted
            .iter()
            .map(|l| line_density(window, df, l.rms * l.rms, l.bin_position, k))
            .sum();
        let effective_floor = floor + leakage;
        if p[k] < threshold * effective_floor {
            continue;
        }
        if accepted
            .iter()
            .any(|l| (l.bin_position - k as f64).abs() <= min_sep_bins)
        {
            continue;
        }
        let amplitude = |j: usize| (p[j] - effective_floor).max(0.0).sqrt();
        let side: isize = if p[k + 1] >= p[k - 1] { 1 } else { -1 };
        let a0 = amplitude(k);
        let a1 = amplitude((k as isize + side) as usize);
        let r = a1 / a0;
        let delta = offset_from_ratio(window, r);
        let x = k as f64 + side as f64 * delta;
        // rms: the lobe above the floor over the lobe's share of the power.
        let lobe: Vec<usize> = (k.saturating_sub(h + 1)..(k + h + 2).min(n))
            .filter(|&m| (m as f64 - x).abs() <= h as f64)
            .collect();
        let excess: f64 = lobe
            .iter()
            .map(|&m| (p[m] - effective_floor).max(0.0))
            .sum();
        let share: f64 = lobe
            .iter()
            .map(|&m| window_kernel(window, m as f64 - x).powi(2))
            .sum::<f64>()
            / mean_square;
        let power = excess * df / share;
        // Frequency 1σ: the floor's noise on the two amplitudes (each
        // magnitude carries half the floor's power, and Welch averaging
        // divides it by √segments) through dδ/dr.
        let sigma2 = effective_floor / 2.0 / psd.segments.max(1) as f64;
        let sigma_r = r * (sigma2 / (a0 * a0) + sigma2 / (a1 * a1).max(f64::MIN_POSITIVE)).sqrt();
        let step = 1e-4;
        let slope = (offset_from_ratio(window, r + step) - offset_from_ratio(window, r - step))
            / (2.0 * step);
        let f_sigma_hz = (slope.abs() * sigma_r * df).min(df);
        // Width: measured against a pure line at the same offset, each
        // at half its own peak bin above the floor.
        let measured = |m: isize| (m >= 0 && (m as usize) < n).then(|| p[m as usize]);
        let pure = |m: isize| {
            (m >= 0 && (m as usize) < n)
                .then(|| effective_floor + line_density(window, df, power, x, m as usize))
        };
        let half_measured = effective_floor + 0.5 * (p[k] - effective_floor);
        let half_pure = effective_floor + 0.5 * line_density(window, df, power, x, k);
        let lobe_width =
            half_power_width(measured, k as isize, half_measured).map_or(f64::NAN, |w| w * df);
        let pure_width = half_power_width(pure, k as isize, half_pure).map_or(f64::NAN, |w| w * df);
        let own_width = (lobe_width * lobe_width - pure_width * pure_width)
            .max(0.0)
            .sqrt();
        accepted.push(DetectedLine {
            f_hz: x * df,
            bin_position: x,
            f_sigma_hz,
            peak_psd: p[k],
            floor_psd: floor,
            prominence_db: 10.0 * (p[k] / effective_floor).log10(),
            rms: power.sqrt(),
            lobe_width_hz: lobe_width,
            width_hz: own_width,
            harmonic: None,
        });
    }
    accepted
}

/// Tags each line that is k·f₀ (k ≥ 2, within `tolerance` relative) of a
/// lower line with the lowest such f₀. `lines` sorted by frequency.
fn tag_harmonics(lines: &mut [DetectedLine], tolerance: f64) {
    for j in 1..lines.len() {
        let f = lines[j].f_hz;
        let family = (0..j).find_map(|i| {
            if lines[i].harmonic.is_some() {
                return None; // a harmonic is not a fundamental
            }
            let f0 = lines[i].f_hz;
            let k = (f / f0).round();
            (k >= 2.0 && (f / (k * f0) - 1.0).abs() <= tolerance).then_some(Harmonic {
                fundamental_hz: f0,
                fundamental_index: i,
                order: k as u32,
            })
        });
        lines[j].harmonic = family;
    }
}

/// The estimated disturbance spectrum d̂ = e / S: the error PSD divided by
/// |S(f)|² bin by bin (`s_mag_sq[k]` at `error.f_hz[k]`, from the running
/// loop's model S or a measured one). Exact where S is smooth over a line's
/// main lobe (module doc).
pub fn disturbance_psd(error: &Psd, s_mag_sq: &[f64]) -> Result<Psd, LineDetectError> {
    check_sensitivity(error, s_mag_sq)?;
    Ok(Psd {
        psd: error.psd.iter().zip(s_mag_sq).map(|(e, s)| e / s).collect(),
        ..error.clone()
    })
}

fn check_sensitivity(error: &Psd, s_mag_sq: &[f64]) -> Result<(), LineDetectError> {
    if s_mag_sq.len() != error.psd.len() {
        return Err(LineDetectError::Length {
            what: "|S|²",
            got: s_mag_sq.len(),
            expected: error.psd.len(),
        });
    }
    if let Some((bin, &value)) = s_mag_sq
        .iter()
        .enumerate()
        .find(|(_, v)| !(v.is_finite() && **v > 0.0))
    {
        return Err(LineDetectError::Sensitivity {
            bin,
            f_hz: error.f_hz[bin],
            value,
        });
    }
    Ok(())
}

/// The PSD without its lines: each line's main lobe replaced by its floor
/// and its side lobes (the window kernel at the line's power and offset)
/// subtracted elsewhere: the broadband part of the spectrum. A caller that
/// integrates |S|² against a spectrum (the rms prediction of a design)
/// takes the lines apart, each at its frequency with its rms, because a
/// Welch lobe (several Hz wide) is far wider than the notch a peak filter
/// puts into S. (The side lobes matter: a Hann line keeps 0.05 % of its
/// power outside the main lobe, which for a line 57 dB above the floor is
/// several times the floor's own power over 100 Hz.)
pub fn without_lines(psd: &Psd, lines: &[DetectedLine]) -> Psd {
    let window = psd.config.window;
    let h = window.main_lobe_half_width_bins() as f64;
    let df = psd.df_hz();
    let mut out = psd.clone();
    for line in lines {
        let power = line.rms * line.rms;
        for (m, v) in out.psd.iter_mut().enumerate() {
            if (m as f64 - line.bin_position).abs() <= h + 0.5 {
                *v = line.floor_psd;
            } else {
                let leak = line_density(window, df, power, line.bin_position, m);
                *v = (*v - leak).max(0.0);
            }
        }
    }
    out
}
