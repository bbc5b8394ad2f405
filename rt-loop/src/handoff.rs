//! The wait-free handoff between the control thread (which owns the mode
//! service, validates requests and builds excitations, allocating as it
//! likes) and the RT thread (which must not allocate, block or lock).
//!
//! Three single-producer single-consumer rings (rtrb: a push or pop is a few
//! atomic loads and stores, never a wait): requests go to the RT thread;
//! what the RT thread replaced goes back, so that the old excitation's
//! memory is freed on the control thread, never on the RT thread; the loop's
//! events (stalls, trips, mode changes) go to the control thread, which
//! publishes them on the bus.
//!
//! # A request answered Busy is never applied
//!
//! The control thread answers a request only once it knows its fate, and
//! the RT thread applies only a request it has claimed. One atomic,
//! `offered`, holds the ticket of the request on offer (0: none): the RT
//! thread claims a request it pops with a compare-exchange of its ticket to
//! 0 before applying it; the control thread, when the RT thread has not
//! taken it in time, withdraws it with the same compare-exchange. Exactly
//! one of the two succeeds. A withdrawn request is answered Busy and, when
//! the RT thread pops it later, goes back unapplied (its memory freed on
//! the control thread); a claimed one is applied and acknowledged, and the
//! control thread, whose withdrawal failed, waits for that acknowledgement
//! and answers with it. The claim is one compare-exchange: wait-free.

use bus::LoopEvent;
use control::biquad::CascadeFilter;
use control::loop_controller::ModeChange;
use control::tracking::TrackingBank;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// What a request changes on the RT thread.
#[derive(Debug)]
pub enum Change {
    /// A mode with its excitation.
    Mode(ModeChange),
    /// A new track-peaks controller C_mp (new peak filters, eq. (15)), built and proven on
    /// the control thread; applied bumplessly (`LoopController::replace_track_peaks_tracking`),
    /// swapped in place so the box comes back holding the old one.
    TrackPeaks(Box<TrackPeaks>),
}

/// Track-peaks' controller: the cascade (PID, notches, fixed peak filters) and the peak
/// filters that follow their lines (empty when every filter is fixed).
#[derive(Debug)]
pub struct TrackPeaks {
    /// The cascade.
    pub cascade: CascadeFilter,
    /// The tracking filters after it.
    pub tracking: TrackingBank,
}

impl From<ModeChange> for Change {
    fn from(change: ModeChange) -> Self {
        Self::Mode(change)
    }
}

/// A request on its way to the RT thread.
#[derive(Debug)]
pub struct Request {
    /// Client's id, echoed in the acknowledgement.
    pub request_id: u64,
    /// The control thread's number of this offer (never 0), claimed by the
    /// RT thread before it applies the request.
    pub ticket: u64,
    /// What to switch to.
    pub change: Change,
}

/// The RT thread's acknowledgement; carries the replaced change back (or,
/// for a withdrawn request, the request's own change, unapplied).
#[derive(Debug)]
pub struct Applied {
    /// Echo of [`Request::request_id`].
    pub request_id: u64,
    /// Echo of [`Request::ticket`].
    pub ticket: u64,
    /// The sensor sample at which the change took effect (the first sample
    /// computed with it); [`Applied::WITHDRAWN`] if it was not applied.
    pub effective_seq: u64,
    /// The change it replaced, or the withdrawn change (dropped by the
    /// control thread).
    pub replaced: Change,
}

impl Applied {
    /// `effective_seq` of a request the control thread had withdrawn.
    pub const WITHDRAWN: u64 = u64::MAX;

    /// Whether the RT thread applied the request.
    pub fn was_applied(&self) -> bool {
        self.effective_seq != Self::WITHDRAWN
    }
}

/// Capacity of each ring. The control thread submits one request at a time
/// and waits for its acknowledgement, so two slots are plenty.
pub const CAPACITY: usize = 4;

/// Capacity of the event ring: the control thread drains it every 10 ms, so
/// it holds a burst of 25 000 events per second; beyond that an event is
/// counted as dropped, never waited for.
pub const EVENT_CAPACITY: usize = 256;

/// Control-thread ends.
#[derive(Debug)]
pub struct ControlEnd {
    /// Requests out.
    pub requests: rtrb::Producer<Request>,
    /// Acknowledgements in.
    pub applied: rtrb::Consumer<Applied>,
    /// Events in.
    pub events: rtrb::Consumer<LoopEvent>,
    /// The ticket on offer (module doc).
    offered: Arc<AtomicU64>,
    /// The last ticket handed out.
    last_ticket: u64,
}

/// RT-thread ends.
#[derive(Debug)]
pub struct RtEnd {
    /// Requests in.
    pub requests: rtrb::Consumer<Request>,
    /// Acknowledgements out.
    pub applied: rtrb::Producer<Applied>,
    /// Events out.
    pub events: rtrb::Producer<LoopEvent>,
    /// The ticket on offer (module doc).
    offered: Arc<AtomicU64>,
}

