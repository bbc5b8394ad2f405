//! The targets of issue 15 on the loop in process (the plant simulator and
//! the loop controller stepped in lockstep order, deterministic: the
//! disturbance is seeded): the paper's plant and plants with their modes
//! moved are resolved and fitted, the identification stays within 60 s of
//! sample time, the notches are proposed by the rule of Sec. IV-A / Table II
//! and proven on the fitted loop, and the summary carries the JSON keys and
//! the `[plant]` fragment that the settings load back.

use control::{Plant, Settings};
use ident::model::{ModelParams, PairKind, paper_model};
use ident::notches::{notches_by_rule, propose_notches};
use ident::simulate::identify_in_process;
use ident::{IdentConfig, IdentReport, IdentSummary};
use std::f64::consts::TAU;
use std::sync::OnceLock;

/// The issue's targets.
const FREQ_TOL: f64 = 0.01;
const ZETA_TOL: f64 = 0.25;
const DELAY_TOL: f64 = 0.10;
const MAX_DB: f64 = 1.0;
const MAX_DEG: f64 = 5.0;
const BUDGET_S: f64 = 60.0;

struct Identified {
    truth: ModelParams,
    report: IdentReport,
    summary: IdentSummary,
}

fn identify(plant: &Plant) -> Identified {
    let settings = Settings::paper();
    let config = IdentConfig::default();
    let (report, passes) = identify_in_process(&settings, plant, config.clone()).unwrap();
    for (plan, pass) in report.plans.iter().zip(&passes) {
        // Within the limits the plan was sized for: no saturation, no trip,
        // the reading well inside the sensor range.
        assert_eq!(pass.saturations, 0, "pass {}", plan.pass);
        assert_eq!(pass.trips, 0, "pass {}", plan.pass);
        assert!(
            pass.max_command_a < settings.actuator.current_limit_a,
            "pass {}: {} A",
            plan.pass,
            pass.max_command_a
        );
        assert!(
            pass.max_abs_y_um < 0.5 * settings.sensor.range_um,
            "pass {}: {} µm",
            plan.pass,
            pass.max_abs_y_um
        );
    }
    let summary = IdentSummary::new(&settings, &report, &config.notch_rule).unwrap();
    println!("{}", summary.table_text());
    Identified {
        truth: ModelParams::from_plant(plant),
        report,
        summary,
    }
}

fn paper() -> &'static Identified {
    static PAPER: OnceLock<Identified> = OnceLock::new();
    PAPER.get_or_init(|| identify(&Settings::paper().simulated_plant()))
}

/// The simulated plant with mode `i`'s frequency times `factors[i]`.
fn moved(factors: [f64; 4]) -> Plant {
    let mut p = Settings::paper().simulated_plant();
    for (m, k) in p.modes.iter_mut().zip(factors) {
        m.w_rad_s *= k;
    }
    p
}

