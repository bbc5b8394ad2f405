//! `analyzer live`: a [`crate::session::LiveSession`]'s poll loop with the terminal view
//! or a status line per second after each due poll. The top of the
//! analyzer's live side: it uses `session` and `tui`, nothing uses it.

use crate::live::{CpuMeter, LiveConfig, LiveError, Periodic};
use crate::session::LiveSession;
use std::fmt;
use std::ops::ControlFlow;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// What `analyzer live` is asked.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveOptions {
    /// Reader, ring, PSD settings.
    pub config: LiveConfig,
    /// Print one status line per second instead of the terminal view.
    pub no_tui: bool,
    /// Stop after this many seconds.
    pub duration: Option<f64>,
}

/// What a live run saw, printed at its end.
#[derive(Clone, Debug, PartialEq)]
pub struct LiveSummary {
    /// Samples received.
    pub received: u64,
    /// Samples lost.
    pub lost: u64,
    /// Restarts of the set.
    pub restarts: u64,
    /// Results requests answered.
    pub requests_served: u64,
    /// Mean CPU use, % of a core.
    pub cpu_percent: f64,
    /// Wall time, s.
    pub seconds: f64,
}

impl fmt::Display for LiveSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "live: {:.1} s, received {} samples, lost {}, restarts {}, served {} requests, cpu {:.1} % of a core",
            self.seconds,
            self.received,
            self.lost,
            self.restarts,
            self.requests_served,
            self.cpu_percent
        )
    }
}

/// Runs `analyzer live` until `q` / Ctrl-C / SIGINT / SIGTERM / the duration.
pub fn run_live(options: &LiveOptions, stop: &AtomicBool) -> Result<LiveSummary, LiveError> {
    if let Some(d) = options.duration
        && !(d.is_finite() && d > 0.0)
    {
        return Err(LiveError::Config(format!(
            "--duration: must be a finite number of seconds > 0 (got {d})"
        )));
    }
    let mut session = LiveSession::open(&options.config)?;
    if let Some(note) = &session.server_note {
        eprintln!("analyzer: {note}");
    }
    let mut cpu = CpuMeter::new();
    let mut terminal = if options.no_tui {
        None
    } else {
        Some(crate::tui::Tui::start(&options.config)?)
    };
    let refresh = if options.no_tui {
        Duration::from_secs(1)
    } else {
        crate::tui::REFRESH
    };
    let output = Periodic::starting_at(Instant::now() + refresh, refresh);
    let result = session.poll_until_stopped(
        &mut cpu,
        output,
        options.duration,
        stop,
        |session, cpu, output_due| {
            if output_due {
                match &mut terminal {
                    None => println!("{}", session.status_line(cpu)),
                    Some(t) => t.draw(session, cpu)?,
                }
            }
            if let Some(t) = &mut terminal
                && t.quit_requested()?
            {
                return Ok(ControlFlow::Break(()));
            }
            Ok(ControlFlow::Continue(()))
        },
    );
    if let Some(t) = terminal {
        t.stop();
    }
    session.finish_flight();
    result?;
    Ok(LiveSummary {
        received: session.state.tracker.received,
        lost: session.state.tracker.lost,
        restarts: session.state.tracker.restarts,
        requests_served: session.requests_served,
        cpu_percent: cpu.average_percent(),
        seconds: session.started.elapsed().as_secs_f64(),
    })
}
