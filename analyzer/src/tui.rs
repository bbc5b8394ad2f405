//! The terminal view of `analyzer live` (ratatui): the live PSD of the
//! measurement (log-log, nm²/Hz) and its cumulative PSD (log-x, nm²), the
//! rms in nm, the loop mode, received and lost samples, the timing
//! percentiles of rt-loop and the I/O process from their heartbeats, and the
//! analyzer's own CPU use. Redrawn every [`REFRESH`]; `q`, `Esc` or Ctrl-C
//! quits and the terminal is restored (also on an error or a panic).

use crate::live::{CpuMeter, LiveConfig, LiveError};
use crate::recorder::FlightRecorder;
use crate::session::{LiveSession, mode_name};
use bus::TimingStats;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Direction, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Borders, Chart, Dataset, GraphType, Paragraph, Row, Table};
use ratatui::{DefaultTerminal, Frame};
use std::time::Duration;

/// Time between two redraws (4 per second).
pub const REFRESH: Duration = Duration::from_millis(250);

/// µm² → nm².
const UM2_TO_NM2: f64 = 1e6;

/// The view's state between frames: the settings shown and the chart
/// buffers (reused, so a frame allocates little). Renders into any ratatui
/// backend (the tests use `TestBackend`).
#[derive(Debug)]
pub struct LiveView {
    window: String,
    nperseg: usize,
    segments: usize,
    psd: Vec<(f64, f64)>,
    cumulative: Vec<(f64, f64)>,
}

impl LiveView {
    /// A view for `config`'s live PSD.
    pub fn new(config: &LiveConfig) -> Self {
        Self {
            window: config.window.name().to_owned(),
            nperseg: config.nperseg,
            segments: config.segments,
            psd: Vec::with_capacity(config.nperseg / 2 + 1),
            cumulative: Vec::with_capacity(config.nperseg / 2 + 1),
        }
    }

    /// Draws one frame of `session`.
    pub fn render(&mut self, frame: &mut Frame, session: &mut LiveSession, cpu: &CpuMeter) {
        self.psd.clear();
        self.cumulative.clear();
        let df = session.state.welch.config().df_hz();
        let rms_nm = session.state.welch.rms().map(|r| r * 1000.0);
        if let Some(p) = session.state.welch.psd() {
            let mut acc = 0.0;
            for (k, pk) in p.iter().enumerate() {
                acc += pk * df;
                if k > 0 {
                    let fk = (k as f64 * df).log10();
                    let v = pk * UM2_TO_NM2;
                    if v > 0.0 {
                        self.psd.push((fk, v.log10()));
                    }
                    self.cumulative.push((fk, acc * UM2_TO_NM2));
                }
            }
        }
        View {
            session,
            cpu,
            rms_nm,
            psd: &self.psd,
            cumulative: &self.cumulative,
            window: &self.window,
            nperseg: self.nperseg,
            segments: self.segments,
            df,
        }
        .render(frame);
    }
}

/// The terminal while `analyzer live` runs.
pub struct Tui {
    terminal: Option<DefaultTerminal>,
    view: LiveView,
}

impl std::fmt::Debug for Tui {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tui").finish_non_exhaustive()
    }
}

impl Tui {
    /// Raw mode, alternate screen (ratatui also installs a panic hook that
    /// restores the terminal).
    pub fn start(config: &LiveConfig) -> Result<Self, LiveError> {
        let terminal = ratatui::try_init().map_err(|e| {
            LiveError::Terminal(format!("cannot set up the terminal: {e} (try --no-tui)"))
        })?;
        Ok(Self {
            terminal: Some(terminal),
            view: LiveView::new(config),
        })
    }

