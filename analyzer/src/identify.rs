//! `analyzer identify`: the identification of issue 15 from recorded
//! passes. Each input is one pass (the supervisor's `identify-pass-K.npy`,
//! or any recording of the loop in identify mode with C_60): the rows in
//! identify mode are kept, the multisine is read back from the excitation
//! column (its period, then its lines from the DFT of one period), the
//! lines are estimated (P̂ = z·T̂/(C_60(1 − T̂)) with its 1σ from the
//! coherence, `ident::estimate`), every line of every pass is fitted
//! together to eq. (1)-(2) on the ZOH plant (`ident::fit`) and notches are
//! proposed by the rule of Sec. IV-A / Table II (`ident::notches`), exactly
//! as the in-process identification does with the same records
//! ([`ident::Identification::from_records`]).
//!
//! Reading the multisine back instead of being told it: the record is
//! then the whole input, and a record that is not what its name says (not
//! periodic, no lines) is refused rather than analysed on a wrong plan.
//! The loop's multisine is a table read (`control::excitation::Multisine`),
//! so the excitation the loop added repeats bit for bit with its period:
//! the period is the smallest P with `r[k + P] == r[k]` for every k, not a
//! tolerance. Its lines are the DFT bins of one period whose amplitude is
//! clearly above numerical zero ([`LINE_THRESHOLD`] of the largest), and
//! the multisine rebuilt from them must give the recorded period back.
//!
//! The identify-mode rows are taken as the pass's record after its
//! settling, as the supervisor writes them: a recording that also holds the
//! loop's transient after the switch to identify mode (a raw `analyzer
//! record` of the switch) has it in its first periods, and it biases the
//! lines; nothing in the record tells a transient from the steady state
//! for certain, so it is not guessed at.
//!
//! Every function returns an [`IdentifyError`]: `BadInput` (exit 2: the file,
//! its columns, no identify-mode rows, no periodic excitation, too few lines
//! to fit) or `Refused` (exit 1: a pass whose loop saturated, left the
//! sensor range or tripped: a nonlinear loop is not identified).

use control::excitation::{Multisine, MultisineLine};
use control::loop_controller::Mode;
use control::{Complex64, Settings};
use ident::plan::LinePlan;
use ident::{IdentConfig, IdentReport, IdentSummary, RecordedPass};
use realfft::RealFftPlanner;
use recfile::recording::{FLAG_GAP, FLAG_OUT_OF_RANGE, FLAG_SATURATED, FLAG_TRIPPED};
use recfile::{Column, Recording};
use std::path::{Path, PathBuf};

/// A line is a DFT bin of one period whose amplitude is above this fraction
/// of the largest line's. The loop's lines span some two decades of
/// amplitude (equal relative accuracy, capped by the current limit); the
/// rounding of a float64 table of 10⁴-10⁵ samples is some 10⁻¹⁴ of its peak.
pub const LINE_THRESHOLD: f64 = 1e-8;

/// The rebuilt multisine must give the recorded period back within this
/// fraction of its peak (rounding of two tabulations of the same cosines).
const REBUILD_TOLERANCE: f64 = 1e-9;

/// Why `analyzer identify` did not identify.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IdentifyError {
    /// The input is not a recorded identification pass (exit 2).
    #[error("{0}")]
    BadInput(String),
    /// A pass whose loop was not linear (exit 1).
    #[error("refused: {0}")]
    Refused(String),
}

fn bad(message: impl Into<String>) -> IdentifyError {
    IdentifyError::BadInput(message.into())
}

/// One pass read from its record.
#[derive(Clone, Debug, PartialEq)]
pub struct Pass {
    /// The file.
    pub input: PathBuf,
    /// Rows in the file.
    pub rows: usize,
    /// Rows in identify mode.
    pub identify_rows: usize,
    /// The plan read back from the excitation.
    pub plan: LinePlan,
    /// The excitation (µm), whole periods from the first identify-mode row.
    pub r: Vec<f64>,
    /// The sensor reading (µm), the same rows.
    pub y: Vec<f64>,
}

/// The smallest `P` (`1 ≤ P ≤ len/2`) with `r[k + P] == r[k]` for every k:
/// the period of a tabulated excitation seen over at least two periods.
/// `None` for a constant signal (no excitation) or one that does not
/// repeat exactly.
pub fn excitation_period(r: &[f64]) -> Option<usize> {
    let first = *r.first()?;
    if r.iter().all(|&v| v == first) {
        return None;
    }
    (1..=r.len() / 2).find(|&p| {
        r[p..]
            .iter()
            .zip(r)
            .all(|(later, earlier)| later == earlier)
    })
}

