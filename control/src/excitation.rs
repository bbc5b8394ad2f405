//! Seeded excitation signals for identification and sensitivity
//! measurement: a sparse multisine on FFT bins, a (log or linear) chirp and
//! band-limited noise, behind [`Excitation`].
//!
//! Units are the caller's (µm for a reference or error injection, A for a
//! current injection). Every generator is allocation-free per sample after
//! construction and has a hard bound [`Excitation::peak_amplitude`] on
//! `|next()|`, so a caller can refuse an excitation that would saturate the
//! current before starting it.

use crate::blocks::{second_order_high_pass, second_order_low_pass};
use crate::disturbance::{ShapedNoise, component_rng, discretise_shape};
use rand::Rng;
use std::f64::consts::{FRAC_1_SQRT_2, TAU};

/// The ChaCha stream of [`BandNoise`] (its seed is the spec's own).
pub const STREAM_BAND_NOISE: u64 = 16;
/// The ChaCha stream of random multisine phases.
pub const STREAM_MULTISINE_PHASES: u64 = 17;

/// An excitation spec that cannot be realised.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("invalid excitation: `{}`: {}", .field, .reason)]
pub struct ExcitationError {
    /// The offending field.
    pub field: &'static str,
    /// Why.
    pub reason: String,
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ExcitationError {
    ExcitationError {
        field,
        reason: reason.into(),
    }
}

/// Every line's amplitude finite and ≥ 0, or the first that is not, named.
fn check_amplitudes(lines: &[MultisineLine]) -> Result<(), ExcitationError> {
    match lines
        .iter()
        .find(|l| !(l.amplitude.is_finite() && l.amplitude >= 0.0))
    {
        Some(bad) => Err(invalid(
            "amplitude",
            format!(
                "line at {} Hz: amplitude must be finite and >= 0 (got {})",
                bad.freq_hz, bad.amplitude
            ),
        )),
        None => Ok(()),
    }
}

fn check_rate(sample_rate_hz: f64) -> Result<(), ExcitationError> {
    if sample_rate_hz.is_finite() && sample_rate_hz > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            "sample_rate_hz",
            format!("must be finite and > 0 (got {sample_rate_hz})"),
        ))
    }
}

fn check_band(field: &'static str, f_hz: f64, sample_rate_hz: f64) -> Result<(), ExcitationError> {
    if f_hz.is_finite() && f_hz > 0.0 && f_hz < sample_rate_hz / 2.0 {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be in (0, {} Hz) (got {f_hz})", sample_rate_hz / 2.0),
        ))
    }
}

fn check_level(field: &'static str, v: f64) -> Result<(), ExcitationError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be finite and >= 0 (got {v})")))
    }
}

/// Phases of a multisine.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Phases {
    /// Schroeder's low-crest-factor phases, generalised to unequal line
    /// powers and sparse bins: `φ_i = −2π Σ_{j<i} (m_i − m_j) p_j` with `m`
    /// the bin numbers and `p_j` the power fraction of line `j`. The group
    /// delay at line `i` is then the cumulative power below it times the
    /// period: the sum sweeps through the lines once per period, each line
    /// getting time in proportion to its power. For contiguous equal lines
    /// (`m_i = i`) it is Schroeder's `φ_i = −π i (i−1)/N` (crest factor
    /// below 2); on a sparse log-spaced grid the sweep picture fails at the
    /// low lines and the crest factor is about 4 (40 lines, 10 Hz – 5 kHz),
    /// as for random phases: check [`Multisine::peak_amplitude`].
    Schroeder,
    /// Independent uniform phases in `[0, 2π)` from the seed.
    Random {
        /// Seed of the phases.
        seed: u64,
    },
}

