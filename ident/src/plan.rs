//! The line plan: which multisine lines each pass excites, with which
//! amplitudes, for how long.
//!
//! * **First pass**: `first_pass.lines` log-spaced lines over the band on
//!   the bins of a 0.2 s period (5 Hz), as the experiment's identification;
//!   it finds the peaks and dips.
//! * **Refining pass**: lines on the bins of a 1 s period (1 Hz) placed
//!   around every mode of the preliminary fit at offsets in units of its
//!   half-power half-width ζf (`refine_pass.offsets`: seven lines within
//!   ±ζf, four more on each skirt), widened to ±3σ of the preliminary
//!   frequency where that is uncertain, plus a sparse log-spaced
//!   background. 1 Hz bins put 27 lines across the narrowest mode of the
//!   paper (4.5 kHz, 2ζf = 27 Hz) and keep ≥ 3 within ±ζf down to
//!   ζf = 1.5 Hz (ζ = 0.0003 at 5 kHz); a 1 s period still leaves some
//!   45 periods to average (and to estimate the coherence from) in the
//!   remaining budget. A narrower mode lengthens the period.
//!
//! # Amplitudes
//!
//! Per line, for equal relative accuracy of T̂ (as rt-loop's
//! `IdentificationMultisine`): over a record of `T_rec` seconds the error of
//! a line's T̂ per quadrature component, relative, is `√(G_y/T_rec)/(|T| a)`
//! (`G_y` the output noise density, `control::disturbance::output_noise_density`
//! through |S|), so `a = √(G_y/T_rec)/(|T| ε)` for a target ε. T is the
//! identification loop's on a sizing plant: the first pass uses the
//! configured plant **without its modes** (the modes are what is looked
//! for; a sizing model with them would starve the lines near where the
//! model, not the plant, resonates), a refining pass the preliminary fit.
//! The design must respect the limits: the exact peak current through C·S
//! (`Multisine::peak_through`) within `current_fraction` of the current
//! limit and the peak at the sensor (through T) within `output_fraction` of
//! half the range. The phases are chosen for a low peak of the current
//! (crest-factor reduction by clipping, Van der Ouderaa et al.: about 2.5
//! instead of the 3.5-4 of random phases on these sparse lines); if the
//! design is still over a limit, the current amplitude `|C S| a` of the
//! dearest lines (the top of the band, where |T| is small and |C S| about
//! 1.6 A/µm) is capped at a common level found by bisection: the cheap lines
//! keep the design accuracy, the capped ones get what the current allows
//! (`LinePlan::expected_rel_sigma`), but in a refining pass never less
//! than `refine_pass.max_rel_sigma` allows (the band-edge line at 5 kHz,
//! the dearest, would otherwise keep a 1σ of 5° when the 4.5 kHz mode that
//! lifts |T| there has moved away). A uniform scale would instead spend the
//! whole shortfall on every line (in the first pass it took the 200 Hz
//! lines from 2 % to 10 %).

use crate::IdentError;
use crate::config::IdentConfig;
use crate::model::{ModalPair, ModelParams};
use control::analysis::DiscreteLoop;
use control::disturbance::output_noise_density;
use control::excitation::{Multisine, MultisineLine, MultisineSpec, Phases};
use control::{DiscreteController, Plant, Settings};
use num_complex::Complex64;
use serde::Serialize;
use std::f64::consts::TAU;

/// What a pass excites.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LinePlan {
    /// 0 for the first pass.
    pub pass: usize,
    /// f_s (Hz).
    pub sample_rate_hz: f64,
    /// Multisine period = analysis segment (samples).
    pub period: usize,
    /// Line bins of the period, increasing.
    pub bins: Vec<usize>,
    /// Peak amplitude per line (µm, added to the reference).
    pub amplitudes_um: Vec<f64>,
    /// Phase per line (rad), chosen for a low peak current.
    pub phases_rad: Vec<f64>,
    /// Periods to let pass before recording.
    pub settle_periods: usize,
    /// Periods to record.
    pub record_periods: usize,
    /// The design relative error of T̂ per line before the limits.
    pub target_rel_sigma: f64,
    /// The expected relative error of T̂ per line on the sizing plant:
    /// `target_rel_sigma`, or more where the limits capped the line.
    pub expected_rel_sigma: Vec<f64>,
    /// Exact peak current of the excitation through C·S on the sizing
    /// plant (A).
    pub peak_current_a: f64,
    /// Peak of the excitation's response at the sensor through T (µm).
    pub peak_output_um: f64,
    /// Why each line is there: `None` background, `Some(i)` around mode `i`
    /// of the preliminary model.
    pub purpose: Vec<Option<usize>>,
}

