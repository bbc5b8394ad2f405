//! Settings (serde) for the whole stack, separate from the runtime types
//! they build. Parsing takes a string: reading the file is the caller's I/O.
//!
//! Every value is validated; an error names the field and the reason, and a
//! refused settings update leaves whatever was active untouched (the caller
//! only swaps after [`Settings::from_toml_str`] returned `Ok`).

use crate::blocks::{PeakZeros, PidGains, notch, peak_filter};
use crate::controller::{Block, ControllerDesign, DiscreteController};
use crate::discretise::Method;
use crate::plant::{Mode, ModeKind, Plant};
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;

/// Why a config was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Not valid TOML, an unknown or a missing key, or a wrong type; the
    /// message is the parser's and names the key and line.
    #[error("invalid config: {}", .0.trim_end())]
    Parse(String),
    /// A value outside its domain.
    #[error("invalid config: `{field}`: {reason}")]
    Invalid {
        /// Dotted path of the field, e.g. `tracking.notches[1].zeta`.
        field: String,
        /// What is wrong, with the offending value.
        reason: String,
    },
}

/// `[sampling]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingSettings {
    /// f_s (Hz).
    pub fs_hz: f64,
    /// `pole-zero-matching` (the paper) or `tustin-prewarp`.
    pub discretisation: Method,
}

/// How Table I's negative ω_{s,2} is read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModeSign {
    /// Keep the printed sign (a right-half-plane zero pair).
    Literal,
    /// Use |ω| (a left-half-plane pair of the same magnitude).
    Abs,
}

/// One row of Table I.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeSettings {
    /// ζ_i.
    pub zeta: f64,
    /// ω_{s,i}/2π in Hz, signed as printed.
    pub freq_hz: f64,
    /// p_i: +1 pole pair, −1 zero pair.
    pub p: i32,
}

/// `[plant]`: eq. (1)-(2), Table I.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSettings {
    /// G_p in µm/(A s²).
    pub gain_um_per_a_s2: f64,
    /// T_s of eq. (1), s.
    pub delay_s: f64,
    /// Reading of Table I's signed frequency.
    pub mode_sign: ModeSign,
    /// Table I.
    pub modes: Vec<ModeSettings>,
    /// ω_j/2π of the sensor's and the amplifier's low-passes (Hz).
    pub low_pass_hz: Vec<f64>,
    /// m_p (kg).
    pub mover_mass_kg: f64,
    /// K_m (N/A).
    pub motor_constant_n_per_a: f64,
    /// Flexure suspension mode (Hz); far below every crossover, so not in
    /// the design model P(s) of eq. (1)-(2), but in the simulated plant
    /// ([`Settings::simulated_plant`]).
    pub suspension_hz: f64,
    /// Damping ratio of the suspension mode (simulated plant only).
    pub suspension_zeta: f64,
}

/// A PID designed by eq. (4)-(7).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DesignedPidSettings {
    /// ω_c/2π (Hz).
    pub crossover_hz: f64,
}

/// `[pid_design]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidDesignSettings {
    /// γ of eq. (4)-(7).
    pub gamma: f64,
}

/// Explicit PID gains.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PidGainSettings {
    /// K_p (A/µm).
    pub kp: f64,
    /// K_i (A/(µm s)).
    pub ki: f64,
    /// K_d (A s/µm).
    pub kd: f64,
    /// K_t (s).
    pub kt: f64,
}

/// A notch of eq. (10), Table II.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NotchSettings {
    /// ω_n/2π (Hz).
    pub freq_hz: f64,
    /// ζ_n, the width.
    pub zeta: f64,
    /// η_n, the depth.
    pub eta: f64,
}

/// A peak filter of eq. (11), Table III.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PeakSettings {
    /// ω_p/2π (Hz).
    pub freq_hz: f64,
    /// d_p, the height.
    pub d_p: f64,
    /// ζ_p, the width.
    pub zeta_p: f64,
    /// Zero location.
    pub zeros: PeakZeros,
}

/// `[tracking]`: C_m (PID + notches) and C_mp (C_m + peak filters).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackingSettings {
    /// The PID gains of C_m.
    pub pid: PidGainSettings,
    /// Notches of C_m, Table II.
    pub notches: Vec<NotchSettings>,
    /// Peak filters added for C_mp, Table III.
    pub peak_filters: Vec<PeakSettings>,
}

/// `[peak_design]`: the rules of Sec. IV-B.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PeakDesignSettings {
    /// LHP zeros up to this multiple of the crossover frequency ("below or
    /// slightly above ω_c"), RHP zeros above it.
    pub lhp_up_to_crossover_ratio: f64,
    /// A design whose modulus margin falls below this is refused.
    pub min_modulus_margin: f64,
}

/// `[sensor]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorSettings {
    /// Full measuring range (µm), centred on the working point.
    pub range_um: f64,
    /// Quantisation step (µm).
    pub resolution_um: f64,
    /// White sensor noise, rms (µm).
    pub noise_rms_um: f64,
}