/// A sparse multisine: `lines` log-spaced frequencies from `f_lo_hz` to
/// `f_hi_hz`, each snapped to the nearest bin `m · f_s/record_len` of a
/// record of `record_len` samples (DC and Nyquist excluded; a bin already
/// taken moves up to the next free one). The signal is periodic in
/// `record_len`, so every record of that length (aligned or not) holds an
/// integer number of periods of every line: no leakage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MultisineSpec {
    /// f_s (Hz).
    pub sample_rate_hz: f64,
    /// The FFT record length (samples), also the period.
    pub record_len: usize,
    /// Lowest target frequency (Hz), at least one bin.
    pub f_lo_hz: f64,
    /// Highest target frequency (Hz), below Nyquist.
    pub f_hi_hz: f64,
    /// Number of lines.
    pub lines: usize,
    /// Phase choice.
    pub phases: Phases,
}

/// One line of a [`Multisine`]: `amplitude · cos(2π bin k / N + phase)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MultisineLine {
    /// FFT bin of the record.
    pub bin: usize,
    /// `bin · f_s / N` (Hz).
    pub freq_hz: f64,
    /// Peak amplitude of the line.
    pub amplitude: f64,
    /// Phase (rad).
    pub phase_rad: f64,
}

/// A periodic multisine, tabulated over one period at construction
/// (`record_len` samples, `record_len · lines` cosines once); `next` is a
/// table read. Its peak is the exact maximum over the period.
#[derive(Clone, Debug, PartialEq)]
pub struct Multisine {
    lines: Vec<MultisineLine>,
    table: Vec<f64>,
    position: usize,
    peak: f64,
    sample_rate_hz: f64,
}

impl Multisine {
    /// The bins the spec's lines snap to, in increasing order (so that a
    /// caller can size a per-line amplitude profile from the frequencies).
    pub fn bins(spec: &MultisineSpec) -> Result<Vec<usize>, ExcitationError> {
        check_rate(spec.sample_rate_hz)?;
        if spec.record_len < 4 {
            return Err(invalid(
                "record_len",
                format!("must be at least 4 samples (got {})", spec.record_len),
            ));
        }
        if spec.lines == 0 {
            return Err(invalid("lines", "at least one line"));
        }
        let n = spec.record_len as f64;
        let resolution = spec.sample_rate_hz / n;
        let nyquist_bin = (spec.record_len - 1) / 2; // below Nyquist
        if !(spec.f_lo_hz.is_finite() && spec.f_lo_hz >= resolution * 0.5) {
            return Err(invalid(
                "f_lo_hz",
                format!(
                    "must be at least the bin spacing {resolution} Hz (got {})",
                    spec.f_lo_hz
                ),
            ));
        }
        if !(spec.f_hi_hz.is_finite() && spec.f_hi_hz >= spec.f_lo_hz) {
            return Err(invalid(
                "f_hi_hz",
                format!("must be >= f_lo_hz (got {})", spec.f_hi_hz),
            ));
        }
        if spec.f_hi_hz / resolution > nyquist_bin as f64 + 0.5 {
            return Err(invalid(
                "f_hi_hz",
                format!(
                    "must be below Nyquist {} Hz (got {})",
                    spec.sample_rate_hz / 2.0,
                    spec.f_hi_hz
                ),
            ));
        }
        let top_bin = ((spec.f_hi_hz / resolution).round() as usize).clamp(1, nyquist_bin);
        // Bounded before anything is allocated from it: no more lines than bins.
        if spec.lines > top_bin {
            return Err(invalid(
                "lines",
                format!(
                    "{} lines do not fit between {} and {} Hz at {resolution} Hz per bin",
                    spec.lines, spec.f_lo_hz, spec.f_hi_hz
                ),
            ));
        }
        let mut bins: Vec<usize> = Vec::with_capacity(spec.lines);
        let ratio = spec.f_hi_hz / spec.f_lo_hz;
        for i in 0..spec.lines {
            let f = if spec.lines == 1 {
                spec.f_lo_hz
            } else {
                spec.f_lo_hz * ratio.powf(i as f64 / (spec.lines - 1) as f64)
            };
            let mut bin = ((f / resolution).round() as usize).clamp(1, top_bin);
            if let Some(&last) = bins.last() {
                bin = bin.max(last + 1);
            }
            if bin > top_bin {
                return Err(invalid(
                    "lines",
                    format!(
                        "{} lines do not fit between {} and {} Hz at {resolution} Hz per bin",
                        spec.lines, spec.f_lo_hz, spec.f_hi_hz
                    ),
                ));
            }
            bins.push(bin);
        }
        Ok(bins)
    }

