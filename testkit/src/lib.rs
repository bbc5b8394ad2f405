//! The test kit of nanotrack's tests (a dev-dependency only, never linked into a binary):
//! what the unit, allocation and process-level tests of every crate share.
//!
//! * [`bins`]: the workspace and its built binaries. A test never builds: `./test.sh`
//!   (`cargo build --workspace --release --bins`) builds them first, and a missing binary
//!   fails the test with that instruction. `NANOTRACK_BIN_DIR` names another directory.
//! * [`names`]: an iceoryx2 instance name and a scratch directory no other test uses.
//! * [`process`]: [`Proc`], a child that is SIGKILLed and reaped when it drops (also when an
//!   assertion fails) and that never signals anything but its own child, and its exit code
//!   waited for ([`Proc::assert_exits`]); running a binary to completion; its logs;
//!   [`wait_for`]; [`serial`].
//! * [`instance`]: what a test asks of an instance: `supervisor status --json`, what is left
//!   in shared memory, the clean-up of what killed processes left; [`CleanOnDrop::unique`], a
//!   test's own instance; [`Scratch`], a test's own instance and directory.
//! * [`set`]: [`ProcessSet`], the set of one test (rt-loop, plant-sim, analyzer, ...) on its
//!   own instance, the arguments the process tests start the loops with, and the wait for
//!   rt-loop's start ([`set::wait_until_rt_loop_started`]).
//! * [`alloc`]: the counting global allocator (per thread) of the allocation tests.
//! * [`peers`]: fake peers on the bus (the I/O side, a tool) for in-process tests;
//!   [`io_peer`]: the test as the I/O process of a real rt-loop.
//! * [`machine`]: processes by identity (`/proc`), the machine lock, the machine's
//!   real-time tuning as a test can see it.
//! * [`noise`]: seeded test signals without a dependency ([`noise::Gaussian`]).
//! * [`http`]: a minimal HTTP/1.1 client for the web view (`analyzer serve`).
//! * [`text`]: reading what the processes wrote (logs and text outputs; recordings are read with `recfile::read`);
//!   [`compare`]: against the reference fixtures.

pub mod alloc;
pub mod bins;
pub mod compare;
pub mod http;
pub mod instance;
pub mod io_peer;
pub mod machine;
pub mod names;
pub mod noise;
pub mod outside;
pub mod peers;
pub mod process;
pub mod set;
pub mod text;

pub use bins::{bin, bin_dir, workspace};
pub use instance::{CleanOnDrop, Scratch, clean_up_instance, leftovers, status_json};
pub use names::{temp_dir, unique_instance};
pub use process::{Proc, read_log, read_stdout, run, serial, wait_for};
pub use set::ProcessSet;
pub use text::{number_after, rss_kib};