/// A shaped-noise disturbance component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FloorSettings {
    /// rms of the component at the plant output (µm).
    pub rms_um: f64,
    /// First-order high-pass corner (Hz).
    pub high_pass_hz: f64,
    /// Second-order low-pass corner (Hz).
    pub low_pass_hz: f64,
    /// Its damping ratio.
    pub low_pass_zeta: f64,
}

/// Broadband 100 Hz – 1 kHz component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BroadbandSettings {
    /// rms (µm).
    pub rms_um: f64,
    /// 2nd-order Butterworth high-pass corner (Hz).
    pub high_pass_hz: f64,
    /// 2nd-order Butterworth low-pass corner (Hz).
    pub low_pass_hz: f64,
}

/// A robot harmonic line (servo on only).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LineSettings {
    /// Frequency (Hz); where the line starts when it sweeps.
    pub freq_hz: f64,
    /// rms of the sinusoid (µm).
    pub rms_um: f64,
    /// A line that moves (another joint speed): its frequency goes linearly from `freq_hz`
    /// to this over `sweep_s` seconds of robot motion (samples with the servo on), then
    /// stays. The phase is continuous: the frequency changes, the sinusoid does not jump.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_to_hz: Option<f64>,
    /// Duration of the sweep (s); given together with `sweep_to_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_s: Option<f64>,
    /// Seconds of robot motion at `freq_hz` before the sweep begins (the robot at one
    /// speed, then changing it); 0 when not given. Only with a sweep.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_start_s: Option<f64>,
}

/// `[disturbance]`: the notes' model, d at the plant output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DisturbanceSettings {
    /// Seed of every random component.
    pub seed: u64,
    /// Floor vibration.
    pub floor: FloorSettings,
    /// Broadband vibration.
    pub broadband: BroadbandSettings,
    /// Robot lines.
    pub robot_lines: Vec<LineSettings>,
}

/// `[actuator]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorSettings {
    /// |i_a| limit (A); the controller saturates here with anti-windup.
    pub current_limit_a: f64,
}

/// `[io]`: duties of the I/O process (plant-sim or a hardware driver).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IoSettings {
    /// With no command for this many sample periods the I/O process drives
    /// 0 A and reports it (what a safe hardware driver must do).
    pub command_timeout_periods: u32,
}

/// `[rt_loop]`: duties of the controller process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtLoopSettings {
    /// With no sensor sample for this many periods rt-loop commands 0 A and
    /// reports it.
    pub sensor_timeout_periods: u32,
    /// If the samples come back within this many periods of the last one,
    /// the loop resumes its mode as it was (the controller keeps its state:
    /// when the I/O process itself stalled, no plant time passed); a longer
    /// loss trips it to `off` (latched until a new mode request).
    pub sensor_loss_trip_periods: u32,
}

/// `[recorder]`: the analyzer's flight recorder (issue 16, docs/recording.md). Read by the
/// analyzer only; here so that the one settings file says it and is checked as a whole.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecorderSettings {
    /// Seconds of every stream kept in memory (0 < s ≤ 600).
    pub flight_seconds: f64,
    /// Of those, the seconds after the event written with it (0 ≤ s < `flight_seconds`).
    pub flight_after_seconds: f64,
    /// Deadline misses, short sensor losses and stalls within one second that make a burst
    /// (≥ 1).
    pub miss_burst: u64,
}

/// `[autotune]`: what `supervisor experiment autotune` may choose and the floors its
/// choice must respect (issue 20). Read by the supervisor only; here so that the one
/// settings file says it and is checked as a whole.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutotuneSettings {
    /// The crossovers searched, `[lo, hi]` (Hz; 0 < lo < hi < f_s/2).
    pub crossover_hz: [f64; 2],
    /// The γ of eq. (4)-(7) searched, `[lo, hi]` (0 < lo < hi).
    pub gamma: [f64; 2],
    /// min |1 + L| at least this (0 < m ≤ 1; the paper's C_mp has 0.47).
    pub min_modulus_margin: f64,
    /// Every gain margin at least this (dB, ≥ 0).
    pub min_gain_margin_db: f64,
    /// The phase margin at least this (degrees, 0 ≤ φ < 90).
    pub min_phase_margin_deg: f64,
    /// The predicted current rms times this stays within `actuator.current_limit_a` (≥ 1).
    pub current_crest: f64,
    /// Measured worse than predicted by more than this fraction (0 ≤ x ≤ 1), or worse than
    /// the configured C_mp: the configured C_mp comes back.
    pub revert_above_predicted: f64,
}

impl Default for AutotuneSettings {
    /// config/paper.toml's.
    fn default() -> Self {
        Settings::paper().autotune
    }
}

