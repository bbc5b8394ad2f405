//! The control thread of rt-loop: serves mode requests (validating them and
//! building excitations off the RT thread), hands them to the RT thread
//! through the wait-free rings, publishes the status heartbeat and each timing
//! interval's histograms, writes the timing logs. It may allocate and block; the RT
//! thread never waits on it.

use crate::handoff::{Change, ControlEnd, Submitted, TrackPeaks};
use crate::shared::SharedStatus;
use bus::CommandFlags;
use bus::PeakZerosKind;
use bus::{
    BusPublisher, BusSubscriber, EventKind, ExcitationKind, ExcitationSettings, IoStatus,
    LoopEvent, ModeRequest, ModeResponse, ModeServer, PeakFilterSpec, ReasonCode, RtLoopStatus,
    StallFlags, TimingStats,
};
use control::PeakZeros;
use control::biquad::{Cascade, CascadeFilter};
use control::build::{BuiltLoop, BuiltSettings};
use control::config::PeakSettings;
use control::discretise::Method;
use control::disturbance::output_noise_density;
use control::excitation::{
    BandNoise, BandNoiseSpec, Chirp, ChirpSpec, Excitation, Multisine, MultisineLine,
    MultisineSpec, Phases, Sweep,
};
use control::loop_controller::{Mode, ModeChange};
use control::tracking::{TrackingBank, TrackingConfig, TrackingPeak, TrackingSpec};
use control::{Complex64, Settings};
use realtime::clock::monotonic_ns;
use realtime::timing::{HlogWriter, IntervalCollector, Percentiles, TimingSet};
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

/// Lines of the identification multisine.
pub const MULTISINE_LINES: usize = 40;
/// Record length of the multisine (1 s at 20 kHz: 1 Hz bins).
pub const MULTISINE_RECORD: usize = 20_000;
/// Record length of the identification multisine (0.2 s: 5 Hz bins, so a
/// 40 s record averages 200 periods).
pub const IDENTIFICATION_RECORD: usize = 4_000;

/// Why a request was refused.
#[derive(Debug)]
pub struct Refusal {
    /// Machine-readable reason.
    pub code: ReasonCode,
    /// For the operator.
    pub message: String,
}

fn refuse(code: ReasonCode, message: impl Into<String>) -> Refusal {
    Refusal {
        code,
        message: message.into(),
    }
}

/// A peak-filter design rt-loop has proven ([`RequestValidator::validate_peak_design`]).
#[derive(Debug)]
pub struct ProvenPeaks {
    /// The settings with the new `tracking.peak_filters`.
    pub settings: Settings,
    /// Their loops, every one proven.
    pub built: BuiltSettings,
    /// The filters that follow their lines (empty: every filter fixed); each one's range
    /// proven.
    pub tracking: TrackingBank,
    /// With tracking filters: C_mp's cascade without them (the PID, the notches, the fixed
    /// peak filters), which they follow on the RT thread.
    pub cascade_without_tracked: Option<Cascade>,
}

impl ProvenPeaks {
    /// The new track-peaks controller, ready for the RT thread (allocates: control thread).
    pub fn track_peaks_filter(&self) -> Box<TrackPeaks> {
        let cascade = match &self.cascade_without_tracked {
            Some(cascade) => cascade.clone(),
            None => self
                .built
                .for_mode(Mode::TrackPeaks)
                .expect("track-peaks runs a built loop")
                .controller
                .cascade
                .clone(),
        };
        Box::new(TrackPeaks {
            cascade: CascadeFilter::new(cascade),
            tracking: self.tracking,
        })
    }

    /// The design's sampled loop: its modulus margin and where it is.
    pub fn modulus_margin(&self) -> (f64, f64) {
        let built = self
            .built
            .for_mode(Mode::TrackPeaks)
            .expect("track-peaks runs a built loop");
        (built.modulus_margin, built.modulus_margin_hz)
    }
}

/// Points of a tracking range at which the loop is proven (ends included).
pub const TRACKING_RANGE_POINTS: usize = 9;