    /// Whether `q`, `Esc` or Ctrl-C was pressed (does not wait).
    pub fn quit_requested(&mut self) -> Result<bool, LiveError> {
        let err = |e: std::io::Error| LiveError::Terminal(format!("terminal input: {e}"));
        while event::poll(Duration::ZERO).map_err(err)? {
            if let Event::Key(k) = event::read().map_err(err)? {
                if k.kind != KeyEventKind::Press {
                    continue;
                }
                let ctrl_c =
                    k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
                if ctrl_c || matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) {
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// Redraws the view.
    pub fn draw(&mut self, session: &mut LiveSession, cpu: &CpuMeter) -> Result<(), LiveError> {
        let Some(terminal) = self.terminal.as_mut() else {
            return Ok(());
        };
        let view = &mut self.view;
        terminal
            .draw(|frame| view.render(frame, session, cpu))
            .map(|_| ())
            .map_err(|e| LiveError::Terminal(format!("cannot draw: {e}")))
    }

    /// Restores the terminal.
    pub fn stop(mut self) {
        self.restore();
    }

    fn restore(&mut self) {
        if self.terminal.take().is_some() {
            let _ = ratatui::try_restore();
        }
    }
}

impl Drop for Tui {
    fn drop(&mut self) {
        self.restore();
    }
}

struct View<'a> {
    session: &'a LiveSession,
    cpu: &'a CpuMeter,
    rms_nm: Option<f64>,
    psd: &'a [(f64, f64)],
    cumulative: &'a [(f64, f64)],
    window: &'a str,
    nperseg: usize,
    segments: usize,
    df: f64,
}

fn decade_label(e: f64) -> String {
    let e = e.round() as i32;
    match e {
        0 => "1".into(),
        1 => "10".into(),
        2 => "100".into(),
        3 => "1k".into(),
        4 => "10k".into(),
        _ => format!("1e{e}"),
    }
}

fn us(ns: u64) -> String {
    if ns == 0 {
        "-".into()
    } else {
        format!("{:.1}", ns as f64 / 1000.0)
    }
}

/// `points` as a line of braille dots in `color`.
fn braille_line<'a>(name: &'a str, color: Color, points: &'a [(f64, f64)]) -> Dataset<'a> {
    Dataset::default()
        .name(name)
        .marker(Marker::Braille)
        .graph_type(GraphType::Line)
        .style(Style::default().fg(color))
        .data(points)
}

fn timing_row<'a>(name: &'a str, t: Option<&TimingStats>) -> Row<'a> {
    let cells = match t {
        Some(t) => vec![
            name.to_owned(),
            us(t.p50_ns),
            us(t.p99_ns),
            us(t.p999_ns),
            us(t.max_ns),
        ],
        None => vec![
            name.to_owned(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
        ],
    };
    Row::new(cells)
}

impl View<'_> {
    fn render(&self, frame: &mut Frame) {
        let rows = Layout::default()
            .direction(Direction::Vertical)
            .constraints([
                Constraint::Length(6),
                Constraint::Min(10),
                Constraint::Length(11),
                Constraint::Length(1),
            ])
            .split(frame.area());
        self.header(frame, rows[0]);
        let charts = Layout::default()
            .direction(Direction::Horizontal)
            .constraints([Constraint::Percentage(50), Constraint::Percentage(50)])
            .split(rows[1]);
        self.psd_chart(frame, charts[0]);
        self.cumulative_chart(frame, charts[1]);
        self.timing(frame, rows[2]);
        self.footer(frame, rows[3]);
    }

    fn header(&self, frame: &mut Frame, area: ratatui::layout::Rect) {
        let s = self.session;
        let st = &s.state;
        let t = &st.tracker;
        let bold = Style::default().add_modifier(Modifier::BOLD);
        let lost_style = if t.lost > 0 {
            Style::default().fg(Color::Red).add_modifier(Modifier::BOLD)
        } else {
            Style::default().fg(Color::Green)
        };
        let rms = self
            .rms_nm
            .map_or_else(|| "-".to_owned(), |r| format!("{r:.3}"));
        let held = st
            .ring
            .held()
            .map_or(0.0, |(a, b)| (b - a + 1) as f64 / st.fs_hz);
        let lines = vec![
            Line::from(vec![
                Span::raw("instance "),
                Span::styled(s.bus().instance().to_string(), bold),
                Span::raw("   mode "),
                Span::styled(mode_name(st.mode), bold),
                Span::raw("   rms "),
                Span::styled(format!("{rms} nm"), bold.fg(Color::Cyan)),
                Span::raw(format!(
                    "   ({} of {} segments × {}, {}, Δf {:.2} Hz)",
                    st.welch.segments(),
                    self.segments,
                    self.nperseg,
                    self.window,
                    self.df
                )),
            ]),
            Line::from(vec![
                Span::raw(format!("received {}   ", t.received)),
                Span::styled(format!("lost {}", t.lost), lost_style),
                Span::raw(format!(
                    " (gaps {}, rt-loop missed ~{}, set restarts {}, publisher drops {})   ring {:.1} s   results served {}",
                    t.gaps,
                    s.loop_gaps()
                        .map_or_else(|| "-".to_owned(), |g| g.to_string()),
                    t.restarts,
                    st.publisher_dropped_batches,
                    held,
                    s.requests_served
                )),
            ]),
            Line::from(vec![
                Span::styled(
                    format!(
                        "stalls {} (longest {:.1} ms, {:.1} ms in all, 0 A in {})",
                        s.stalls.count,
                        s.stalls.max_ns as f64 * 1e-6,
                        s.stalls.total_ns as f64 * 1e-6,
                        s.stalls.io_zero
                    ),
                    if s.stalls.count > 0 {
                        Style::default().fg(Color::Yellow)
                    } else {
                        Style::default().fg(Color::Green)
                    },
                ),
                Span::raw("   "),
                Span::styled(
                    match s.last_trip {
                        None => "no trip".to_owned(),
                        Some(e) => format!(
                            "trips {}: the last at sample {} ({}; supervisor arm)",
                            s.trips,
                            e.first_seq,
                            control::loop_controller::TripReason::from_u32(e.detail)
                                .map_or("unknown cause", |r| r.describe())
                        ),
                    },
                    if s.trips > 0 {
                        Style::default().fg(Color::Red).add_modifier(Modifier::BOLD)
                    } else {
                        Style::default().fg(Color::Green)
                    },
                ),
            ]),
            flight_line(s.flight.as_ref()),
        ];
        let block = Block::default()
            .borders(Borders::ALL)
            .title(" nanotrack analyzer live ");
        frame.render_widget(Paragraph::new(lines).block(block), area);
    }

