//! The results service `nanotrack/<instance>/analysis`: `analyzer live`
//! answers rms, PSD, cumulative PSD and frequency-response requests from its
//! ring buffer; [`query`] / [`ResultsClient`] ask it (for the supervisor and
//! tools).
//!
//! # Protocol
//!
//! Request [`AnalysisRequest`] → response [`AnalysisResponse`] (flat,
//! 65 792 bytes, arrays of [`bus::ANALYSIS_MAX_BINS`] = 2049 bins, i.e.
//! `nperseg` ≤ [`bus::ANALYSIS_MAX_NPERSEG`] = 4096). The window is given by
//! sample numbers `[first_seq, last_seq]` or as the last N seconds up to the
//! newest sample held. The answer:
//!
//! * `rms`: rms of the signal about its mean over the window (`numpy.std`);
//! * `psd` / `cpsd`: Welch (50 % overlap, the requested window; `nperseg` 0
//!   = the largest power of two ≤ 4096 giving 8 segments, as the offline
//!   `analyzer psd`), with `f_hz`, the PSD and its cumulative sum, and
//!   `rms = √(Σ psd·Δf)`;
//! * `frf`: the H1 estimate from the excitation r to y (T) or to
//!   `e = r − y` (S) with the coherence ([`spectra::frf::h1`]); `rms` is the
//!   output's.
//!
//! Every response carries the window's sample count and how many of those
//! samples the analyzer never received (`lost_samples`); lost samples are
//! held at the previous value for the spectra and the message says so.
//! A window the ring does not hold (entirely) is refused
//! ([`AnalysisStatus::WindowNotHeld`]) with the range it does hold.

use crate::live::{LiveState, SampleRing};
use crate::offline;
use bus::ports::{AnalysisClient, AnalysisServer};
use bus::{
    ANALYSIS_MAX_BINS, ANALYSIS_MAX_NPERSEG, AnalysisKind, AnalysisRequest, AnalysisResponse,
    AnalysisSignal, AnalysisStatus, AnalysisWindow, Bus, BusError, FrfOutput, Role, SpectralWindow,
    TelemetrySample,
};
use spectra::frf;
use spectra::{self, WelchConfig, Window};
use std::time::{Duration, Instant};

/// The analysis window of spectra.
pub fn window_of(w: SpectralWindow) -> Window {
    match w {
        SpectralWindow::Hann => Window::Hann,
        SpectralWindow::Boxcar => Window::Boxcar,
        SpectralWindow::Hamming => Window::Hamming,
        SpectralWindow::Blackman => Window::Blackman,
        SpectralWindow::FlatTop => Window::FlatTop,
    }
}

/// The wire value of a window.
pub fn spectral_window(w: Window) -> SpectralWindow {
    match w {
        Window::Hann => SpectralWindow::Hann,
        Window::Boxcar => SpectralWindow::Boxcar,
        Window::Hamming => SpectralWindow::Hamming,
        Window::Blackman => SpectralWindow::Blackman,
        Window::FlatTop => SpectralWindow::FlatTop,
    }
}

fn signal_value(signal: AnalysisSignal) -> fn(&TelemetrySample) -> f64 {
    match signal {
        AnalysisSignal::Measurement => |s| s.measurement_um,
        AnalysisSignal::Error => |s| s.excitation_um - s.measurement_um,
        AnalysisSignal::Excitation => |s| s.excitation_um,
        AnalysisSignal::Command => |s| s.command_a,
    }
}

/// Values of `pick` for `first..=last`; a lost sample takes the previous
/// value (the first received one at the start). Returns the values and the
/// number of lost samples, `None` if not one was received.
fn extract(
    ring: &SampleRing,
    first: u64,
    last: u64,
    pick: fn(&TelemetrySample) -> f64,
) -> Option<(Vec<f64>, u64)> {
    let start = (first..=last).find_map(|q| ring.get(q))?;
    let mut held = pick(start);
    let mut lost = 0;
    let values = (first..=last)
        .map(|q| match ring.get(q) {
            Some(s) => {
                held = pick(s);
                held
            }
            None => {
                lost += 1;
                held
            }
        })
        .collect();
    Some((values, lost))
}

fn held_text(first: u64, last: u64, fs_hz: f64) -> String {
    format!(
        "seq {first}..={last} ({:.1} s)",
        (last - first + 1) as f64 / fs_hz
    )
}