/// The tracking filters of `settings`' C_mp (`tracked`: their index among its peak filters
/// and their spec), each proven over its range before anything is switched in: the loop is
/// built and checked (`Settings::build`: stable, modulus margin above the floor) with each
/// filter at [`TRACKING_RANGE_POINTS`] frequencies across its range, the others where they
/// start, and with all of them at the low ends and at the high ends together (C_mp alone,
/// `Settings::prove_c_mp`: the other loops do not change). Returns the
/// bank and C_mp's cascade without the tracked filters (they run after it). Control
/// thread: allocates.
fn prove_tracking(
    settings: &Settings,
    tracked: &[(usize, &PeakFilterSpec)],
) -> Result<(TrackingBank, Cascade), Refusal> {
    if settings.sampling.discretisation != Method::PoleZeroMatching {
        return Err(refuse(
            ReasonCode::DesignRefused,
            "tracking peak filters are realised pole-zero matched (eq. (11)); these settings discretise otherwise",
        ));
    }
    let config = TrackingConfig::default();
    let sample_period_s = settings.sample_period_s();
    let mut filters = Vec::with_capacity(tracked.len());
    for &(i, spec) in tracked {
        let peak = &settings.tracking.peak_filters[i];
        let tracking_spec = TrackingSpec {
            freq_hz: peak.freq_hz,
            d_p: peak.d_p,
            zeta_p: peak.zeta_p,
            zeros: peak.zeros,
            range_hz: [spec.track_lo_hz, spec.track_hi_hz],
            min_amplitude_a: spec.min_amplitude_a,
        };
        let filter = TrackingPeak::new(tracking_spec, &config, sample_period_s).map_err(|err| {
            refuse(
                ReasonCode::InvalidValue,
                format!("peak_design.filters[{i}]: {err}"),
            )
        })?;
        filters.push(filter);
    }
    let at = |moves: &[(usize, f64)]| -> Result<(), String> {
        let mut moved = settings.clone();
        for &(i, f) in moves {
            moved.tracking.peak_filters[i].freq_hz = f;
        }
        moved
            .prove_c_mp()
            .map(|_| ())
            .map_err(|err| err.to_string())
    };
    for &(i, spec) in tracked {
        let [lo, hi] = [spec.track_lo_hz, spec.track_hi_hz];
        for k in 0..TRACKING_RANGE_POINTS {
            let f = lo + (hi - lo) * k as f64 / (TRACKING_RANGE_POINTS - 1) as f64;
            at(&[(i, f)]).map_err(|err| {
                refuse(
                    ReasonCode::DesignRefused,
                    format!(
                        "peak_design.filters[{i}]: tracking range {lo:.1}-{hi:.1} Hz not proven: at {f:.2} Hz, {err}"
                    ),
                )
            })?;
        }
    }
    for (end, name) in [(0, "low"), (1, "high")] {
        let moves: Vec<(usize, f64)> = tracked
            .iter()
            .map(|&(i, spec)| (i, [spec.track_lo_hz, spec.track_hi_hz][end]))
            .collect();
        at(&moves).map_err(|err| {
            refuse(
                ReasonCode::DesignRefused,
                format!("tracking ranges not proven with every filter at its {name} end: {err}"),
            )
        })?;
    }
    let mut fixed = settings.clone();
    let tracked_index: Vec<usize> = tracked.iter().map(|&(i, _)| i).collect();
    fixed.tracking.peak_filters = settings
        .tracking
        .peak_filters
        .iter()
        .enumerate()
        .filter(|(i, _)| !tracked_index.contains(i))
        .map(|(_, p)| p.clone())
        .collect();
    let cascade = fixed
        .discrete_controllers()
        .map_err(|err| refuse(ReasonCode::DesignRefused, err.to_string()))?
        .c_mp
        .cascade;
    let bank = TrackingBank::new(&filters)
        .map_err(|err| refuse(ReasonCode::InvalidValue, err.to_string()))?;
    Ok((bank, cascade))
}

/// Validates requests against the loop's designs.
#[derive(Debug)]
pub struct RequestValidator {
    settings: Settings,
    /// The loops as built and proven at start-up (`Settings::build`), to
    /// bound the current an excitation causes in the mode it runs in.
    built: BuiltSettings,
}

impl RequestValidator {
    /// The validator of the loops rt-loop runs (start-up).
    pub fn new(settings: &Settings, built: &BuiltSettings) -> Self {
        Self {
            settings: settings.clone(),
            built: built.clone(),
        }
    }

    /// The largest |C S| (A/µm) over a band: the current per µm of
    /// excitation at the reference.
    fn current_gain(built: &BuiltLoop, lo_hz: f64, hi_hz: f64) -> f64 {
        let n = 400;
        (0..=n)
            .map(|i| lo_hz * (hi_hz / lo_hz).powf(i as f64 / n as f64))
            .map(|f| {
                let l: Complex64 = built.sampled.response(f);
                (built.controller.response(f) / (1.0 + l)).norm()
            })
            .fold(0.0, f64::max)
    }

