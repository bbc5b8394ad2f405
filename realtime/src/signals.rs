//! The stop signals of every binary of the set: SIGINT, SIGTERM, SIGHUP and
//! SIGQUIT all mean "stop cleanly" (a hardware driver killed by a hang-up
//! must still drive 0 A, a recorder must still finish its file).
//!
//! The first signal asks for the stop. A second one (run.sh's SIGTERM a few
//! milliseconds after the SIGINT of a Ctrl-C) is counted and waits: it must
//! not cut the 0 A or the flush of the output files. From the third on, a
//! signal ends the process at once (`_exit(1)`) if the process allows it
//! ([`StopSignals::allow_cut`]): the I/O process allows it only once its
//! 0 A is driven, the others from the start.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// The signals that stop a binary of the set cleanly.
pub const STOP_SIGNALS: [i32; 4] = [
    signal_hook::consts::SIGINT,
    signal_hook::consts::SIGTERM,
    signal_hook::consts::SIGHUP,
    signal_hook::consts::SIGQUIT,
];

/// The signal count from which a signal cuts the process short.
pub const CUT_AT: usize = 3;

/// The stop flag and the signal count of one process.
#[derive(Debug, Clone)]
pub struct StopSignals {
    stop: Arc<AtomicBool>,
    count: Arc<AtomicUsize>,
    may_cut: Arc<AtomicBool>,
}

impl StopSignals {
    /// Installs the handlers of [`STOP_SIGNALS`]. With `cut_allowed` false,
    /// no signal cuts the process until [`StopSignals::allow_cut`].
    pub fn install(cut_allowed: bool) -> std::io::Result<Self> {
        Self::install_with(Arc::new(AtomicBool::new(false)), cut_allowed)
    }

    /// [`StopSignals::install`] setting an existing flag.
    pub fn install_with(stop: Arc<AtomicBool>, cut_allowed: bool) -> std::io::Result<Self> {
        let me = Self {
            stop,
            count: Arc::new(AtomicUsize::new(0)),
            may_cut: Arc::new(AtomicBool::new(cut_allowed)),
        };
        for sig in STOP_SIGNALS {
            let (stop, count, may_cut) = (
                Arc::clone(&me.stop),
                Arc::clone(&me.count),
                Arc::clone(&me.may_cut),
            );
            // SAFETY: the handler only does atomic loads and stores and
            // `_exit`, all async-signal-safe; it allocates nothing and takes
            // no lock.
            unsafe {
                signal_hook::low_level::register(sig, move || {
                    stop.store(true, Ordering::SeqCst);
                    let n = count.fetch_add(1, Ordering::SeqCst) + 1;
                    if n >= CUT_AT && may_cut.load(Ordering::SeqCst) {
                        signal_hook::low_level::exit(1);
                    }
                })?;
            }
        }
        Ok(me)
    }

    /// The stop flag (set by any of the signals).
    pub fn flag(&self) -> &Arc<AtomicBool> {
        &self.stop
    }

    /// Whether a stop was asked for.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Signals received so far.
    pub fn count(&self) -> usize {
        self.count.load(Ordering::SeqCst)
    }

    /// From now on the [`CUT_AT`]-th signal (or any after it) ends the
    /// process at once; if that many came already, it ends now.
    pub fn allow_cut(&self) {
        self.may_cut.store(true, Ordering::SeqCst);
        if self.count() >= CUT_AT {
            signal_hook::low_level::exit(1);
        }
    }
}
