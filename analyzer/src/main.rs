//! `analyzer`: the command-line shell around the analyzer library.
//!
//! Exit status (`app::Exit`): 0 success; 1 refused (an unstable design; an
//! identification run or pass whose loop saturated; a results query the live
//! analyzer refused); 2 bad input (unreadable or invalid config or recording,
//! a pass without identify-mode rows or periodic excitation, bad arguments); 4 the bus failed; 5 no live analyzer to ask (or no answer).

use analyzer::design;
use analyzer::identify;
use analyzer::live::{self, LiveConfig, RecordLimit, RecordOptions};
use analyzer::offline::{self, ControllerName, FrfRequest, PsdRequest};
use analyzer::results;
use analyzer::run::{LiveOptions, run_live};
use app::{ConfigArg, Exit, Fail, InstanceArg};
use clap::{Args, Parser, Subcommand};
use ident::IdentConfig;
use spectra::Window;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "analyzer",
    version,
    about = "nanotrack analyzer: design report, spectra, frequency responses, plots",
    after_help = "\
EXIT STATUS
  0  success
  1  refused: an unstable design (e.g. the printed K_i = 1.38e4) or one whose sampled loop's
     modulus margin is below peak_design.min_modulus_margin; an identification run or pass
     whose loop saturated, left the sensor range or tripped; a results query the live
     analyzer refused
  2  bad input: unreadable or invalid config or recording, a pass without identify-mode
     rows or without a periodic excitation, bad arguments, instance name, contract
     version mismatch
  4  the bus failed (an iceoryx2 node, service or port could not be created)
  5  query: no live analyzer serves the instance, or it did not answer in time"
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
        #[command(flatten)]
        config: ConfigArg,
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
        /// Recording (.npy or .csv: analyzer record, plant-sim --record, a
        /// CSV with a header) or one-column signal file.
        #[arg(long)]
        input: PathBuf,
        /// Sample rate (Hz).
        #[arg(long, allow_negative_numbers = true)]
        fs: f64,
        /// Column to analyse (default: disturbance_um of a plant-sim record,
        /// measurement_um of a recording, the only column of a signal;
        /// error_um = excitation − measurement).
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
        #[command(flatten)]
        config: ConfigArg,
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
    /// Identify the plant from recorded identification passes (issue 15):
    /// the identify-mode rows of each, the multisine read back from the
    /// excitation (period and lines), P̂ with its uncertainty at every line,
    /// eq. (1)-(2) fitted to all lines of all passes, the fitted table beside
    /// the configured plant (Table I) with 95 % intervals, and notches
    /// proposed by the rule of Sec. IV-A (never switched in).
    Identify {
        /// One recorded pass (.npy or .csv, the columns of `analyzer
        /// record`, e.g. the supervisor's identify-pass-K.npy); repeat for
        /// every pass, in the order they ran (the first is pass 0).
        #[arg(long, required = true)]
        input: Vec<PathBuf>,
        #[command(flatten)]
        config: ConfigArg,
        /// Write the summary as JSON (fitted_modes, fitted_delay_s,
        /// fit_max_db, fit_max_deg, lines, proposed_notches, and the rest).
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
        /// Write the fitted model as a [plant] settings fragment.
        #[arg(long, value_name = "FILE")]
        plant_toml: Option<PathBuf>,
        /// Write Fig. 4 (measured P̂ and T̂ with their ±2σ band, the
        /// configured and the fitted model) into this directory as
        /// fig4_identification.svg and .png.
        #[arg(long, value_name = "DIR")]
        plots: Option<PathBuf>,
    },
    /// Record the telemetry of a running set to a recording (.npy or .csv,
    /// the format of `psd` / `frf`); prints the samples lost at the end.
    /// SIGINT / SIGTERM end it with the file finished.
    Record {
        /// The file: .npy or .csv (one row per sample), or .mcap (every stream: telemetry,
        /// sensor, commands, events, timing; docs/recording.md). Repeat for several files of
        /// the same samples.
        #[arg(long, required = true)]
        out: Vec<PathBuf>,
        #[command(flatten)]
        instance: InstanceArg,
        /// rt-loop's --out directory: its HDR interval logs (*.hlog) are attached to the
        /// MCAP files when the recording ends.
        #[arg(long, value_name = "DIR")]
        hlog_dir: Option<PathBuf>,
        /// The settings the set runs with (an MCAP file carries them, for its replay).
        /// Default: config/paper.toml if it is there, else none.
        #[arg(long, value_name = "PATH")]
        config: Option<PathBuf>,
        /// Stop after this many seconds.
        #[arg(long, conflicts_with = "samples", allow_negative_numbers = true)]
        duration: Option<f64>,
        /// Stop after this many samples (rows).
        #[arg(long)]
        samples: Option<u64>,
        /// Sample rate for the time_s column (time_s = seq / fs).
        #[arg(long, default_value_t = live::DEFAULT_FS_HZ, allow_negative_numbers = true)]
        fs: f64,
    },
    /// Replay an MCAP recording: the controller of the settings it carries (or of
    /// --config) over the recorded sensor stream and mode events; says "identical over N
    /// samples" or the first sample whose recomputed command differs (status 1).
    Replay {
        /// The recording (.mcap, from analyzer record or the flight recorder).
        file: PathBuf,
        /// Replay with these settings instead of the recorded ones.
        #[arg(long, value_name = "PATH")]
        config: Option<PathBuf>,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Live view of a running set: PSD and cumulative PSD of the measurement,
    /// rms, mode, lost samples, timing percentiles; serves the results
    /// service nanotrack/<instance>/analysis while it runs. q / Ctrl-C quits.
    Live {
        #[command(flatten)]
        instance: InstanceArg,
        /// Segment length of the live PSD (2..=4096).
        #[arg(long, default_value_t = live::DEFAULT_NPERSEG)]
        nperseg: usize,
        /// Segment window (scipy's periodic windows).
        #[arg(long, default_value = "hann", value_parser = parse_window)]
        window: Window,
        /// Segments the live PSD averages (a sliding window, 50 % overlap).
        #[arg(long, default_value_t = live::DEFAULT_SEGMENTS)]
        segments: usize,
        /// Seconds of telemetry kept for the results service.
        #[arg(long, default_value_t = live::DEFAULT_RING_SECONDS, allow_negative_numbers = true)]
        ring_seconds: f64,
        /// Sample rate of the loop (Hz).
        #[arg(long, default_value_t = live::DEFAULT_FS_HZ, allow_negative_numbers = true)]
        fs: f64,
        /// Print one status line per second instead of the terminal view.
        #[arg(long)]
        no_tui: bool,
        /// Stop after this many seconds.
        #[arg(long, allow_negative_numbers = true)]
        duration: Option<f64>,
        #[command(flatten)]
        flight: FlightArgs,
    },
    /// The live web view of a running set (docs/web.md): one page (the error PSD and its
    /// cumulative PSD with the rms, the measured |S| against the model, the loop timing
    /// and HDR percentile plots, mode, peak filters, servo, trips, stalls, lost samples,
    /// process health) and its JSON under /api/ (status, psd, timing, sensitivity,
    /// panels). Read-only unless --allow-control. The same intake as `analyzer live
    /// --no-tui`, its flight recorder and results service too (run.sh --web runs it
    /// instead of `analyzer live`). SIGINT / SIGTERM end it.
    Serve {
        #[command(flatten)]
        instance: InstanceArg,
        /// Address to listen on; anything but loopback prints a warning naming what is
        /// exposed.
        #[arg(long, default_value = "127.0.0.1:8080")]
        listen: std::net::SocketAddr,
        /// Accept mode changes from the page (POST /api/mode), each with the token printed
        /// at start in the X-Nanotrack-Token header, through the supervisor's guarded state
        /// machine.
        #[arg(long)]
        allow_control: bool,
        /// Where the token goes (created 0600).
        #[arg(long, value_name = "PATH", default_value = "out/web-token")]
        token_file: PathBuf,
        #[command(flatten)]
        flight: FlightArgs,
        /// rt-loop's and the I/O process's .hlog interval logs (run.sh's --out): the HDR
        /// percentile plots of the whole run.
        #[arg(long, value_name = "DIR")]
        hlog_dir: Option<PathBuf>,
        /// Segment length of the live PSD (2..=4096).
        #[arg(long, default_value_t = live::DEFAULT_NPERSEG)]
        nperseg: usize,
        /// Segments the live PSD averages (a sliding window, 50 % overlap).
        #[arg(long, default_value_t = live::DEFAULT_SEGMENTS)]
        segments: usize,
        /// Seconds of telemetry kept (the measured sensitivity is taken from them).
        #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
        ring_seconds: f64,
        /// Sample rate of the loop (Hz).
        #[arg(long, default_value_t = live::DEFAULT_FS_HZ, allow_negative_numbers = true)]
        fs: f64,
        /// Stop after this many seconds.
        #[arg(long, allow_negative_numbers = true)]
        duration: Option<f64>,
    },
    /// Ask a running `analyzer live` (results service) for the rms, PSD,
    /// cumulative PSD or frequency response over a window it holds.
    Query {
        #[command(flatten)]
        instance: InstanceArg,
        /// What to compute: rms, psd, cpsd or frf.
        #[arg(long, default_value = "rms", value_parser = parse_kind)]
        kind: bus::AnalysisKind,
        /// Window: the last S seconds (default 1 s).
        #[arg(long, conflicts_with = "seq", allow_negative_numbers = true)]
        last: Option<f64>,
        /// Window: sample numbers FIRST..LAST (both included).
        #[arg(long, value_name = "FIRST..LAST", value_parser = parse_seq_range)]
        seq: Option<(u64, u64)>,
        /// Segment length (0 = the analyzer's default; at most 4096).
        #[arg(long, default_value_t = 0)]
        nperseg: u32,
        /// Segment window.
        #[arg(long, default_value = "hann", value_parser = parse_window)]
        window: Window,
        /// Signal of rms / psd / cpsd: measurement, error, excitation, command.
        #[arg(long, default_value = "measurement", value_parser = parse_signal)]
        signal: bus::AnalysisSignal,
        /// Output of frf: t (excitation → measurement) or s (excitation → error).
        #[arg(long, default_value = "t", value_parser = parse_frf_output)]
        output: bus::FrfOutput,
        /// Seconds to wait for the answer.
        #[arg(long, default_value_t = 5.0)]
        timeout: f64,
        /// Print the answer as one JSON object (with the arrays).
        #[arg(long)]
        json: bool,
    },
}