    /// Builds the multisine; `amplitude_of(freq_hz)` gives each line's peak
    /// amplitude (e.g. a constant, or one raised where |T| is small).
    pub fn new(
        spec: &MultisineSpec,
        amplitude_of: impl Fn(f64) -> f64,
    ) -> Result<Self, ExcitationError> {
        let bins = Self::bins(spec)?;
        let resolution = spec.sample_rate_hz / spec.record_len as f64;
        let mut lines: Vec<MultisineLine> = bins
            .iter()
            .map(|&bin| {
                let freq_hz = bin as f64 * resolution;
                MultisineLine {
                    bin,
                    freq_hz,
                    amplitude: amplitude_of(freq_hz),
                    phase_rad: 0.0,
                }
            })
            .collect();
        check_amplitudes(&lines)?;
        match spec.phases {
            Phases::Schroeder => {
                let total: f64 = lines.iter().map(|l| l.amplitude * l.amplitude).sum();
                let powers: Vec<f64> = lines
                    .iter()
                    .map(|l| {
                        if total > 0.0 {
                            l.amplitude * l.amplitude / total
                        } else {
                            1.0 / bins.len() as f64
                        }
                    })
                    .collect();
                for i in 0..lines.len() {
                    let s: f64 = (0..i)
                        .map(|j| (lines[i].bin - lines[j].bin) as f64 * powers[j])
                        .sum();
                    lines[i].phase_rad = (-TAU * s).rem_euclid(TAU);
                }
            }
            Phases::Random { seed } => {
                let mut rng = component_rng(seed, STREAM_MULTISINE_PHASES);
                for line in &mut lines {
                    line.phase_rad = rng.random::<f64>() * TAU;
                }
            }
        }
        Ok(Self::tabulated(lines, spec.record_len, spec.sample_rate_hz))
    }

    /// Equal amplitude on every line.
    pub fn flat(spec: &MultisineSpec, amplitude: f64) -> Result<Self, ExcitationError> {
        Self::new(spec, |_| amplitude)
    }

    /// The lines.
    pub fn lines(&self) -> &[MultisineLine] {
        &self.lines
    }

    /// The period (= record length) in samples.
    pub fn period(&self) -> usize {
        self.table.len()
    }

    /// f_s (Hz).
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// `√(Σ A_i²/2)`.
    pub fn rms(&self) -> f64 {
        (self
            .lines
            .iter()
            .map(|l| l.amplitude * l.amplitude)
            .sum::<f64>()
            / 2.0)
            .sqrt()
    }

    /// max |x| over a period (exact: the tabulated maximum).
    pub fn peak_amplitude(&self) -> f64 {
        self.peak
    }

    /// Restarts at sample 0 of the period.
    pub fn reset(&mut self) {
        self.position = 0;
    }

    /// The next sample. No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        let v = self.table[self.position];
        self.position += 1;
        if self.position == self.table.len() {
            self.position = 0;
        }
        v
    }
}

impl Multisine {
    /// The multisine of validated `lines` over a record of `record_len` samples: one
    /// period tabulated (the real-time path reads the table), its peak, from sample 0.
    fn tabulated(lines: Vec<MultisineLine>, record_len: usize, sample_rate_hz: f64) -> Self {
        let mut table = vec![0.0; record_len];
        tabulate(&lines, &mut table);
        let peak = peak_of(&table);
        Self {
            lines,
            table,
            position: 0,
            peak,
            sample_rate_hz,
        }
    }