    fn psd_chart(&self, frame: &mut Frame, area: ratatui::layout::Rect) {
        let (mut y_lo, mut y_hi) = self
            .psd
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        if !(y_lo.is_finite() && y_hi.is_finite()) {
            (y_lo, y_hi) = (-6.0, 0.0);
        }
        let (y_lo, y_hi, y_decades) = log_axis(y_lo, y_hi, 6);
        let y_labels: Vec<Span> = y_decades
            .into_iter()
            .map(|e| Span::raw(format!("1e{}", e as i32)))
            .collect();
        self.frequency_chart(
            frame,
            area,
            " PSD of the measurement (nm²/Hz) vs f (Hz), log-log ",
            braille_line("PSD", Color::Yellow, self.psd),
            Axis::default().bounds([y_lo, y_hi]).labels(y_labels),
        );
    }

    fn cumulative_chart(&self, frame: &mut Frame, area: ratatui::layout::Rect) {
        let top = self.cumulative.last().map_or(1.0, |p| p.1).max(1e-12);
        let labels = vec![
            Span::raw("0"),
            Span::raw(format!("{:.3}", top / 2.0)),
            Span::raw(format!("{top:.3}")),
        ];
        self.frequency_chart(
            frame,
            area,
            " cumulative PSD (nm²) vs f (Hz), log-x; the end is rms² ",
            braille_line("cumulative", Color::Cyan, self.cumulative),
            Axis::default().bounds([0.0, top]).labels(labels),
        );
    }

    /// A chart of `line` against the log frequency axis of the PSD's bins, in a box titled
    /// `title`, with no legend (the title says what the line is).
    fn frequency_chart(
        &self,
        frame: &mut Frame,
        area: ratatui::layout::Rect,
        title: &str,
        line: Dataset,
        y_axis: Axis,
    ) {
        let (x_lo, x_hi) = self.x_bounds();
        let chart = Chart::new(vec![line])
            .block(Block::default().borders(Borders::ALL).title(title))
            .x_axis(self.x_axis(x_lo, x_hi))
            .y_axis(y_axis)
            .legend_position(None);
        frame.render_widget(chart, area);
    }

    fn x_bounds(&self) -> (f64, f64) {
        let fs = self.session.state.fs_hz;
        let (lo, hi, _) = log_axis(self.df.max(1e-9).log10(), (fs / 2.0).log10(), 7);
        (lo, hi)
    }

    fn x_axis(&self, lo: f64, hi: f64) -> Axis<'static> {
        let (lo, hi, decades) = log_axis(lo, hi, 7);
        let labels: Vec<Span> = decades
            .into_iter()
            .map(|e| Span::raw(decade_label(e)))
            .collect();
        Axis::default().bounds([lo, hi]).labels(labels)
    }

    fn timing(&self, frame: &mut Frame, area: ratatui::layout::Rect) {
        let rt = self.session.rt.as_ref();
        let io = self.session.io.as_ref();
        let rows = vec![
            timing_row("rt-loop period", rt.map(|s| &s.period)),
            timing_row("rt-loop latency (sensor → loop)", rt.map(|s| &s.latency)),
            timing_row("rt-loop compute", rt.map(|s| &s.compute)),
            timing_row("rt-loop round trip", rt.map(|s| &s.round_trip)),
            timing_row("io period", io.map(|s| &s.period)),
            timing_row("io latency (command → io)", io.map(|s| &s.latency)),
            timing_row("io round trip", io.map(|s| &s.round_trip)),
        ];
        let counters = match (rt, io) {
            (None, None) => "no heartbeat from rt-loop or the I/O process yet".to_owned(),
            _ => format!(
                "rt-loop: deadline misses {}, sensor gaps {}, telemetry drops {}   io: commands missing {}, late {}, deadline misses {}",
                rt.map_or(0, |s| s.deadline_misses),
                rt.map_or(0, |s| s.sensor_gaps),
                rt.map_or(0, |s| s.telemetry_drops),
                io.map_or(0, |s| s.commands_missing),
                io.map_or(0, |s| s.commands_late),
                io.map_or(0, |s| s.deadline_misses),
            ),
        };
        let header = Row::new(vec!["timing (µs)", "p50", "p99", "p99.9", "max"])
            .style(Style::default().add_modifier(Modifier::BOLD));
        let table = Table::new(
            rows,
            [
                Constraint::Length(34),
                Constraint::Length(10),
                Constraint::Length(10),
                Constraint::Length(10),
                Constraint::Length(10),
            ],
        )
        .header(header)
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" timing of the last status interval · {counters} ")),
        );
        frame.render_widget(table, area);
    }

    fn footer(&self, frame: &mut Frame, area: ratatui::layout::Rect) {
        let cpu = self
            .cpu
            .recent_percent()
            .map_or_else(|| "-".to_owned(), |p| format!("{p:.1}"));
        let serving = match &self.session.server_note {
            None => format!(
                "serving {}",
                self.session.bus().instance().analysis_service_name()
            ),
            Some(note) => note.clone(),
        };
        let text = format!(
            " q / Esc / Ctrl-C quit · analyzer CPU {cpu} % of a core (avg {:.1} %) · {serving}",
            self.cpu.average_percent()
        );
        frame.render_widget(
            Paragraph::new(text).style(Style::default().add_modifier(Modifier::REVERSED)),
            area,
        );
    }
}