    /// Builds the excitation of a request, refusing one that is invalid or
    /// would saturate the current.
    pub fn excitation(&self, mode: Mode, e: &ExcitationSettings) -> Result<Excitation, Refusal> {
        // Counts and sizes first: nothing is allocated from an unbounded one.
        e.check_sizes()
            .map_err(|err| refuse(ReasonCode::InvalidExcitation, err.to_string()))?;
        let kind = e.kind().map_err(|v| {
            refuse(
                ReasonCode::InvalidValue,
                format!("unknown excitation kind {}", v.value),
            )
        })?;
        if kind == ExcitationKind::None {
            return Ok(Excitation::Off);
        }
        let fs = self.settings.sampling.fs_hz;
        if kind == ExcitationKind::Lines {
            // The identification's own plan (issue 15): the lines as given, checked by
            // `Multisine::from_lines` (bins increasing within the period, amplitudes and
            // phases finite), then bounded by the current like every multisine.
            let table = &e.line_table;
            let lines: Vec<MultisineLine> = table
                .valid()
                .iter()
                .map(|l| MultisineLine {
                    bin: l.bin as usize,
                    freq_hz: 0.0,
                    amplitude: l.amplitude_um,
                    phase_rad: l.phase_rad,
                })
                .collect();
            let multisine =
                Multisine::from_lines(fs, table.period as usize, &lines).map_err(|err| {
                    refuse(ReasonCode::InvalidExcitation, format!("line table: {err}"))
                })?;
            let excitation = Excitation::from(multisine);
            self.check_current(mode, &excitation, e)?;
            return Ok(excitation);
        }
        let nyquist = fs / 2.0;
        if !(e.amplitude_um.is_finite() && e.amplitude_um > 0.0) {
            return Err(refuse(
                ReasonCode::InvalidExcitation,
                format!(
                    "excitation amplitude must be > 0 µm (got {})",
                    e.amplitude_um
                ),
            ));
        }
        if !(e.band_lo_hz.is_finite()
            && e.band_hi_hz.is_finite()
            && e.band_lo_hz > 0.0
            && e.band_lo_hz < e.band_hi_hz
            && e.band_hi_hz < nyquist)
        {
            return Err(refuse(
                ReasonCode::InvalidExcitation,
                format!(
                    "excitation band must satisfy 0 < lo < hi < {nyquist} Hz (got {} .. {} Hz)",
                    e.band_lo_hz, e.band_hi_hz
                ),
            ));
        }
        let lines = if e.lines == 0 {
            MULTISINE_LINES
        } else {
            e.lines as usize
        };
        let spec = MultisineSpec {
            sample_rate_hz: fs,
            record_len: MULTISINE_RECORD,
            f_lo_hz: e.band_lo_hz,
            f_hi_hz: e.band_hi_hz,
            lines,
            phases: Phases::Random { seed: e.seed },
        };
        let excitation: Excitation = match kind {
            ExcitationKind::Multisine => Multisine::flat(&spec, e.amplitude_um).map(Into::into),
            ExcitationKind::IdentificationMultisine => {
                // Sized per line for equal relative accuracy of T (Sec.
                // III-B): amplitude k·√G_y/|T| on the loop of this mode.
                let sampled = &self
                    .built
                    .for_mode(mode)
                    .unwrap_or(&self.built.loops().c_60)
                    .sampled;
                let spec = MultisineSpec {
                    record_len: IDENTIFICATION_RECORD,
                    ..spec
                };
                Multisine::new(&spec, |f| {
                    let l = sampled.response(f);
                    let t = l / (1.0 + l);
                    let noise = output_noise_density(&self.settings, (1.0 - t).norm(), f);
                    e.amplitude_um * noise.sqrt() / t.norm()
                })
                .map(Into::into)
            }
            ExcitationKind::Chirp => Chirp::new(ChirpSpec {
                sample_rate_hz: fs,
                f0_hz: e.band_lo_hz,
                f1_hz: e.band_hi_hz,
                duration_s: 10.0,
                amplitude: e.amplitude_um,
                sweep: Sweep::Logarithmic,
                repeating: true,
            })
            .map(Into::into),
            ExcitationKind::Noise => BandNoise::new(&BandNoiseSpec {
                sample_rate_hz: fs,
                lo_hz: e.band_lo_hz,
                hi_hz: e.band_hi_hz,
                rms: e.amplitude_um,
                seed: e.seed,
                crest_factor: 4.0,
            })
            .map(Into::into),
            ExcitationKind::None | ExcitationKind::Lines => unreachable!("handled above"),
        }
        .map_err(|err| refuse(ReasonCode::InvalidExcitation, err.to_string()))?;
        self.check_current(mode, &excitation, e)?;
        Ok(excitation)
    }

    /// Refuses an excitation whose peak current in the loop of `mode` would exceed the
    /// actuator's limit: exact for a multisine (its lines through C·S), bounded by the
    /// largest |C S| over the band otherwise.
    fn check_current(
        &self,
        mode: Mode,
        excitation: &Excitation,
        e: &ExcitationSettings,
    ) -> Result<(), Refusal> {
        if let Some(built) = self.built.for_mode(mode) {
            let peak_current = match excitation {
                // Exact: the multisine's lines through C·S of this loop.
                Excitation::Multisine(m) => m.peak_through(|f| {
                    let l: Complex64 = built.sampled.response(f);
                    built.controller.response(f) / (1.0 + l)
                }),
                other => {
                    other.peak_amplitude() * Self::current_gain(built, e.band_lo_hz, e.band_hi_hz)
                }
            };
            let limit = self.settings.actuator.current_limit_a;
            if peak_current > limit {
                return Err(refuse(
                    ReasonCode::InvalidExcitation,
                    format!(
                        "excitation would saturate the current: up to {peak_current:.2} A in {} against the {limit} A limit",
                        mode.as_str()
                    ),
                ));
            }
        }
        Ok(())
    }

    /// [`prove_peak_design`] against the loop's settings.
    pub fn validate_peak_design(
        &self,
        request: &ModeRequest,
    ) -> Result<Option<ProvenPeaks>, Refusal> {
        prove_peak_design(&self.settings, request)
    }
}

