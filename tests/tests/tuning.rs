//! The machine's real-time tuning left behind (issue 13, items 1 and 2):
//! `rt-tune hold` SIGKILLed, concurrent holders, dead holders, the stale
//! shield, and a tuned `run.sh` whose launcher is SIGKILLed.
//!
//! These change the real machine (RT throttling, the core shield, IRQ
//! affinities), so they need root, take the machine lock
//! (`/tmp/nanotrack-machine.lock`, as `flock` from a shell does) so that
//! they never overlap another tuned run, and compare the machine with what
//! it was before at the end of each test; a failing test puts back what it
//! found (`Machine::drop`). Without root they print why and pass.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use testkit::machine::{
    MachineLock, ProcInfo, TuningSnapshot, descendants, has_ended, headless_set_came_up, is_root,
    kill_leftovers, machine_lock, run_sh_on, signal_proc, tuning_snapshot,
};
use testkit::{CleanOnDrop, Proc, bin, read_log, serial, temp_dir, wait_for};

const RT_RUNTIME: &str = "/proc/sys/kernel/sched_rt_runtime_us";
const CPUSET: &str = "/sys/fs/cgroup/cpuset";
const CGROUP2: &str = "/sys/fs/cgroup";

/// The shield goes into the v1 cpuset hierarchy where there is one ...
fn v1() -> bool {
    Path::new(CPUSET).join("cpuset.cpus").is_file()
}

/// ... else into a cgroup-v2 partition.
fn v2() -> bool {
    std::fs::read_to_string(Path::new(CGROUP2).join("cgroup.controllers"))
        .is_ok_and(|c| c.split_whitespace().any(|c| c == "cpuset"))
}

/// The machine as a test found it: held under the machine lock, put back
/// on drop if the test left it changed (and then the test fails anyway).
struct Machine {
    before: TuningSnapshot,
    dir: std::path::PathBuf,
    _lock: MachineLock,
    _serial: std::sync::MutexGuard<'static, ()>,
}

impl Machine {
    /// `None` (and a printed reason) when not root.
    fn take(tag: &str) -> Option<Self> {
        if !is_root() {
            eprintln!("skipped: changing the machine's real-time tuning needs root");
            return None;
        }
        if !v1() && !v2() {
            eprintln!(
                "skipped: no cpuset hierarchy (neither cgroup v1 at {CPUSET} nor cgroup v2 \
                 with the cpuset controller at {CGROUP2})"
            );
            return None;
        }
        let serial = serial();
        let lock = machine_lock();
        Some(Self {
            before: tuning_snapshot(),
            dir: temp_dir(tag),
            _lock: lock,
            _serial: serial,
        })
    }

    /// [`Machine::take`], asserting that RT throttling is on before the test
    /// (what every hold here turns off and must put back).
    fn take_throttled(tag: &str) -> Option<Self> {
        let m = Self::take(tag)?;
        assert_rt_throttled_before(&m);
        Some(m)
    }

    fn hold(&self, label: &str, args: &[&str]) -> Proc {
        let mut command = Command::new(bin("rt-tune"));
        command.arg("hold").args(args);
        Proc::spawn_command(label, command, &self.dir)
    }

    /// `rt-tune hold OPTIONS -- sleep 60` as `label`, returned once its
    /// tuning is applied and its `sleep` runs ([`wait_applied`], the shield
    /// looked for if OPTIONS shield a core).
    fn applied_hold(&self, label: &str, options: &[&str]) -> Proc {
        let args: Vec<&str> = options
            .iter()
            .copied()
            .chain(["--", "sleep", "60"])
            .collect();
        let holder = self.hold(label, &args);
        wait_applied(self, &holder, label, options.contains(&"--shield-core"));
        holder
    }