impl LinePlan {
    /// The plan of a pass read back from its record (`analyzer identify`):
    /// what the excitation itself tells — the period, the lines' bins,
    /// amplitudes and phases (the phases relative to the record's first
    /// sample) and the whole periods recorded — and nothing the record
    /// cannot tell. The settling before the record is not in it
    /// (`settle_periods` 0, so `duration_s` is the recorded time only); the
    /// design figures of the sizing plant were never recorded:
    /// `target_rel_sigma`, `peak_current_a` and `peak_output_um` are NaN,
    /// `expected_rel_sigma` is empty, and every line's `purpose` is `None`
    /// (why a line was placed is not recorded). The estimate and the fit
    /// use only the pass index, the sample rate, the period and the bins,
    /// so a plan read back gives the same lines as the plan that ran.
    /// `Multisine::from_lines` validates the lines (`multisine`).
    pub fn from_record(
        pass: usize,
        sample_rate_hz: f64,
        period: usize,
        lines: &[MultisineLine],
        record_periods: usize,
    ) -> Result<Self, IdentError> {
        let plan = Self {
            pass,
            sample_rate_hz,
            period,
            bins: lines.iter().map(|l| l.bin).collect(),
            amplitudes_um: lines.iter().map(|l| l.amplitude).collect(),
            phases_rad: lines.iter().map(|l| l.phase_rad).collect(),
            settle_periods: 0,
            record_periods,
            target_rel_sigma: f64::NAN,
            expected_rel_sigma: Vec::new(),
            peak_current_a: f64::NAN,
            peak_output_um: f64::NAN,
            purpose: vec![None; lines.len()],
        };
        plan.multisine()?;
        Ok(plan)
    }

    /// Line frequencies (Hz).
    pub fn frequencies_hz(&self) -> Vec<f64> {
        let df = self.bin_hz();
        self.bins.iter().map(|&b| b as f64 * df).collect()
    }

    /// Bin spacing (Hz).
    pub fn bin_hz(&self) -> f64 {
        self.sample_rate_hz / self.period as f64
    }

    /// The excitation to add to the reference (identify mode, C_60).
    pub fn multisine(&self) -> Result<Multisine, IdentError> {
        let lines: Vec<MultisineLine> = self
            .bins
            .iter()
            .zip(&self.amplitudes_um)
            .zip(&self.phases_rad)
            .map(|((&bin, &amplitude), &phase_rad)| MultisineLine {
                bin,
                freq_hz: 0.0,
                amplitude,
                phase_rad,
            })
            .collect();
        Multisine::from_lines(self.sample_rate_hz, self.period, &lines)
            .map_err(|e| IdentError::Plan(e.to_string()))
    }

    /// Samples to let pass after the excitation starts.
    pub fn settle_samples(&self) -> usize {
        self.settle_periods * self.period
    }

    /// Samples to record after the settling.
    pub fn record_samples(&self) -> usize {
        self.record_periods * self.period
    }

    /// Settling plus record (samples).
    pub fn total_samples(&self) -> usize {
        self.settle_samples() + self.record_samples()
    }

    /// Settling plus record (s).
    pub fn duration_s(&self) -> f64 {
        self.total_samples() as f64 / self.sample_rate_hz
    }
}

/// The identification loop (C_60) on a sizing plant: T and C·S per line.
struct Sizing<'a> {
    settings: &'a Settings,
    c60: &'a DiscreteController,
    sampled: DiscreteLoop,
}

impl<'a> Sizing<'a> {
    fn new(settings: &'a Settings, c60: &'a DiscreteController, plant: &Plant) -> Self {
        Self {
            settings,
            c60,
            sampled: DiscreteLoop::new(c60, plant),
        }
    }

    fn t(&self, f: f64) -> Complex64 {
        let l = self.sampled.response(f);
        l / (1.0 + l)
    }

    fn current_gain(&self, f: f64) -> Complex64 {
        self.c60.response(f) * (1.0 - self.t(f))
    }

    fn amplitude(&self, f: f64, record_s: f64, target: f64) -> f64 {
        let t = self.t(f);
        let g = output_noise_density(self.settings, (1.0 - t).norm(), f);
        (g / record_s).sqrt() / (t.norm() * target)
    }
}

/// Sums of cosines on the bins of one period, by table: the peaks of the
/// excitation's current and sensor signals for given amplitudes and phases,
/// and the phases' crest-factor reduction. Allocates its tables once.
struct Synth {
    n: usize,
    cos: Vec<f64>,
    sin: Vec<f64>,
    bins: Vec<usize>,
    buffer: Vec<f64>,
}