/// The peak-filter design of a request (with the PID gains it was tuned with, if the
/// request carries them: an autotuned controller), built and proven against `base` (the
/// loop's settings): the candidate C_mp = C_pid · Π notches · Π C_pf,i (eq. (15)) is
/// discretised and its sampled loop must be stable with a modulus margin of at least
/// `peak_design.min_modulus_margin` (`Settings::build`, the same proof as at start-up), or
/// the request is refused with the reason and nothing changes. `None` when the request
/// carries no design. Pure: it runs on a worker thread ([`PendingProof`]).
pub fn prove_peak_design(
    base: &Settings,
    request: &ModeRequest,
) -> Result<Option<ProvenPeaks>, Refusal> {
    {
        let pid = request.requested_tracking_pid();
        let notches = request.requested_tracking_notches();
        let Some(design) = request.requested_peak_design() else {
            if pid.is_some() {
                return Err(refuse(
                    ReasonCode::InvalidValue,
                    "tracking_pid comes with the peak_design it was tuned with",
                ));
            }
            if notches.is_some() {
                return Err(refuse(
                    ReasonCode::InvalidValue,
                    "tracking_notches come with the peak_design they were tuned with",
                ));
            }
            return Ok(None);
        };
        if let Some(notches) = notches {
            notches
                .check_sizes()
                .map_err(|err| refuse(ReasonCode::InvalidValue, err.to_string()))?;
        }
        design
            .check_sizes()
            .map_err(|err| refuse(ReasonCode::InvalidValue, err.to_string()))?;
        let peak_filters = design
            .valid()
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                let zeros = match PeakZerosKind::try_from(spec.zeros) {
                    Ok(PeakZerosKind::Lhp) => PeakZeros::Lhp,
                    Ok(PeakZerosKind::Rhp) => PeakZeros::Rhp,
                    Err(v) => {
                        return Err(refuse(
                            ReasonCode::InvalidValue,
                            format!("peak_design.filters[{i}].zeros: unknown value {}", v.value),
                        ));
                    }
                };
                Ok(PeakSettings {
                    freq_hz: spec.freq_hz,
                    d_p: spec.d_p,
                    zeta_p: spec.zeta_p,
                    zeros,
                })
            })
            .collect::<Result<Vec<_>, Refusal>>()?;
        let mut settings = base.clone();
        settings.tracking.peak_filters = peak_filters;
        if let Some(pid) = pid {
            settings.tracking.pid = control::config::PidGainSettings {
                kp: pid.kp,
                ki: pid.ki,
                kd: pid.kd,
                kt: pid.kt,
            };
        }
        // The notches replace track-peaks' own. Only the track-peaks controller built here is
        // switched in (the running C_m keeps its notches), as with the PID above.
        if let Some(n) = notches {
            settings.tracking.notches = n
                .valid()
                .iter()
                .map(|spec| control::config::NotchSettings {
                    freq_hz: spec.freq_hz,
                    zeta: spec.zeta,
                    eta: spec.eta,
                })
                .collect();
        }
        // The names in the settings' own messages (tracking.peak_filters[i]) are those of
        // the request's filters, in order.
        settings
            .validate()
            .map_err(|err| refuse(ReasonCode::InvalidValue, format!("peak design: {err}")))?;
        let built = settings
            .build()
            .map_err(|err| refuse(ReasonCode::DesignRefused, err.to_string()))?;
        let tracked: Vec<(usize, &PeakFilterSpec)> = design
            .valid()
            .iter()
            .enumerate()
            .filter(|(_, spec)| spec.tracks())
            .collect();
        if tracked.is_empty() {
            return Ok(Some(ProvenPeaks {
                settings,
                built,
                tracking: TrackingBank::EMPTY,
                cascade_without_tracked: None,
            }));
        }
        let (tracking, cascade) = prove_tracking(&settings, &tracked)?;
        Ok(Some(ProvenPeaks {
            settings,
            built,
            tracking,
            cascade_without_tracked: Some(cascade),
        }))
    }
}

impl RequestValidator {
    /// Adopts a design the RT thread has switched in: later requests are checked against
    /// its loop (the current an excitation causes in track-peaks).
    pub fn adopt(&mut self, proven: ProvenPeaks) {
        self.settings = proven.settings;
        self.built = proven.built;
    }

    /// Turns a request into the change to apply, or refuses it.
    pub fn validate(
        &self,
        request: &ModeRequest,
        current: Mode,
    ) -> Result<Option<ModeChange>, Refusal> {
        request
            .check_sizes()
            .map_err(|err| refuse(ReasonCode::InvalidExcitation, err.to_string()))?;
        let requested = request.requested_mode().map_err(|v| {
            refuse(
                ReasonCode::InvalidValue,
                format!("unknown mode value {}", v.value),
            )
        })?;
        let mut mode = requested.map(|m| {
            Mode::from_u32(u32::from(m)).expect("bus and control modes share their values")
        });
        if let Some(peaks) = request.requested_peak_filters() {
            let base = mode.unwrap_or(current);
            mode = Some(match (base, peaks) {
                (Mode::Track | Mode::TrackPeaks, true) => Mode::TrackPeaks,
                (Mode::Track | Mode::TrackPeaks, false) => Mode::Track,
                (other, _) => {
                    return Err(refuse(
                        ReasonCode::NotAllowedInCurrentMode,
                        format!(
                            "peak filters belong to tracking; the loop is in {}",
                            other.as_str()
                        ),
                    ));
                }
            });
        }
        let excitation = match request.requested_excitation() {
            Some(e) => Some(self.excitation(mode.unwrap_or(current), e)?),
            None => None,
        };
        if mode == Some(Mode::Identify)
            && excitation
                .as_ref()
                .is_none_or(|e| matches!(e, Excitation::Off))
        {
            return Err(refuse(
                ReasonCode::InvalidExcitation,
                "identify needs an excitation (multisine, chirp or noise)",
            ));
        }
        if mode.is_none() && excitation.is_none() {
            return Ok(None);
        }
        Ok(Some(ModeChange {
            mode: mode.unwrap_or(current),
            excitation: excitation.unwrap_or(Excitation::Off),
        }))
    }
}

/// What the I/O process must run with for rt-loop to close the loop with
/// it: the same sample period and current limit (published in every
/// [`IoStatus`]). A mismatch stops rt-loop (exit 1): its controllers were
/// discretised for its own period, its saturation and anti-windup assume its
/// own limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IoExpectation {
    /// rt-loop's period (ns).
    pub period_ns: u64,
    /// rt-loop's current limit (A).
    pub current_limit_a: f64,
}

