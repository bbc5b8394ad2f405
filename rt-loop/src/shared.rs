//! Counters the real-time thread publishes to the control thread: plain
//! atomics, written with `Relaxed` stores by one writer (wait-free), read
//! for status and health.

use bus::TrackingStatus;
use control::tracking::{MAX_TRACKED, TrackingBank};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering::Relaxed};

/// Shared between the RT thread and the control thread. Each field has one
/// writer: the RT thread, except `stop` (the control thread, on a stop signal or the end of
/// `--duration`; the main thread after a panic of the control thread) and
/// `servo_request` (the control thread, from an accepted request).
#[derive(Debug, Default)]
pub struct SharedStatus {
    /// Control cycles run (samples answered).
    pub cycles: AtomicU64,
    /// Last sensor `seq` handled.
    pub last_seq: AtomicU64,
    /// Commands published after the next sample was due.
    pub deadline_misses: AtomicU64,
    /// Sensor samples never seen (gaps in `seq`: lost from a full queue).
    pub sensor_gaps: AtomicU64,
    /// Times a new I/O process was seen (its `seq` began again at 1).
    pub io_restarts: AtomicU64,
    /// Samples the controller ran over late, after a stall, without
    /// publishing their command (a newer sample was already queued).
    pub caught_up: AtomicU64,
    /// Telemetry batches that could not be published.
    pub telemetry_drops: AtomicU64,
    /// Samples refused by validation (non-finite, out of order).
    pub invalid_samples: AtomicU64,
    /// Last commanded current, f64 bits.
    pub actuator_current_bits: AtomicU64,
    /// Current mode (`control::loop_controller::Mode` as u32).
    pub mode: AtomicU32,
    /// [`bus::CommandFlags`] bits of the last command.
    pub flags: AtomicU32,
    /// The latched trip's reason (0 none, else `TripReason` as u32).
    pub trip_reason: AtomicU32,
    /// The sample at which it tripped.
    pub trip_seq: AtomicU64,
    /// The mode that ran when it tripped (`Mode` as u32).
    pub trip_mode: AtomicU32,
    /// Stalls (see `bus::stall`) ended so far.
    pub stalls: AtomicU64,
    /// Their total length (ns).
    pub stall_total_ns: AtomicU64,
    /// The longest (ns).
    pub stall_max_ns: AtomicU64,
    /// Stalls during which the I/O side drove 0 A.
    pub stalls_io_zero: AtomicU64,
    /// Events the RT thread could not hand to the control thread (ring full).
    pub events_dropped: AtomicU64,
    /// Kernel thread id of the RT thread (set once at its start).
    pub rt_tid: AtomicU32,
    /// Times the sensor was lost (no sample for the timeout).
    pub sensor_losses: AtomicU64,
    /// The RT thread has stopped (also when it panicked).
    pub finished: AtomicBool,
    /// The RT thread panicked: the loop is gone, the process must stop.
    pub rt_failed: AtomicBool,
    /// The I/O process runs with another sample period or current limit:
    /// the process stops (exit 1) rather than close the loop with it.
    pub io_refused: AtomicBool,
    /// Ask the RT thread to stop.
    pub stop: AtomicBool,
    /// Robot servo request (simulation): a [`ServoRequest`] as `u32`
    /// ([`SharedStatus::servo_request`], [`SharedStatus::request_servo`]).
    servo_request: AtomicU32,
    /// The tracking filters of track-peaks ([`SharedStatus::store_tracking`]): how many,
    /// which are locked, and each one's filter frequency, estimate and amplitude as bits.
    tracking_count: AtomicU32,
    tracking_locked: AtomicU32,
    tracking: [[AtomicU64; 3]; MAX_TRACKED],
}

/// What the operator asked of the robot servo (a simulated disturbance
/// source: the command's `SERVO_ON` flag switches it in plant-sim).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[repr(u32)]
pub enum ServoRequest {
    /// Nothing asked: the command follows the I/O process's `SERVO_ON`.
    #[default]
    FollowIo = 0,
    /// Servo off.
    Off = 1,
    /// Servo on.
    On = 2,
}

impl ServoRequest {
    /// The value stored; anything else reads as [`ServoRequest::FollowIo`].
    const fn from_u32(value: u32) -> Self {
        match value {
            1 => Self::Off,
            2 => Self::On,
            _ => Self::FollowIo,
        }
    }
}

impl SharedStatus {
    /// The robot servo request (RT thread, every command).
    #[inline]
    pub fn servo_request(&self) -> ServoRequest {
        ServoRequest::from_u32(self.servo_request.load(Relaxed))
    }

    /// Records an accepted servo request (control thread, its one writer).
    pub fn request_servo(&self, on: bool) {
        let request = if on {
            ServoRequest::On
        } else {
            ServoRequest::Off
        };
        self.servo_request.store(request as u32, Relaxed);
    }

