//! The test as the I/O process of one real rt-loop: it opens the bus in the
//! I/O role, starts `rt-loop` in `analyze` on its own instance, publishes the
//! sensor samples a test chooses (values, flags, sample times a real I/O
//! process would never send) and reads the answers. Every reading answered
//! is kept with its answer, so that a test can replay them through an
//! in-process controller ([`assert_answers_of_an_in_process_controller`]).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use bus::{ActuatorCommand, Bus, BusPublisher, BusSubscriber, Role, SensorSample};

use crate::instance::{CleanOnDrop, clean_up_instance};
use crate::names::temp_dir;
use crate::process::{Proc, read_log};
use crate::set::wait_until_rt_loop_started;

/// A sample as a lockstep I/O process sends it (flags `LOCKSTEP | SIMULATED`: no sample
/// clock, so rt-loop applies no sensor timeout), timed now.
pub fn lockstep_sample(seq: u64, distance_um: f64) -> SensorSample {
    let now = bus::monotonic_ns();
    SensorSample {
        seq,
        sample_time_ns: now,
        published_ns: now,
        distance_um,
        flags: bus::SensorFlags::LOCKSTEP | bus::SensorFlags::SIMULATED,
        ..SensorSample::default()
    }
}

/// One rt-loop and the test as its I/O process (module doc).
pub struct IoPeer {
    /// The instance.
    pub instance: String,
    /// Logs and scratch files.
    pub dir: PathBuf,
    /// The rt-loop under test.
    pub rt: Proc,
    sensor: BusPublisher<SensorSample>,
    commands: BusSubscriber<ActuatorCommand>,
    /// The last sample number [`IoPeer::next_seq`] handed out.
    pub seq: u64,
    /// Every reading answered, with its answer, in order (what the test
    /// recorded with [`IoPeer::answered`]).
    pub answered: Vec<(f64, ActuatorCommand)>,
    _bus: Bus,
    _clean: CleanOnDrop,
}

impl std::fmt::Debug for IoPeer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IoPeer")
            .field("instance", &self.instance)
            .field("seq", &self.seq)
            .field("answered", &self.answered.len())
            .finish_non_exhaustive()
    }
}

impl IoPeer {
    /// Opens the bus as the I/O process and starts rt-loop in `analyze`
    /// (SCHED_OTHER, no mlockall, plus `rt_extra`); returns once rt-loop's
    /// ports are up and connected.
    pub fn start(tag: &str, rt_extra: &[&str]) -> Self {
        let clean = CleanOnDrop::unique(tag);
        let instance = clean.name().to_owned();
        let dir = temp_dir(tag);
        let bus = Bus::open(&instance, Role::Io).expect("open as the I/O process");
        let sensor = bus.sensor_publisher().expect("sensor publisher");
        let commands = bus.command_subscriber().expect("command subscriber");
        let args: Vec<&str> = [
            "--instance",
            &instance,
            "--mode",
            "analyze",
            "--sched",
            "other",
            "--no-mlock",
        ]
        .into_iter()
        .chain(rt_extra.iter().copied())
        .collect();
        let rt = Proc::spawn("rt-loop", &args, &dir);
        let peer = Self {
            instance,
            dir,
            rt,
            sensor,
            commands,
            seq: 0,
            answered: Vec::new(),
            _bus: bus,
            _clean: clean,
        };
        wait_until_rt_loop_started(&peer.rt);
        // rt-loop's subscriber exists now (it opens its ports before it says
        // "started"): connect to it.
        peer.sensor
            .update_connections()
            .expect("update connections");
        peer
    }

    /// rt-loop's stderr so far.
    pub fn log(&self) -> String {
        read_log(&self.dir, "rt-loop")
    }

    /// The next sample number.
    pub fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq
    }

    /// Publishes `sample` and waits up to `timeout` for the first command
    /// that `answers` accepts (commands before it are read and dropped).
    pub fn exchange(
        &mut self,
        sample: SensorSample,
        timeout: Duration,
        answers: impl Fn(&ActuatorCommand) -> bool,
    ) -> Option<ActuatorCommand> {
        self.sensor.publish(sample).expect("publish");
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            while let Ok(Some(c)) = self.commands.receive() {
                if answers(&c) {
                    return Some(c);
                }
            }
            std::hint::spin_loop();
        }
        None
    }

    /// Keeps `(reading, its answer)` for the replay.
    pub fn answered(&mut self, distance_um: f64, command: ActuatorCommand) {
        self.answered.push((distance_um, command));
    }

    /// SIGTERM to rt-loop (its exit status returned), then nothing of the
    /// instance may be left in shared memory.
    pub fn finish(mut self) -> Option<std::process::ExitStatus> {
        let status = self.rt.terminate(Duration::from_secs(5));
        let (instance, dir) = (self.instance.clone(), self.dir.clone());
        drop(self);
        let left = clean_up_instance(&instance);
        assert!(left.is_empty(), "left: {left:?}");
        let _ = std::fs::remove_dir_all(dir);
        status
    }
}

/// The answers are those of an in-process controller (the same
/// `LoopController`, the paper's settings, started in analyze as
/// [`IoPeer::start`] starts rt-loop) stepped over exactly the readings
/// answered, bit for bit: a reading that reached rt-loop's controller
/// without being answered, or a gap it did not carry its state over, would
/// change every answer after it.
pub fn assert_answers_of_an_in_process_controller(answered: &[(f64, ActuatorCommand)]) {
    let text = std::fs::read_to_string(crate::workspace().join("config/paper.toml"))
        .expect("config/paper.toml");
    let settings = control::config::Settings::from_toml_str(&text).expect("settings");
    let mut controller =
        control::loop_controller::LoopController::new(&settings).expect("controller");
    controller.change_mode(control::loop_controller::ModeChange {
        mode: control::loop_controller::Mode::Analyze,
        excitation: control::excitation::Excitation::Off,
    });
    assert!(!answered.is_empty(), "no answered reading to replay");
    for (k, (distance_um, c)) in answered.iter().enumerate() {
        let out = controller.step(control::loop_controller::Reading::Valid(*distance_um));
        assert_eq!(
            out.command_a.to_bits(),
            c.current_a.to_bits(),
            "answer {k} (sample {}, reading {distance_um} µm): rt-loop {} A, in-process {} A",
            c.answers_seq,
            c.current_a,
            out.command_a
        );
    }
}