impl IoExpectation {
    /// From rt-loop's settings (the same rounding as the I/O process's).
    pub fn from_settings(settings: &Settings) -> Self {
        Self {
            period_ns: (settings.sample_period_s() * 1e9).round() as u64,
            current_limit_a: settings.actuator.current_limit_a,
        }
    }

    /// Checks one heartbeat of the I/O process.
    pub fn check(&self, io: &IoStatus) -> Result<(), String> {
        if io.period_ns == self.period_ns && io.current_limit_a == self.current_limit_a {
            return Ok(());
        }
        let hz = |ns: u64| {
            if ns == 0 {
                "an unknown rate".to_owned()
            } else {
                format!("{} Hz", 1e9 / ns as f64)
            }
        };
        Err(format!(
            "the I/O process (pid {}) runs at {} (period {} ns) with a current limit of {} A; \
             this rt-loop at {} (period {} ns) with {} A: refusing to close the loop with it \
             (sampling.fs_hz and actuator.current_limit_a must be the same on both sides)",
            io.pid,
            hz(io.period_ns),
            io.period_ns,
            io.current_limit_a,
            hz(self.period_ns),
            self.period_ns,
            self.current_limit_a
        ))
    }
}

fn stats(p: Option<&Percentiles>) -> TimingStats {
    p.map_or_else(TimingStats::default, |p| TimingStats {
        p50_ns: p.p50_ns,
        p99_ns: p.p99_ns,
        p999_ns: p.p99_9_ns,
        max_ns: p.max_ns,
    })
}

/// The control thread's state.
#[derive(Debug)]
pub struct ControlThread {
    /// Mode service.
    pub server: ModeServer,
    /// Status heartbeat out.
    pub status: BusPublisher<RtLoopStatus>,
    /// The loop's events out (stalls, trips, mode changes).
    pub events: BusPublisher<LoopEvent>,
    /// The core the RT thread is pinned to (−1: not pinned), for the status.
    pub rt_core: i32,
    /// Events published.
    pub events_published: u64,
    /// Stalls reported on stderr so far, and the count at which the next is.
    pub stall_reports: (u64, u64),
    /// Ends of the handoff.
    pub handoff: ControlEnd,
    /// Counters of the RT thread.
    pub shared: Arc<SharedStatus>,
    /// Validation.
    pub validator: RequestValidator,
    /// Timing intervals from the RT thread.
    pub collector: IntervalCollector,
    /// Each interval's histograms out, on `timing/rt-loop` (as they come).
    pub histograms: crate::histograms::HistogramPublisher,
    /// Interval logs, one per histogram name (written as they come).
    pub hlogs: Hlogs,
    /// All intervals merged: the run's totals.
    pub totals: TimingSet,
    /// Process start (monotonic ns).
    pub started_ns: u64,
    /// Accepted / rejected requests.
    pub accepted: u64,
    /// Rejected requests.
    pub rejected: u64,
    /// Heartbeats sent.
    pub status_seq: u64,
    /// Test hook (`NANOTRACK_TEST_PANIC=control`): panic when a request is
    /// served.
    pub test_panic_on_request: bool,
    /// The I/O process's heartbeats, checked against [`Self::io_expectation`].
    pub io_status: BusSubscriber<IoStatus>,
    /// What the I/O process must run with.
    pub io_expectation: IoExpectation,
    /// A peak-filter design being proven on its worker thread, with the request it came
    /// in (answered when the proof is done; the heartbeat goes on meanwhile).
    pub proof: Option<PendingProof>,
    /// Set by the stop signals (`realtime::signals::StopSignals`).
    pub stop_requested: Arc<std::sync::atomic::AtomicBool>,
    /// `--duration`'s end (`CLOCK_MONOTONIC` ns).
    pub deadline_ns: Option<u64>,
}

/// The mode service's request as the control thread holds it until it answers.
pub type ActiveModeRequest = bus::ports::ModeActiveRequest;

/// A design request whose proof runs on a worker thread: proving a tracked design takes
/// about 0.85 s per filter (`prove_tracking`), far longer than the 100 ms between
/// heartbeats, so the control thread must not do it itself (a supervisor would see rt-loop
/// as hung).
pub struct PendingProof {
    active: ActiveModeRequest,
    request: ModeRequest,
    worker: std::thread::JoinHandle<Result<Option<ProvenPeaks>, Refusal>>,
}

impl std::fmt::Debug for PendingProof {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PendingProof")
            .field("request_id", &self.request.request_id)
            .field("finished", &self.worker.is_finished())
            .finish_non_exhaustive()
    }
}