/// Creates both ends (allocates the rings: start-up only).
pub fn channel() -> (ControlEnd, RtEnd) {
    let (req_tx, req_rx) = rtrb::RingBuffer::new(CAPACITY);
    let (ack_tx, ack_rx) = rtrb::RingBuffer::new(CAPACITY);
    let (event_tx, event_rx) = rtrb::RingBuffer::new(EVENT_CAPACITY);
    let offered = Arc::new(AtomicU64::new(0));
    (
        ControlEnd {
            requests: req_tx,
            applied: ack_rx,
            events: event_rx,
            offered: Arc::clone(&offered),
            last_ticket: 0,
        },
        RtEnd {
            requests: req_rx,
            applied: ack_tx,
            events: event_tx,
            offered,
        },
    )
}

/// The outcome of [`ControlEnd::submit`].
#[derive(Debug, PartialEq, Eq)]
pub enum Submitted {
    /// Applied from this sample.
    Applied {
        /// The first sample computed with the change.
        effective_seq: u64,
    },
    /// The RT thread did not take it in time (or the ring was full): it was
    /// withdrawn and will never be applied.
    Busy,
    /// The RT thread is gone (it panicked): nothing will be applied.
    RtGone,
}

impl ControlEnd {
    /// Offers a change to the RT thread without waiting; `Err` gives it back
    /// when the ring is full. The offer replaces any earlier one that was not
    /// claimed (that one will come back unapplied). Returns the ticket.
    pub fn offer(&mut self, request_id: u64, change: impl Into<Change>) -> Result<u64, Change> {
        let change = change.into();
        if self.requests.slots() == 0 {
            return Err(change);
        }
        self.last_ticket += 1;
        let ticket = self.last_ticket;
        self.offered.store(ticket, Ordering::Release);
        match self.requests.push(Request {
            request_id,
            ticket,
            change,
        }) {
            Ok(()) => Ok(ticket),
            Err(rtrb::PushError::Full(r)) => {
                self.offered.store(0, Ordering::Release);
                Err(r.change)
            }
        }
    }

    /// Withdraws the offer `ticket` if the RT thread has not claimed it:
    /// `true` if withdrawn (it will never be applied), `false` if the RT
    /// thread claimed it (its acknowledgement is on its way).
    pub fn withdraw(&mut self, ticket: u64) -> bool {
        self.offered
            .compare_exchange(ticket, 0, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
    }

    /// Hands a change to the RT thread and waits up to `timeout` for it to
    /// be applied; if it was not taken by then it is withdrawn (never
    /// applied later) and the answer is [`Submitted::Busy`]. Acknowledgements
    /// of other requests that come back meanwhile are dropped here (off the
    /// RT thread), as are withdrawn requests returned unapplied.
    pub fn submit(
        &mut self,
        request_id: u64,
        change: impl Into<Change>,
        timeout: Duration,
    ) -> Submitted {
        let Ok(ticket) = self.offer(request_id, change) else {
            return Submitted::Busy;
        };
        let deadline = Instant::now() + timeout;
        let mut withdrawal_failed = false;
        loop {
            while let Ok(applied) = self.applied.pop() {
                let (mine, seq) = (applied.ticket == ticket, applied.effective_seq);
                let was_applied = applied.was_applied();
                // The replaced excitation is dropped here, off the RT thread.
                drop(applied);
                if mine && was_applied {
                    return Submitted::Applied { effective_seq: seq };
                }
            }
            if self.applied.is_abandoned() {
                // The RT thread ended (a panic) without acknowledging it.
                return Submitted::RtGone;
            }
            if !withdrawal_failed && Instant::now() >= deadline {
                if self.withdraw(ticket) {
                    return Submitted::Busy;
                }
                // Claimed just now: it is being applied, its
                // acknowledgement follows at once.
                withdrawal_failed = true;
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }
}

impl RtEnd {
    /// Takes the next request if one is waiting and there is room to send
    /// its acknowledgement back (otherwise it stays queued: nothing is ever
    /// dropped on the RT thread). A request the control thread has withdrawn
    /// (answered Busy) is not returned: it goes back unapplied.
    #[inline]
    pub fn take(&mut self) -> Option<Request> {
        loop {
            if self.applied.slots() == 0 {
                return None;
            }
            let request = self.requests.pop().ok()?;
            if self
                .offered
                .compare_exchange(request.ticket, 0, Ordering::AcqRel, Ordering::Acquire)
                .is_ok()
            {
                return Some(request);
            }
            // Withdrawn: back to the control thread, whose memory it is.
            let _ = self.applied.push(Applied {
                request_id: request.request_id,
                ticket: request.ticket,
                effective_seq: Applied::WITHDRAWN,
                replaced: request.change,
            });
        }
    }

    /// Hands an event to the control thread; `false` if the ring is full (the
    /// event is dropped, never waited for).
    #[inline]
    pub fn send_event(&mut self, event: LoopEvent) -> bool {
        self.events.push(event).is_ok()
    }

    /// Sends an acknowledgement; room was checked by [`RtEnd::take`].
    #[inline]
    pub fn acknowledge(&mut self, applied: Applied) {
        // Room is guaranteed: `take` only returns a request when a slot is
        // free and only this thread pushes.
        let _ = self.applied.push(applied);
    }
}