/// The lines of one period of a multisine, `r[k] = Σ A cos(2π b k/N + φ)`
/// (`control::excitation::Multisine`'s form): from the DFT
/// `X_b = Σ_k r[k] e^{−j2πbk/N} = (N/2) A e^{jφ}`, `A = 2|X_b|/N`,
/// `φ = ∠X_b`, at the bins 1..=(N−1)/2 above [`LINE_THRESHOLD`] of the
/// largest. A period with a component at DC or at Nyquist (N even) is not
/// such a multisine and is refused naming it.
pub fn lines_of_period(period: &[f64], sample_rate_hz: f64) -> Result<Vec<MultisineLine>, String> {
    let n = period.len();
    if n < 4 {
        return Err(format!("a period of {n} samples holds no multisine line"));
    }
    let fft = RealFftPlanner::<f64>::new().plan_fft_forward(n);
    let mut input = period.to_vec();
    let mut spectrum = fft.make_output_vec();
    fft.process(&mut input, &mut spectrum)
        .map_err(|e| format!("DFT of one period: {e}"))?;
    let amplitude = |x: Complex64| 2.0 * x.norm() / n as f64;
    let largest = spectrum
        .iter()
        .skip(1)
        .copied()
        .map(amplitude)
        .fold(0.0f64, f64::max);
    let threshold = LINE_THRESHOLD * largest;
    if spectrum[0].norm() / n as f64 > threshold {
        return Err(format!(
            "the excitation has a mean of {:.3e} µm over its period: a multisine has none",
            spectrum[0].re / n as f64
        ));
    }
    if n.is_multiple_of(2) && spectrum[n / 2].norm() / n as f64 > threshold {
        return Err("the excitation has a component at the Nyquist frequency".into());
    }
    let df = sample_rate_hz / n as f64;
    Ok((1..=(n - 1) / 2)
        .filter(|&b| amplitude(spectrum[b]) > threshold)
        .map(|b| MultisineLine {
            bin: b,
            freq_hz: b as f64 * df,
            amplitude: amplitude(spectrum[b]),
            phase_rad: spectrum[b].arg(),
        })
        .collect())
}

/// The rows in identify mode: they must be one run of consecutive samples
/// (one pass per file). Returns the row range.
fn identify_rows(rec: &Recording, input: &Path) -> Result<std::ops::Range<usize>, IdentifyError> {
    let identify = f64::from(Mode::Identify.as_u32());
    let mode = rec.column(Column::Mode);
    let Some(start) = mode.iter().position(|&m| m == identify) else {
        let seen: Vec<&str> = {
            let mut names: Vec<&str> = mode
                .iter()
                .map(|&m| {
                    Mode::from_u32(m as u32)
                        .filter(|x| f64::from(x.as_u32()) == m)
                        .map_or("unknown", Mode::as_str)
                })
                .collect();
            names.sort_unstable();
            names.dedup();
            names
        };
        return Err(bad(format!(
            "{}: no row in mode identify (the mode column holds {}): not an identification pass",
            input.display(),
            seen.join(", ")
        )));
    };
    let end = start
        + mode[start..]
            .iter()
            .position(|&m| m != identify)
            .unwrap_or(mode.len() - start);
    if let Some(later) = mode[end..].iter().position(|&m| m == identify) {
        return Err(bad(format!(
            "{}: the identify-mode rows are not one run (rows {}..{}, then again from row {}): \
             give each pass as its own file",
            input.display(),
            start + 1,
            end,
            end + later + 1
        )));
    }
    let seq = &rec.column(Column::Seq)[start..end];
    if let Some(i) = seq.windows(2).position(|w| w[1] != w[0] + 1.0) {
        return Err(bad(format!(
            "{}: samples are missing in the identify-mode rows (seq {} then {} at row {}): \
             the periods no longer line up",
            input.display(),
            seq[i],
            seq[i + 1],
            start + i + 2
        )));
    }
    Ok(start..end)
}