/// Answers `request` from `ring` into `out` (see the module doc).
pub fn answer(
    ring: &SampleRing,
    fs_hz: f64,
    request: &AnalysisRequest,
    out: &mut AnalysisResponse,
) {
    let refuse = |out: &mut AnalysisResponse, status, message: &str| {
        *out = AnalysisResponse::refused(request, status, message);
    };
    let invalid = AnalysisStatus::InvalidRequest;
    // A field whose wire value names no choice the contract has.
    let refuse_unknown = |out: &mut AnalysisResponse, field: &str, value: u32| {
        refuse(out, invalid, &format!("unknown {field} {value}"));
    };
    let Ok(kind) = request.kind() else {
        return refuse_unknown(out, "kind", request.kind);
    };
    if kind == AnalysisKind::Snapshot {
        return refuse(
            out,
            AnalysisStatus::Internal,
            "this analyzer runs no flight recorder (analyzer live without --no-flight)",
        );
    }
    let Ok(window_kind) = request.window() else {
        return refuse_unknown(out, "window", request.window);
    };
    let Ok(sw) = request.spectral_window() else {
        return refuse_unknown(out, "spectral_window", request.spectral_window);
    };
    let Ok(signal) = request.signal() else {
        return refuse_unknown(out, "signal", request.signal);
    };
    let Ok(frf_output) = request.frf_output() else {
        return refuse_unknown(out, "frf_output", request.frf_output);
    };
    let nperseg = request.nperseg as usize;
    if nperseg == 1 || nperseg > ANALYSIS_MAX_NPERSEG {
        return refuse(
            out,
            invalid,
            &format!("nperseg {nperseg}: must be 0 (default) or 2..={ANALYSIS_MAX_NPERSEG}"),
        );
    }
    let Some((lo, hi)) = ring.held() else {
        return refuse(
            out,
            AnalysisStatus::NoData,
            "no telemetry received yet (is rt-loop running?)",
        );
    };
    let (first, last) = match window_kind {
        AnalysisWindow::SeqRange => {
            let (a, b) = (request.first_seq, request.last_seq);
            if a > b {
                return refuse(
                    out,
                    invalid,
                    &format!("window seq {a}..={b}: first_seq is after last_seq"),
                );
            }
            if a < lo || b > hi {
                return refuse(
                    out,
                    AnalysisStatus::WindowNotHeld,
                    &format!(
                        "window seq {a}..={b} not held; held: {}",
                        held_text(lo, hi, fs_hz)
                    ),
                );
            }
            (a, b)
        }
        AnalysisWindow::LastSeconds => {
            let secs = request.last_seconds;
            let n = (secs * fs_hz).round();
            if !(secs.is_finite() && n >= 1.0) {
                return refuse(
                    out,
                    invalid,
                    &format!("last_seconds {secs}: must be at least one sample long"),
                );
            }
            let held = hi - lo + 1;
            if n > held as f64 {
                return refuse(
                    out,
                    AnalysisStatus::WindowNotHeld,
                    &format!("last {secs} s not held; held: {}", held_text(lo, hi, fs_hz)),
                );
            }
            (hi + 1 - n as u64, hi)
        }
    };
    let pick = match kind {
        AnalysisKind::Frf => signal_value(match frf_output {
            FrfOutput::Measurement => AnalysisSignal::Measurement,
            FrfOutput::Error => AnalysisSignal::Error,
        }),
        _ => signal_value(signal),
    };
    let Some((x, lost)) = extract(ring, first, last, pick) else {
        return refuse(
            out,
            AnalysisStatus::WindowNotHeld,
            &format!(
                "no sample of seq {first}..={last} was received (all {} lost)",
                last - first + 1
            ),
        );
    };
    let samples = x.len();
    let header = |out: &mut AnalysisResponse| {
        out.request_id = request.request_id;
        out.status = AnalysisStatus::Ok.into();
        out.kind = kind.into();
        out.first_seq = first;
        out.last_seq = last;
        out.samples = samples as u64;
        out.lost_samples = lost;
        out.fs_hz = fs_hz;
        out.signal = signal.into();
        out.frf_output = frf_output.into();
        out.spectral_window = sw.into();
        out.df_hz = 0.0;
        out.nperseg = 0;
        out.bins = 0;
        out.segments = 0;
        out.message_len = 0;
        out.message = [0; bus::MESSAGE_LEN];
        if lost > 0 {
            out.set_message(&format!(
                "{lost} of {samples} samples lost in the window (held at the previous value)"
            ));
        }
    };
    if kind == AnalysisKind::Rms {
        header(out);
        out.rms = spectra::rms_detrended(&x);
        return;
    }
    let nperseg = if nperseg == 0 {
        if samples < 2 {
            return refuse(
                out,
                AnalysisStatus::TooShort,
                &format!("{samples} sample(s) in the window, too few for a spectrum"),
            );
        }
        offline::default_nperseg(samples, fs_hz, 0.5).min(ANALYSIS_MAX_NPERSEG)
    } else {
        nperseg
    };
    if samples < nperseg {
        return refuse(
            out,
            AnalysisStatus::TooShort,
            &format!("{samples} samples in the window, fewer than one segment ({nperseg})"),
        );
    }
    let config = WelchConfig::new(fs_hz, nperseg, window_of(sw));
    match kind {
        AnalysisKind::Rms | AnalysisKind::Snapshot => unreachable!("answered above"),
        AnalysisKind::Psd | AnalysisKind::Cpsd => {
            let psd = match spectra::welch(&x, &config) {
                Ok(p) => p,
                Err(e) => return refuse(out, AnalysisStatus::Internal, &e.to_string()),
            };
            header(out);
            let bins = psd.psd.len().min(ANALYSIS_MAX_BINS);
            let cum = psd.cumulative();
            fill(&mut out.f_hz, &psd.f_hz[..bins]);
            fill(&mut out.a, &psd.psd[..bins]);
            fill(&mut out.b, &cum[..bins]);
            out.c = [0.0; ANALYSIS_MAX_BINS];
            out.bins = bins as u32;
            out.segments = psd.segments as u32;
            out.rms = cum.last().copied().unwrap_or(0.0).sqrt();
        }
        AnalysisKind::Frf => {
            let Some((r, _)) = extract(ring, first, last, |s| s.excitation_um) else {
                return refuse(out, AnalysisStatus::Internal, "excitation vanished");
            };
            if r.iter().all(|&v| v == r[0]) {
                return refuse(
                    out,
                    AnalysisStatus::NoExcitation,
                    &format!(
                        "the excitation is constant over seq {first}..={last}: no frequency response (identify mode?)"
                    ),
                );
            }
            let h = match frf::h1(&r, &x, &config) {
                Ok(h) => h,
                Err(e) => return refuse(out, AnalysisStatus::Internal, &e.to_string()),
            };
            header(out);
            let bins = h.h.len().min(ANALYSIS_MAX_BINS);
            fill(&mut out.f_hz, &h.spectra.f_hz[..bins]);
            for (k, v) in h.h[..bins].iter().enumerate() {
                out.a[k] = v.re;
                out.b[k] = v.im;
            }
            fill(&mut out.c, &h.coherence[..bins]);
            for arr in [&mut out.a, &mut out.b] {
                arr[bins..].fill(0.0);
            }
            out.bins = bins as u32;
            out.segments = h.spectra.segments as u32;
            out.rms = spectra::rms_detrended(&x);
        }
    }
    out.nperseg = nperseg as u32;
    out.df_hz = config.df_hz();
}