fn parse_kind(name: &str) -> Result<bus::AnalysisKind, String> {
    use bus::AnalysisKind as K;
    match name.to_ascii_lowercase().as_str() {
        "rms" => Ok(K::Rms),
        "psd" => Ok(K::Psd),
        "cpsd" => Ok(K::Cpsd),
        "frf" => Ok(K::Frf),
        _ => Err(format!(
            "unknown kind `{name}` (choose rms, psd, cpsd, frf)"
        )),
    }
}

fn parse_signal(name: &str) -> Result<bus::AnalysisSignal, String> {
    use bus::AnalysisSignal as S;
    match name.to_ascii_lowercase().as_str() {
        "measurement" | "measurement_um" | "y" => Ok(S::Measurement),
        "error" | "error_um" | "e" => Ok(S::Error),
        "excitation" | "excitation_um" | "r" => Ok(S::Excitation),
        "command" | "command_a" | "u" => Ok(S::Command),
        _ => Err(format!(
            "unknown signal `{name}` (choose measurement, error, excitation, command)"
        )),
    }
}

fn parse_frf_output(name: &str) -> Result<bus::FrfOutput, String> {
    match name.to_ascii_lowercase().as_str() {
        "t" | "measurement" => Ok(bus::FrfOutput::Measurement),
        "s" | "error" => Ok(bus::FrfOutput::Error),
        _ => Err(format!("unknown frf output `{name}` (choose t or s)")),
    }
}