/// Reads pass `pass` (its position among the inputs) from `input`.
pub fn read_pass(input: &Path, pass: usize, sample_rate_hz: f64) -> Result<Pass, IdentifyError> {
    let table = recfile::read(input).map_err(|e| bad(e.to_string()))?;
    let rows = table.rows();
    let rec = Recording::from_table(table).map_err(|e| bad(e.to_string()))?;
    let range = identify_rows(&rec, input)?;
    let (first, last) = (range.start + 1, range.end);
    let flags = &rec.column(Column::Flags)[range.clone()];
    for (bit, what) in [
        (FLAG_SATURATED, "the command hit the current limit"),
        (FLAG_OUT_OF_RANGE, "the sensor was out of range"),
        (FLAG_TRIPPED, "the loop tripped"),
    ] {
        let hits = flags.iter().filter(|&&f| (f as u32) & bit != 0).count();
        if hits > 0 {
            return Err(IdentifyError::Refused(format!(
                "{}: {what} on {hits} of the identify-mode rows {first}..={last}: \
                 a loop that was not linear is not identified",
                input.display()
            )));
        }
    }
    if let Some(i) = flags.iter().position(|&f| (f as u32) & FLAG_GAP != 0) {
        return Err(bad(format!(
            "{}: samples are missing before row {} (flag gap): the periods no longer line up",
            input.display(),
            range.start + i + 1
        )));
    }
    let r_all = &rec.column(Column::ExcitationUm)[range.clone()];
    let y_all = &rec.column(Column::MeasurementUm)[range.clone()];
    for (name, values) in [("excitation_um", r_all), ("measurement_um", y_all)] {
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "{}: row {} of column `{name}` is not a finite number",
                input.display(),
                range.start + i + 1
            )));
        }
    }
    let Some(period) = excitation_period(r_all) else {
        let what = if r_all.iter().all(|&v| v == r_all[0]) {
            "is constant: nothing excited the loop"
        } else {
            "does not repeat exactly over two or more periods: \
             not the tabulated multisine of an identification pass"
        };
        return Err(bad(format!(
            "{}: the excitation_um column of the {} identify-mode rows {first}..={last} {what}",
            input.display(),
            r_all.len()
        )));
    };
    let lines = lines_of_period(&r_all[..period], sample_rate_hz)
        .map_err(|e| bad(format!("{}: {e}", input.display())))?;
    let record_periods = r_all.len() / period;
    let plan = LinePlan::from_record(pass, sample_rate_hz, period, &lines, record_periods)
        .map_err(|e| bad(format!("{}: {e}", input.display())))?;
    check_rebuilt(&plan, &r_all[..period]).map_err(|e| bad(format!("{}: {e}", input.display())))?;
    let used = record_periods * period;
    Ok(Pass {
        input: input.to_path_buf(),
        rows,
        identify_rows: r_all.len(),
        plan,
        r: r_all[..used].to_vec(),
        y: y_all[..used].to_vec(),
    })
}

/// The multisine of `plan` must give the recorded period back: the lines
/// read are the whole excitation.
fn check_rebuilt(plan: &LinePlan, period: &[f64]) -> Result<(), String> {
    let mut m: Multisine = plan.multisine().map_err(|e| e.to_string())?;
    let peak = period.iter().fold(0.0f64, |p, v| p.max(v.abs()));
    let worst = period
        .iter()
        .map(|&v| (m.next() - v).abs())
        .fold(0.0f64, f64::max);
    if worst > REBUILD_TOLERANCE * peak {
        return Err(format!(
            "the {} lines read from the excitation rebuild its period only to {worst:.3e} µm \
             (peak {peak:.3e} µm): it is not a multisine on the period's bins",
            plan.bins.len()
        ));
    }
    Ok(())
}

/// What `analyzer identify` found.
#[derive(Clone, Debug)]
pub struct Identified {
    /// The passes as read (records dropped from the report once used).
    pub passes: Vec<PassSummary>,
    /// The identification.
    pub report: IdentReport,
    /// The fitted table, the JSON keys, the notch proposal, the `[plant]`
    /// fragment.
    pub summary: IdentSummary,
}

/// One input as the text reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct PassSummary {
    /// The file.
    pub input: PathBuf,
    /// Rows in the file.
    pub rows: usize,
    /// Rows in identify mode.
    pub identify_rows: usize,
    /// The period (samples).
    pub period: usize,
    /// Whole periods used.
    pub periods: usize,
    /// Lines read from the excitation.
    pub lines: usize,
    /// Their band (Hz).
    pub band_hz: [f64; 2],
}

/// Identifies the plant from the passes in `inputs` (pass K = the K-th
/// input) on the loop of `settings` (its C_60 turns T̂ into P̂; its plant is
/// the reference column of the table), measured and fitted as `config`
/// says.
pub fn identify(
    settings: &Settings,
    config: &IdentConfig,
    inputs: &[PathBuf],
) -> Result<Identified, IdentifyError> {
    if inputs.is_empty() {
        return Err(bad("--input: give at least one recorded pass"));
    }
    let fs = settings.sampling.fs_hz;
    let passes: Vec<Pass> = inputs
        .iter()
        .enumerate()
        .map(|(k, input)| read_pass(input, k, fs))
        .collect::<Result<_, _>>()?;
    let recorded: Vec<RecordedPass<'_>> = passes
        .iter()
        .map(|p| RecordedPass {
            plan: &p.plan,
            r: &p.r,
            y: &p.y,
        })
        .collect();
    let report = ident::Identification::from_records(settings, config.clone(), &recorded)
        .map_err(|e| bad(e.to_string()))?;
    let summary =
        IdentSummary::new(settings, &report, &config.notch_rule).map_err(|e| bad(e.to_string()))?;
    let passes = passes
        .iter()
        .map(|p| {
            let f = p.plan.frequencies_hz();
            PassSummary {
                input: p.input.clone(),
                rows: p.rows,
                identify_rows: p.identify_rows,
                period: p.plan.period,
                periods: p.plan.record_periods,
                lines: p.plan.bins.len(),
                band_hz: [f[0], f[f.len() - 1]],
            }
        })
        .collect();
    Ok(Identified {
        passes,
        report,
        summary,
    })
}