    /// The exact peak over one period of this multisine passed through a
    /// linear system with response `h(f)` (e.g. the current it causes,
    /// C·S): `max_k |Σ |h_i| A_i cos(2π m_i k/N + φ_i + ∠h_i)|`. Allocates
    /// one period; for validation off the real-time path.
    pub fn peak_through(&self, h: impl Fn(f64) -> num_complex::Complex64) -> f64 {
        let lines: Vec<MultisineLine> = self
            .lines
            .iter()
            .map(|l| {
                let g = h(l.freq_hz);
                MultisineLine {
                    amplitude: l.amplitude * g.norm(),
                    phase_rad: l.phase_rad + g.arg(),
                    ..*l
                }
            })
            .collect();
        let mut table = vec![0.0; self.table.len()];
        tabulate(&lines, &mut table);
        peak_of(&table)
    }

    /// A multisine of explicitly given lines on the bins of a
    /// `record_len`-sample period (e.g. lines concentrated around a plant's
    /// resonances, planned from a first measurement, with phases chosen for
    /// a low crest factor): each line's `bin`, `amplitude` and `phase_rad`
    /// as given, its `freq_hz` recomputed as `bin · f_s / record_len`. The
    /// bins must be strictly increasing, above DC and below Nyquist; the
    /// amplitudes finite and ≥ 0, the phases finite. Periodic in
    /// `record_len` like every multisine: no leakage over whole periods.
    /// `Multisine::from_lines(f_s, m.period(), m.lines())` rebuilds `m`.
    pub fn from_lines(
        sample_rate_hz: f64,
        record_len: usize,
        lines: &[MultisineLine],
    ) -> Result<Self, ExcitationError> {
        check_rate(sample_rate_hz)?;
        if record_len < 4 {
            return Err(invalid(
                "record_len",
                format!("must be at least 4 samples (got {record_len})"),
            ));
        }
        if lines.is_empty() {
            return Err(invalid("lines", "at least one line"));
        }
        let nyquist_bin = (record_len - 1) / 2;
        if let Some(w) = lines.windows(2).find(|w| w[1].bin <= w[0].bin) {
            return Err(invalid(
                "lines",
                format!(
                    "bins must be strictly increasing (got {} then {})",
                    w[0].bin, w[1].bin
                ),
            ));
        }
        if let Some(bad) = lines.iter().find(|l| l.bin == 0 || l.bin > nyquist_bin) {
            return Err(invalid(
                "lines",
                format!(
                    "bin {} is not in 1..={nyquist_bin} (above DC, below Nyquist)",
                    bad.bin
                ),
            ));
        }
        let resolution = sample_rate_hz / record_len as f64;
        let lines: Vec<MultisineLine> = lines
            .iter()
            .map(|l| MultisineLine {
                freq_hz: l.bin as f64 * resolution,
                ..*l
            })
            .collect();
        check_amplitudes(&lines)?;
        if let Some(bad) = lines.iter().find(|l| !l.phase_rad.is_finite()) {
            return Err(invalid(
                "phase_rad",
                format!(
                    "line at {} Hz: phase must be finite (got {})",
                    bad.freq_hz, bad.phase_rad
                ),
            ));
        }
        Ok(Self::tabulated(lines, record_len, sample_rate_hz))
    }
}

/// `table[k] = Σ A cos(2π m k/N + φ)` over one period.
fn tabulate(lines: &[MultisineLine], table: &mut [f64]) {
    let n = table.len();
    let step = TAU / n as f64;
    table.fill(0.0);
    for line in lines {
        for (k, v) in table.iter_mut().enumerate() {
            // The index modulo N keeps the argument exact and small.
            let m = (line.bin * k) % n;
            *v += line.amplitude * (step * m as f64 + line.phase_rad).cos();
        }
    }
}

fn peak_of(table: &[f64]) -> f64 {
    table.iter().fold(0.0f64, |m, v| m.max(v.abs()))
}

/// How a chirp's frequency moves from f0 to f1.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sweep {
    /// `f(t) = f0 + (f1 − f0) t/D`.
    Linear,
    /// `f(t) = f0 (f1/f0)^{t/D}`: equal time per decade.
    Logarithmic,
}