impl ControlThread {
    fn serve_requests(&mut self) {
        self.finish_proof();
        loop {
            let active = match self.server.receive() {
                Ok(Some(active)) => active,
                Ok(None) => return,
                Err(e) => {
                    eprintln!("rt-loop: mode service receive failed: {e:?}");
                    return;
                }
            };
            let request = *active.payload();
            if self.test_panic_on_request {
                panic!(
                    "NANOTRACK_TEST_PANIC=control: the test hook's panic on the control thread (request {})",
                    request.request_id
                );
            }
            if let Some(proof) = &self.proof {
                let current = Mode::from_u32(self.shared.mode.load(Relaxed)).unwrap_or(Mode::Off);
                let message = format!(
                    "a peak-filter design (request {}) is being proven; nothing changed",
                    proof.request.request_id
                );
                self.respond(
                    &active,
                    ModeResponse::rejected(
                        request.request_id,
                        ReasonCode::Busy,
                        to_bus(current),
                        &message,
                    ),
                );
                self.rejected += 1;
                continue;
            }
            if request.requested_peak_design().is_some() {
                // Proven off this thread; the request is answered when the proof is done.
                let settings = self.validator.settings.clone();
                let worker = std::thread::Builder::new()
                    .name("rt-loop-prove".into())
                    .spawn(move || prove_peak_design(&settings, &request));
                match worker {
                    Ok(worker) => {
                        self.proof = Some(PendingProof {
                            active,
                            request,
                            worker,
                        });
                        continue;
                    }
                    Err(e) => {
                        let peaks = Err(refuse(
                            ReasonCode::Internal,
                            format!("cannot start the design's proof: {e}"),
                        ));
                        self.answer(&active, &request, peaks);
                        continue;
                    }
                }
            }
            let peaks = self.validator.validate_peak_design(&request);
            self.answer(&active, &request, peaks);
        }
    }

    /// Answers the request whose design proof is done (nothing while it runs).
    fn finish_proof(&mut self) {
        if !self.proof.as_ref().is_some_and(|p| p.worker.is_finished()) {
            return;
        }
        let PendingProof {
            active,
            request,
            worker,
        } = self.proof.take().expect("checked");
        let peaks = worker.join().unwrap_or_else(|_| {
            Err(refuse(
                ReasonCode::Internal,
                "the design's proof panicked; nothing changed",
            ))
        });
        self.answer(&active, &request, peaks);
    }

    fn respond(&self, active: &ActiveModeRequest, response: ModeResponse) {
        if let Err(e) = active.send_copy(response) {
            eprintln!(
                "rt-loop: cannot answer mode request {}: {e:?}",
                response.request_id
            );
        }
    }

    /// Validates and applies one request whose peak design (if any) was proven: `peaks`.
    fn answer(
        &mut self,
        active: &ActiveModeRequest,
        request: &ModeRequest,
        peaks: Result<Option<ProvenPeaks>, Refusal>,
    ) {
        let request = *request;
        let current = Mode::from_u32(self.shared.mode.load(Relaxed)).unwrap_or(Mode::Off);
        {
            let peaks = match peaks {
                Ok(peaks) => peaks,
                Err(refusal) => {
                    self.rejected += 1;
                    let response = ModeResponse::rejected(
                        request.request_id,
                        refusal.code,
                        to_bus(current),
                        &refusal.message,
                    );
                    self.respond(active, response);
                    return;
                }
            };
            let validated = self.validator.validate(&request, current);
            let validated = match (validated, peaks) {
                (Ok(change), Some(peaks)) => {
                    let filter = peaks.track_peaks_filter();
                    let (margin, at_hz) = peaks.modulus_margin();
                    match self.submit(request.request_id, Change::TrackPeaks(filter)) {
                        Ok(effective_seq) => {
                            eprintln!(
                                "rt-loop: new peak filters ({} of them, modulus margin {margin:.3} at {at_hz:.0} Hz) in track-peaks from sample {effective_seq}",
                                peaks.settings.tracking.peak_filters.len()
                            );
                            self.validator.adopt(peaks);
                            if change.is_none() {
                                self.accepted += 1;
                                let response = ModeResponse::accepted(
                                    request.request_id,
                                    effective_seq,
                                    to_bus(current),
                                );
                                if let Err(e) = active.send_copy(response) {
                                    eprintln!(
                                        "rt-loop: cannot answer mode request {}: {e:?}",
                                        request.request_id
                                    );
                                }
                                return;
                            }
                            Ok(change)
                        }
                        Err(_) => Err(refuse(
                            ReasonCode::Busy,
                            "the real-time loop did not take the new peak filters within 1 s; withdrawn, nothing changed",
                        )),
                    }
                }
                (validated, _) => validated,
            };
            // The servo switch takes effect only with an accepted request:
            // on a refusal nothing changes.
            if validated.is_ok()
                && let Some(servo) = request.requested_robot_servo()
            {
                self.shared.request_servo(servo);
            }
            let response = match validated {
                Err(refusal) => {
                    self.rejected += 1;
                    ModeResponse::rejected(
                        request.request_id,
                        refusal.code,
                        to_bus(current),
                        &refusal.message,
                    )
                }
                Ok(None) => {
                    self.accepted += 1;
                    ModeResponse::accepted(
                        request.request_id,
                        self.shared.last_seq.load(Relaxed).saturating_add(1),
                        to_bus(current),
                    )
                }
                Ok(Some(change)) => {
                    let mode = change.mode;
                    match self.submit(request.request_id, change) {
                        Ok(effective_seq) => {
                            self.accepted += 1;
                            eprintln!(
                                "rt-loop: mode {} from sample {effective_seq}",
                                mode.as_str()
                            );
                            ModeResponse::accepted(request.request_id, effective_seq, to_bus(mode))
                        }
                        Err(Submitted::RtGone) => {
                            self.rejected += 1;
                            ModeResponse::rejected(
                                request.request_id,
                                ReasonCode::Internal,
                                to_bus(current),
                                "the real-time thread has stopped (internal error): nothing applied",
                            )
                        }
                        Err(_) => {
                            self.rejected += 1;
                            ModeResponse::rejected(
                                request.request_id,
                                ReasonCode::Busy,
                                to_bus(current),
                                "the real-time loop did not take the request within 1 s; withdrawn, nothing changed",
                            )
                        }
                    }
                }
            };
            if let Err(e) = active.send_copy(response) {
                eprintln!(
                    "rt-loop: cannot answer mode request {}: {e:?}",
                    request.request_id
                );
            }
        }
    }