fn parse_seq_range(text: &str) -> Result<(u64, u64), String> {
    let (a, b) = text
        .split_once("..")
        .ok_or_else(|| format!("`{text}`: expected FIRST..LAST"))?;
    let b = b.strip_prefix('=').unwrap_or(b);
    let num = |v: &str| {
        v.trim()
            .parse::<u64>()
            .map_err(|_| format!("`{v}` is not a sample number"))
    };
    Ok((num(a)?, num(b)?))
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

fn write_plot(figure: &plot::Figure, path: &std::path::Path) -> Result<(), Fail> {
    let written = offline::write_plot(figure, path).map_err(bad)?;
    let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
    eprintln!("analyzer: wrote {}", names.join(", "));
    Ok(())
}

/// Prints to stdout; a closed pipe (`analyzer design | head`) is not an error.
/// The flight recorder's options, and the settings, of `analyzer live` and `analyzer serve`.
#[derive(Args, Debug)]
struct FlightArgs {
    /// The flight recorder's directory: on a trip, a burst of deadline misses or
    /// stalls, a sensor loss or `supervisor snapshot`, the seconds around it go to
    /// DIR/<UTC>-<cause>.mcap.
    #[arg(long, value_name = "DIR", default_value = "out/events")]
    flight_dir: PathBuf,
    /// Seconds of every stream the flight recorder keeps (default: the config's
    /// recorder.flight_seconds, else 10).
    #[arg(long, allow_negative_numbers = true)]
    flight_seconds: Option<f64>,
    /// Of those, the seconds after the event (default: recorder.flight_after_seconds,
    /// else 2).
    #[arg(long, allow_negative_numbers = true)]
    flight_after: Option<f64>,
    /// Deadline misses, short sensor losses and stalls within one second that make a
    /// burst, a file at most every --flight-seconds (default: recorder.miss_burst, else
    /// 1000).
    #[arg(long)]
    miss_burst: Option<u64>,
    /// No flight recorder.
    #[arg(long)]
    no_flight: bool,
    /// The settings the set runs with (the flight recorder's files carry them, for
    /// their replay; the web view draws each mode's model |S| from them). Default:
    /// config/paper.toml if it is there, else none.
    #[arg(long, value_name = "PATH")]
    config: Option<PathBuf>,
}

impl FlightArgs {
    /// The flight recorder these options ask for (`None`: `--no-flight`).
    fn config(
        &self,
        instance: &str,
        fs: f64,
    ) -> Result<Option<analyzer::recorder::FlightConfig>, Fail> {
        if self.no_flight {
            return Ok(None);
        }
        let header = header_for(
            self.config.as_deref(),
            instance,
            fs,
            "the flight recorder's files",
        )?;
        let defaults = analyzer::recorder::FlightConfig::default();
        // The config's [recorder] where the header carries one (it was validated).
        let recorded = control::Settings::from_toml_str(&header.settings_toml)
            .ok()
            .map(|s| s.recorder);
        Ok(Some(analyzer::recorder::FlightConfig {
            seconds: self
                .flight_seconds
                .or(recorded.as_ref().map(|r| r.flight_seconds))
                .unwrap_or(defaults.seconds),
            after_seconds: self
                .flight_after
                .or(recorded.as_ref().map(|r| r.flight_after_seconds))
                .unwrap_or(defaults.after_seconds),
            miss_burst: self
                .miss_burst
                .or(recorded.as_ref().map(|r| r.miss_burst))
                .unwrap_or(defaults.miss_burst),
            dir: self.flight_dir.clone(),
            fs_hz: fs,
            header,
        }))
    }
}

fn print_stdout(text: &str) {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let _ = out.write_all(text.as_bytes()).and_then(|()| out.flush());
}

/// Bad input (status 2) with this message.
fn bad(e: impl std::fmt::Display) -> Fail {
    Fail::bad_input(e.to_string())
}

/// Runs `record`, `live` or `serve` with the stop flag of SIGINT / SIGTERM
/// ([`live::stop_on_signals`]) and prints the summary it ends with.
fn until_stopped<S: std::fmt::Display>(
    run: impl FnOnce(&std::sync::atomic::AtomicBool) -> Result<S, live::LiveError>,
) -> Result<Exit, Fail> {
    let stop = live::stop_on_signals().map_err(live_fail)?;
    let summary = run(&stop).map_err(live_fail)?;
    print_stdout(&format!("analyzer: {summary}\n"));
    Ok(Exit::Ok)
}

/// The status of a live or record failure: a bus that failed is 4, a setting
/// or the recording's path 2, the terminal 1.
fn live_fail(e: live::LiveError) -> Fail {
    match e {
        live::LiveError::Bus(e) => e.into(),
        live::LiveError::Receive(m) => Fail::bus(m),
        live::LiveError::Config(m) | live::LiveError::Recording(m) => Fail::bad_input(m),
        live::LiveError::Terminal(m) => Fail::failed(m),
    }
}

/// The status of a query that got no answer: no live analyzer or no answer
/// in time is 5 (not running), a bus that failed 4.
fn query_fail(e: results::QueryError) -> Fail {
    match e {
        results::QueryError::Bus(e) => e.into(),
        results::QueryError::NotServed(m) | results::QueryError::Timeout(m) => Fail::not_running(m),
        results::QueryError::Transport(m) => Fail::bus(m),
    }
}

fn run_query(
    instance: &str,
    request: &bus::AnalysisRequest,
    timeout: f64,
    json: bool,
) -> Result<Exit, Fail> {
    if !(timeout.is_finite() && timeout > 0.0) {
        return Err(bad(format!("--timeout: must be > 0 s (got {timeout})")));
    }
    let r = results::query(
        instance,
        request,
        std::time::Duration::from_secs_f64(timeout),
    )
    .map_err(query_fail)?;
    let status = r
        .status()
        .map_or_else(|e| e.to_string(), |s| format!("{s:?}"));
    if json {
        let value = serde_json::json!({
            "status": status,
            "message": r.message(),
            "first_seq": r.first_seq,
            "last_seq": r.last_seq,
            "samples": r.samples,
            "lost_samples": r.lost_samples,
            "fs_hz": r.fs_hz,
            "df_hz": r.df_hz,
            "nperseg": r.nperseg,
            "segments": r.segments,
            "rms": r.rms,
            "f": r.frequencies(),
            "a": r.psd(),
            "b": r.cumulative_psd(),
            "c": r.coherence(),
        });
        print_stdout(&format!("{value}\n"));
    } else if !r.is_ok() {
        print_stdout(&format!("refused ({status}): {}\n", r.message()));
    } else {
        let mut text = format!(
            "{status}: seq {}..={} ({} samples, {} lost), rms {:.6e}",
            r.first_seq, r.last_seq, r.samples, r.lost_samples, r.rms
        );
        if r.bins > 0 {
            text += &format!(
                ", {} bins, nperseg {}, {} segments, df {:.4} Hz",
                r.bins, r.nperseg, r.segments, r.df_hz
            );
        }
        if !r.message().is_empty() {
            text += &format!("; {}", r.message());
        }
        print_stdout(&(text + "\n"));
    }
    Ok(if r.is_ok() { Exit::Ok } else { Exit::Failed })
}

/// The settings record of an MCAP file: the config's text, validated as rt-loop loads it
/// (a config that does not load is bad input, nothing recorded).
fn recording_header(
    config: &std::path::Path,
    instance: &str,
    fs_hz: f64,
) -> Result<recfile::mcap::RecordingHeader, Fail> {
    app::load_settings(config)?;
    let settings_toml = std::fs::read_to_string(config)
        .map_err(|e| Fail::bad_input(format!("cannot read config {}: {e}", config.display())))?;
    Ok(recfile::mcap::RecordingHeader {
        sample_rate_hz: fs_hz,
        settings_toml,
        settings_path: config.display().to_string(),
        instance: instance.to_owned(),
        writer: "analyzer record".into(),
        cause: String::new(),
    })
}

/// `analyzer replay`.
fn replay_command(
    file: &std::path::Path,
    config: Option<&std::path::Path>,
    json: bool,
) -> Result<Exit, Fail> {
    if recfile::Format::from_path(file).ok() != Some(recfile::Format::Mcap) {
        return Err(Fail::bad_input(format!(
            "{}: a replay reads an MCAP recording (.mcap: analyzer record --out FILE.mcap)",
            file.display()
        )));
    }
    let recording = recfile::mcap::read_mcap(file).map_err(|e| Fail::bad_input(e.to_string()))?;
    let (settings, source) = match config {
        Some(path) => (app::load_settings(path)?, path.display().to_string()),
        None => {
            if recording.header.settings_toml.is_empty() {
                return Err(Fail::bad_input(format!(
                    "{}: the recording carries no settings; give them with --config",
                    file.display()
                )));
            }
            let settings = control::Settings::from_toml_str(&recording.header.settings_toml)
                .map_err(|e| {
                    Fail::bad_input(format!("{}: its recorded settings: {e}", file.display()))
                })?;
            (
                settings,
                format!("recorded ({})", recording.header.settings_path),
            )
        }
    };
    let report = analyzer::replay::replay(&recording, &settings)
        .map_err(|e| Fail::bad_input(format!("{}: {e}", file.display())))?;
    if json {
        let d = report.divergence.as_ref();
        print_stdout(&format!(
            "{}\n",
            serde_json::json!({
                "file": file.display().to_string(),
                "settings": source,
                "identical": report.identical(),
                "compared": report.compared,
                "recorded": report.recorded,
                "first_seq": report.first_seq,
                "mode_changes": report.mode_changes,
                "divergence_seq": d.map(|d| d.seq),
                "recorded_a": d.map(|d| d.recorded_a),
                "replayed_a": d.map(|d| d.replayed_a),
                "ended_early": report.ended_early,
            })
        ));
    } else {
        print_stdout(&format!(
            "analyzer: replay of {} with the {source} settings: {report}\n",
            file.display()
        ));
    }
    Ok(if report.identical() {
        Exit::Ok
    } else {
        Exit::Failed
    })
}

/// The settings record of `--config`, or of config/paper.toml where it is and no
/// `--config` was given (else none, said on stderr: `what` is replayed with `--config`).
fn header_for(
    config: Option<&std::path::Path>,
    instance: &str,
    fs_hz: f64,
    what: &str,
) -> Result<recfile::mcap::RecordingHeader, Fail> {
    if let Some(path) = config {
        return recording_header(path, instance, fs_hz);
    }
    recording_header(std::path::Path::new("config/paper.toml"), instance, fs_hz).or_else(|_| {
        eprintln!(
            "analyzer: no --config and no config/paper.toml here: {what} carry no settings \
             (replay them with --config)"
        );
        Ok(recfile::mcap::RecordingHeader {
            sample_rate_hz: fs_hz,
            instance: instance.to_owned(),
            ..Default::default()
        })
    })
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    match cli.command {
        Command::Replay { file, config, json } => replay_command(&file, config.as_deref(), json),
        Command::Record {
            out,
            instance,
            hlog_dir,
            config,
            duration,
            samples,
            fs,
        } => {
            let header = header_for(config.as_deref(), &instance.instance, fs, "its MCAP files")?;
            let limit = match (duration, samples) {
                (Some(d), _) => RecordLimit::Seconds(d),
                (None, Some(n)) => RecordLimit::Samples(n),
                (None, None) => RecordLimit::Unlimited,
            };
            let options = RecordOptions {
                out,
                header,
                hlog_dir,
                instance: instance.instance,
                limit,
                fs_hz: fs,
            };
            until_stopped(|stop| live::record(&options, stop))
        }
        Command::Live {
            instance,
            nperseg,
            window,
            segments,
            ring_seconds,
            fs,
            no_tui,
            duration,
            flight,
        } => {
            let flight = flight.config(&instance.instance, fs)?;
            let options = LiveOptions {
                config: LiveConfig {
                    instance: instance.instance,
                    fs_hz: fs,
                    ring_seconds,
                    nperseg,
                    window,
                    segments,
                    serve_results: true,
                    flight,
                },
                no_tui,
                duration,
            };
            options.config.validate().map_err(live_fail)?;
            until_stopped(|stop| run_live(&options, stop))
        }
        Command::Serve {
            instance,
            listen,
            allow_control,
            token_file,
            flight,
            hlog_dir,
            nperseg,
            segments,
            ring_seconds,
            fs,
            duration,
        } => {
            let recorder = flight.config(&instance.instance, fs)?;
            let config_path = flight
                .config
                .clone()
                .unwrap_or_else(|| PathBuf::from("config/paper.toml"));
            let settings = match app::load_settings(&config_path) {
                Ok(s) => Some(s),
                Err(e) if config_path == std::path::Path::new("config/paper.toml") => {
                    eprintln!("analyzer: no settings ({e}): the page shows no model |S|");
                    None
                }
                Err(e) => return Err(e),
            };
            let options = analyzer::web::WebOptions {
                config: LiveConfig {
                    instance: instance.instance,
                    fs_hz: fs,
                    ring_seconds,
                    nperseg,
                    window: Window::Hann,
                    segments,
                    serve_results: true,
                    flight: recorder,
                },
                listen,
                allow_control,
                token_file,
                settings,
                hlog_dir,
                duration,
            };
            options.config.validate().map_err(live_fail)?;
            until_stopped(|stop| analyzer::web::run_serve(&options, stop))
        }
        Command::Query {
            instance,
            kind,
            last,
            seq,
            nperseg,
            window,
            signal,
            output,
            timeout,
            json,
        } => {
            let id =
                u64::from(std::process::id()) << 20 | u64::from(bus::monotonic_ns() as u32 >> 12);
            let mut request = bus::AnalysisRequest::new(id, kind)
                .with_nperseg(nperseg)
                .with_spectral_window(results::spectral_window(window))
                .with_signal(signal)
                .with_frf_output(output);
            request = match (seq, last) {
                (Some((a, b)), _) => request.with_seq_range(a, b),
                (None, Some(s)) => request.with_last_seconds(s),
                (None, None) => request.with_last_seconds(1.0),
            };
            run_query(&instance.instance, &request, timeout, json)
        }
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
            .map_err(bad)?;
            // Plot first: a bad --plot is bad input, reported before output.
            if let Some(path) = plot {
                write_plot(&report.figure(), &path)?;
            }
            let text = if json {
                serde_json::to_string(&report.json()).map_err(bad)? + "\n"
            } else {
                report.render_text()
            };
            print_stdout(&text);
            Ok(Exit::Ok)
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
            let settings = app::load_settings(&config.config)?;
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
            .map_err(bad)?;
            if let Some(path) = plot {
                write_plot(&report.figure(&settings), &path)?;
            }
            let text = if json {
                serde_json::to_string_pretty(&report).map_err(bad)? + "\n"
            } else {
                report.render_text()
            };
            print_stdout(&text);
            match &report.refusal {
                Some(why) => {
                    eprintln!("analyzer: refused: {why}");
                    Ok(Exit::Failed)
                }
                None => Ok(Exit::Ok),
            }
        }
        Command::Identify {
            input,
            config,
            json,
            plant_toml,
            plots,
        } => {
            let settings = app::load_settings(&config.config)?;
            let identified = identify::identify(&settings, &IdentConfig::default(), &input)
                .map_err(|e| match e {
                    identify::IdentifyError::BadInput(m) => Fail::bad_input(m),
                    refused @ identify::IdentifyError::Refused(_) => {
                        Fail::failed(refused.to_string())
                    }
                })?;
            let write = |path: &std::path::Path, what: &str, text: &str| {
                recfile::files::write_atomically(path, text)
                    .map_err(|e| bad(format!("--{what} {}: {e}", path.display())))?;
                eprintln!("analyzer: wrote {}", path.display());
                Ok::<(), Fail>(())
            };
            if let Some(path) = &json {
                let text = serde_json::to_string_pretty(&identified.summary).map_err(bad)? + "\n";
                write(path, "json", &text)?;
            }
            if let Some(path) = &plant_toml {
                write(path, "plant-toml", &identified.summary.plant_toml)?;
            }
            if let Some(dir) = &plots {
                let plots_fail =
                    |e: plot::PlotError| bad(format!("--plots {}: {e}", dir.display()));
                let figure = plot::identification::figure_4(&settings, &identified.report)
                    .map_err(plots_fail)?;
                let written =
                    plot::write_figure(&figure, dir, "fig4_identification").map_err(plots_fail)?;
                let names: Vec<String> = written.iter().map(|p| p.display().to_string()).collect();
                eprintln!("analyzer: wrote {}", names.join(", "));
            }
            print_stdout(&identified.render_text());
            Ok(Exit::Ok)
        }
        Command::Design {
            config,
            json,
            plots,
            peak,
            d_p,
            zeta_p,
        } => {
            let settings = app::load_settings(&config.config)?;
            if let Some(bad) = peak
                .iter()
                .find(|f| !(f.is_finite() && **f > 0.0 && **f < settings.sampling.fs_hz / 2.0))
            {
                return Err(Fail::bad_input(format!(
                    "--peak: {bad} Hz is not a frequency between 0 and the Nyquist frequency"
                )));
            }
            if let Some(d) = d_p
                && !(d.is_finite() && d > 1.0)
            {
                return Err(bad(format!("--d-p: the peak height must be > 1 (got {d})")));
            }
            if let Some(z) = zeta_p
                && !(z.is_finite() && z > 0.0)
            {
                return Err(bad(format!(
                    "--zeta-p: the peak width must be > 0 (got {z})"
                )));
            }
            let requests = design::peak_requests(&settings, &peak, d_p, zeta_p);
            let report = design::build_report(&settings, &requests).map_err(bad)?;
            let text = if json {
                serde_json::to_string_pretty(&report).map_err(bad)? + "\n"
            } else {
                design::render_text(&report)
            };
            print_stdout(&text);
            if let Some(dir) = plots {
                let written = plot::figures::write_design_figures(&settings, &dir)
                    .map_err(|e| bad(format!("--plots {}: {e}", dir.display())))?;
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
                Ok(Exit::Failed)
            } else if let Some((name, margin)) = report.below_modulus_margin.first() {
                eprintln!(
                    "analyzer: design refused: the sampled loop with {name} has a modulus margin \
                     of {margin:.3}, below peak_design.min_modulus_margin = {}",
                    report.min_modulus_margin
                );
                Ok(Exit::Failed)
            } else if peaks_refused {
                eprintln!(
                    "analyzer: no acceptable peak filter for at least one requested frequency"
                );
                Ok(Exit::Failed)
            } else {
                Ok(Exit::Ok)
            }
        }
    }
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    app::run("analyzer", || {
        // Started by a launcher (run.sh): die with it.
        if !realtime::launcher::die_with_parent_or_exit("analyzer") {
            return Ok(Exit::Failed);
        }
        run(cli)
    })
}
