//! The hardware: a DAC for the current amplifier, an ADC for the distance
//! sensor. Replace [`LoopbackDaq`] with your card.

/// One conversion of the distance sensor's ADC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AdcReading {
    /// The signed code (two's complement, full scale ±32768).
    pub code: i32,
    /// The sensor or the ADC reports a fault (no target, overload, lost
    /// sync...): the sample carries `SENSOR_FAULT` and `OUT_OF_RANGE` (on
    /// either of which rt-loop trips to `off`).
    pub fault: bool,
}

/// The I/O card. Every method runs on the real-time path once per period:
/// no allocation, no blocking, no lock.
pub trait Daq {
    /// **HARDWARE WRITE**: the DAC code that sets the current amplifier's
    /// input (signed, ±32767 = ±`current_limit_a`); held until the next write.
    fn write_dac(&mut self, code: i32);

    /// **HARDWARE READ**: one conversion of the distance sensor's ADC,
    /// triggered (or latched) at this sample instant.
    fn read_adc(&mut self) -> AdcReading;

    /// **HARDWARE READ**: the current actually applied, as a DAC-scaled code:
    /// the amplifier's current monitor through an ADC channel if the card has
    /// one, else the DAC register read back.
    fn read_current_monitor(&mut self) -> i32;

    /// **HARDWARE WRITE** (optional): the robot's servo enable, if it is wired
    /// to this card. Called when the applied command's `SERVO_ON` changes.
    fn write_servo_enable(&mut self, _on: bool) {}

    /// A simulated device (the samples carry `SIMULATED`). `false` for hardware.
    fn is_simulated(&self) -> bool {
        false
    }
}

/// Conversions between physical units and codes (16-bit converters).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Current at DAC code +32767 (A): the amplifier's range.
    pub current_full_scale_a: f64,
    /// The sensor's measuring range (µm) over the ADC's 65536 codes.
    pub range_um: f64,
}

/// The most positive code of a 16-bit converter.
pub const CODE_MAX: i32 = 32767;
/// The most negative code of a 16-bit converter.
pub const CODE_MIN: i32 = -32768;

impl Scaling {
    /// From the amplifier's full-scale current and the sensor's range.
    pub fn new(current_full_scale_a: f64, range_um: f64) -> Self {
        Self {
            current_full_scale_a,
            range_um,
        }
    }

    /// The DAC code of `current_a`, rounded and clamped.
    #[inline]
    pub fn dac_code(&self, current_a: f64) -> i32 {
        let code = (current_a / self.current_full_scale_a * f64::from(CODE_MAX)).round();
        code.clamp(-f64::from(CODE_MAX), f64::from(CODE_MAX)) as i32
    }

    /// The current of a DAC-scaled code (A).
    #[inline]
    pub fn current_from_code(&self, code: i32) -> f64 {
        f64::from(code) * self.current_full_scale_a / f64::from(CODE_MAX)
    }

    /// The distance of an ADC code (µm) and whether it sits at a rail (the
    /// sensor is out of range; the reading is clamped).
    #[inline]
    pub fn distance_from_code(&self, code: i32) -> (f64, bool) {
        let lsb = self.range_um / 65536.0;
        let code = code.clamp(CODE_MIN, CODE_MAX);
        (f64::from(code) * lsb, code == CODE_MIN || code == CODE_MAX)
    }

    /// The ADC code of a distance (µm), saturating at the rails.
    #[inline]
    pub fn adc_code(&self, distance_um: f64) -> i32 {
        let lsb = self.range_um / 65536.0;
        (distance_um / lsb)
            .round()
            .clamp(f64::from(CODE_MIN), f64::from(CODE_MAX)) as i32
    }
}

/// A demo device: the DAC drives a first-order stage (5 µm/A, τ = 2 ms)
/// whose output, plus a 100 Hz "vibration" of `vibration_um` amplitude, is
/// read by the ADC (with the paper's 2.5 µm range and 5 A amplifier, a
/// constant 0.5 A drives it to 2.5 µm, beyond the range). Not a model of the paper's plant;
/// it exists so the template runs, closes a loop and passes `io-conformance`
/// (a constant 0.5 A saturates the ADC: the out-of-range check).
#[derive(Debug, Clone)]
pub struct LoopbackDaq {
    scaling: Scaling,
    dac_code: i32,
    position_um: f64,
    pole: f64,
    gain_um_per_a: f64,
    vibration_um: f64,
    phase_step: f64,
    k: u64,
}

impl LoopbackDaq {
    /// Gain of the demo stage (µm/A).
    pub const GAIN_UM_PER_A: f64 = 5.0;
    /// Time constant of the demo stage (s).
    pub const TAU_S: f64 = 2e-3;

    /// A device with the converters of `scaling`, sampled every `period_s`,
    /// with a 100 Hz vibration of `vibration_um` at its output.
    pub fn new(scaling: Scaling, period_s: f64, vibration_um: f64) -> Self {
        Self {
            scaling,
            dac_code: 0,
            position_um: 0.0,
            pole: (-period_s / Self::TAU_S).exp(),
            gain_um_per_a: Self::GAIN_UM_PER_A,
            vibration_um,
            phase_step: 2.0 * std::f64::consts::PI * 100.0 * period_s,
            k: 0,
        }
    }

    /// The DAC register.
    pub fn dac_code(&self) -> i32 {
        self.dac_code
    }
}

impl Daq for LoopbackDaq {
    fn write_dac(&mut self, code: i32) {
        // HARDWARE WRITE goes here: e.g. a volatile store to the DAC's
        // memory-mapped data register.
        self.dac_code = code.clamp(-CODE_MAX, CODE_MAX);
    }

    fn read_adc(&mut self) -> AdcReading {
        // HARDWARE READ goes here: e.g. the latest conversion from the ADC's
        // DMA ring, triggered by the card's sample clock.
        let vib = self.vibration_um * (self.phase_step * self.k as f64).sin();
        let code = self.scaling.adc_code(self.position_um + vib);
        // The stage moves towards gain × current over the period.
        let current = self.scaling.current_from_code(self.dac_code);
        self.position_um =
            self.pole * self.position_um + (1.0 - self.pole) * self.gain_um_per_a * current;
        self.k += 1;
        AdcReading { code, fault: false }
    }

    fn read_current_monitor(&mut self) -> i32 {
        // HARDWARE READ goes here: the amplifier's current monitor, or the DAC
        // register read back.
        self.dac_code
    }

    fn is_simulated(&self) -> bool {
        true
    }
}
