//! Helpers of the process-level tests: the real `plant-sim` binary as a child
//! (killed on drop), a unique instance per test, and the test as controller.

#![allow(dead_code)]

use bus::CommandFlags;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bus::{ActuatorCommand, Bus, BusPublisher, BusSubscriber, IoStatus, Role, SensorSample};

/// The tests of one binary run in parallel threads; each child busy-polls a
/// core, so process tests take turns (the machine has two cores).
static TURN: Mutex<()> = Mutex::new(());

/// Takes this test's turn (ignores poisoning by a failed test).
pub fn turn() -> MutexGuard<'static, ()> {
    TURN.lock().unwrap_or_else(|p| p.into_inner())
}

/// A per-test instance name and scratch directory.
pub struct Scratch {
    pub instance: String,
    pub dir: PathBuf,
}

impl Scratch {
    pub fn new(tag: &str) -> Self {
        let instance = format!("ps-test-{}-{tag}", std::process::id());
        assert!(instance.len() <= 32, "{instance} too long");
        let dir = std::env::temp_dir().join(&instance);
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self { instance, dir }
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// The workspace's paper config.
pub fn paper_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/paper.toml")
}

/// A running `plant-sim`; killed and reaped on drop whatever happened.
pub struct PlantSim {
    child: Option<Child>,
    stderr_path: PathBuf,
}

impl PlantSim {
    /// Spawns `plant-sim --config <paper> --instance <scratch> <args>`, stderr to a file.
    pub fn spawn(scratch: &Scratch, args: &[&str]) -> Self {
        Self::spawn_raw(
            scratch,
            &[
                &["--config", paper_config().to_str().unwrap()],
                &["--instance", scratch.instance.as_str()],
                args,
            ]
            .concat(),
        )
    }

    /// Spawns `plant-sim <args>` exactly as given.
    pub fn spawn_raw(scratch: &Scratch, args: &[&str]) -> Self {
        let n = std::fs::read_dir(&scratch.dir)
            .map(|d| d.count())
            .unwrap_or(0);
        let stderr_path = scratch.path(&format!("stderr-{n}.txt"));
        let stderr = std::fs::File::create(&stderr_path).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_plant-sim"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .expect("spawn plant-sim");
        Self {
            child: Some(child),
            stderr_path,
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    /// Waits up to `timeout` for the exit; kills it and panics on timeout.
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(status) = self.child.as_mut().unwrap().try_wait().unwrap() {
                self.child = None;
                return status;
            }
            if t0.elapsed() > timeout {
                let stderr = self.stderr();
                self.kill();
                panic!("plant-sim did not exit within {timeout:?}; stderr:\n{stderr}");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Sends a signal.
    pub fn signal(&self, sig: i32) {
        // SAFETY: plain kill(2) on our own child's pid.
        let rc = unsafe { libc::kill(self.pid(), sig) };
        assert_eq!(rc, 0, "kill failed");
    }

    /// What it wrote to stderr so far.
    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }

    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for PlantSim {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The test as controller: sensor subscriber, command publisher, status subscriber.
pub struct Controller {
    pub sensor: BusSubscriber<SensorSample>,
    pub command: BusPublisher<ActuatorCommand>,
    pub status: BusSubscriber<IoStatus>,
    _bus: Bus,
}

impl Controller {
    pub fn open(instance: &str) -> Self {
        let bus = Bus::open(instance, Role::RtLoop).expect("controller bus");
        Self {
            sensor: bus.sensor_subscriber().unwrap(),
            command: bus.command_publisher().unwrap(),
            status: bus.io_status_subscriber().unwrap(),
            _bus: bus,
        }
    }

    /// Busy-polls for the next sample (oldest first), up to `timeout`.
    pub fn next_sample(&self, timeout: Duration) -> Option<SensorSample> {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.sensor.receive().unwrap() {
                return Some(s);
            }
            if t0.elapsed() > timeout {
                return None;
            }
            std::hint::spin_loop();
        }
    }

    pub fn answer(&self, sample: &SensorSample, current_a: f64, flags: CommandFlags) {
        self.command
            .publish(ActuatorCommand {
                answers_seq: sample.seq,
                sample_time_ns: sample.sample_time_ns,
                published_ns: bus::monotonic_ns(),
                current_a,
                flags,
                mode: 0,
            })
            .unwrap();
    }

    pub fn statuses(&self) -> Vec<IoStatus> {
        let mut v = Vec::new();
        self.status.drain(|s| v.push(*s)).unwrap();
        v
    }
}