/// Every true mode found (same kind), frequency within 1 %, damping within
/// 25 %, no extra mode; the delay within 10 %; the fit within 1 dB / 5° of
/// the measured P̂ over the band; at most 60 s of sample time; every mode's
/// half-power band resolved by several lines.
fn assert_targets(id: &Identified) {
    let fit = &id.report.fit;
    let modes = &fit.model.modes;
    assert_eq!(
        modes.len(),
        id.truth.modes.len(),
        "fitted {modes:?}, true {:?}",
        id.truth.modes
    );
    for (m, t) in modes.iter().zip(&id.truth.modes) {
        assert_eq!(m.kind, t.kind, "{m:?} vs {t:?}");
        let df = m.freq_hz / t.freq_hz - 1.0;
        let dz = m.zeta / t.zeta - 1.0;
        println!(
            "{:>16} {:7.1} Hz: Δf {:+.4} %, Δζ {:+.2} %",
            t.kind.as_str(),
            t.freq_hz,
            100.0 * df,
            100.0 * dz
        );
        assert!(df.abs() < FREQ_TOL, "{m:?} vs {t:?}: Δf {df}");
        assert!(dz.abs() < ZETA_TOL, "{m:?} vs {t:?}: Δζ {dz}");
    }
    let dd = fit.model.delay_s / id.truth.delay_s - 1.0;
    println!("delay Δ {:+.2} %", 100.0 * dd);
    assert!(dd.abs() < DELAY_TOL, "delay {} s", fit.model.delay_s);
    let s = &id.summary;
    println!(
        "fit {:.3} dB {:.3}° ({} lines of the last pass), sample time {:.2} s",
        s.fit_max_db, s.fit_max_deg, s.fit_last_pass.lines, s.sample_time_s
    );
    assert!(s.fit_max_db <= MAX_DB, "{:?}", s.fit_last_pass);
    assert!(s.fit_max_deg <= MAX_DEG, "{:?}", s.fit_last_pass);
    // Judged 200 Hz - 5 kHz, resonances included: lines at both ends and
    // within every mode's half-power band.
    let band = s.band_hz;
    let last = &id.report.plans[id.report.plans.len() - 1];
    let f = last.frequencies_hz();
    assert!(
        f[0] <= band[0] + 1.0 && f[f.len() - 1] >= band[1] - 1.0,
        "{f:?}"
    );
    assert!(s.coverage_met);
    for m in &fit.modes {
        assert!(m.lines_within_half_power >= 3, "{m:?}");
    }
    // The plan's total samples within the budget.
    let fs = Settings::paper().sampling.fs_hz;
    let total: usize = id.report.plans.iter().map(|p| p.total_samples()).sum();
    assert_eq!(total, id.report.total_samples);
    assert!(total as f64 <= BUDGET_S * fs, "{total} samples");
    // The lines' coherence is reported and the poor ones marked, not
    // dropped.
    let threshold = IdentConfig::default().poor_coherence;
    for p in &id.report.points {
        assert_eq!(p.poor_coherence, p.coherence < threshold, "{p:?}");
    }
}

#[test]
fn the_paper_plant_is_resolved_and_fitted_within_the_targets() {
    let id = paper();
    assert_targets(id);
    // The data-driven fit, not Table I: the truth sits inside the 95 %
    // intervals of the frequencies (within a few σ; deterministic run).
    for (m, t) in id.report.fit.modes.iter().zip(&id.truth.modes) {
        let sigmas = (m.freq_hz.value - t.freq_hz).abs() / m.freq_hz.std;
        assert!(sigmas < 4.0, "{m:?} vs {t:?}: {sigmas} σ");
    }
}

#[test]
fn a_plant_with_its_modes_moved_is_fitted_as_well() {
    // Moved 10-20 %, every mode still inside the identified band (a mode
    // moved above 5 kHz is outside what the lines cover and not a target).
    for factors in [[1.15, 1.15, 1.15, 0.85], [0.88, 0.9, 1.12, 0.9]] {
        println!("modes moved by {factors:?}");
        let id = identify(&moved(factors));
        assert_targets(&id);
        // The proposal follows the modes and its loop is proven.
        let s = &id.summary;
        assert!(s.notches_accepted, "{:?}", s.notches_refused);
        let truth_poles: Vec<f64> = id
            .truth
            .modes
            .iter()
            .filter(|m| m.kind == PairKind::Pole)
            .map(|m| m.freq_hz)
            .collect();
        for n in &s.notch_proposal.notches {
            for f in &n.covers_hz {
                assert!(
                    truth_poles.iter().any(|t| (f / t - 1.0).abs() < FREQ_TOL),
                    "{n:?}"
                );
            }
        }
        let covered: usize = s
            .notch_proposal
            .notches
            .iter()
            .map(|n| n.covers_hz.len())
            .sum();
        assert_eq!(covered, truth_poles.len());
    }
}

#[test]
fn the_rule_gives_table_ii_from_table_i() {
    let rule = IdentConfig::default().notch_rule;
    let notches = notches_by_rule(&paper_model(), 1000.0, &rule);
    let settings = Settings::paper();
    let table_ii = &settings.tracking.notches;
    assert_eq!(notches.len(), table_ii.len());
    for (n, t) in notches.iter().zip(table_ii) {
        assert!((n.notch.freq_hz - t.freq_hz).abs() < 1e-9, "{n:?} vs {t:?}");
        assert_eq!((n.notch.zeta, n.notch.eta), (t.zeta, t.eta));
    }
    assert_eq!(notches[0].covers_hz, vec![2250.0, 2750.0]);
    assert_eq!(notches[1].covers_hz, vec![4500.0]);
    // On Table I the proposal is the configured C_m, and it is accepted.
    let p = propose_notches(&settings, &paper_model(), &rule).unwrap();
    assert!(p.accepted, "{:?}", p.refused);
    let (a, b) = (&p.proposed.discrete, &p.configured.discrete);
    assert!((a.modulus_margin - b.modulus_margin).abs() < 1e-9);
    assert!((a.crossover_hz.unwrap() - b.crossover_hz.unwrap()).abs() < 1e-6);
}

