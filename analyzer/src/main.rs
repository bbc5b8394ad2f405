//! `analyzer`: the command-line shell around the analyzer library.
//!
//! Exit status: 0 success; 1 refused (an unstable design; an identification
//! run whose loop saturated); 2 bad input (unreadable or invalid config or
//! recording, bad arguments).

use analyzer::design;
use analyzer::offline::{self, ControllerName, FrfRequest, PsdRequest};
use analyzer::spectra::Window;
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
    /// Welch PSD of one column of a recording (or of a one-column .npy/.csv),
    /// as scipy.signal.welch: the rms and the largest lines, or the PSD and
    /// its cumulative sum as JSON, and optionally the PSD/CPSD figure.
    Psd {
        /// Recording (.npy or .csv) or one-column signal file.
        #[arg(long)]
        input: PathBuf,
        /// Sample rate (Hz).
        #[arg(long, allow_negative_numbers = true)]
        fs: f64,
        /// Column to analyse (default: measurement_um of a recording, the
        /// only column of a signal; error_um = excitation − measurement).
        #[arg(long)]
        column: Option<String>,
        /// Segment length (default: the largest power of two giving at least
        /// 8 segments, at most f_s samples).
        #[arg(long)]
        nperseg: Option<usize>,
        /// Segment window (scipy's periodic windows).
        #[arg(long, default_value = "hann", value_parser = parse_window)]
        window: Window,
        /// Overlap of consecutive segments, a fraction in [0, 1).
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
        overlap: f64,
        /// Print {fs_hz, nperseg, window, f, psd, cpsd, rms} as JSON.
        #[arg(long)]
        json: bool,
        /// Write the PSD and CPSD figure to FILE.png (and FILE.svg).
        #[arg(long, value_name = "FILE.png")]
        plot: Option<PathBuf>,
    },
    /// Frequency response of an identification recording: T = y/r and
    /// S = e/r with coherence at the excited lines, and the plant estimate
    /// P̂ = z·T/(C(1−T)) against the model from 200 Hz to 5 kHz.
    Frf {
        /// Recording (.npy or .csv) with excitation_um and measurement_um.
        #[arg(long)]
        input: PathBuf,
        /// Sample rate (Hz; default: from the time_s column).
        #[arg(long, allow_negative_numbers = true)]
        fs: Option<f64>,
        /// The controller that ran (default: the one of the recording's
        /// mode): C_60, C_30, C_m or C_mp.
        #[arg(long, value_parser = parse_controller)]
        controller: Option<ControllerName>,
        /// Config file (TOML) of the controllers and the plant model.
        #[arg(long, default_value = "config/paper.toml")]
        config: PathBuf,
        /// Segment length for an aperiodic excitation (a periodic one is
        /// analysed over its period).
        #[arg(long)]
        nperseg: Option<usize>,
        /// Samples to drop at the start of the run (default: one period of
        /// a periodic excitation, else none).
        #[arg(long)]
        skip: Option<usize>,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
        /// Write the T / P̂ / S / coherence figure to FILE.png (and FILE.svg).
        #[arg(long, value_name = "FILE.png")]
        plot: Option<PathBuf>,
    },
}

fn parse_window(name: &str) -> Result<Window, String> {
    Window::parse(name).ok_or_else(|| {
        format!(
            "unknown window `{name}` (choose {})",
            Window::ALL.map(Window::name).join(", ")
        )
    })
}

fn parse_controller(name: &str) -> Result<ControllerName, String> {
    ControllerName::parse(name).ok_or_else(|| {
        format!(
            "unknown controller `{name}` (choose {})",
            ControllerName::ALL.map(ControllerName::as_str).join(", ")
        )
    })
}

fn write_plot(figure: &analyzer::plot::Figure, path: &std::path::Path) -> Result<(), String> {
    let written = offline::write_plot(figure, path).map_err(|e| e.to_string())?;
    let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    eprintln!("analyzer: wrote {}", names.join(", "));
    Ok(())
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
        Command::Psd {
            input,
            fs,
            column,
            nperseg,
            window,
            overlap,
            json,
            plot,
        } => {
            let report = offline::psd(&PsdRequest {
                input,
                fs_hz: fs,
                column,
                nperseg,
                window,
                overlap,
            })
            .map_err(|e| e.to_string())?;
            // Plot first: a bad --plot is bad input, reported before output.
            if let Some(path) = plot {
                write_plot(&report.figure(), &path)?;
            }
            let text = if json {
                serde_json::to_string(&report.json()).map_err(|e| e.to_string())? + "\n"
            } else {
                report.render_text()
            };
            print_stdout(&text);
            Ok(ExitCode::SUCCESS)
        }
        Command::Frf {
            input,
            fs,
            controller,
            config,
            nperseg,
            skip,
            json,
            plot,
        } => {
            let settings = load_settings(&config)?;
            let report = offline::frf(
                &FrfRequest {
                    input,
                    fs_hz: fs,
                    controller,
                    nperseg,
                    skip,
                },
                &settings,
            )
            .map_err(|e| e.to_string())?;
            if let Some(path) = plot {
                write_plot(&report.figure(&settings), &path)?;
            }
            let text = if json {
                serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n"
            } else {
                report.render_text()
            };
            print_stdout(&text);
            match &report.refusal {
                Some(why) => {
                    eprintln!("analyzer: refused: {why}");
                    Ok(ExitCode::from(1))
                }
                None => Ok(ExitCode::SUCCESS),
            }
        }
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
