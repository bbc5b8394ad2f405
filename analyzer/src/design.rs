//! `analyzer design`: the loop figures of the paper's four controllers and
//! the peak-filter design method, as text and as JSON.

use control::analysis::{self, DiscreteLoop, LoopAnalysis};
use control::config::{ControllerSet, Settings};
use control::peak_design::{self, PeakDesignReport, PeakRequest, PeakRules};
use control::{ControllerDesign, DiscreteController, Plant};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// Frequencies at which |S| is reported (Hz): the robot's lines.
pub const SENSITIVITY_HZ: [f64; 3] = [50.0, 100.0, 150.0];

/// One discrete block as reported.
#[derive(Clone, Debug, Serialize)]
pub struct BlockReport {
    /// `pid`, `notch1`, `peak2`, ...
    pub name: String,
    /// `[b0, b1, b2]`.
    pub b: [f64; 3],
    /// `[1, a1, a2]`.
    pub a: [f64; 3],
    /// Continuous numerator `[s², s, 1]`.
    pub continuous_num: [f64; 3],
    /// Continuous denominator.
    pub continuous_den: [f64; 3],
}

/// The report of one controller.
#[derive(Clone, Debug, Serialize)]
pub struct ControllerReport {
    /// Cascade order.
    pub blocks: Vec<BlockReport>,
    /// The continuous loop C(s)·P(s), delay included.
    pub continuous: analysis::LoopFigures,
    /// The sampled loop C(z)·z⁻¹·P_zoh(z).
    pub discrete: analysis::LoopFigures,
    /// |S| of the sampled loop (dB) at 50, 100, 150 Hz.
    pub sensitivity_db: BTreeMap<String, f64>,
}

/// The whole design report.
#[derive(Clone, Debug, Serialize)]
pub struct DesignReport {
    /// f_s.
    pub fs_hz: f64,
    /// Discretisation method.
    pub discretisation: &'static str,
    /// `C_30`, `C_60`, `C_m`, `C_mp`.
    pub controllers: BTreeMap<String, ControllerReport>,
    /// Names of the controllers whose continuous or sampled loop is unstable.
    pub unstable: Vec<String>,
    /// Controllers whose sampled loop's modulus margin is below
    /// `peak_design.min_modulus_margin` (refused by rt-loop too), with it.
    pub below_modulus_margin: Vec<(String, f64)>,
    /// The floor, `peak_design.min_modulus_margin`.
    pub min_modulus_margin: f64,
    /// The peak design of `--peak`, if asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_design: Option<PeakDesignReport>,
}

/// Errors of the design command.
#[derive(Debug, thiserror::Error)]
pub enum DesignError {
    /// A block could not be discretised.
    #[error("{0}")]
    Block(control::controller::BlockError),
}

impl From<control::controller::BlockError> for DesignError {
    fn from(e: control::controller::BlockError) -> Self {
        Self::Block(e)
    }
}

fn controller_report(
    design: &ControllerDesign,
    discrete: &DiscreteController,
    plant: &Plant,
) -> ControllerReport {
    let LoopAnalysis {
        continuous,
        discrete: sampled_figures,
    } = analysis::analyse(design, discrete, plant);
    let sampled = DiscreteLoop::new(discrete, plant);
    let sensitivity_db = SENSITIVITY_HZ
        .iter()
        .map(|&f| {
            (
                format!("{f:.0}"),
                analysis::sensitivity_db(sampled.response(f)),
            )
        })
        .collect();
    let blocks = design
        .blocks
        .iter()
        .zip(discrete.cascade.sections())
        .map(|(block, q)| BlockReport {
            name: block.name.clone(),
            b: q.b,
            a: [1.0, q.a[0], q.a[1]],
            continuous_num: block.section.num,
            continuous_den: block.section.den,
        })
        .collect();
    ControllerReport {
        blocks,
        continuous,
        discrete: sampled_figures,
        sensitivity_db,
    }
}