#[test]
fn the_notches_proposed_from_the_fitted_paper_plant_are_table_ii_and_proven() {
    let s = &paper().summary;
    let table_ii = &Settings::paper().tracking.notches;
    assert_eq!(s.proposed_notches.len(), table_ii.len(), "{s:?}");
    for (n, t) in s.proposed_notches.iter().zip(table_ii) {
        assert!(
            (n.freq_hz / t.freq_hz - 1.0).abs() < 0.005,
            "{n:?} vs {t:?}"
        );
        assert_eq!((n.zeta, n.eta), (t.zeta, t.eta));
    }
    let p = &s.notch_proposal;
    assert!(p.accepted && s.notches_accepted, "{:?}", p.refused);
    let (a, b) = (&p.proposed.discrete, &p.configured.discrete);
    println!(
        "C_m proposed: fc {:?} Hz PM {:?}° GM {:?} dB MM {:.3}; configured: fc {:?} PM {:?} GM {:?} MM {:.3}",
        a.crossover_hz,
        a.phase_margin_deg,
        a.gain_margin_db,
        a.modulus_margin,
        b.crossover_hz,
        b.phase_margin_deg,
        b.gain_margin_db,
        b.modulus_margin
    );
    assert!(a.stable && p.proposed.continuous.stable);
    assert!(a.modulus_margin >= p.min_modulus_margin);
    assert!((a.crossover_hz.unwrap() / b.crossover_hz.unwrap() - 1.0).abs() < 0.01);
    assert!((a.modulus_margin - b.modulus_margin).abs() < 0.01);
    assert!((a.phase_margin_deg.unwrap() - b.phase_margin_deg.unwrap()).abs() < 1.0);
    // Nothing switched in: the settings' notches are the configured ones.
    assert_eq!(&Settings::paper().tracking.notches, table_ii);
}

#[test]
fn a_proposal_that_is_unstable_or_below_the_floor_is_refused_with_the_reason() {
    let settings = Settings::paper();
    let mut rule = IdentConfig::default().notch_rule;
    // Above the floor the proposal passes on Table I; a floor above its
    // modulus margin refuses it and says so.
    rule.min_modulus_margin = Some(0.95);
    let p = propose_notches(&settings, &paper_model(), &rule).unwrap();
    assert!(!p.accepted);
    let why = p.refused.unwrap();
    assert!(
        why.contains("modulus margin") && why.contains("0.950"),
        "{why}"
    );
    // A plant 20 times stiffer in gain: the C_m loop crosses over where
    // the delay has eaten the phase, and is unstable.
    let rule = IdentConfig::default().notch_rule;
    let mut hot = paper_model();
    hot.gain_um_per_a_s2 *= 20.0;
    let p = propose_notches(&settings, &hot, &rule).unwrap();
    assert!(!p.accepted);
    assert!(p.refused.as_deref().unwrap().contains("unstable"), "{p:?}");
    // A resonance so high that its notch would reach Nyquist.
    let mut high = paper_model();
    high.modes[3].freq_hz = 8500.0;
    let p = propose_notches(&settings, &high, &rule).unwrap();
    assert!(!p.accepted);
    assert!(p.refused.as_deref().unwrap().contains("Nyquist"), "{p:?}");
}

#[test]
fn the_plant_fragment_loads_back_into_the_settings() {
    let id = paper();
    let loaded = Settings::paper()
        .with_plant_toml(&id.summary.plant_toml)
        .unwrap();
    // The design model from the loaded settings is the fitted model, bit
    // for bit (the RHP zero pair with its negative frequency).
    assert_eq!(loaded.plant(), id.report.fit.model.plant());
    let zero = &loaded.plant.modes[1];
    assert!(zero.p == -1 && zero.freq_hz < 0.0, "{zero:?}");
    // The mover's data the fit does not see are kept.
    let paper = Settings::paper();
    assert_eq!(loaded.plant.mover_mass_kg, paper.plant.mover_mass_kg);
    assert_eq!(loaded.plant.suspension_hz, paper.plant.suspension_hz);
    assert_eq!(loaded.tracking, paper.tracking);
    // And the loaded plant's ω are the fitted frequencies.
    for (m, f) in loaded.plant().modes.iter().zip(&id.report.fit.model.modes) {
        assert!((m.w_rad_s.abs() / TAU - f.freq_hz).abs() < 1e-9);
    }
}

