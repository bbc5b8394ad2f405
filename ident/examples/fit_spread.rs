//! Design study: the spread of the fitted model's deviation from the last
//! pass's P̂ over disturbance seeds. The process runs differ from each other
//! by where the requests land, so one seed's pass is no proof: the target
//! (1 dB / 5° over some 90 lines) is the largest of ~180 noisy components,
//! and this shows where it lands for a given line noise.
//!
//! `cargo run --release -p ident --example fit_spread -- [SEEDS] [MAX_REL_SIGMA]
//! [FIRST_PASS_PERIODS] [BACKGROUND_LINES] [moved|paper]`
use control::Settings;
use ident::simulate::identify_in_process;
use ident::{IdentConfig, IdentSummary};

fn main() {
    let factors: [f64; 4] = [0.88, 0.9, 1.12, 0.9];
    let args: Vec<String> = std::env::args().collect();
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(6);
    let max_rel: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0.03);
    let first_periods: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(50);
    let background: usize = args.get(4).and_then(|s| s.parse().ok()).unwrap_or(30);
    let moved = args.get(5).map(|s| s == "moved").unwrap_or(true);
    for seed in 0..seeds {
        let mut settings = Settings::paper();
        settings.disturbance.seed = 1000 + seed;
        let mut plant = settings.simulated_plant();
        if moved {
            for (m, k) in plant.modes.iter_mut().zip(factors) {
                m.w_rad_s *= k;
            }
        }
        let mut config = IdentConfig::default();
        config.refine_pass.max_rel_sigma = max_rel;
        config.first_pass.record_periods = first_periods;
        config.refine_pass.background_lines = background;
        let (report, passes) = identify_in_process(&settings, &plant, config.clone()).unwrap();
        let s = IdentSummary::new(&settings, &report, &config.notch_rule).unwrap();
        let last = report.plans.last().unwrap();
        for (plan, pass) in report.plans.iter().zip(&passes) {
            println!(
                "  pass {}: planned peak {:.2} A, commanded {:.2} A, |y| {:.3} µm",
                plan.pass, plan.peak_current_a, pass.max_command_a, pass.max_abs_y_um
            );
        }
        let worst = last.expected_rel_sigma.iter().cloned().fold(0.0, f64::max);
        println!(
            "seed {seed}: {:.2} dB @{:.0}, {:.2}° @{:.0}, {:.2}σ, lines {}, worst σ {:.2}°, t {:.1} s, modes {:?}",
            s.fit_max_db,
            s.fit_last_pass.max_db_at_hz,
            s.fit_max_deg,
            s.fit_last_pass.max_deg_at_hz,
            s.fit_last_pass.max_sigmas,
            s.fit_last_pass.lines,
            worst.to_degrees(),
            s.sample_time_s,
            s.fitted_modes
                .iter()
                .map(|m| (m.freq_hz.round(), (m.zeta * 1e4).round() / 1e4))
                .collect::<Vec<_>>()
        );
    }
}