/// The whole configuration (`config/paper.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Settings {
    /// `[sampling]`.
    pub sampling: SamplingSettings,
    /// `[plant]`.
    pub plant: PlantSettings,
    /// `[pid_design]`.
    pub pid_design: PidDesignSettings,
    /// C_60.
    pub identification: DesignedPidSettings,
    /// C_30.
    pub vibration_analysis: DesignedPidSettings,
    /// C_m and C_mp.
    pub tracking: TrackingSettings,
    /// `[peak_design]`.
    pub peak_design: PeakDesignSettings,
    /// `[sensor]`.
    pub sensor: SensorSettings,
    /// `[disturbance]`.
    pub disturbance: DisturbanceSettings,
    /// `[actuator]`.
    pub actuator: ActuatorSettings,
    /// `[io]`.
    pub io: IoSettings,
    /// `[rt_loop]`.
    pub rt_loop: RtLoopSettings,
    /// `[recorder]`.
    pub recorder: RecorderSettings,
    /// `[autotune]`; the paper's where a file has none (the settings that recordings
    /// written before it carry).
    #[serde(default)]
    pub autotune: AutotuneSettings,
}

/// The highest sample rate accepted (`sampling.fs_hz`): a 10 µs period, about
/// the loop's round trip (sample → shared memory → controller → command) on
/// the machines measured (BENCHMARKS.md); far above it the period rounds to
/// 0 ns and the pacer cannot run.
pub const MAX_FS_HZ: f64 = 100_000.0;

/// The longest `io.command_timeout_periods` and `rt_loop.sensor_timeout_periods`
/// may last (s): the actuator is at 0 A within 1 ms of the last command
/// computed (20 periods at 20 kHz; the paper's config: 4).
pub const MAX_SAFE_STATE_DELAY_S: f64 = 1e-3;

/// The longest sensor loss after which the loop may resume as is
/// (`rt_loop.sensor_loss_trip_periods`, s; the paper's config: 0.1 s).
pub const MAX_RESUME_AFTER_S: f64 = 1.0;

/// The paper's configuration, compiled in so that tests and tools always
/// have the reference set (the file `config/paper.toml` is the same text).
pub const PAPER_TOML: &str = include_str!("../../config/paper.toml");

struct Check<'a> {
    errors: &'a mut Option<ConfigError>,
}

impl Check<'_> {
    fn fail(&mut self, field: &str, reason: String) {
        if self.errors.is_none() {
            *self.errors = Some(ConfigError::Invalid {
                field: field.to_owned(),
                reason,
            });
        }
    }
    fn finite(&mut self, field: &str, v: f64) -> bool {
        if v.is_finite() {
            true
        } else {
            self.fail(field, format!("must be a finite number (got {v})"));
            false
        }
    }
    fn positive(&mut self, field: &str, v: f64) {
        if self.finite(field, v) && v <= 0.0 {
            self.fail(field, format!("must be > 0 (got {v})"));
        }
    }
    fn non_negative(&mut self, field: &str, v: f64) {
        if self.finite(field, v) && v < 0.0 {
            self.fail(field, format!("must be >= 0 (got {v})"));
        }
    }
    fn at_least(&mut self, field: &str, v: f64, lo: f64) {
        if self.finite(field, v) && v < lo {
            self.fail(field, format!("must be >= {lo} (got {v})"));
        }
    }
    fn at_most(&mut self, field: &str, v: f64, hi: f64) {
        if self.finite(field, v) && v > hi {
            self.fail(field, format!("must be <= {hi} (got {v})"));
        }
    }
    fn below(&mut self, field: &str, v: f64, hi: f64) {
        if self.finite(field, v) && v >= hi {
            self.fail(field, format!("must be < {hi} (got {v})"));
        }
    }
    fn frequency(&mut self, field: &str, v: f64, nyquist: f64) {
        if !self.finite(field, v) {
            return;
        }
        if v <= 0.0 {
            self.fail(field, format!("frequency must be > 0 Hz (got {v})"));
        } else if v >= nyquist {
            self.fail(
                field,
                format!(
                    "{v} Hz is at or above the Nyquist frequency {nyquist} Hz of the sample rate"
                ),
            );
        }
    }
    fn zeta(&mut self, field: &str, v: f64) {
        if self.finite(field, v) && v <= 0.0 {
            self.fail(field, format!("damping ratio must be > 0 (got {v})"));
        }
    }
}