#[test]
fn the_summary_json_carries_the_keys_of_the_issue() {
    let s = &paper().summary;
    let v = serde_json::to_value(s).unwrap();
    let modes = v["fitted_modes"].as_array().unwrap();
    assert_eq!(modes.len(), 4);
    for m in modes {
        assert!(m["freq_hz"].is_f64() && m["zeta"].is_f64(), "{m}");
        assert!(m["p"] == 1 || m["p"] == -1, "{m}");
    }
    assert_eq!(modes[1]["p"], -1);
    assert!(modes[1]["freq_hz"].as_f64().unwrap() < 0.0);
    for key in ["fitted_delay_s", "fit_max_db", "fit_max_deg"] {
        assert!(v[key].is_f64(), "{key}: {}", v[key]);
    }
    assert_eq!(
        v["lines"].as_u64().unwrap() as usize,
        paper().report.points.len()
    );
    let notches = v["proposed_notches"].as_array().unwrap();
    assert_eq!(notches.len(), 2);
    for n in notches {
        assert!(
            n["freq_hz"].is_f64() && n["zeta"].is_f64() && n["eta"].is_f64(),
            "{n}"
        );
    }
    // The fitted table beside Table I, with 95 % intervals that hold the
    // estimate.
    let rows = v["table"]["modes"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for r in rows {
        let ci = r["freq_hz"]["ci95"].as_array().unwrap();
        let value = r["freq_hz"]["value"].as_f64().unwrap();
        assert!(ci[0].as_f64().unwrap() < value && value < ci[1].as_f64().unwrap());
        assert!(r["configured"]["freq_hz"].is_f64());
    }
    assert!(s.table.unmatched_configured.is_empty());
    let text = s.table_text();
    assert!(
        text.contains("zero pair (RHP)") && text.contains("proposal accepted"),
        "{text}"
    );
}

#[test]
fn passes_recorded_elsewhere_give_the_report_of_the_session_that_planned_them() {
    use control::excitation::MultisineLine;
    use ident::plan::LinePlan;
    use ident::simulate::ClosedLoop;
    use ident::{Identification, RecordedPass};
    let settings = Settings::paper();
    let config = IdentConfig::default();
    let mut closed_loop = ClosedLoop::new(&settings, &settings.simulated_plant()).unwrap();
    let mut id = Identification::new(&settings, config.clone()).unwrap();
    let mut records = Vec::new();
    while let Some(plan) = id.next_plan().unwrap() {
        let record = closed_loop.run(&plan).unwrap();
        id.add_record(&plan, &record.r, &record.y).unwrap();
        // The plan as a record tells it: the lines, not the design.
        let lines: Vec<MultisineLine> = plan.multisine().unwrap().lines().to_vec();
        let read_back = LinePlan::from_record(
            plan.pass,
            plan.sample_rate_hz,
            plan.period,
            &lines,
            plan.record_periods,
        )
        .unwrap();
        assert_eq!(read_back.bins, plan.bins);
        assert!(read_back.peak_current_a.is_nan() && read_back.expected_rel_sigma.is_empty());
        records.push((read_back, record));
    }
    let session = id.finish().unwrap();
    let passes: Vec<RecordedPass<'_>> = records
        .iter()
        .map(|(plan, record)| RecordedPass {
            plan,
            r: &record.r,
            y: &record.y,
        })
        .collect();
    let replayed = Identification::from_records(&settings, config.clone(), &passes).unwrap();
    assert_eq!(replayed.points, session.points);
    assert_eq!(replayed.preliminary, session.preliminary);
    assert_eq!(replayed.fit, session.fit);
    assert_eq!(replayed.deviation_last_pass, session.deviation_last_pass);
    assert_eq!(replayed.coverage_met, session.coverage_met);
    // Out of order or none: refused.
    let swapped = [passes[1], passes[0]];
    assert!(Identification::from_records(&settings, config.clone(), &swapped).is_err());
    assert!(Identification::from_records(&settings, config, &[]).is_err());
}