/// A swept sine `amplitude · sin φ(t)` from `f0_hz` to `f1_hz` in
/// `duration_s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ChirpSpec {
    /// f_s (Hz).
    pub sample_rate_hz: f64,
    /// Start frequency (Hz).
    pub f0_hz: f64,
    /// End frequency (Hz).
    pub f1_hz: f64,
    /// Duration of one sweep (s).
    pub duration_s: f64,
    /// Peak amplitude.
    pub amplitude: f64,
    /// Linear or logarithmic.
    pub sweep: Sweep,
    /// Start again at f0 after each sweep (the phase restarts at 0); else
    /// the output is 0 after one sweep.
    pub repeating: bool,
}

/// A chirp; the phase is computed in closed form from the sample index
/// within the sweep, so it does not drift.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Chirp {
    spec: ChirpSpec,
    sweep_len: u64,
    k: u64,
    finished: bool,
    /// ln(f1/f0).
    log_ratio: f64,
}

impl Chirp {
    /// Builds the chirp.
    pub fn new(spec: ChirpSpec) -> Result<Self, ExcitationError> {
        check_rate(spec.sample_rate_hz)?;
        check_band("f0_hz", spec.f0_hz, spec.sample_rate_hz)?;
        check_band("f1_hz", spec.f1_hz, spec.sample_rate_hz)?;
        check_level("amplitude", spec.amplitude)?;
        let samples = spec.duration_s * spec.sample_rate_hz;
        if !(samples.is_finite() && samples >= 1.0) {
            return Err(invalid(
                "duration_s",
                format!("must last at least one sample (got {} s)", spec.duration_s),
            ));
        }
        Ok(Self {
            spec,
            sweep_len: samples.round() as u64,
            k: 0,
            finished: false,
            log_ratio: (spec.f1_hz / spec.f0_hz).ln(),
        })
    }

    /// Samples per sweep.
    pub fn sweep_len(&self) -> u64 {
        self.sweep_len
    }

    /// Instantaneous frequency at `t_s` into a sweep (Hz).
    pub fn frequency_at(&self, t_s: f64) -> f64 {
        let (f0, f1, d) = (self.spec.f0_hz, self.spec.f1_hz, self.spec.duration_s);
        match self.spec.sweep {
            Sweep::Linear => f0 + (f1 - f0) * t_s / d,
            Sweep::Logarithmic => f0 * (self.log_ratio * t_s / d).exp(),
        }
    }

    fn phase_at(&self, t: f64) -> f64 {
        let (f0, f1, d) = (self.spec.f0_hz, self.spec.f1_hz, self.spec.duration_s);
        match self.spec.sweep {
            Sweep::Linear => TAU * (f0 * t + (f1 - f0) * t * t / (2.0 * d)),
            Sweep::Logarithmic if self.log_ratio.abs() < 1e-12 => TAU * f0 * t,
            Sweep::Logarithmic => TAU * f0 * d / self.log_ratio * (self.log_ratio * t / d).exp_m1(),
        }
    }

    /// The amplitude (a hard bound on |x|).
    pub fn peak_amplitude(&self) -> f64 {
        self.spec.amplitude
    }

    /// Restarts the sweep.
    pub fn reset(&mut self) {
        self.k = 0;
        self.finished = false;
    }

    /// The next sample. No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        if self.finished {
            return 0.0;
        }
        let t = self.k as f64 / self.spec.sample_rate_hz;
        let v = self.spec.amplitude * self.phase_at(t).sin();
        self.k += 1;
        if self.k == self.sweep_len {
            self.k = 0;
            self.finished = !self.spec.repeating;
        }
        v
    }
}