/// Peak requests from `--peak` frequencies; height and width default to the
/// config's first peak filter (Table III).
pub fn peak_requests(
    settings: &Settings,
    freqs_hz: &[f64],
    d_p: Option<f64>,
    zeta_p: Option<f64>,
) -> Vec<PeakRequest> {
    let template = settings.tracking.peak_filters.first();
    let d_p = d_p.or(template.map(|p| p.d_p)).unwrap_or(10.0);
    let zeta_p = zeta_p.or(template.map(|p| p.zeta_p)).unwrap_or(0.005);
    freqs_hz
        .iter()
        .map(|&freq_hz| PeakRequest {
            freq_hz,
            d_p,
            zeta_p,
        })
        .collect()
}

/// Builds the report (the heavy part: tens of thousands of responses).
pub fn build_report(
    settings: &Settings,
    peaks: &[PeakRequest],
) -> Result<DesignReport, DesignError> {
    let plant = settings.plant();
    let designs: ControllerSet<ControllerDesign> = settings.controller_designs();
    let discrete = settings.discrete_controllers()?;
    let mut controllers = BTreeMap::new();
    let mut unstable = Vec::new();
    let mut below_modulus_margin = Vec::new();
    for ((name, design), (_, sampled)) in designs.iter().zip(discrete.iter()) {
        let report = controller_report(design, sampled, &plant);
        if !(report.continuous.stable && report.discrete.stable) {
            unstable.push(name.to_owned());
        }
        if report.discrete.modulus_margin < settings.peak_design.min_modulus_margin {
            below_modulus_margin.push((name.to_owned(), report.discrete.modulus_margin));
        }
        controllers.insert(name.to_owned(), report);
    }
    let peak_design = if peaks.is_empty() {
        None
    } else {
        Some(peak_design::design_peak_filters(
            &designs.c_m,
            &plant,
            settings.sample_period_s(),
            settings.sampling.discretisation,
            peaks,
            &PeakRules {
                lhp_up_to_crossover_ratio: settings.peak_design.lhp_up_to_crossover_ratio,
                min_modulus_margin: settings.peak_design.min_modulus_margin,
            },
        )?)
    };
    Ok(DesignReport {
        fs_hz: settings.sampling.fs_hz,
        discretisation: settings.sampling.discretisation.as_str(),
        controllers,
        unstable,
        below_modulus_margin,
        min_modulus_margin: settings.peak_design.min_modulus_margin,
        peak_design,
    })
}

fn opt(v: Option<f64>, precision: usize) -> String {
    v.map_or_else(|| "—".to_owned(), |x| format!("{x:.precision$}"))
}