fn fill(dst: &mut [f64; ANALYSIS_MAX_BINS], src: &[f64]) {
    dst[..src.len()].copy_from_slice(src);
    dst[src.len()..].fill(0.0);
}

/// [`answer`] into a new boxed response (for tests and tools).
pub fn answer_boxed(
    ring: &SampleRing,
    fs_hz: f64,
    request: &AnalysisRequest,
) -> Box<AnalysisResponse> {
    let mut out = Box::<AnalysisResponse>::default();
    answer(ring, fs_hz, request, &mut out);
    out
}

/// Answers every pending request of `server` from `state`; returns how many
/// were answered. Never blocks; failures are reported on stderr.
///
/// A [`AnalysisKind::Snapshot`] request goes to `snapshot` (the flight recorder): the file
/// it will write and the sample it is centred on, or why not.
pub fn serve(
    server: &AnalysisServer,
    state: &LiveState,
    snapshot: &mut dyn FnMut() -> Option<(String, u64)>,
) -> u64 {
    let mut served = 0;
    loop {
        let active = match server.receive() {
            Ok(Some(a)) => a,
            Ok(None) => return served,
            Err(e) => {
                eprintln!("analyzer: results service receive failed: {e:?}");
                return served;
            }
        };
        let request = *active.payload();
        match active.loan() {
            Ok(mut response) => {
                if request.kind() == Ok(AnalysisKind::Snapshot) {
                    let out = response.payload_mut();
                    match snapshot() {
                        Some((file, seq)) => {
                            *out = AnalysisResponse::refused(&request, AnalysisStatus::Ok, "");
                            out.last_seq = seq;
                            out.first_seq = seq;
                            out.set_message(&file);
                        }
                        None => answer(&state.ring, state.fs_hz, &request, out),
                    }
                } else {
                    answer(&state.ring, state.fs_hz, &request, response.payload_mut());
                }
                match response.send() {
                    Ok(()) => served += 1,
                    Err(e) => eprintln!(
                        "analyzer: cannot answer results request {}: {e:?}",
                        request.request_id
                    ),
                }
            }
            Err(e) => eprintln!(
                "analyzer: cannot answer results request {}: {e:?}",
                request.request_id
            ),
        }
    }
}

