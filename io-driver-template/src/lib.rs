//! # io-driver-template: start here to drive the bench
//!
//! A hardware I/O driver of nanotrack is an [`IoBackend`]: per sample it
//! writes the actuator current (a DAC feeding the current amplifier) and
//! reads the distance sensor (an ADC). Everything else the contract asks for
//! (docs/io-driver.md) is done by [`nanotrack_io::IoLoop`] and
//! [`nanotrack_io::process::run_io_process`], which this template uses:
//!
//! * the sample clock at absolute deadlines, sequence numbers, the heartbeat;
//! * validation of every command (non-finite or over `actuator.current_limit_a`:
//!   refused and never written to the DAC);
//! * hold of the last command for a late answer, and after
//!   `io.command_timeout_periods` periods without one, 0 A and `SAFE_STATE`;
//! * 0 A on shutdown (SIGINT/SIGTERM, also several in a row, and the SIGTERM
//!   a dying launcher sends: `NANOTRACK_PARENT_PID`) through
//!   [`IoBackend::drive_zero`], and on drop (error return, panic);
//! * the contract version check and the refusal of a second I/O process.
//!
//! What you write is a [`Daq`] for your card: fill in the three functions
//! marked **HARDWARE** ([`Daq::write_dac`], [`Daq::read_adc`],
//! [`Daq::read_current_monitor`]) and, if the robot's servo enable is wired
//! to the I/O card, [`Daq::write_servo_enable`]. [`DaqBackend`] converts
//! between amperes / micrometres and codes, flags out-of-range readings
//! (the ADC at a rail) and sensor faults (`SENSOR_FAULT` together with
//! `OUT_OF_RANGE`, on which rt-loop trips to `off`). [`LoopbackDaq`] is a demo device
//! (a first-order stage between DAC and ADC) so the template runs and passes
//! `io-conformance` as it is.
//!
//! Rules for the hardware functions: they run on the real-time path, once per
//! 50 µs period: no allocation, no blocking call, no lock; a register access
//! or a memory-mapped read/write is fine, a blocking `read(2)` on a device
//! file is not (use the card's DMA ring or a polled register).

pub mod device;

pub use device::{AdcReading, Daq, LoopbackDaq, Scaling};

use bus::SensorFlags;
use nanotrack_io::{IoBackend, Reading};

/// An [`IoBackend`] around a [`Daq`]: unit conversion, range and fault flags.
#[derive(Debug)]
pub struct DaqBackend<D: Daq> {
    daq: D,
    scaling: Scaling,
    fault: bool,
    servo_written: Option<bool>,
}

impl<D: Daq> DaqBackend<D> {
    /// The backend; the DAC is written to 0 A at once (a driver starts safe).
    pub fn new(mut daq: D, scaling: Scaling) -> Self {
        daq.write_dac(scaling.dac_code(0.0));
        Self {
            daq,
            scaling,
            fault: false,
            servo_written: None,
        }
    }

    /// The device.
    pub fn daq(&self) -> &D {
        &self.daq
    }
}

/// The DAC goes to 0 A whenever the backend goes away without a shutdown:
/// an error return after start-up, a panic (unwinding). What no software
/// can cover is the driver's own SIGKILL or a crash of the machine: the
/// current amplifier needs its own watchdog (docs/io-driver.md).
impl<D: Daq> Drop for DaqBackend<D> {
    fn drop(&mut self) {
        self.daq.write_dac(self.scaling.dac_code(0.0));
    }
}

impl<D: Daq> IoBackend for DaqBackend<D> {
    #[inline]
    fn sample(&mut self, command_a: f64, servo_on: bool) -> Reading {
        if self.servo_written != Some(servo_on) {
            self.daq.write_servo_enable(servo_on);
            self.servo_written = Some(servo_on);
        }
        // The command is already validated by IoLoop (finite, within the
        // current limit); the DAC code is clamped to its range anyway.
        self.daq.write_dac(self.scaling.dac_code(command_a));
        let adc = self.daq.read_adc();
        let applied_a = self
            .scaling
            .current_from_code(self.daq.read_current_monitor());
        self.fault = adc.fault;
        let (measured_um, at_rail) = self.scaling.distance_from_code(adc.code);
        Reading {
            measured_um,
            // A faulted reading is no distance: it carries SENSOR_FAULT (on
            // which rt-loop trips as on an invalid value) and OUT_OF_RANGE
            // too, for controllers that only look at the range.
            out_of_range: at_rail || adc.fault,
            applied_a,
        }
    }

    fn drive_zero(&mut self) {
        self.daq.write_dac(self.scaling.dac_code(0.0));
    }

    #[inline]
    fn extra_flags(&self) -> SensorFlags {
        let mut flags = SensorFlags::empty();
        if self.fault {
            flags |= SensorFlags::SENSOR_FAULT;
        }
        if self.daq.is_simulated() {
            flags |= SensorFlags::SIMULATED;
        }
        flags
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn backend() -> DaqBackend<LoopbackDaq> {
        let scaling = Scaling::new(5.0, 2.5);
        DaqBackend::new(LoopbackDaq::new(scaling, 50e-6, 0.0), scaling)
    }

    #[test]
    fn command_is_written_and_read_back_within_one_dac_step() {
        let mut b = backend();
        let step = 5.0 / 32767.0;
        for i in [-4.9, -0.3, 0.0, 0.001, 0.25, 5.0] {
            let r = b.sample(i, false);
            assert!(
                (r.applied_a - i).abs() <= step / 2.0 + 1e-12,
                "{i}: {}",
                r.applied_a
            );
        }
        b.drive_zero();
        assert_eq!(b.daq().dac_code(), 0);
        assert!(b.extra_flags().intersects(SensorFlags::SIMULATED));
    }

    /// A card whose sensor reports a fault on every conversion.
    #[derive(Debug, Default)]
    struct FaultyDaq {
        dac: i32,
    }

    impl Daq for FaultyDaq {
        fn write_dac(&mut self, code: i32) {
            self.dac = code;
        }
        fn read_adc(&mut self) -> AdcReading {
            AdcReading {
                code: 10,
                fault: true,
            }
        }
        fn read_current_monitor(&mut self) -> i32 {
            self.dac
        }
    }

    #[test]
    fn a_sensor_fault_is_flagged_and_not_a_valid_reading() {
        let mut b = DaqBackend::new(FaultyDaq::default(), Scaling::new(5.0, 2.5));
        let r = b.sample(0.1, false);
        assert!(r.out_of_range);
        assert_eq!(b.extra_flags(), SensorFlags::SENSOR_FAULT);
    }

    #[test]
    fn constant_current_drives_the_reading_out_of_range() {
        let mut b = backend();
        let mut first = None;
        for k in 0..2000 {
            let r = b.sample(0.5, false);
            assert!(r.measured_um.abs() <= 1.25);
            if r.out_of_range {
                first.get_or_insert(k);
            }
        }
        assert!(
            first.is_some(),
            "0.5 A × 5 µm/A = 2.5 µm is beyond ±1.25 µm"
        );
        // back in range at 0 A
        for _ in 0..2000 {
            b.sample(0.0, false);
        }
        assert!(!b.sample(0.0, false).out_of_range);
    }
}