impl Synth {
    fn new(period: usize, bins: &[usize]) -> Self {
        let step = TAU / period as f64;
        Self {
            n: period,
            cos: (0..period).map(|m| (step * m as f64).cos()).collect(),
            sin: (0..period).map(|m| (step * m as f64).sin()).collect(),
            bins: bins.to_vec(),
            buffer: vec![0.0; period],
        }
    }

    /// `x[k] = Σ c_i cos(2π b_i k/N + ψ_i)` into the buffer; its peak.
    fn synthesise(&mut self, c: &[f64], psi: &[f64]) -> f64 {
        self.buffer.fill(0.0);
        for (i, &b) in self.bins.iter().enumerate() {
            let (ci, si) = (c[i] * psi[i].cos(), c[i] * psi[i].sin());
            let mut m = 0usize;
            for v in self.buffer.iter_mut() {
                *v += ci * self.cos[m] - si * self.sin[m];
                m += b;
                if m >= self.n {
                    m -= self.n;
                }
            }
        }
        self.buffer.iter().fold(0.0f64, |p, v| p.max(v.abs()))
    }

    /// Phases for a low peak of `Σ c_i cos(2π b_i k/N + ψ_i)`: the clipping
    /// algorithm of Van der Ouderaa, Schoukens and Renneboog (1988): clip
    /// the signal a little below its peak, keep the clipped signal's phases
    /// at the lines, repeat; the best phases seen are returned. From
    /// seeded random phases.
    fn low_crest_phases(&mut self, c: &[f64], seed: u64, iterations: usize) -> Vec<f64> {
        let mut state = seed ^ 0x9e37_79b9_7f4a_7c15;
        let mut uniform = || {
            // splitmix64
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut psi: Vec<f64> = c.iter().map(|_| TAU * uniform()).collect();
        let mut peak = self.synthesise(c, &psi);
        let mut best = (peak, psi.clone());
        let rms = (c.iter().map(|v| v * v).sum::<f64>() / 2.0).sqrt();
        for _ in 0..iterations {
            let level = (0.9 * peak).max(1.2 * rms);
            for v in &mut self.buffer {
                *v = v.clamp(-level, level);
            }
            for (i, &b) in self.bins.iter().enumerate() {
                let (mut re, mut im) = (0.0, 0.0);
                let mut m = 0usize;
                for v in &self.buffer {
                    re += v * self.cos[m];
                    im -= v * self.sin[m];
                    m += b;
                    if m >= self.n {
                        m -= self.n;
                    }
                }
                if re != 0.0 || im != 0.0 {
                    psi[i] = im.atan2(re);
                }
            }
            peak = self.synthesise(c, &psi);
            if peak < best.0 {
                best = (peak, psi.clone());
            }
        }
        best.1
    }
}

/// Iterations of the crest-factor reduction.
const CREST_ITERATIONS: usize = 40;

/// Sizes the amplitudes of `bins`, chooses the phases, applies the limits.
#[allow(clippy::too_many_arguments)]
fn sized_plan(
    settings: &Settings,
    c60: &DiscreteController,
    config: &IdentConfig,
    sizing_plant: &Plant,
    pass: usize,
    period: usize,
    bins: Vec<usize>,
    purpose: Vec<Option<usize>>,
    settle_periods: usize,
    record_periods: usize,
    target_rel_sigma: f64,
    max_rel_sigma: f64,
) -> Result<LinePlan, IdentError> {
    let fs = settings.sampling.fs_hz;
    let sizing = Sizing::new(settings, c60, sizing_plant);
    let df = fs / period as f64;
    let record_s = (record_periods * period) as f64 / fs;
    let design: Vec<f64> = bins
        .iter()
        .map(|&b| sizing.amplitude(b as f64 * df, record_s, target_rel_sigma))
        .collect();
    let current_limit = config.current_fraction * settings.actuator.current_limit_a;
    let output_limit = config.output_fraction * settings.sensor.range_um / 2.0;
    let current_gain: Vec<Complex64> = bins
        .iter()
        .map(|&b| sizing.current_gain(b as f64 * df))
        .collect();
    let output_gain: Vec<Complex64> = bins.iter().map(|&b| sizing.t(b as f64 * df)).collect();
    let mut synth = Synth::new(period, &bins);
    // Phases for a low peak of the current (the binding limit): chosen on
    // the current signal, then shifted back by ∠(C S) to the reference.
    let phases_for = |synth: &mut Synth, amplitudes: &[f64]| -> Vec<f64> {
        let c: Vec<f64> = amplitudes
            .iter()
            .zip(&current_gain)
            .map(|(a, g)| a * g.norm())
            .collect();
        synth
            .low_crest_phases(&c, config.phase_seed, CREST_ITERATIONS)
            .iter()
            .zip(&current_gain)
            .map(|(psi, g)| (psi - g.arg()).rem_euclid(TAU))
            .collect()
    };
    // The load: the larger of the peak current and the peak output, each
    // relative to its limit.
    let load = |synth: &mut Synth, amplitudes: &[f64], phases: &[f64]| -> f64 {
        let through = |synth: &mut Synth, gain: &[Complex64]| {
            let c: Vec<f64> = amplitudes
                .iter()
                .zip(gain)
                .map(|(a, g)| a * g.norm())
                .collect();
            let psi: Vec<f64> = phases.iter().zip(gain).map(|(p, g)| p + g.arg()).collect();
            synth.synthesise(&c, &psi)
        };
        (through(synth, &current_gain) / current_limit)
            .max(through(synth, &output_gain) / output_limit)
    };
    let mut amplitudes = design.clone();
    let mut phases = phases_for(&mut synth, &amplitudes);
    if load(&mut synth, &amplitudes, &phases) > 1.0 {
        // Over the limits: cap the current amplitude |C S| a of the
        // dearest lines at a common level found by bisection (the phases
        // kept), so the cheap lines keep their design accuracy; then the
        // phases again for the capped amplitudes.
        // No line is capped below the amplitude of `max_rel_sigma`: a line
        // at the band's edge, where |T| is smallest, would otherwise be
        // left with a 1σ of several degrees, more than the fit is judged
        // by; the current it keeps comes off the common cap of the others.
        let capped = |cap: f64| -> Vec<f64> {
            design
                .iter()
                .zip(&current_gain)
                .map(|(&a, g)| {
                    a.min(cap / g.norm())
                        .max(a * target_rel_sigma / max_rel_sigma)
                })
                .collect()
        };
        let top = design
            .iter()
            .zip(&current_gain)
            .map(|(a, g)| a * g.norm())
            .fold(0.0f64, f64::max);
        let (mut lo, mut hi) = (0.0, top);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if load(&mut synth, &capped(mid), &phases) > 1.0 {
                hi = mid;
            } else {
                lo = mid;
            }
            if hi - lo < 1e-3 * top {
                break;
            }
        }
        amplitudes = capped(lo);
        phases = phases_for(&mut synth, &amplitudes);
    }
    // The new phases may land a little above 1: scale the rest off.
    let l = load(&mut synth, &amplitudes, &phases);
    if l > 1.0 {
        amplitudes.iter_mut().for_each(|a| *a /= l);
    }
    let mut plan = LinePlan {
        pass,
        sample_rate_hz: fs,
        period,
        amplitudes_um: amplitudes,
        bins,
        phases_rad: phases,
        settle_periods,
        record_periods,
        target_rel_sigma,
        expected_rel_sigma: Vec::new(),
        peak_current_a: 0.0,
        peak_output_um: 0.0,
        purpose,
    };
    plan.expected_rel_sigma = design
        .iter()
        .zip(&plan.amplitudes_um)
        .map(|(a, b)| target_rel_sigma * a / b)
        .collect();
    // The exact peaks of the multisine itself through C·S and T.
    let m = plan.multisine()?;
    plan.peak_current_a = m.peak_through(|f| sizing.current_gain(f));
    plan.peak_output_um = m.peak_through(|f| sizing.t(f));
    Ok(plan)
}