impl Settings {
    /// Parses and validates. Unknown and missing keys are refused by the
    /// parser; values by [`Settings::validate`].
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let settings: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        settings.validate()?;
        Ok(settings)
    }

    /// These settings with `[plant]` replaced by a settings fragment (a
    /// TOML text whose only table is `[plant]`, e.g. an identified model),
    /// validated as a whole. Every key of `[plant]` is required, unknown
    /// keys and other tables are refused; nothing is changed on error.
    pub fn with_plant_toml(&self, fragment: &str) -> Result<Self, ConfigError> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct PlantFragment {
            plant: PlantSettings,
        }
        let parsed: PlantFragment =
            toml::from_str(fragment).map_err(|e| ConfigError::Parse(e.to_string()))?;
        let settings = Self {
            plant: parsed.plant,
            ..self.clone()
        };
        settings.validate()?;
        Ok(settings)
    }

    /// The paper's configuration.
    pub fn paper() -> Self {
        Self::from_toml_str(PAPER_TOML).expect("config/paper.toml is valid")
    }

    /// Checks every value; the first problem is returned.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let mut first = None;
        let mut c = Check { errors: &mut first };
        c.positive("sampling.fs_hz", self.sampling.fs_hz);
        if self.sampling.fs_hz.is_finite() && self.sampling.fs_hz > MAX_FS_HZ {
            c.fail(
                "sampling.fs_hz",
                format!(
                    "{} Hz is above the bound of {MAX_FS_HZ} Hz: one period ({} µs) must hold \
                     the loop's round trip through shared memory and the controller",
                    self.sampling.fs_hz,
                    1e6 / MAX_FS_HZ
                ),
            );
        }
        let nyquist = if self.sampling.fs_hz.is_finite() && self.sampling.fs_hz > 0.0 {
            self.sampling.fs_hz / 2.0
        } else {
            f64::INFINITY
        };
        let p = &self.plant;
        c.positive("plant.gain_um_per_a_s2", p.gain_um_per_a_s2);
        c.non_negative("plant.delay_s", p.delay_s);
        for (i, m) in p.modes.iter().enumerate() {
            c.zeta(&format!("plant.modes[{i}].zeta"), m.zeta);
            let field = format!("plant.modes[{i}].freq_hz");
            // The sign of a mode frequency carries meaning (Table I); its
            // magnitude must still be a valid frequency.
            if c.finite(&field, m.freq_hz) {
                c.frequency(&field, m.freq_hz.abs(), f64::INFINITY);
            }
            if m.p != 1 && m.p != -1 {
                c.fail(
                    &format!("plant.modes[{i}].p"),
                    format!("must be +1 (pole pair) or -1 (zero pair) (got {})", m.p),
                );
            }
        }
        for (i, &f) in p.low_pass_hz.iter().enumerate() {
            c.frequency(&format!("plant.low_pass_hz[{i}]"), f, f64::INFINITY);
        }
        c.positive("plant.mover_mass_kg", p.mover_mass_kg);
        c.positive("plant.motor_constant_n_per_a", p.motor_constant_n_per_a);
        c.frequency("plant.suspension_hz", p.suspension_hz, f64::INFINITY);
        c.zeta("plant.suspension_zeta", p.suspension_zeta);
        c.positive("pid_design.gamma", self.pid_design.gamma);
        c.frequency(
            "identification.crossover_hz",
            self.identification.crossover_hz,
            nyquist,
        );
        c.frequency(
            "vibration_analysis.crossover_hz",
            self.vibration_analysis.crossover_hz,
            nyquist,
        );
        let g = &self.tracking.pid;
        c.non_negative("tracking.pid.kp", g.kp);
        c.non_negative("tracking.pid.ki", g.ki);
        c.non_negative("tracking.pid.kd", g.kd);
        c.positive("tracking.pid.kt", g.kt);
        for (i, n) in self.tracking.notches.iter().enumerate() {
            c.frequency(
                &format!("tracking.notches[{i}].freq_hz"),
                n.freq_hz,
                nyquist,
            );
            c.zeta(&format!("tracking.notches[{i}].zeta"), n.zeta);
            let field = format!("tracking.notches[{i}].eta");
            if c.finite(&field, n.eta) && !(0.0..1.0).contains(&n.eta) {
                c.fail(
                    &field,
                    format!("notch depth must be in [0, 1) (got {})", n.eta),
                );
            }
        }
        for (i, pk) in self.tracking.peak_filters.iter().enumerate() {
            c.frequency(
                &format!("tracking.peak_filters[{i}].freq_hz"),
                pk.freq_hz,
                nyquist,
            );
            c.zeta(&format!("tracking.peak_filters[{i}].zeta_p"), pk.zeta_p);
            let field = format!("tracking.peak_filters[{i}].d_p");
            if c.finite(&field, pk.d_p) && pk.d_p <= 1.0 {
                c.fail(&field, format!("peak height must be > 1 (got {})", pk.d_p));
            }
        }
        c.positive(
            "peak_design.lhp_up_to_crossover_ratio",
            self.peak_design.lhp_up_to_crossover_ratio,
        );
        c.positive(
            "peak_design.min_modulus_margin",
            self.peak_design.min_modulus_margin,
        );
        c.positive("sensor.range_um", self.sensor.range_um);
        c.positive("sensor.resolution_um", self.sensor.resolution_um);
        c.non_negative("sensor.noise_rms_um", self.sensor.noise_rms_um);
        let d = &self.disturbance;
        c.non_negative("disturbance.floor.rms_um", d.floor.rms_um);
        c.frequency(
            "disturbance.floor.high_pass_hz",
            d.floor.high_pass_hz,
            nyquist,
        );
        c.frequency(
            "disturbance.floor.low_pass_hz",
            d.floor.low_pass_hz,
            nyquist,
        );
        c.zeta("disturbance.floor.low_pass_zeta", d.floor.low_pass_zeta);
        c.non_negative("disturbance.broadband.rms_um", d.broadband.rms_um);
        c.frequency(
            "disturbance.broadband.high_pass_hz",
            d.broadband.high_pass_hz,
            nyquist,
        );
        c.frequency(
            "disturbance.broadband.low_pass_hz",
            d.broadband.low_pass_hz,
            nyquist,
        );
        for (i, l) in d.robot_lines.iter().enumerate() {
            c.frequency(
                &format!("disturbance.robot_lines[{i}].freq_hz"),
                l.freq_hz,
                nyquist,
            );
            c.non_negative(&format!("disturbance.robot_lines[{i}].rms_um"), l.rms_um);
            match (l.sweep_to_hz, l.sweep_s) {
                (None, None) => {}
                (Some(to), Some(s)) => {
                    c.frequency(
                        &format!("disturbance.robot_lines[{i}].sweep_to_hz"),
                        to,
                        nyquist,
                    );
                    c.positive(&format!("disturbance.robot_lines[{i}].sweep_s"), s);
                }
                (Some(_), None) | (None, Some(_)) => c.fail(
                    &format!("disturbance.robot_lines[{i}]"),
                    "sweep_to_hz and sweep_s go together".to_owned(),
                ),
            }
            if let Some(start) = l.sweep_start_s {
                c.non_negative(
                    &format!("disturbance.robot_lines[{i}].sweep_start_s"),
                    start,
                );
                if l.sweep_to_hz.is_none() {
                    c.fail(
                        &format!("disturbance.robot_lines[{i}].sweep_start_s"),
                        "given without a sweep (sweep_to_hz and sweep_s)".to_owned(),
                    );
                }
            }
        }
        c.positive("actuator.current_limit_a", self.actuator.current_limit_a);
        // The timeouts bound how long the actuator is driven by a command
        // nobody computed: at most MAX_SAFE_STATE_DELAY_S before 0 A.
        let period_s = if self.sampling.fs_hz.is_finite() && self.sampling.fs_hz > 0.0 {
            1.0 / self.sampling.fs_hz
        } else {
            0.0
        };
        for (field, periods) in [
            (
                "io.command_timeout_periods",
                self.io.command_timeout_periods,
            ),
            (
                "rt_loop.sensor_timeout_periods",
                self.rt_loop.sensor_timeout_periods,
            ),
        ] {
            if periods == 0 {
                c.fail(field, "must be at least 1 period".into());
            } else if f64::from(periods) * period_s > MAX_SAFE_STATE_DELAY_S {
                c.fail(
                    field,
                    format!(
                        "{periods} periods ({:.3} ms) is above the bound of {} ms: the actuator \
                         must be at 0 A within that of the last command computed",
                        f64::from(periods) * period_s * 1e3,
                        MAX_SAFE_STATE_DELAY_S * 1e3
                    ),
                );
            }
        }
        let trip = self.rt_loop.sensor_loss_trip_periods;
        if trip < self.rt_loop.sensor_timeout_periods {
            c.fail(
                "rt_loop.sensor_loss_trip_periods",
                format!(
                    "{trip} periods is below rt_loop.sensor_timeout_periods ({}): a loss is \
                     only seen after the sensor timeout",
                    self.rt_loop.sensor_timeout_periods
                ),
            );
        } else if f64::from(trip) * period_s > MAX_RESUME_AFTER_S {
            c.fail(
                "rt_loop.sensor_loss_trip_periods",
                format!(
                    "{trip} periods ({:.3} s) is above the bound of {} s: a loop resumed as is \
                     after a longer loss would run a controller state that no longer matches \
                     the plant (the mover settles on its suspension meanwhile)",
                    f64::from(trip) * period_s,
                    MAX_RESUME_AFTER_S
                ),
            );
        }
        let r = &self.recorder;
        if !(r.flight_seconds.is_finite() && r.flight_seconds > 0.0 && r.flight_seconds <= 600.0) {
            c.fail(
                "recorder.flight_seconds",
                format!(
                    "must be above 0 and at most 600 s (got {})",
                    r.flight_seconds
                ),
            );
        } else if !(r.flight_after_seconds.is_finite()
            && r.flight_after_seconds >= 0.0
            && r.flight_after_seconds < r.flight_seconds)
        {
            c.fail(
                "recorder.flight_after_seconds",
                format!(
                    "must be at least 0 and below recorder.flight_seconds ({}) (got {})",
                    r.flight_seconds, r.flight_after_seconds
                ),
            );
        }
        if r.miss_burst == 0 {
            c.fail("recorder.miss_burst", "must be at least 1 (got 0)".into());
        }
        let a = &self.autotune;
        let nyquist = self.sampling.fs_hz / 2.0;
        let ordered = |r: [f64; 2], top: f64| {
            r.iter().all(|v| v.is_finite()) && 0.0 < r[0] && r[0] < r[1] && r[1] < top
        };
        if !ordered(a.crossover_hz, nyquist) {
            c.fail(
                "autotune.crossover_hz",
                format!(
                    "must be [lo, hi] with 0 < lo < hi < f_s/2 = {nyquist} Hz (got {:?})",
                    a.crossover_hz
                ),
            );
        }
        if !ordered(a.gamma, f64::INFINITY) {
            c.fail(
                "autotune.gamma",
                format!("must be [lo, hi] with 0 < lo < hi (got {:?})", a.gamma),
            );
        }
        c.positive("autotune.min_modulus_margin", a.min_modulus_margin);
        c.at_most("autotune.min_modulus_margin", a.min_modulus_margin, 1.0);
        c.non_negative("autotune.min_gain_margin_db", a.min_gain_margin_db);
        c.non_negative("autotune.min_phase_margin_deg", a.min_phase_margin_deg);
        c.below(
            "autotune.min_phase_margin_deg",
            a.min_phase_margin_deg,
            90.0,
        );
        c.at_least("autotune.current_crest", a.current_crest, 1.0);
        c.non_negative("autotune.revert_above_predicted", a.revert_above_predicted);
        c.at_most(
            "autotune.revert_above_predicted",
            a.revert_above_predicted,
            1.0,
        );
        match first {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// T = 1/f_s.
    pub fn sample_period_s(&self) -> f64 {
        1.0 / self.sampling.fs_hz
    }

    /// m̃ = m_p/K_m per µm (A s²/µm), the mass line of eq. (4)-(7).
    pub fn m_tilde(&self) -> f64 {
        self.plant.mover_mass_kg / self.plant.motor_constant_n_per_a * 1e-6
    }

    /// P(s) from `[plant]`: the paper's design model of eq. (1)-(2), with the
    /// mass line G_p/s². Every controller design, loop figure, stability
    /// check and estimate of the plant is made against this model.
    pub fn plant(&self) -> Plant {
        let p = &self.plant;
        Plant {
            gain: p.gain_um_per_a_s2,
            suspension: None,
            modes: p
                .modes
                .iter()
                .map(|m| {
                    let f = match p.mode_sign {
                        ModeSign::Literal => m.freq_hz,
                        ModeSign::Abs => m.freq_hz.abs(),
                    };
                    Mode {
                        zeta: m.zeta,
                        w_rad_s: TAU * f,
                        kind: if m.p > 0 {
                            ModeKind::Pole
                        } else {
                            ModeKind::Zero
                        },
                    }
                })
                .collect(),
            low_pass_hz: p.low_pass_hz.clone(),
            delay_s: p.delay_s,
        }
    }

    /// The plant the simulator runs: [`Settings::plant`] with the mover on
    /// its flexure suspension (`plant.suspension_hz`, `plant.suspension_zeta`)
    /// instead of the free mass line. It differs from the design model only
    /// well below every crossover; it is what makes 0 A a physical safe state
    /// (the mover settles back to rest instead of drifting out of range).
    pub fn simulated_plant(&self) -> Plant {
        Plant {
            suspension: Some(crate::plant::Suspension {
                w_rad_s: TAU * self.plant.suspension_hz,
                zeta: self.plant.suspension_zeta,
            }),
            ..self.plant()
        }
    }

    fn designed_pid(&self, name: &str, crossover_hz: f64) -> ControllerDesign {
        let gains = PidGains::from_crossover(self.m_tilde(), crossover_hz, self.pid_design.gamma);
        ControllerDesign {
            name: name.to_owned(),
            blocks: vec![Block {
                name: "pid".into(),
                section: gains.section(),
            }],
        }
    }

    /// The tracking PID gains as printed (with the notes' K_i).
    pub fn tracking_gains(&self) -> PidGains {
        let g = &self.tracking.pid;
        PidGains {
            kp: g.kp,
            ki: g.ki,
            kd: g.kd,
            kt: g.kt,
        }
    }

    /// C_60, C_30, C_m and C_mp.
    pub fn controller_designs(&self) -> ControllerSet<ControllerDesign> {
        let mut blocks = vec![Block {
            name: "pid".into(),
            section: self.tracking_gains().section(),
        }];
        blocks.extend(
            self.tracking
                .notches
                .iter()
                .enumerate()
                .map(|(i, n)| Block {
                    name: format!("notch{}", i + 1),
                    section: notch(n.freq_hz, n.zeta, n.eta),
                }),
        );
        let c_m = ControllerDesign {
            name: "C_m".into(),
            blocks,
        };
        let c_mp = c_m.with_blocks(
            "C_mp",
            self.tracking
                .peak_filters
                .iter()
                .enumerate()
                .map(|(i, p)| Block {
                    name: format!("peak{}", i + 1),
                    section: peak_filter(p.freq_hz, p.zeta_p, p.d_p, p.zeros),
                }),
        );
        ControllerSet {
            c_30: self.designed_pid("C_30", self.vibration_analysis.crossover_hz),
            c_60: self.designed_pid("C_60", self.identification.crossover_hz),
            c_m,
            c_mp,
        }
    }

    /// The four controllers discretised with the configured method.
    pub fn discrete_controllers(
        &self,
    ) -> Result<ControllerSet<DiscreteController>, crate::controller::BlockError> {
        let t = self.sample_period_s();
        let m = self.sampling.discretisation;
        let d = self.controller_designs();
        Ok(ControllerSet {
            c_30: d.c_30.discretise(t, m)?,
            c_60: d.c_60.discretise(t, m)?,
            c_m: d.c_m.discretise(t, m)?,
            c_mp: d.c_mp.discretise(t, m)?,
        })
    }
}