/// Gaussian noise band-limited by a 2nd-order Butterworth high-pass at
/// `lo_hz` and a 2nd-order Butterworth low-pass at `hi_hz` (pole-zero
/// matched), scaled analytically to `rms` and started stationary (as the
/// disturbance model's components), then clipped at `crest_factor · rms` so
/// that the peak is bounded (at a crest factor of 4 the clipping touches
/// 6·10⁻⁵ of the samples and lowers the rms by about 10⁻⁵ relative).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandNoiseSpec {
    /// f_s (Hz).
    pub sample_rate_hz: f64,
    /// High-pass corner (Hz).
    pub lo_hz: f64,
    /// Low-pass corner (Hz), above `lo_hz`.
    pub hi_hz: f64,
    /// Stationary rms before clipping.
    pub rms: f64,
    /// Seed (stream [`STREAM_BAND_NOISE`]).
    pub seed: u64,
    /// Clip level in units of rms (at least 1).
    pub crest_factor: f64,
}

/// Band-limited noise; see [`BandNoiseSpec`].
#[derive(Clone, Debug)]
pub struct BandNoise {
    noise: ShapedNoise,
    limit: f64,
}

impl BandNoise {
    /// Builds the generator.
    pub fn new(spec: &BandNoiseSpec) -> Result<Self, ExcitationError> {
        check_rate(spec.sample_rate_hz)?;
        check_band("lo_hz", spec.lo_hz, spec.sample_rate_hz)?;
        check_band("hi_hz", spec.hi_hz, spec.sample_rate_hz)?;
        if spec.hi_hz <= spec.lo_hz {
            return Err(invalid(
                "hi_hz",
                format!("must be above lo_hz {} (got {})", spec.lo_hz, spec.hi_hz),
            ));
        }
        check_level("rms", spec.rms)?;
        if !(spec.crest_factor.is_finite() && spec.crest_factor >= 1.0) {
            return Err(invalid(
                "crest_factor",
                format!("must be finite and >= 1 (got {})", spec.crest_factor),
            ));
        }
        let sections = discretise_shape(
            &[
                second_order_high_pass(spec.lo_hz, FRAC_1_SQRT_2),
                second_order_low_pass(spec.hi_hz, FRAC_1_SQRT_2),
            ],
            1.0 / spec.sample_rate_hz,
        )
        .map_err(|e| invalid("hi_hz", e.to_string()))?;
        let noise = ShapedNoise::new(
            sections,
            spec.rms,
            component_rng(spec.seed, STREAM_BAND_NOISE),
        )
        .map_err(|e| invalid("lo_hz", e))?;
        Ok(Self {
            noise,
            limit: spec.crest_factor * spec.rms,
        })
    }

    /// The stationary rms (before clipping).
    pub fn rms(&self) -> f64 {
        self.noise.rms()
    }

    /// The clip level.
    pub fn peak_amplitude(&self) -> f64 {
        self.limit
    }

    /// The next sample. No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        self.noise.next().clamp(-self.limit, self.limit)
    }
}

/// Any excitation.
#[derive(Clone, Debug)]
pub enum Excitation {
    /// No excitation (0 on every sample).
    Off,
    /// A multisine.
    Multisine(Multisine),
    /// A chirp.
    Chirp(Chirp),
    /// Band-limited noise (boxed: its generator state is large).
    BandNoise(Box<BandNoise>),
    /// A recorded excitation played back sample for sample (the replay of a recording:
    /// the controller sees the reference it saw in the loop).
    Playback(Playback),
}

/// A recorded excitation (µm per sample), played back in order; 0 after its end.
#[derive(Clone, Debug, PartialEq)]
pub struct Playback {
    values: Vec<f64>,
    position: usize,
    peak: f64,
}

impl Playback {
    /// From the recorded values; every one must be finite.
    pub fn new(values: Vec<f64>) -> Result<Self, ExcitationError> {
        if let Some(&bad) = values.iter().find(|v| !v.is_finite()) {
            return Err(invalid(
                "playback",
                format!("a recorded value is not finite ({bad})"),
            ));
        }
        let peak = values.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        Ok(Self {
            values,
            position: 0,
            peak,
        })
    }