impl Identified {
    /// The passes read, the fitted table beside the configured plant (Table
    /// I on the paper's settings) with 95 % intervals, and the notch
    /// proposal with its loop figures.
    pub fn render_text(&self) -> String {
        let mut out = String::new();
        for (k, p) in self.passes.iter().enumerate() {
            out += &format!(
                "pass {k}: {}: {} of {} rows in identify mode; period {} samples, {} whole periods; \
                 {} lines {:.0}-{:.0} Hz\n",
                p.input.display(),
                p.identify_rows,
                p.rows,
                p.period,
                p.periods,
                p.lines,
                p.band_hz[0],
                p.band_hz[1]
            );
        }
        out += "\n";
        out += &self.summary.table_text();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use control::excitation::Multisine;

    fn table(m: &mut Multisine, samples: usize) -> Vec<f64> {
        m.reset();
        (0..samples).map(|_| m.next()).collect()
    }

    #[test]
    fn the_period_and_the_lines_of_a_multisine_are_read_back() {
        let fs = 20_000.0;
        let period = 400;
        let lines: Vec<MultisineLine> = [(3usize, 0.02, 0.4), (17, 0.005, -2.0), (90, 0.3, 3.0)]
            .iter()
            .map(|&(bin, amplitude, phase_rad)| MultisineLine {
                bin,
                freq_hz: 0.0,
                amplitude,
                phase_rad,
            })
            .collect();
        let mut m = Multisine::from_lines(fs, period, &lines).unwrap();
        let r = table(&mut m, 5 * period + 123);
        assert_eq!(excitation_period(&r), Some(period));
        let got = lines_of_period(&r[..period], fs).unwrap();
        assert_eq!(got.len(), lines.len(), "{got:?}");
        for (g, want) in got.iter().zip(&lines) {
            assert_eq!(g.bin, want.bin);
            assert!((g.freq_hz - want.bin as f64 * fs / period as f64).abs() < 1e-9);
            assert!((g.amplitude / want.amplitude - 1.0).abs() < 1e-9, "{g:?}");
            let dphi = (g.phase_rad - want.phase_rad).rem_euclid(std::f64::consts::TAU);
            assert!(dphi.min(std::f64::consts::TAU - dphi) < 1e-9, "{g:?}");
        }
        let plan = LinePlan::from_record(2, fs, period, &got, 5).unwrap();
        assert_eq!(plan.bins, vec![3, 17, 90]);
        assert_eq!(plan.pass, 2);
        check_rebuilt(&plan, &r[..period]).unwrap();
        // A period whose lines share a divisor is the smaller one.
        let even = Multisine::from_lines(
            fs,
            period,
            &[MultisineLine {
                bin: 4,
                freq_hz: 0.0,
                amplitude: 1.0,
                phase_rad: 0.0,
            }],
        );
        let r = table(&mut even.unwrap(), 3 * period);
        assert_eq!(excitation_period(&r), Some(period / 4));
    }

    #[test]
    fn a_signal_that_does_not_repeat_exactly_has_no_period() {
        assert_eq!(excitation_period(&[0.5; 100]), None);
        assert_eq!(excitation_period(&[]), None);
        // A sine that is not a table read: periodic in exact arithmetic,
        // not bit for bit.
        let r: Vec<f64> = (0..4000)
            .map(|k| (std::f64::consts::TAU * 50.0 * k as f64 / 20_000.0).sin() * 0.01)
            .collect();
        assert_eq!(excitation_period(&r), None);
        // One period seen once is not enough.
        let mut m = Multisine::from_lines(
            20_000.0,
            400,
            &[MultisineLine {
                bin: 7,
                freq_hz: 0.0,
                amplitude: 1.0,
                phase_rad: 0.3,
            }],
        )
        .unwrap();
        assert_eq!(excitation_period(&table(&mut m, 599)), None);
        assert_eq!(excitation_period(&table(&mut m, 800)), Some(400));
    }

    #[test]
    fn a_period_with_a_mean_is_not_a_multisine() {
        let period: Vec<f64> = (0..100).map(|k| 1.0 + (k as f64 * 0.3).cos()).collect();
        let e = lines_of_period(&period, 20_000.0).unwrap_err();
        assert!(e.contains("mean"), "{e}");
    }
}