/// Why a results query got no answer.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// The bus or the client port could not be opened.
    #[error("{0}")]
    Bus(BusError),
    /// No live analyzer serves the instance.
    #[error("{0}")]
    NotServed(String),
    /// No answer within the timeout.
    #[error("{0}")]
    Timeout(String),
    /// Sending or receiving failed.
    #[error("{0}")]
    Transport(String),
}

impl From<BusError> for QueryError {
    fn from(e: BusError) -> Self {
        Self::Bus(e)
    }
}

/// A client of the results service, kept for repeated queries.
#[derive(Debug)]
pub struct ResultsClient {
    client: AnalysisClient,
    service: String,
}

impl ResultsClient {
    /// A client on `bus`'s instance.
    pub fn new(bus: &Bus) -> Result<Self, QueryError> {
        Ok(Self {
            client: bus.analysis_client()?,
            service: bus.instance().analysis_service_name(),
        })
    }

    /// Sends `request` and waits up to `timeout` for its answer. A refusal
    /// is an answer: check [`AnalysisResponse::status`].
    pub fn query(
        &self,
        request: &AnalysisRequest,
        timeout: Duration,
    ) -> Result<AnalysisResponse, QueryError> {
        let end = Instant::now() + timeout;
        let pending = self
            .client
            .send_copy(*request)
            .map_err(|e| QueryError::Transport(format!("cannot send the request: {e:?}")))?;
        if pending.number_of_server_connections() == 0 {
            return Err(QueryError::NotServed(format!(
                "no live analyzer serves {} (start `analyzer live`)",
                self.service
            )));
        }
        loop {
            let connected = pending.is_connected();
            match pending.receive() {
                Ok(Some(r)) if r.payload().request_id == request.request_id => {
                    return Ok(*r.payload());
                }
                Ok(Some(_)) => continue,
                Ok(None) => {}
                Err(e) => {
                    return Err(QueryError::Transport(format!(
                        "receiving the answer failed: {e:?}"
                    )));
                }
            }
            if !connected {
                return Err(QueryError::Transport(
                    "the analyzer dropped the request without answering".into(),
                ));
            }
            if Instant::now() >= end {
                return Err(QueryError::Timeout(format!(
                    "no answer from {} within {:.1} s",
                    self.service,
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// One query of `instance`'s results service (opens a node as
/// [`Role::Tool`]; keep a [`ResultsClient`] for repeated queries).
pub fn query(
    instance: &str,
    request: &AnalysisRequest,
    timeout: Duration,
) -> Result<AnalysisResponse, QueryError> {
    let bus = Bus::open(instance, Role::Tool)?;
    ResultsClient::new(&bus)?.query(request, timeout)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ring_with(seqs: impl Iterator<Item = u64>, f: impl Fn(u64) -> (f64, f64)) -> SampleRing {
        let mut ring = SampleRing::new(100_000);
        for q in seqs {
            let (y, r) = f(q);
            ring.push(&TelemetrySample {
                seq: q,
                measurement_um: y,
                excitation_um: r,
                ..Default::default()
            });
        }
        ring
    }

    #[test]
    fn rms_over_a_window_counts_lost_samples() {
        let ring = ring_with((1..=1000).filter(|q| q % 100 != 50), |q| {
            (if q % 2 == 0 { 1.0 } else { -1.0 }, 0.0)
        });
        let req = AnalysisRequest::new(3, AnalysisKind::Rms).with_seq_range(1, 1000);
        let r = answer_boxed(&ring, 1000.0, &req);
        assert!(r.is_ok(), "{r:?}");
        assert_eq!((r.samples, r.lost_samples), (1000, 10));
        assert!(r.message().contains("10 of 1000 samples lost"), "{r:?}");
        assert!((r.rms - 1.0).abs() < 1e-3, "{}", r.rms);
    }

    #[test]
    fn refusals_say_why() {
        let ring = ring_with(100..=200, |_| (0.0, 0.0));
        let cases = [
            (
                AnalysisRequest::new(1, AnalysisKind::Psd).with_seq_range(50, 150),
                AnalysisStatus::WindowNotHeld,
                "held: seq 100..=200",
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Psd).with_last_seconds(10.0),
                AnalysisStatus::WindowNotHeld,
                "last 10 s not held",
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Psd).with_nperseg(8192),
                AnalysisStatus::InvalidRequest,
                "nperseg 8192",
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Psd)
                    .with_seq_range(100, 120)
                    .with_nperseg(64),
                AnalysisStatus::TooShort,
                "fewer than one segment",
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Frf).with_seq_range(100, 200),
                AnalysisStatus::NoExcitation,
                "excitation is constant",
            ),
        ];
        for (req, status, needle) in cases {
            let r = answer_boxed(&ring, 100.0, &req);
            assert_eq!(r.status(), Ok(status), "{r:?}");
            assert!(r.message().contains(needle), "{needle}: {r:?}");
        }
        let mut bad = AnalysisRequest::new(1, AnalysisKind::Rms);
        bad.kind = 77;
        let r = answer_boxed(&ring, 100.0, &bad);
        assert!(r.message().contains("unknown kind 77"));
        let empty = SampleRing::new(10);
        let r = answer_boxed(&empty, 100.0, &AnalysisRequest::new(1, AnalysisKind::Rms));
        assert_eq!(r.status(), Ok(AnalysisStatus::NoData));
    }

    /// Issue 13, item 3: every size of a request is bounded before anything
    /// is allocated from it: the window by what the ring holds, `nperseg` by
    /// [`ANALYSIS_MAX_NPERSEG`]; the extremes a peer can write are refused.
    #[test]
    fn the_largest_sizes_a_peer_can_write_are_refused_before_anything_is_allocated() {
        let ring = ring_with(100..=200, |_| (0.0, 0.0));
        let cases = [
            (
                AnalysisRequest::new(1, AnalysisKind::Psd).with_seq_range(0, u64::MAX),
                AnalysisStatus::WindowNotHeld,
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Psd).with_seq_range(u64::MAX, u64::MAX),
                AnalysisStatus::WindowNotHeld,
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Rms).with_last_seconds(f64::MAX),
                AnalysisStatus::WindowNotHeld,
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Rms).with_last_seconds(f64::INFINITY),
                AnalysisStatus::InvalidRequest,
            ),
            (
                AnalysisRequest::new(1, AnalysisKind::Psd)
                    .with_seq_range(100, 200)
                    .with_nperseg(u32::MAX),
                AnalysisStatus::InvalidRequest,
            ),
        ];
        for (req, status) in cases {
            let r = answer_boxed(&ring, 20_000.0, &req);
            assert_eq!(r.status(), Ok(status), "{req:?}: {r:?}");
        }
        // and a ring whose newest sample number is the largest one
        let mut top = SampleRing::new(16);
        top.push(&TelemetrySample {
            seq: u64::MAX,
            ..Default::default()
        });
        assert_eq!(top.held(), Some((u64::MAX, u64::MAX)));
    }

    #[test]
    fn frf_of_a_gain_is_the_gain() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut noise = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let r: Vec<f64> = (0..40_000).map(|_| noise()).collect();
        let ring = ring_with(1..=40_000, |q| {
            let x = r[(q - 1) as usize];
            (0.25 * x, x)
        });
        let req = AnalysisRequest::new(5, AnalysisKind::Frf)
            .with_seq_range(1, 40_000)
            .with_nperseg(1024);
        let t = answer_boxed(&ring, 20_000.0, &req);
        assert!(t.is_ok(), "{t:?}");
        assert_eq!(t.bins, 513);
        assert!(t.frf_re()[1..].iter().all(|v| (v - 0.25).abs() < 1e-9));
        assert!(t.frf_im()[1..].iter().all(|v| v.abs() < 1e-9));
        assert!(t.coherence()[1..].iter().all(|c| (c - 1.0).abs() < 1e-9));
        let s = answer_boxed(&ring, 20_000.0, &req.with_frf_output(FrfOutput::Error));
        assert!(s.frf_re()[1..].iter().all(|v| (v - 0.75).abs() < 1e-9));
    }
}