    /// The next recorded value (0 after the end). No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream: 0 after the recording's end, not None"
    )]
    pub fn next(&mut self) -> f64 {
        let v = self.values.get(self.position).copied().unwrap_or(0.0);
        self.position += 1;
        v
    }
}

impl Excitation {
    /// The next sample. No allocation.
    #[inline]
    #[allow(
        clippy::should_implement_trait,
        reason = "an endless stream with no end of iteration: the value itself, not an Option"
    )]
    pub fn next(&mut self) -> f64 {
        match self {
            Self::Off => 0.0,
            Self::Multisine(m) => m.next(),
            Self::Chirp(c) => c.next(),
            Self::BandNoise(b) => b.next(),
            Self::Playback(p) => p.next(),
        }
    }

    /// A hard bound on `|next()|`.
    pub fn peak_amplitude(&self) -> f64 {
        match self {
            Self::Off => 0.0,
            Self::Multisine(m) => m.peak_amplitude(),
            Self::Chirp(c) => c.peak_amplitude(),
            Self::BandNoise(b) => b.peak_amplitude(),
            Self::Playback(p) => p.peak,
        }
    }
}

impl From<Multisine> for Excitation {
    fn from(m: Multisine) -> Self {
        Self::Multisine(m)
    }
}

impl From<Chirp> for Excitation {
    fn from(c: Chirp) -> Self {
        Self::Chirp(c)
    }
}

