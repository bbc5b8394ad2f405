//! `analyzer`: the command-line shell around the analyzer library.
//!
//! Exit status: 0 success; 1 the design is unstable (refused); 2 bad input
//! (unreadable or invalid config, bad arguments).

use analyzer::design;
use clap::{Parser, Subcommand};
use control::Settings;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "analyzer",
    version,
    about = "nanotrack analyzer: design report, spectra, frequency responses, plots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Loop figures of C_30, C_60, C_m and C_mp (continuous and sampled
    /// loop), |S| at 50/100/150 Hz, the discrete biquads; optionally the
    /// peak-filter design for added disturbance lines.
    Design {
        /// Config file (TOML).
        #[arg(long, default_value = "config/paper.toml")]
        config: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
        /// Write the figures (SVG and PNG) into this directory.
        #[arg(long)]
        plots: Option<PathBuf>,
        /// Design peak filters on top of C_m at these frequencies (Hz),
        /// comma separated.
        #[arg(long, value_delimiter = ',')]
        peak: Vec<f64>,
        /// Peak height d_p for --peak (default: the config's).
        #[arg(long)]
        d_p: Option<f64>,
        /// Peak width ζ_p for --peak (default: the config's).
        #[arg(long)]
        zeta_p: Option<f64>,
    },
}

/// Prints to stdout; a closed pipe (`analyzer design | head`) is not an error.
fn print_stdout(text: &str) {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let _ = out.write_all(text.as_bytes()).and_then(|()| out.flush());
}

fn load_settings(path: &PathBuf) -> Result<Settings, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read config {}: {e}", path.display()))?;
    Settings::from_toml_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn run(cli: Cli) -> Result<ExitCode, String> {
    match cli.command {
        Command::Design {
            config,
            json,
            plots,
            peak,
            d_p,
            zeta_p,
        } => {
            let settings = load_settings(&config)?;
            if let Some(bad) = peak
                .iter()
                .find(|f| !(f.is_finite() && **f > 0.0 && **f < settings.sampling.fs_hz / 2.0))
            {
                return Err(format!(
                    "--peak: {bad} Hz is not a frequency between 0 and the Nyquist frequency"
                ));
            }
            if let Some(d) = d_p
                && !(d.is_finite() && d > 1.0)
            {
                return Err(format!("--d-p: the peak height must be > 1 (got {d})"));
            }
            if let Some(z) = zeta_p
                && !(z.is_finite() && z > 0.0)
            {
                return Err(format!("--zeta-p: the peak width must be > 0 (got {z})"));
            }
            let requests = design::peak_requests(&settings, &peak, d_p, zeta_p);
            let report = design::build_report(&settings, &requests).map_err(|e| e.to_string())?;
            let text = if json {
                serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n"
            } else {
                design::render_text(&report)
            };
            print_stdout(&text);
            if let Some(dir) = plots {
                let written = analyzer::figures::write_design_figures(&settings, &dir)
                    .map_err(|e| format!("--plots {}: {e}", dir.display()))?;
                eprintln!(
                    "analyzer: wrote {} figure files to {}",
                    written.len(),
                    dir.display()
                );
            }
            let peaks_refused = report.peak_design.as_ref().is_some_and(|p| !p.accepted);
            if !report.unstable.is_empty() {
                eprintln!(
                    "analyzer: unstable design refused: {} (worst poles in the report)",
                    report.unstable.join(", ")
                );
                Ok(ExitCode::from(1))
            } else if peaks_refused {
                eprintln!(
                    "analyzer: no acceptable peak filter for at least one requested frequency"
                );
                Ok(ExitCode::from(1))
            } else {
                Ok(ExitCode::SUCCESS)
            }
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(message) => {
            eprintln!("analyzer: {message}");
            ExitCode::from(2)
        }
    }
}