/// The configured plant without its modes: the first pass's sizing model.
pub fn mode_free_plant(settings: &Settings) -> Plant {
    Plant {
        modes: Vec::new(),
        ..settings.plant()
    }
}

/// The first pass: log-spaced lines over the band, sized on the mode-free
/// plant.
pub fn first_pass(
    settings: &Settings,
    c60: &DiscreteController,
    config: &IdentConfig,
) -> Result<LinePlan, IdentError> {
    let fp = &config.first_pass;
    let spec = MultisineSpec {
        sample_rate_hz: settings.sampling.fs_hz,
        record_len: fp.period,
        f_lo_hz: config.band_hz[0],
        f_hi_hz: config.band_hz[1],
        lines: fp.lines,
        phases: Phases::Schroeder,
    };
    let bins = Multisine::bins(&spec).map_err(|e| IdentError::Plan(e.to_string()))?;
    let purpose = vec![None; bins.len()];
    sized_plan(
        settings,
        c60,
        config,
        &mode_free_plant(settings),
        0,
        fp.period,
        bins,
        purpose,
        fp.settle_periods,
        fp.record_periods,
        fp.target_rel_sigma,
        f64::INFINITY,
    )
}

/// A mode of the preliminary fit with the 1σ of its frequency (Hz).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ModeToResolve {
    /// The mode.
    pub mode: ModalPair,
    /// 1σ of its frequency (Hz) from the preliminary fit.
    pub freq_sigma_hz: f64,
}