/// The human-readable report.
pub fn render_text(report: &DesignReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "nanotrack design report — f_s = {} Hz, discretisation: {}",
        report.fs_hz, report.discretisation
    );
    for name in ["C_30", "C_60", "C_m", "C_mp"] {
        let Some(c) = report.controllers.get(name) else {
            continue;
        };
        let _ = writeln!(out, "\n== {name} ==");
        let _ = writeln!(
            out,
            "{:<11} {:>10} {:>8} {:>16} {:>8} {:>10} {:>9} {:>7} {:>14}",
            "loop",
            "f_c (Hz)",
            "PM (°)",
            "GM (dB @ Hz)",
            "mod.m.",
            "|S|=1 (Hz)",
            "|S|pk dB",
            "stable",
            "worst pole"
        );
        for (kind, f) in [("continuous", &c.continuous), ("discrete", &c.discrete)] {
            let gm = match (f.gain_margin_db, f.gain_margin_hz) {
                (Some(db), Some(hz)) => format!("{db:.2} @ {hz:.1}"),
                _ => "—".to_owned(),
            };
            let worst = if kind == "continuous" {
                format!("{:.3} 1/s", f.worst_pole)
            } else {
                format!("|z| {:.6}", f.worst_pole)
            };
            let _ = writeln!(
                out,
                "{:<11} {:>10} {:>8} {:>16} {:>8.3} {:>10} {:>9.2} {:>7} {:>14}",
                kind,
                opt(f.crossover_hz, 1),
                opt(f.phase_margin_deg, 1),
                gm,
                f.modulus_margin,
                opt(f.s_unity_hz, 1),
                f.s_peak_db,
                if f.stable { "yes" } else { "NO" },
                worst
            );
        }
        let s: Vec<String> = SENSITIVITY_HZ
            .iter()
            .filter_map(|f| {
                let key = format!("{f:.0}");
                c.sensitivity_db
                    .get(&key)
                    .map(|v| format!("{key} Hz {v:.2} dB"))
            })
            .collect();
        let _ = writeln!(out, "|S| (sampled loop): {}", s.join(", "));
        let _ = writeln!(out, "discrete biquads (b0 b1 b2 | 1 a1 a2):");
        for b in &c.blocks {
            let _ = writeln!(
                out,
                "  {:<7} {:>+.12e} {:>+.12e} {:>+.12e} | 1 {:>+.12e} {:>+.12e}",
                b.name, b.b[0], b.b[1], b.b[2], b.a[1], b.a[2]
            );
        }
    }
    if let Some(c_m) = report.controllers.get("C_m")
        && let Some(c_mp) = report.controllers.get("C_mp")
    {
        let _ = writeln!(
            out,
            "\nPeak filters, |S| of C_mp against C_m (sampled loop):"
        );
        for f in ["100", "150"] {
            if let (Some(a), Some(b)) = (c_m.sensitivity_db.get(f), c_mp.sensitivity_db.get(f)) {
                let _ = writeln!(
                    out,
                    "  {f} Hz: {a:.2} dB → {b:.2} dB ({:.2} dB lower)",
                    a - b
                );
            }
        }
    }
    if let Some(p) = &report.peak_design {
        let _ = writeln!(
            out,
            "\n== peak-filter design on top of C_m (Sec. IV-B to IV-D) =="
        );
        for choice in &p.choices {
            let r = &choice.request;
            let _ = writeln!(
                out,
                "peak at {:.1} Hz (d_p = {}, ζ_p = {}): {}",
                r.freq_hz, r.d_p, r.zeta_p, choice.rule
            );
            for c in &choice.candidates {
                let band = c.amplification.map_or_else(
                    || "no amplification".to_owned(),
                    |a| {
                        format!(
                            "|δS| > 0 dB from {:.1} to {:.1} Hz, peak {:+.2} dB at {:.1} Hz",
                            a.lo_hz, a.hi_hz, a.peak_db, a.peak_hz
                        )
                    },
                );
                let _ = writeln!(
                    out,
                    "  {} zeros: sampled loop {} (|z|max {:.6}), continuous {}, modulus margin {:.3}, |δS| at peak {:+.2} dB; {}{}",
                    c.zeros.as_str().to_uppercase(),
                    if c.discrete_stable {
                        "stable"
                    } else {
                        "UNSTABLE"
                    },
                    c.discrete_worst_pole,
                    if c.continuous_stable {
                        "stable"
                    } else {
                        "UNSTABLE"
                    },
                    c.modulus_margin,
                    c.delta_s_at_peak_db,
                    band,
                    c.refused
                        .as_ref()
                        .map_or(String::new(), |r| format!(" — refused: {r}")),
                );
            }
            let _ = writeln!(
                out,
                "  → {}",
                choice
                    .chosen
                    .map_or("no acceptable peak filter".to_owned(), |z| format!(
                        "{} zeros",
                        z.as_str().to_uppercase()
                    ))
            );
        }
    }
    for (name, margin) in &report.below_modulus_margin {
        let _ = writeln!(
            out,
            "\nMODULUS MARGIN: {name} {margin:.3} below peak_design.min_modulus_margin = {} — this design is refused",
            report.min_modulus_margin
        );
    }
    if report.unstable.is_empty() {
        let _ = writeln!(out, "\nall four loops are stable");
    } else {
        let _ = writeln!(
            out,
            "\nUNSTABLE: {} — this design is refused",
            report.unstable.join(", ")
        );
    }
    out
}
