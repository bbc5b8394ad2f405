//! The process set of one test on its own instance, and the arguments the process tests
//! start the loops with.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde_json::Value;

use crate::instance::{clean_up_instance, status_json};
use crate::names::{temp_dir, unique_instance};
use crate::process::{Proc, read_log, run, wait_for};

/// rt-loop's options of a process test beside another loop: SCHED_OTHER, the sleeping
/// spin, no mlockall, so that a set does not take both cores of a small CI machine (the
/// command and sensor timeouts work the same with either wait strategy).
pub const RT_LOOP_SHARING: [&str; 5] = ["--sched", "other", "--wait", "sleep-spin", "--no-mlock"];

/// plant-sim's options of a process test in real time: as [`RT_LOOP_SHARING`], without
/// the memory lock it does not take anyway.
pub const PLANT_SIM_SHARING: [&str; 6] = [
    "--pace",
    "realtime",
    "--sched",
    "other",
    "--wait",
    "sleep-spin",
];

/// `--instance INSTANCE`, then `options`, then `extra`.
pub fn args_on(instance: &str, options: &[&str], extra: &[&str]) -> Vec<String> {
    ["--instance", instance]
        .iter()
        .chain(options)
        .chain(extra)
        .map(|s| (*s).to_owned())
        .collect()
}

/// rt-loop on `instance` with [`RT_LOOP_SHARING`] and `extra`.
pub fn rt_loop_args(instance: &str, extra: &[&str]) -> Vec<String> {
    args_on(instance, &RT_LOOP_SHARING, extra)
}

/// plant-sim on `instance` in real time with [`PLANT_SIM_SHARING`] and `extra`.
pub fn plant_sim_args(instance: &str, extra: &[&str]) -> Vec<String> {
    args_on(instance, &PLANT_SIM_SHARING, extra)
}

/// The end of rt-loop's start-up line (`rt-loop: instance …, started`): it opens its ports
/// before it logs it, so a peer that connects after this line finds them.
pub const RT_LOOP_STARTED: &str = ", started";

/// Waits up to 20 s until rt-loop `rt` logs [`RT_LOOP_STARTED`]; panics with its log if it
/// does not.
pub fn wait_until_rt_loop_started(rt: &Proc) {
    assert!(
        wait_for(Duration::from_secs(20), || rt
            .stderr()
            .contains(RT_LOOP_STARTED)),
        "{} did not start within 20 s:\n{}",
        rt.name,
        rt.stderr()
    );
}

/// Records one lockstep run of the two loops on `instance` (no run.sh, no supervisor):
/// rt-loop in `mode`, plant-sim for `samples` samples with the robot servo `servo`
/// (`on`/`off`), recording every sample to `record`; logs in `dir`. Panics, naming the run
/// `what` and with both logs, unless plant-sim ends within 120 s and both exit 0.
pub fn record_lockstep(
    what: &str,
    instance: &str,
    dir: &Path,
    mode: &str,
    servo: &str,
    samples: u64,
    record: &Path,
) {
    let mut rt = Proc::spawn(
        "rt-loop",
        &args_on(
            instance,
            &["--mode", mode, "--sched", "other", "--no-mlock"],
            &[],
        ),
        dir,
    );
    let samples = samples.to_string();
    let mut io = Proc::spawn(
        "plant-sim",
        &args_on(
            instance,
            &[
                "--pace",
                "lockstep",
                "--samples",
                &samples,
                "--servo",
                servo,
            ],
            &[
                "--sched",
                "other",
                "--record",
                record.to_str().expect("utf-8 path"),
                "--quiet",
            ],
        ),
        dir,
    );
    let status = io.wait_timeout(Duration::from_secs(120));
    let rt_status = rt.terminate(Duration::from_secs(10));
    assert!(
        status.is_some_and(|s| s.success()),
        "{what}: plant-sim {status:?}\n{}\nrt-loop:\n{}",
        read_log(dir, "plant-sim"),
        read_log(dir, "rt-loop")
    );
    assert!(
        rt_status.is_some_and(|s| s.success()),
        "{what}: rt-loop {rt_status:?}\n{}",
        read_log(dir, "rt-loop")
    );
}