/// The bins of a refining pass: for every mode, `0` and `±u·ζf` for each
/// configured offset `u`, the dense part (|u| ≤ 1) widened to cover ±3σ of
/// the frequency at the same spacing; plus the log-spaced background.
/// Returns the bins and each one's purpose (the first mode that asked for
/// it, or the background).
pub fn refine_bins(
    modes: &[ModeToResolve],
    config: &IdentConfig,
    period: usize,
    sample_rate_hz: f64,
) -> (Vec<usize>, Vec<Option<usize>>) {
    let df = sample_rate_hz / period as f64;
    let [lo, hi] = config.band_hz;
    let to_bin = |f: f64| (f / df).round() as usize;
    let (lo_bin, hi_bin) = (to_bin(lo).max(1), to_bin(hi).min((period - 1) / 2));
    let mut wanted: Vec<(usize, Option<usize>)> = Vec::new();
    let rp = &config.refine_pass;
    let nb = rp.background_lines;
    for i in 0..nb {
        let f = if nb == 1 {
            lo
        } else {
            lo * (hi / lo).powf(i as f64 / (nb - 1) as f64)
        };
        wanted.push((to_bin(f), None));
    }
    for (index, m) in modes.iter().enumerate() {
        let f0 = m.mode.freq_hz;
        let hw = m.mode.zeta * f0;
        let mut offsets_hz: Vec<f64> = vec![0.0];
        for &u in &rp.offsets {
            offsets_hz.push(u * hw);
            offsets_hz.push(-u * hw);
        }
        // Widen the dense part to ±3σ of the frequency, at the spacing of
        // the dense offsets.
        let dense_step = rp
            .offsets
            .iter()
            .copied()
            .filter(|&u| u <= 1.0)
            .fold(1.0f64, f64::min)
            * hw;
        let reach = 3.0 * m.freq_sigma_hz;
        if reach > hw && dense_step > 0.0 {
            let steps = (reach / dense_step).ceil() as i64;
            let steps = steps.min(200);
            for k in -steps..=steps {
                offsets_hz.push(k as f64 * dense_step);
            }
        }
        for o in offsets_hz {
            wanted.push((to_bin(f0 + o), Some(index)));
        }
    }
    wanted.retain(|&(b, _)| (lo_bin..=hi_bin).contains(&b));
    // Sort by bin; a mode's claim wins over the background's.
    wanted.sort_by_key(|&(b, p)| (b, p.is_none(), p));
    wanted.dedup_by_key(|w| w.0);
    wanted.into_iter().unzip()
}

/// A refining pass around `modes`, sized on the preliminary model, over
/// the remaining budget (`remaining_s`). `None` if fewer than
/// `refine_pass.min_record_periods` periods fit.
pub fn refine_pass(
    settings: &Settings,
    c60: &DiscreteController,
    config: &IdentConfig,
    pass: usize,
    preliminary: &ModelParams,
    modes: &[ModeToResolve],
    remaining_s: f64,
) -> Result<Option<LinePlan>, IdentError> {
    let rp = &config.refine_pass;
    let fs = settings.sampling.fs_hz;
    // Lengthen the period (whole multiples) until the narrowest mode's ζf
    // holds `min_bins_per_half_width` bins.
    let narrowest = modes
        .iter()
        .map(|m| m.mode.zeta * m.mode.freq_hz)
        .fold(f64::INFINITY, f64::min);
    let mut period = rp.period;
    while narrowest.is_finite() && narrowest < rp.min_bins_per_half_width * fs / period as f64 {
        period += rp.period;
        if period > 16 * rp.period {
            break;
        }
    }
    let period_s = period as f64 / fs;
    let available = (remaining_s / period_s).floor() as usize;
    if available < rp.settle_periods + rp.min_record_periods {
        return Ok(None);
    }
    let record_periods = available - rp.settle_periods;
    let (bins, purpose) = refine_bins(modes, config, period, fs);
    sized_plan(
        settings,
        c60,
        config,
        &preliminary.plant(),
        pass,
        period,
        bins,
        purpose,
        rp.settle_periods,
        record_periods,
        rp.target_rel_sigma,
        rp.max_rel_sigma,
    )
    .map(Some)
}