/// The header's flight recorder line: what waits, the files written and the newest one
/// (cause and path), so that after a trip the file to open is on the screen (issue 16:
/// "says so in the status"). Yellow while an event waits for its after-window, red when the
/// newest file could not be written.
fn flight_line(flight: Option<&FlightRecorder>) -> Line<'static> {
    let Some(f) = flight else {
        return Line::from(Span::styled(
            "flight recorder off (--no-flight)",
            Style::default().fg(Color::DarkGray),
        ));
    };
    let style = if f.last_file().is_some_and(|l| l.result.is_err()) {
        Style::default().fg(Color::Red).add_modifier(Modifier::BOLD)
    } else if f.pending().is_some() {
        Style::default().fg(Color::Yellow)
    } else {
        Style::default()
    };
    Line::from(Span::styled(f.status_text(), style))
}

/// A log axis over whole decades that contains `[lo, hi]` (log10 values)
/// with at most `max_labels` labels: ratatui spreads the labels evenly over
/// the axis, so the bounds are widened to a whole number of label steps and
/// every label sits on its decade. Returns `(lo, hi, label decades)`.
fn log_axis(lo: f64, hi: f64, max_labels: usize) -> (f64, f64, Vec<f64>) {
    let lo = lo.floor();
    let hi = hi.ceil().max(lo + 1.0);
    let span = (hi - lo) as usize;
    let step = span.div_ceil(max_labels.max(2) - 1).max(1);
    let steps = span.div_ceil(step);
    let hi = lo + (steps * step) as f64;
    let labels = (0..=steps).map(|i| lo + (i * step) as f64).collect();
    (lo, hi, labels)
}

#[cfg(test)]
mod tests {
    use super::{flight_line, log_axis};
    use crate::recorder::Cause;
    use recfile::mcap::SampleRecord;

    fn text(line: &ratatui::text::Line<'_>) -> String {
        line.spans.iter().map(|s| s.content.as_ref()).collect()
    }

    /// The header names the newest event file, its cause and the count.
    #[test]
    fn the_flight_line_names_the_last_event_file() {
        assert!(text(&flight_line(None)).contains("off"));
        let (mut fr, dir) = crate::recorder::test_recorder("tui");
        let idle = text(&flight_line(Some(&fr)));
        assert!(idle.contains("0 event files"), "{idle}");
        fr.push_sample(SampleRecord {
            seq: 1,
            ..SampleRecord::default()
        });
        let (path, _) = fr.trigger(Cause::Snapshot, 0);
        assert!(text(&flight_line(Some(&fr))).contains("snapshot pending"));
        assert!(fr.write_pending().unwrap().result.is_ok());
        let line = text(&flight_line(Some(&fr)));
        assert!(
            line.contains("1 event file;")
                && line.contains("last: snapshot (seq 1)")
                && line.contains(&path.display().to_string()),
            "{line}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_axis_puts_labels_on_decades() {
        assert_eq!(
            log_axis(0.69, 4.0, 7),
            (0.0, 4.0, vec![0.0, 1.0, 2.0, 3.0, 4.0])
        );
        let (lo, hi, l) = log_axis(-13.2, -1.5, 6);
        assert_eq!((lo, hi), (-14.0, 1.0));
        assert_eq!(l, vec![-14.0, -11.0, -8.0, -5.0, -2.0, 1.0]);
        assert!(l.len() <= 6);
    }
}