    /// `rt-tune ARGS` to completion: (exit code, stderr + stdout).
    fn rt_tune(&self, args: &[&str]) -> (i32, String) {
        let out = Command::new(bin("rt-tune"))
            .args(args)
            .output()
            .expect("rt-tune runs");
        (
            out.status.code().unwrap_or(-1),
            format!(
                "{}{}",
                String::from_utf8_lossy(&out.stderr),
                String::from_utf8_lossy(&out.stdout)
            ),
        )
    }

    /// `rt-tune ARGS`, which must exit 0: its stderr + stdout.
    fn rt_tune_ok(&self, args: &[&str]) -> String {
        let (code, out) = self.rt_tune(args);
        assert_eq!(code, 0, "rt-tune {args:?}:\n{out}");
        out
    }

    fn log(&self, label: &str) -> String {
        read_log(&self.dir, label)
    }

    /// Asserts that the machine is as the test found it.
    fn assert_as_before(&self, when: &str) {
        let now = tuning_snapshot();
        assert_eq!(now, self.before, "{when}: the machine is not as before");
    }
}

impl Drop for Machine {
    fn drop(&mut self) {
        put_back(&self.before);
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Puts back RT throttling, IRQ affinities and the cpusets of `before`,
/// removes records, whatever the code under test did.
fn put_back(before: &TuningSnapshot) {
    let now = tuning_snapshot();
    if now == *before {
        return;
    }
    eprintln!("test clean-up: putting the machine back:\n  now    {now:?}\n  before {before:?}");
    if now.rt_runtime != before.rt_runtime {
        let _ = std::fs::write(RT_RUNTIME, format!("{}\n", before.rt_runtime));
    }
    for (irq, affinity) in &before.irqs {
        let _ = std::fs::write(format!("/proc/irq/{irq}/smp_affinity_list"), affinity);
    }
    for dir in now.cpusets.iter().filter(|c| !before.cpusets.contains(c)) {
        let (hierarchy, root) = match dir.split_once('/') {
            Some(("cpuset", name)) => (Path::new(CPUSET).join(name), CPUSET),
            Some(("cgroup2", name)) => (Path::new("/sys/fs/cgroup").join(name), "/sys/fs/cgroup"),
            _ => continue,
        };
        for file in ["tasks", "cgroup.procs"] {
            if let Ok(list) = std::fs::read_to_string(hierarchy.join(file)) {
                for pid in list.split_whitespace() {
                    let _ = std::fs::write(Path::new(root).join(file), pid);
                }
            }
        }
        let _ = std::fs::write(hierarchy.join("cpuset.cpus.partition"), "member");
        let _ = std::fs::remove_dir(&hierarchy);
    }
    if now.subtree_control != before.subtree_control && before.subtree_control.is_empty() {
        let _ = std::fs::write(Path::new(CGROUP2).join("cgroup.subtree_control"), "-cpuset");
    }
    for record in now.records.iter().filter(|r| !before.records.contains(r)) {
        let _ = std::fs::remove_file(Path::new("/run/nanotrack").join(record));
    }
}

fn rt_runtime() -> String {
    std::fs::read_to_string(RT_RUNTIME)
        .unwrap_or_default()
        .trim()
        .to_string()
}

fn shielded() -> bool {
    if v1() {
        Path::new(CPUSET).join("nanotrack-system").exists()
    } else {
        Path::new(CGROUP2).join("nanotrack-rt1").exists()
    }
}

/// Waits until a hold is applied (RT throttling off; the shield up if
/// `shield`) and its command (`sleep`) runs.
fn wait_applied(m: &Machine, holder: &Proc, label: &str, shield: bool) {
    let ok = wait_for(Duration::from_secs(10), || {
        rt_runtime() == "-1"
            && (!shield || shielded())
            && descendants(holder.pid()).iter().any(|p| p.comm == "sleep")
    });
    assert!(ok, "{label} never applied its tuning:\n{}", m.log(label));
}

fn cmdline(pid: u32) -> String {
    std::fs::read(format!("/proc/{pid}/cmdline"))
        .map(|b| String::from_utf8_lossy(&b).replace('\0', " "))
        .unwrap_or_default()
}

/// SIGKILLs `p` and every process below it, the parent-death signal and the
/// guardian of rt-tune included: the holder is lost without any chance to
/// restore (what the OOM killer or `kill -9` of its process group does).
fn kill_tree(p: &mut Proc) -> Vec<ProcInfo> {
    let below = descendants(p.pid());
    // The guardian first (else it restores), then the holder (else its
    // command's end starts its own restore), then the command.
    for q in below.iter().filter(|q| q.comm == "rt-tune") {
        signal_proc(q, libc::SIGKILL);
    }
    p.kill_now();
    for q in &below {
        signal_proc(q, libc::SIGKILL);
    }
    assert!(
        wait_for(Duration::from_secs(5), || below.iter().all(has_ended)),
        "{below:?}"
    );
    below
}

/// RT throttling was on when the test took the machine (`m.before`).
fn assert_rt_throttled_before(m: &Machine) {
    assert_ne!(
        m.before.rt_runtime, "-1",
        "RT throttling is already off before the test: another tuned run without the machine lock?"
    );
}

#[test]
fn a_sigkilled_hold_is_restored_by_the_next_one_not_taken_as_its_baseline() {
    let Some(m) = Machine::take_throttled("killed") else {
        return;
    };
    let original = m.before.rt_runtime.clone();
    let mut a = m.applied_hold("a", &["--shield-core", "1"]);
    kill_tree(&mut a);
    // What a lost holder leaves: RT throttling off, the shield up.
    assert_eq!(rt_runtime(), "-1");
    assert!(shielded());

    let out = m.rt_tune_ok(&["hold", "--shield-core", "1", "--", "cat", RT_RUNTIME]);
    assert!(out.contains("-1"), "the second hold ran tuned: {out}");
    assert_eq!(
        rt_runtime(),
        original,
        "the second hold took the first one's -1 for the original value:\n{out}"
    );
    m.assert_as_before("after the hold that followed a SIGKILLed one");
}

#[test]
fn rt_tune_restore_puts_back_what_a_lost_holder_left_and_is_idempotent() {
    let Some(m) = Machine::take_throttled("restore") else {
        return;
    };
    let instance = "wt13-restore";
    let mut a = m.applied_hold("a", &["--instance", instance, "--shield-core", "1"]);
    assert!(
        Path::new(&format!("/run/nanotrack/tune-{instance}.json")).is_file(),
        "no record of the hold: {:?}",
        tuning_snapshot().records
    );
    kill_tree(&mut a);
    assert_eq!(rt_runtime(), "-1");

    let out = m.rt_tune_ok(&["restore"]);
    assert!(
        out.contains(instance),
        "names the holder it restored for: {out}"
    );
    assert!(out.contains("sched_rt_runtime_us"), "{out}");
    assert!(out.contains("core 1"), "{out}");
    m.assert_as_before("after rt-tune restore");

    let again = m.rt_tune_ok(&["restore"]);
    assert!(again.contains("nothing to restore"), "{again}");
    m.assert_as_before("after a second rt-tune restore");
}

#[test]
fn a_sigkilled_rt_tune_is_restored_by_its_guardian_and_its_command_ends() {
    let Some(m) = Machine::take_throttled("guardian") else {
        return;
    };
    let mut a = m.applied_hold("a", &["--shield-core", "1"]);
    let below = descendants(a.pid());
    let sleep: Vec<ProcInfo> = below
        .iter()
        .filter(|p| p.comm == "sleep")
        .cloned()
        .collect();
    assert_eq!(sleep.len(), 1, "{below:?}");
    a.kill_now(); // rt-tune alone
    let restored = wait_for(Duration::from_secs(5), || tuning_snapshot() == m.before);
    let ended = wait_for(Duration::from_secs(5), || below.iter().all(has_ended));
    kill_leftovers(&below);
    assert!(
        ended,
        "5 s after rt-tune hold was SIGKILLed its command still ran: {below:?}"
    );
    assert!(
        restored,
        "5 s after rt-tune hold was SIGKILLed the tuning was still there:\n{}",
        m.log("a")
    );
}

#[test]
fn a_second_hold_of_the_shielded_core_is_refused_and_changes_nothing() {
    let Some(m) = Machine::take_throttled("samecore") else {
        return;
    };
    let mut a = m.applied_hold("a", &["--shield-core", "1"]);
    let held = tuning_snapshot();

    let (code, out) = m.rt_tune(&["hold", "--shield-core", "1", "--", "true"]);
    assert_eq!(
        code, 3,
        "a second hold of the shielded core must be refused (exit 3):\n{out}"
    );
    assert!(
        out.contains(&a.pid().to_string()),
        "names the holder: {out}"
    );
    assert!(out.contains("core 1"), "{out}");
    assert_eq!(
        tuning_snapshot(),
        held,
        "the refused hold changed the tuning"
    );

    // Without a shield it may share the rest; the first holder keeps its own.
    let out = m.rt_tune_ok(&["hold", "--", "cat", RT_RUNTIME]);
    assert!(out.contains("-1"), "{out}");
    assert_eq!(
        tuning_snapshot(),
        held,
        "the second holder tore down the first's"
    );

    a.terminate(Duration::from_secs(10));
    m.assert_as_before("after the first holder ended");
}

#[test]
fn the_last_holder_to_end_restores_rt_throttling() {
    let Some(m) = Machine::take_throttled("lastholder") else {
        return;
    };
    let mut a = m.applied_hold("a", &[]);
    let mut b = m.hold("b", &["--", "sleep", "60"]);
    assert!(wait_for(Duration::from_secs(5), || m
        .log("b")
        .contains("rt-throttling")));
    a.terminate(Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(
        rt_runtime(),
        "-1",
        "the first holder to end restored RT throttling under the second:\n{}\n{}",
        m.log("a"),
        m.log("b")
    );
    b.terminate(Duration::from_secs(10));
    m.assert_as_before("after both holders ended");
}

#[test]
fn a_lost_shield_holder_is_cleaned_up_while_a_live_holder_keeps_its_tuning() {
    let Some(m) = Machine::take_throttled("deadholder") else {
        return;
    };
    let mut a = m.applied_hold("a", &["--instance", "wt13-live"]);
    let mut b = m.applied_hold("b", &["--instance", "wt13-lost", "--shield-core", "1"]);
    kill_tree(&mut b);
    assert!(shielded());

    let out = m.rt_tune_ok(&["restore"]);
    assert!(out.contains("wt13-lost"), "{out}");
    assert!(
        out.contains("wt13-live"),
        "names the live holder it left alone: {out}"
    );
    assert!(!shielded(), "the lost holder's shield is still up:\n{out}");
    assert_eq!(
        rt_runtime(),
        "-1",
        "the live holder lost RT throttling:\n{out}"
    );
    assert_eq!(tuning_snapshot().irqs, m.before.irqs, "{out}");

    a.terminate(Duration::from_secs(10));
    m.assert_as_before("after the live holder ended");
}

/// The stale-shield path: a `nanotrack-system` cpuset without any record
/// (left by an rt-tune older than the records, or made by hand) is taken
/// down by the next hold, its tasks moved back.
#[test]
fn a_stale_shield_cpuset_without_a_record_is_released_by_the_next_hold() {
    let Some(m) = Machine::take("stale") else {
        return;
    };
    if !v1() {
        eprintln!("skipped: the stale v1 cpuset needs a cgroup-v1 cpuset hierarchy");
        return;
    }
    assert_rt_throttled_before(&m);
    let stale = Path::new(CPUSET).join("nanotrack-system");
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("cpuset.cpus"), "0").unwrap();
    std::fs::write(stale.join("cpuset.mems"), "0").unwrap();
    let mut sleeper = Proc::spawn_command(
        "sleeper",
        {
            let mut c = Command::new("sleep");
            c.arg("60");
            c
        },
        &m.dir,
    );
    std::fs::write(stale.join("tasks"), sleeper.pid().to_string()).unwrap();

    let out = m.rt_tune_ok(&["hold", "--shield-core", "1", "--", "true"]);
    let cgroup = std::fs::read_to_string(format!("/proc/{}/cpuset", sleeper.pid())).unwrap();
    sleeper.kill_now();
    assert_eq!(
        cgroup.trim(),
        "/",
        "the stale cpuset's task was not moved back"
    );
    assert!(!stale.exists(), "{out}");
    m.assert_as_before("after the hold that found a stale shield");
}

// ---- a tuned run.sh whose launcher is SIGKILLed (item 2) --------------------

/// Starts `run.sh --headless` tuned (real time, rt-loop SCHED_FIFO on the
/// shielded core 1) on a new instance named after `tag` and waits for its
/// set: (the instance's clean-up, rt-tune, the set below it).
fn tuned_run(m: &Machine, tag: &str) -> (CleanOnDrop, Proc, Vec<ProcInfo>) {
    let clean = CleanOnDrop::unique(tag);
    let instance = clean.name();
    let run = run_sh_on(
        "run.sh",
        &["--headless", "--tune"],
        instance,
        &m.dir.join("out"),
        &m.dir,
    );
    assert!(
        headless_set_came_up(run.pid(), instance),
        "the tuned set never came up: {:?}\n{}",
        descendants(run.pid()),
        m.log("run.sh")
    );
    assert!(shielded() && rt_runtime() == "-1", "{}", m.log("run.sh"));
    let below = descendants(run.pid());
    eprintln!(
        "the tuned set: {:?}",
        below.iter().map(|p| (p.pid, &p.comm)).collect::<Vec<_>>()
    );
    (clean, run, below)
}

fn assert_all_ended_and_untuned(m: &Machine, below: &[ProcInfo], what: &str) {
    let ended = wait_for(Duration::from_secs(8), || below.iter().all(has_ended));
    let left = kill_leftovers(below);
    assert!(
        ended,
        "8 s after {what} these still ran (now SIGKILLed): {left:?}\n{}",
        m.log("run.sh")
    );
    assert!(
        wait_for(Duration::from_secs(5), || tuning_snapshot() == m.before),
        "{what}: the tuning was left behind:\n{}",
        m.log("run.sh")
    );
}

#[test]
fn a_sigkilled_rt_tune_under_run_sh_takes_the_set_and_the_tuning_with_it() {
    let Some(m) = Machine::take_throttled("runtune") else {
        return;
    };
    let (_clean, mut rt_tune, below) = tuned_run(&m, "kt");
    assert!(
        below.iter().any(|p| cmdline(p.pid).contains("run.sh")),
        "{below:?}"
    );
    rt_tune.kill_now();
    assert_all_ended_and_untuned(&m, &below, "rt-tune hold was SIGKILLed");
}

#[test]
fn a_sigkilled_tuned_run_sh_takes_its_set_with_it_and_rt_tune_restores() {
    let Some(m) = Machine::take_throttled("runsh") else {
        return;
    };
    let (_clean, mut rt_tune, below) = tuned_run(&m, "ks");
    let script = below
        .iter()
        .find(|p| cmdline(p.pid).contains("run.sh"))
        .expect("run.sh below rt-tune")
        .clone();
    signal_proc(&script, libc::SIGKILL);
    let status = rt_tune.wait_timeout(Duration::from_secs(10));
    assert!(
        status.is_some(),
        "rt-tune did not end after its run.sh was SIGKILLed"
    );
    assert_all_ended_and_untuned(&m, &below, "the tuned run.sh was SIGKILLed");
}