    /// Hands a change to the RT thread and waits for its acknowledgement
    /// (up to 1 s); `Err(Busy)` when it was not taken in time: then it has
    /// been withdrawn and is never applied ([`crate::handoff`]).
    fn submit(&mut self, request_id: u64, change: impl Into<Change>) -> Result<u64, Submitted> {
        match self
            .handoff
            .submit(request_id, change, Duration::from_secs(1))
        {
            Submitted::Applied { effective_seq } => Ok(effective_seq),
            other => Err(other),
        }
    }

    /// Checks every I/O heartbeat received since the last call.
    fn check_io(&mut self) -> Result<(), String> {
        let mut result = Ok(());
        let _ = self.io_status.drain(|status| {
            if result.is_ok() {
                result = self.io_expectation.check(status);
            }
        });
        result
    }

    /// After a stop was asked (a refused I/O process, a panic): waits up to
    /// 1 s for the RT thread to finish, then keeps what was measured and
    /// hands on the last events. No further heartbeat follows.
    fn wind_down_after_stop(&mut self) {
        let end = monotonic_ns() + 1_000_000_000;
        while !self.shared.finished.load(Relaxed) && monotonic_ns() < end {
            std::thread::sleep(Duration::from_millis(1));
        }
        let _ = self.collect_timing();
        self.publish_events();
    }

    fn collect_timing(&mut self) -> Option<realtime::timing::PercentileTable> {
        let mut last = None;
        while let Some(snapshot) = self.collector.try_recv() {
            self.histograms.publish(&snapshot);
            for (name, writer) in &mut self.hlogs.0 {
                if let Some(h) = snapshot.set.by_name(name) {
                    let mut one = TimingSet::new();
                    if one.add(name).is_ok()
                        && let Some(id) = one.id(name)
                        && let Some(target) = one.get_mut(id)
                    {
                        target.add(h);
                    }
                    let _ = writer.write_set(&one, snapshot.start_ns, snapshot.end_ns);
                }
            }
            self.totals.merge(&snapshot.set);
            last = Some(snapshot.set.percentiles());
            self.collector.recycle(snapshot);
        }
        last
    }

    fn publish_status(&mut self, recent: Option<&realtime::timing::PercentileTable>) {
        let s = &self.shared;
        let row = |name: &str| recent.and_then(|t| t.rows.iter().find(|r| r.name == name));
        self.status_seq += 1;
        let now = monotonic_ns();
        let status = RtLoopStatus {
            status_seq: self.status_seq,
            published_ns: now,
            uptime_ns: now - self.started_ns,
            cycles: s.cycles.load(Relaxed),
            last_seq: s.last_seq.load(Relaxed),
            deadline_misses: s.deadline_misses.load(Relaxed),
            sensor_gaps: s.sensor_gaps.load(Relaxed),
            telemetry_drops: s.telemetry_drops.load(Relaxed),
            mode_requests_accepted: self.accepted,
            mode_requests_rejected: self.rejected,
            actuator_current_a: s.actuator_current_a(),
            pid: std::process::id(),
            mode: s.mode.load(Relaxed),
            flags: CommandFlags::from_bits_retain(s.flags.load(Relaxed)),
            _reserved: 0,
            period: stats(row("period")),
            latency: stats(row("transport")),
            compute: stats(row("compute")),
            round_trip: stats(row("sample_to_command")),
            stalls: s.stalls.load(Relaxed),
            stall_total_ns: s.stall_total_ns.load(Relaxed),
            stall_max_ns: s.stall_max_ns.load(Relaxed),
            stalls_io_zero: s.stalls_io_zero.load(Relaxed),
            caught_up: s.caught_up.load(Relaxed),
            sensor_losses: s.sensor_losses.load(Relaxed),
            trip_seq: s.trip_seq.load(Relaxed),
            trip_reason: s.trip_reason.load(Relaxed),
            trip_mode: s.trip_mode.load(Relaxed),
            rt_tid: s.rt_tid.load(Relaxed),
            rt_core: self.rt_core,
            events_published: self.events_published,
            events_dropped: s.events_dropped.load(Relaxed),
            tracking: s.tracking_status(),
        };
        let _ = self.status.publish(status);
    }