impl From<BandNoise> for Excitation {
    fn from(b: BandNoise) -> Self {
        Self::BandNoise(Box::new(b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FS: f64 = 20_000.0;

    fn spec(lines: usize, phases: Phases) -> MultisineSpec {
        MultisineSpec {
            sample_rate_hz: FS,
            record_len: 20_000,
            f_lo_hz: 10.0,
            f_hi_hz: 5_000.0,
            lines,
            phases,
        }
    }

    #[test]
    fn multisine_lines_sit_on_distinct_bins_and_the_signal_is_periodic() {
        let mut m = Multisine::flat(&spec(40, Phases::Schroeder), 0.1).unwrap();
        let bins: Vec<usize> = m.lines().iter().map(|l| l.bin).collect();
        assert_eq!(bins.len(), 40);
        assert!(bins.windows(2).all(|w| w[1] > w[0]), "{bins:?}");
        assert_eq!(bins[0], 10);
        assert_eq!(*bins.last().unwrap(), 5_000);
        let first: Vec<f64> = (0..m.period()).map(|_| m.next()).collect();
        let second: Vec<f64> = (0..m.period()).map(|_| m.next()).collect();
        assert_eq!(first, second);
        // Well below the √(2N) ≈ 8.9 of aligned phases.
        let crest = m.peak_amplitude() / m.rms();
        assert!(crest < 4.5, "crest factor {crest}");
        let rms = (first.iter().map(|v| v * v).sum::<f64>() / first.len() as f64).sqrt();
        assert!((rms / m.rms() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_line_count_beyond_the_bins_is_refused_before_anything_is_allocated() {
        // usize::MAX lines would ask `Vec::with_capacity` for 2^67 bytes
        // (an abort, not an error) if the count were not bounded first.
        for lines in [usize::MAX, u32::MAX as usize, 5_001, 4_992] {
            match Multisine::bins(&spec(lines, Phases::Schroeder)) {
                Err(e) => assert_eq!(e.field, "lines", "{e}"),
                Ok(bins) => panic!("{lines} lines: {} bins", bins.len()),
            }
        }
        // 10 .. 5000 Hz at 1 Hz per bin holds 4 991 bins, all of them usable
        assert_eq!(
            Multisine::bins(&spec(4_991, Phases::Schroeder))
                .unwrap()
                .len(),
            4_991
        );
    }

    #[test]
    fn schroeder_phases_on_contiguous_lines_have_a_low_crest_factor() {
        let mut s = spec(40, Phases::Schroeder);
        (s.f_lo_hz, s.f_hi_hz) = (100.0, 139.0);
        let m = Multisine::flat(&s, 1.0).unwrap();
        assert_eq!(m.lines()[39].bin, 139);
        let crest = m.peak_amplitude() / m.rms();
        assert!(crest < 2.0, "crest factor {crest}");
    }

    #[test]
    fn multisine_profile_and_refusals() {
        let m = Multisine::new(&spec(5, Phases::Random { seed: 3 }), |f| f / 1000.0).unwrap();
        for l in m.lines() {
            assert!((l.amplitude - l.freq_hz / 1000.0).abs() < 1e-15);
        }
        assert!(Multisine::flat(&spec(6000, Phases::Schroeder), 1.0).is_err());
        let mut s = spec(5, Phases::Schroeder);
        s.f_hi_hz = 10_000.0;
        assert!(Multisine::flat(&s, 1.0).is_err());
        assert!(Multisine::new(&spec(5, Phases::Schroeder), |_| f64::NAN).is_err());
    }

    #[test]
    fn a_multisine_from_its_lines_is_the_same_signal() {
        let s = spec(12, Phases::Random { seed: 5 });
        let from_spec = Multisine::new(&s, |f| 1e-3 * f.sqrt()).unwrap();
        let rebuilt = Multisine::from_lines(FS, s.record_len, from_spec.lines()).unwrap();
        assert_eq!(rebuilt, from_spec);
        let line = |bin: usize, amplitude: f64, phase_rad: f64| MultisineLine {
            bin,
            freq_hz: 0.0,
            amplitude,
            phase_rad,
        };
        let m = Multisine::from_lines(
            FS,
            20_000,
            &[
                line(4500, 1.0, 0.0),
                line(4503, 0.5, 1.0),
                line(4507, 0.2, 2.0),
            ],
        )
        .unwrap();
        assert_eq!(m.lines()[1].freq_hz, 4503.0);
        assert!(
            (m.peak_amplitude() - 1.7).abs() < 0.2,
            "{}",
            m.peak_amplitude()
        );
        let bad = |lines: &[MultisineLine]| Multisine::from_lines(FS, 20_000, lines).is_err();
        assert!(bad(&[line(10, 1.0, 0.0), line(10, 1.0, 0.0)]));
        assert!(bad(&[line(0, 1.0, 0.0)]));
        assert!(bad(&[line(10_000, 1.0, 0.0)]));
        assert!(bad(&[line(10, f64::NAN, 0.0)]));
        assert!(bad(&[line(10, 1.0, f64::INFINITY)]));
        assert!(bad(&[]));
    }

    #[test]
    fn chirp_sweeps_and_stops() {
        let mut c = Chirp::new(ChirpSpec {
            sample_rate_hz: FS,
            f0_hz: 10.0,
            f1_hz: 1000.0,
            duration_s: 0.5,
            amplitude: 0.2,
            sweep: Sweep::Logarithmic,
            repeating: false,
        })
        .unwrap();
        assert!((c.frequency_at(0.25) - 100.0).abs() < 1e-9);
        let xs: Vec<f64> = (0..20_000).map(|_| c.next()).collect();
        assert!(xs.iter().all(|v| v.abs() <= 0.2));
        assert!(xs[..10_000].iter().any(|v| v.abs() > 0.19));
        assert!(xs[10_000..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn band_noise_is_bounded_and_near_its_rms() {
        let mut b = BandNoise::new(&BandNoiseSpec {
            sample_rate_hz: FS,
            lo_hz: 200.0,
            hi_hz: 2000.0,
            rms: 0.05,
            seed: 9,
            crest_factor: 4.0,
        })
        .unwrap();
        let n = 400_000;
        let mut sum = 0.0;
        for _ in 0..n {
            let v = b.next();
            assert!(v.abs() <= b.peak_amplitude());
            sum += v * v;
        }
        let rms = (sum / n as f64).sqrt();
        assert!((rms / 0.05 - 1.0).abs() < 0.02, "{rms}");
    }
}
