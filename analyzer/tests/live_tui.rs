//! The terminal view rendered into ratatui's `TestBackend` from a live
//! session fed with synthetic telemetry.

use analyzer::live::{CpuMeter, LiveConfig};
use analyzer::session::LiveSession;
use analyzer::tui::LiveView;
use bus::{TELEMETRY_BATCH_LEN, TelemetryBatch, TelemetrySample};
use ratatui::Terminal;
use ratatui::backend::TestBackend;

#[test]
fn the_view_shows_rms_mode_losses_and_both_charts() {
    let config = LiveConfig {
        instance: format!("lt{}", std::process::id()),
        ring_seconds: 2.0,
        nperseg: 1024,
        segments: 8,
        ..LiveConfig::default()
    };
    let mut session = LiveSession::open(&config).unwrap();
    // 1 s of a 0.1 µm-amplitude 300 Hz sine (rms 70.711 nm), one batch lost.
    for b in 0..1000u64 {
        if b == 500 {
            continue;
        }
        let mut batch = TelemetryBatch::default();
        for k in 0..TELEMETRY_BATCH_LEN as u64 {
            let seq = 1 + b * 20 + k;
            let t = seq as f64 / 20_000.0;
            batch.push(TelemetrySample {
                seq,
                measurement_um: 0.1 * (std::f64::consts::TAU * 300.0 * t).sin(),
                mode: bus::Mode::Track.into(),
                ..Default::default()
            });
        }
        session.state.ingest(&batch);
    }
    let cpu = CpuMeter::new();
    let mut view = LiveView::new(&config);
    let mut terminal = Terminal::new(TestBackend::new(160, 44)).unwrap();
    terminal
        .draw(|f| view.render(f, &mut session, &cpu))
        .unwrap();
    let buffer = terminal.backend().buffer();
    let text: String = (0..buffer.area.height)
        .map(|y| {
            let line: String = (0..buffer.area.width)
                .map(|x| buffer[(x, y)].symbol().to_owned())
                .collect();
            line + "\n"
        })
        .collect();
    println!("{text}");
    for needle in [
        "mode track",
        "rms 70.7",
        "lost 20",
        "PSD of the measurement",
        "cumulative PSD",
        "rt-loop period",
        "io round trip",
        "analyzer CPU",
        "q / Esc / Ctrl-C quit",
        "1k",
    ] {
        assert!(text.contains(needle), "{needle} missing:\n{text}");
    }
}