    /// Publishes the RT thread's events on the bus and reports trips (all)
    /// and stalls (the first five one by one, then at 10, 100, 1000, ...).
    fn publish_events(&mut self) {
        while let Ok(event) = self.handoff.events.pop() {
            if self.events.publish(event).is_ok() {
                self.events_published = event.event_seq;
            }
            let mode = |m: u32| Mode::from_u32(m).map_or("?", Mode::as_str);
            match EventKind::try_from(event.kind) {
                Ok(EventKind::Trip) => {
                    let cause = control::loop_controller::TripReason::from_u32(event.detail)
                        .map_or("unknown cause", |r| r.describe());
                    eprintln!(
                        "rt-loop: {cause}: safe state (0 A, mode off) at sample {}, from {}; `supervisor arm` restarts it",
                        event.first_seq,
                        mode(event.mode)
                    );
                }
                Ok(EventKind::Stall) => {
                    let (reported, next) = &mut self.stall_reports;
                    *reported += 1;
                    if *reported >= *next {
                        *next = next_report_after(*reported);
                        eprintln!(
                            "rt-loop: stall {} at sample {}: {} periods ({:.3} ms) in {}, {} samples caught up{}{} ({} stall(s) so far)",
                            event.event_seq,
                            event.first_seq,
                            event.periods,
                            event.duration_ns as f64 * 1e-6,
                            mode(event.mode),
                            event.caught_up,
                            if event.stall_flags().intersects(StallFlags::IO_ZERO_CURRENT) {
                                ", the I/O side drove 0 A"
                            } else {
                                ""
                            },
                            if event.stall_flags().intersects(StallFlags::CLOCK_GAP) {
                                ", the sample clock stopped"
                            } else {
                                ""
                            },
                            *reported
                        );
                    }
                }
                Ok(EventKind::ModeChange | EventKind::PeaksReplaced) | Err(_) => {}
            }
        }
    }

    /// Runs until the RT thread has finished (or a thread panicked: then
    /// the RT thread is stopped, no status with a stale mode follows, and
    /// the timing logs written so far are flushed); returns the run's
    /// totals.
    pub fn run(mut self) -> TimingSet {
        let mut last_status = 0u64;
        let mut recent = None;
        let mut next_loss_report = 1;
        loop {
            // A stop signal or the end of --duration stops the RT thread from here, at
            // this thread's 10 ms pace: a watcher thread of its own woke 200 times a
            // second on the I/O process's core and preempted its sample clock
            // (BENCHMARKS.md, "Performance that survives the noise").
            if self.stop_requested.load(Relaxed)
                || self.deadline_ns.is_some_and(|d| monotonic_ns() >= d)
            {
                self.shared.stop.store(true, Relaxed);
            }
            // The I/O side first: no request is served for a loop that
            // would close with an I/O process of another rate or limit.
            if let Err(why) = self.check_io() {
                eprintln!("rt-loop: {why}; stopping (exit 1)");
                self.shared.io_refused.store(true, Relaxed);
                self.shared.stop.store(true, Relaxed);
            }
            if self.shared.io_refused.load(Relaxed) {
                self.wind_down_after_stop();
                break;
            }
            self.serve_requests();
            while let Ok(applied) = self.handoff.applied.pop() {
                drop(applied.replaced);
            }
            if let Some(table) = self.collect_timing() {
                recent = Some(table);
            }
            let losses = self.shared.sensor_losses.load(Relaxed);
            // The first five losses are reported one by one, later ones at
            // 10, 100, 1000, ... (a stalling I/O process would flood the log).
            if losses >= next_loss_report {
                next_loss_report = next_report_after(losses);
                eprintln!(
                    "rt-loop: no sensor sample for the timeout: commanded 0 A ({losses} time(s) so far)"
                );
            }
            self.publish_events();
            let now = monotonic_ns();
            if now - last_status >= 100_000_000 {
                last_status = now;
                self.publish_status(recent.as_ref());
            }
            if self.shared.rt_failed.load(Relaxed) || crate::shared::PANICKED.load(Relaxed) {
                // A panic: the loop is gone (or about to go). Stop the RT
                // thread if it still runs, keep what was measured, publish
                // no further heartbeat (its mode would be stale).
                self.shared.stop.store(true, Relaxed);
                self.wind_down_after_stop();
                break;
            }
            if self.shared.finished.load(Relaxed) && self.collector.is_done() {
                let _ = self.collect_timing();
                self.publish_events();
                self.publish_status(recent.as_ref());
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.hlogs.commit();
        self.totals
    }
}

/// rt-loop's timing logs (`--out`), written as `.NAME.partial` and flushed
/// after every interval. Each gets its own name when the control thread
/// ends, also by a panic (the drop): what was measured until then is kept.
#[derive(Debug, Default)]
pub struct Hlogs(pub Vec<(String, HlogWriter<recfile::files::PartialFile>)>);

impl Hlogs {
    /// Gives every log its own name (`recfile::files`); a failure is
    /// reported and leaves that log under its temporary name.
    pub fn commit(&mut self) {
        for (name, writer) in self.0.drain(..) {
            if let Err(e) = writer.commit() {
                eprintln!("rt-loop: writing the {name} log: {e}");
            }
        }
    }
}

impl Drop for Hlogs {
    fn drop(&mut self) {
        self.commit();
    }
}

fn to_bus(mode: Mode) -> bus::Mode {
    bus::Mode::try_from(mode.as_u32()).expect("bus and control modes share their values")
}

/// The sensor-loss count at which the next one is reported after `losses`:
/// each of the first five, then 10, 100, 1000, ...
fn next_report_after(losses: u64) -> u64 {
    if losses < 5 {
        losses + 1
    } else {
        10u64.saturating_pow(losses.ilog10() + 1)
    }
}

#[cfg(test)]
mod report_tests {
    use super::next_report_after;

    #[test]
    fn sensor_losses_are_reported_one_by_one_then_at_powers_of_ten() {
        let mut at = 1;
        let mut reported = Vec::new();
        for losses in 1..=20_000u64 {
            if losses >= at {
                reported.push(losses);
                at = next_report_after(losses);
            }
        }
        assert_eq!(reported, [1, 2, 3, 4, 5, 10, 100, 1000, 10_000]);
    }
}
