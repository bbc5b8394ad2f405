//! The experiments of `./run.sh --lockstep --experiment NAME`, as the tests
//! of identify, autotune and auto-peaks run them.
//! (Included by path, `#[path = "common/lockstep_experiment.rs"] mod lockstep_experiment;`,
//! by the test files that use it.)

use std::time::Duration;

use testkit::Scratch;
use testkit::machine::run_sh_lockstep;

/// How long one lockstep experiment may take (run.sh must exit 0 by then).
const EXPERIMENT_TIMEOUT: Duration = Duration::from_secs(300);

/// `./run.sh --lockstep --no-tune --experiment EXPERIMENT OPTIONS` on a
/// fresh instance and directory named after `tag`, which must exit 0
/// within [`EXPERIMENT_TIMEOUT`] (testkit's `run_sh_lockstep`): the scratch
/// (the results in `scratch.path("out")`) and the table it printed.
pub fn run_experiment(tag: &str, experiment: &str, options: &[&str]) -> (Scratch, String) {
    let args: Vec<&str> = ["--experiment", experiment]
        .into_iter()
        .chain(options.iter().copied())
        .collect();
    run_sh_lockstep(tag, &args, EXPERIMENT_TIMEOUT)
}