/// The paper's four controllers.
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerSet<T> {
    /// Vibration analysis, eq. (4)-(7) at 30 Hz.
    pub c_30: T,
    /// Identification, eq. (4)-(7) at 60 Hz.
    pub c_60: T,
    /// Tracking: PID + notches, eq. (10).
    pub c_m: T,
    /// Tracking with peak filters, eq. (15).
    pub c_mp: T,
}

impl<T> ControllerSet<T> {
    /// `(name, item)` in report order.
    pub fn iter(&self) -> impl Iterator<Item = (&'static str, &T)> {
        [
            ("C_30", &self.c_30),
            ("C_60", &self.c_60),
            ("C_m", &self.c_m),
            ("C_mp", &self.c_mp),
        ]
        .into_iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plant_fragment_replaces_the_plant_only() {
        let paper = Settings::paper();
        #[derive(Serialize)]
        struct Fragment {
            plant: PlantSettings,
        }
        let fragment_of = |plant: PlantSettings| toml::to_string(&Fragment { plant }).unwrap();
        let fragment = fragment_of(PlantSettings {
            gain_um_per_a_s2: 0.2e6,
            ..paper.plant.clone()
        });
        let loaded = paper.with_plant_toml(&fragment).unwrap();
        assert_eq!(loaded.plant.gain_um_per_a_s2, 0.2e6);
        assert_eq!(loaded.plant.modes, paper.plant.modes);
        assert_eq!(loaded.tracking, paper.tracking);
        // Another table, a missing key, an invalid value: refused.
        assert!(
            paper
                .with_plant_toml(&(fragment.clone() + "[sensor]\nrange_um = 1.0\n"))
                .is_err()
        );
        let without_delay: String = fragment
            .lines()
            .filter(|l| !l.starts_with("delay_s"))
            .map(|l| format!("{l}\n"))
            .collect();
        assert!(paper.with_plant_toml(&without_delay).is_err());
        let negative_gain = fragment_of(PlantSettings {
            gain_um_per_a_s2: -1.0,
            ..paper.plant.clone()
        });
        assert!(paper.with_plant_toml(&negative_gain).is_err());
    }

    fn with(replace: &str, by: &str) -> Result<Settings, ConfigError> {
        assert!(PAPER_TOML.contains(replace), "{replace}");
        Settings::from_toml_str(&PAPER_TOML.replacen(replace, by, 1))
    }

    fn invalid_field(r: Result<Settings, ConfigError>) -> String {
        match r {
            Err(ConfigError::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        }
    }

    /// Issue 13, item 11: the bounds that keep the safety timeouts and the
    /// sample rate meaningful, each refusal naming its field.
    #[test]
    fn timeouts_trip_time_and_sample_rate_are_bounded() {
        let cases = [
            (
                "command_timeout_periods = 4",
                "command_timeout_periods = 4294967295",
                "io.command_timeout_periods",
            ),
            (
                "command_timeout_periods = 4",
                "command_timeout_periods = 21",
                "io.command_timeout_periods",
            ),
            (
                "sensor_timeout_periods = 4",
                "sensor_timeout_periods = 4294967295",
                "rt_loop.sensor_timeout_periods",
            ),
            (
                "sensor_loss_trip_periods = 2000",
                "sensor_loss_trip_periods = 4294967295",
                "rt_loop.sensor_loss_trip_periods",
            ),
            (
                "sensor_loss_trip_periods = 2000",
                "sensor_loss_trip_periods = 3",
                "rt_loop.sensor_loss_trip_periods",
            ),
            ("fs_hz = 20000.0", "fs_hz = 1e12", "sampling.fs_hz"),
            ("fs_hz = 20000.0", "fs_hz = 100001.0", "sampling.fs_hz"),
        ];
        for (from, to, field) in cases {
            assert_eq!(invalid_field(with(from, to)), field, "{to}");
        }
        // the bounds themselves are accepted
        for (from, to) in [
            (
                "command_timeout_periods = 4",
                "command_timeout_periods = 20",
            ),
            (
                "sensor_loss_trip_periods = 2000",
                "sensor_loss_trip_periods = 20000",
            ),
            (
                "sensor_loss_trip_periods = 2000",
                "sensor_loss_trip_periods = 4",
            ),
        ] {
            assert!(with(from, to).is_ok(), "{to}");
        }
    }

    #[test]
    fn the_paper_config_loads() {
        let s = Settings::paper();
        assert_eq!(s.sampling.fs_hz, 20_000.0);
        assert_eq!(s.tracking.notches.len(), 2);
        assert_eq!(s.tracking.peak_filters.len(), 2);
        assert!((s.m_tilde() - 3.4677e-6).abs() < 1e-9);
    }

    #[test]
    fn bad_values_name_their_field() {
        assert_eq!(
            invalid_field(with("zeta = 0.2", "zeta = -0.2")),
            "tracking.notches[0].zeta"
        );
        assert_eq!(
            invalid_field(with("fs_hz = 20000.0", "fs_hz = nan")),
            "sampling.fs_hz"
        );
        assert_eq!(
            invalid_field(with("d_p = 10.0", "d_p = 1.0")),
            "tracking.peak_filters[0].d_p"
        );
        assert_eq!(
            invalid_field(with("freq_hz = 5000.0", "freq_hz = 10500.0")),
            "tracking.notches[1].freq_hz"
        );
        assert_eq!(
            invalid_field(with("freq_hz = 100.0", "freq_hz = -100.0")),
            "tracking.peak_filters[0].freq_hz"
        );
        assert_eq!(
            invalid_field(with("current_limit_a = 5.0", "current_limit_a = inf")),
            "actuator.current_limit_a"
        );
    }

    #[test]
    fn the_flight_recorder_settings_are_checked() {
        let paper = Settings::paper().recorder;
        assert_eq!(
            (
                paper.flight_seconds,
                paper.flight_after_seconds,
                paper.miss_burst
            ),
            (10.0, 2.0, 1000)
        );
        assert_eq!(
            invalid_field(with("flight_seconds = 10.0", "flight_seconds = 0.0")),
            "recorder.flight_seconds"
        );
        assert_eq!(
            invalid_field(with(
                "flight_after_seconds = 2.0",
                "flight_after_seconds = 10.0"
            )),
            "recorder.flight_after_seconds"
        );
        assert_eq!(
            invalid_field(with("miss_burst = 1000", "miss_burst = 0")),
            "recorder.miss_burst"
        );
    }

    #[test]
    fn the_autotune_settings_are_checked() {
        let paper = Settings::paper().autotune;
        assert_eq!(
            (paper.crossover_hz, paper.gamma, paper.min_modulus_margin),
            ([150.0, 500.0], [1.5, 10.0], 0.5)
        );
        let refused = [
            (
                "crossover_hz = [150.0, 500.0]",
                "crossover_hz = [500.0, 150.0]",
                "autotune.crossover_hz",
            ),
            (
                "crossover_hz = [150.0, 500.0]",
                "crossover_hz = [150.0, 10000.0]",
                "autotune.crossover_hz",
            ),
            (
                "gamma = [1.5, 10.0]",
                "gamma = [0.0, 10.0]",
                "autotune.gamma",
            ),
            (
                "min_modulus_margin = 0.5",
                "min_modulus_margin = 0.0",
                "autotune.min_modulus_margin",
            ),
            (
                "min_modulus_margin = 0.5",
                "min_modulus_margin = 1.5",
                "autotune.min_modulus_margin",
            ),
            (
                "min_gain_margin_db = 6.0",
                "min_gain_margin_db = -1.0",
                "autotune.min_gain_margin_db",
            ),
            (
                "min_phase_margin_deg = 30.0",
                "min_phase_margin_deg = 90.0",
                "autotune.min_phase_margin_deg",
            ),
            (
                "current_crest = 4.0",
                "current_crest = 0.5",
                "autotune.current_crest",
            ),
            (
                "revert_above_predicted = 0.1",
                "revert_above_predicted = -0.1",
                "autotune.revert_above_predicted",
            ),
            (
                "revert_above_predicted = 0.1",
                "revert_above_predicted = nan",
                "autotune.revert_above_predicted",
            ),
        ];
        for (from, to, field) in refused {
            assert!(PAPER_TOML.contains(from), "{from}");
            assert_eq!(invalid_field(with(from, to)), field, "{to}");
        }
    }

    #[test]
    fn unknown_and_missing_keys_are_refused() {
        let unknown = with("[sampling]", "[sampling]\nfs_khz = 20.0");
        match unknown {
            Err(ConfigError::Parse(m)) => assert!(m.contains("fs_khz"), "{m}"),
            other => panic!("{other:?}"),
        }
        let missing = Settings::from_toml_str(&PAPER_TOML.replacen("gamma = 3.0", "", 1));
        match missing {
            Err(ConfigError::Parse(m)) => assert!(m.contains("gamma"), "{m}"),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            Settings::from_toml_str("this is = = not toml"),
            Err(ConfigError::Parse(_))
        ));
    }
}