    /// The last command in A.
    pub fn actuator_current_a(&self) -> f64 {
        f64::from_bits(self.actuator_current_bits.load(Relaxed))
    }

    /// Stores the last command.
    #[inline]
    pub fn set_actuator_current_a(&self, a: f64) {
        self.actuator_current_bits.store(a.to_bits(), Relaxed);
    }

    /// Stores the tracking filters' state (RT thread, every
    /// [`crate::task::TRACKING_STATUS_EVERY`] samples; plain stores, no allocation).
    /// The fields are stored one by one: a reader may see one filter from this store and
    /// another from the last, 10 ms apart, which the status can live with.
    #[inline]
    pub fn store_tracking(&self, bank: &TrackingBank) {
        let mut locked = 0u32;
        for (i, (slot, f)) in self.tracking.iter().zip(bank.filters()).enumerate() {
            slot[0].store(f.filter_hz().to_bits(), Relaxed);
            slot[1].store(f.estimate_hz().to_bits(), Relaxed);
            slot[2].store(f.amplitude_a().to_bits(), Relaxed);
            if f.locked() {
                locked |= 1 << i;
            }
        }
        self.tracking_locked.store(locked, Relaxed);
        self.tracking_count.store(bank.len() as u32, Relaxed);
    }

    /// The tracking filters as the status carries them.
    pub fn tracking_status(&self) -> TrackingStatus {
        let mut status = TrackingStatus {
            count: self.tracking_count.load(Relaxed),
            locked: self.tracking_locked.load(Relaxed),
            ..TrackingStatus::default()
        };
        for (i, slot) in self.tracking.iter().enumerate() {
            status.filter_hz[i] = f64::from_bits(slot[0].load(Relaxed));
            status.estimate_hz[i] = f64::from_bits(slot[1].load(Relaxed));
            status.amplitude_a[i] = f64::from_bits(slot[2].load(Relaxed));
        }
        status
    }
}

/// A thread of this process panicked (set by [`install_panic_hook`]'s hook):
/// the control thread stops the process (exit 1) instead of running on
/// without its loop.
pub static PANICKED: AtomicBool = AtomicBool::new(false);

/// The test hook `NANOTRACK_TEST_PANIC` (read once at start-up; nothing on
/// the hot path reads the environment): `rt` makes the RT thread panic
/// when it takes a mode request, `control` the control thread when it
/// serves one. For the process tests of the panic path only.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PanicHook {
    /// Panic on the RT thread when a request is taken.
    pub rt_on_request: bool,
    /// Panic on the control thread when a request is served.
    pub control_on_request: bool,
}

impl PanicHook {
    /// Reads `NANOTRACK_TEST_PANIC`.
    pub fn from_env() -> Self {
        match std::env::var("NANOTRACK_TEST_PANIC").as_deref() {
            Ok("rt") => Self {
                rt_on_request: true,
                ..Self::default()
            },
            Ok("control") => Self {
                control_on_request: true,
                ..Self::default()
            },
            _ => Self::default(),
        }
    }
}

/// Installs the panic hook of rt-loop: a panic on any thread is reported as
/// an internal error naming the thread and the place, sets [`PANICKED`],
/// then the default hook prints its usual report.
pub fn install_panic_hook() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        PANICKED.store(true, Relaxed);
        let thread = std::thread::current();
        let name = thread.name().unwrap_or("unnamed");
        let what = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let place = info
            .location()
            .map_or_else(String::new, |l| format!(" at {}:{}", l.file(), l.line()));
        eprintln!(
            "rt-loop: internal error: thread '{name}' panicked{place}: {what}; the process stops \
             (exit 1; the I/O process drives 0 A after its command timeout)"
        );
        default(info);
    }));
}

/// Marks the RT thread's end when dropped: `finished` always, `rt_failed`
/// too when it is dropped while the thread unwinds from a panic, so that the
/// control thread never waits for a thread that is gone.
#[derive(Debug)]
pub struct RtThreadExit(pub std::sync::Arc<SharedStatus>);

impl Drop for RtThreadExit {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.rt_failed.store(true, Relaxed);
        }
        self.0.finished.store(true, Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_servo_follows_the_io_process_until_a_request_switches_it() {
        let shared = SharedStatus::default();
        assert_eq!(shared.servo_request(), ServoRequest::FollowIo);
        shared.request_servo(true);
        assert_eq!(shared.servo_request(), ServoRequest::On);
        shared.request_servo(false);
        assert_eq!(shared.servo_request(), ServoRequest::Off);
        // A stored value of no request reads as "follow the I/O process".
        shared.servo_request.store(7, Relaxed);
        assert_eq!(shared.servo_request(), ServoRequest::FollowIo);
    }
}