/// The processes of one test on its own instance, with their log directory. Dropping it
/// kills what still runs and removes what the killed processes left in shared memory
/// (also when the test fails; the logs stay then).
#[derive(Debug)]
pub struct ProcessSet {
    /// The instance.
    pub instance: String,
    /// The log directory (`<label>.stderr`, `<label>.stdout`, records).
    pub dir: PathBuf,
    procs: Vec<Proc>,
}

impl ProcessSet {
    /// An empty set on a fresh instance and directory.
    pub fn new(tag: &str) -> Self {
        Self {
            instance: unique_instance(tag),
            dir: temp_dir(tag),
            procs: Vec::new(),
        }
    }

    /// Spawns `bin(name) args` logging as `label`; returns its index.
    pub fn spawn<S: AsRef<OsStr>>(&mut self, label: &str, name: &str, args: &[S]) -> usize {
        self.procs
            .push(Proc::spawn_as(label, name, args, &self.dir));
        self.procs.len() - 1
    }

    /// rt-loop ([`rt_loop_args`] with `extra`), logging as `label`.
    pub fn rt_loop(&mut self, label: &str, extra: &[&str]) -> usize {
        let args = rt_loop_args(&self.instance, extra);
        self.spawn(label, "rt-loop", &args)
    }

    /// plant-sim in real time ([`plant_sim_args`] with `extra`), logging as `label`.
    pub fn plant_sim(&mut self, label: &str, extra: &[&str]) -> usize {
        let args = plant_sim_args(&self.instance, extra);
        self.spawn(label, "plant-sim", &args)
    }

    /// The process of index `i`.
    pub fn proc(&self, i: usize) -> &Proc {
        &self.procs[i]
    }

    /// The process of index `i`, to stop or kill it.
    pub fn proc_mut(&mut self, i: usize) -> &mut Proc {
        &mut self.procs[i]
    }

    /// `<dir>/<name>`.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// `supervisor --instance INSTANCE ARGS...`: (exit code, stdout + stderr).
    pub fn supervisor(&self, args: &[&str]) -> (i32, String) {
        let mut all = vec!["--instance", self.instance.as_str()];
        all.extend_from_slice(args);
        let (code, out, err) = run("supervisor", &all);
        (code, format!("{out}{err}"))
    }

    /// `supervisor status --json`, polled until `f` holds; panics with the last status and
    /// the logs after `timeout`.
    pub fn status_until(&self, timeout: Duration, f: impl Fn(&Value) -> bool) -> Value {
        let mut last = Value::Null;
        let ok = wait_for(timeout, || {
            last = status_json(&self.instance).1;
            f(&last)
        });
        assert!(
            ok,
            "status never showed the expected state within {timeout:?}:\n{last:#}\n{}",
            self.logs()
        );
        last
    }

    /// The end of every child's stderr log, for failure messages.
    pub fn logs(&self) -> String {
        let mut text = String::new();
        for p in &self.procs {
            text += &format!(
                "--- {} stderr:\n{}\n",
                p.name,
                tail(&read_log(&self.dir, &p.name), 3000)
            );
        }
        text
    }

    /// Stops every child (SIGTERM, SIGKILL after 5 s) and returns what the instance left
    /// in shared memory after the dead-node clean-up (nothing, for a set that stopped
    /// cleanly).
    pub fn stop(&mut self) -> Vec<String> {
        for p in &mut self.procs {
            p.terminate(Duration::from_secs(5));
        }
        clean_up_instance(&self.instance)
    }

    /// [`ProcessSet::stop`], asserting that the instance left nothing in shared memory.
    pub fn finish(mut self) {
        let left = self.stop();
        assert!(
            left.is_empty(),
            "instance {} left in shared memory: {left:?}",
            self.instance
        );
    }
}

impl Drop for ProcessSet {
    fn drop(&mut self) {
        for p in &mut self.procs {
            p.kill_now();
        }
        let _ = clean_up_instance(&self.instance);
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The last `bytes` (about) of `text`, on a character boundary.
pub fn tail(text: &str, bytes: usize) -> &str {
    let start = text.len().saturating_sub(bytes);
    let start = (start..text.len())
        .find(|&i| text.is_char_boundary(i))
        .unwrap_or(text.len());
    &text[start..]
}
