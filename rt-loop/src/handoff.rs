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

use bus::LoopEvent;
use control::loop_controller::ModeChange;

/// A request on its way to the RT thread.
#[derive(Debug)]
pub struct Request {
    /// Client's id, echoed in the acknowledgement.
    pub request_id: u64,
    /// What to switch to.
    pub change: ModeChange,
}

/// The RT thread's acknowledgement; carries the replaced change back.
#[derive(Debug)]
pub struct Applied {
    /// Echo of [`Request::request_id`].
    pub request_id: u64,
    /// The sensor sample at which the change took effect (the first sample
    /// computed with it).
    pub effective_seq: u64,
    /// The change it replaced (dropped by the control thread).
    pub replaced: ModeChange,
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
}

/// Creates both ends (allocates the rings: start-up only).
pub fn channel() -> (ControlEnd, RtEnd) {
    let (req_tx, req_rx) = rtrb::RingBuffer::new(CAPACITY);
    let (ack_tx, ack_rx) = rtrb::RingBuffer::new(CAPACITY);
    let (event_tx, event_rx) = rtrb::RingBuffer::new(EVENT_CAPACITY);
    (
        ControlEnd {
            requests: req_tx,
            applied: ack_rx,
            events: event_rx,
        },
        RtEnd {
            requests: req_rx,
            applied: ack_tx,
            events: event_tx,
        },
    )
}

impl RtEnd {
    /// Takes the next request if one is waiting and there is room to send
    /// its acknowledgement back (otherwise it stays queued: nothing is ever
    /// dropped on the RT thread).
    #[inline]
    pub fn take(&mut self) -> Option<Request> {
        if self.applied.slots() == 0 {
            return None;
        }
        self.requests.pop().ok()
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
