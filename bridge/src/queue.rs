//! The bridge's own bounded queue between its iceoryx2 intake and its publisher thread
//! (issue 18: "a slow or lost network costs the bridge samples, counted and published").
//!
//! Zenoh's publishers run with congestion control `Block`, so a slow network makes `put`
//! wait instead of dropping the message inside Zenoh, where nothing would count it
//! (docs/zenoh.md, "What is counted"). The waiting is done by one publisher thread; the
//! intake thread only hands its messages to this queue, which never waits for the
//! publisher: a message that finds its key's queue full is refused, and counted as
//! dropped for that key. So a message the bridge does not get out is one the bridge
//! itself dropped, here, and the counts in `status` (`bridge.keys`) are exact.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};

use serde_json::{Value, json};

/// One of the bridge's four message streams, one per key under `nanotrack/<instance>/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stream {
    /// `status`: the supervisor's status JSON with the bridge's counters.
    Status,
    /// `events`: loop events and miss bursts.
    Events,
    /// `telemetry`: decimated blocks.
    Telemetry,
    /// `timing`: percentiles per heartbeat interval.
    Timing,
}

impl Stream {
    /// Every stream, in the order the publisher serves them when several wait: events
    /// first (rare, and a trip is what a watcher most needs), then status, timing, and
    /// the telemetry blocks, which are most of the traffic.
    pub const ALL: [Stream; 4] = [
        Stream::Events,
        Stream::Status,
        Stream::Timing,
        Stream::Telemetry,
    ];

    /// The last part of the stream's key (`nanotrack/<instance>/<name>`).
    pub fn name(self) -> &'static str {
        match self {
            Stream::Status => "status",
            Stream::Events => "events",
            Stream::Telemetry => "telemetry",
            Stream::Timing => "timing",
        }
    }

    /// The stream's place in [`Stream::ALL`] (and in the queue's arrays).
    fn index(self) -> usize {
        match self {
            Stream::Events => 0,
            Stream::Status => 1,
            Stream::Timing => 2,
            Stream::Telemetry => 3,
        }
    }
}

/// What happened to one stream's messages so far.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamCounts {
    /// Messages the queue took.
    pub queued: u64,
    /// Messages the queue refused because the stream's queue was full (or still held
    /// when the bridge stopped): the bridge's own loss, the one a slow network causes.
    pub dropped: u64,
    /// Messages Zenoh took (`put` returned `Ok`).
    pub published: u64,
    /// Messages `put` returned an error for (a closed session or publisher).
    pub put_errors: u64,
}

/// How many messages each stream's queue holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Capacity {
    /// `status` messages.
    pub status: usize,
    /// `events` messages.
    pub events: usize,
    /// `telemetry` blocks.
    pub telemetry: usize,
    /// `timing` messages.
    pub timing: usize,
}

/// The fewest messages a stream's queue holds, whatever the rates: one being published
/// and one waiting, so that a network that only hiccups loses nothing.
pub const MIN_CAPACITY: usize = 2;

impl Capacity {
    /// Room for `seconds` of each stream at its rate: `telemetry_hz` blocks, `status_hz`
    /// statuses and `timing_hz` timing messages per second, [`MIN_CAPACITY`] at least.
    /// Events come in bursts, not at a rate: they get [`MIN_CAPACITY`] here, and their
    /// room from [`Capacity::at_least`].
    pub fn for_seconds(seconds: f64, telemetry_hz: f64, status_hz: f64, timing_hz: f64) -> Self {
        let room = |hz: f64| ((seconds * hz).ceil() as usize).max(MIN_CAPACITY);
        Self {
            status: room(status_hz),
            events: MIN_CAPACITY,
            telemetry: room(telemetry_hz),
            timing: room(timing_hz),
        }
    }

    /// Each stream's room raised to `floor`'s where that is larger. The bridge's floor is
    /// what one poll can bring from the bus, so that a poll's messages always fit behind
    /// an idle publisher and the queue drops only when the network has not taken the
    /// messages before them.
    pub fn at_least(self, floor: Capacity) -> Self {
        Self {
            status: self.status.max(floor.status),
            events: self.events.max(floor.events),
            telemetry: self.telemetry.max(floor.telemetry),
            timing: self.timing.max(floor.timing),
        }
    }

    fn of(&self, stream: Stream) -> usize {
        match stream {
            Stream::Status => self.status,
            Stream::Events => self.events,
            Stream::Telemetry => self.telemetry,
            Stream::Timing => self.timing,
        }
    }
}

#[derive(Debug)]
struct State {
    waiting: [VecDeque<Vec<u8>>; 4],
    counts: [StreamCounts; 4],
    closed: bool,
}

/// The bounded queue: many messages in at once from the intake, one out at a time to the
/// publisher. Its lock is held only to move payloads in or out, never across a `put`.
#[derive(Debug)]
pub struct OutQueue {
    capacity: Capacity,
    state: Mutex<State>,
    ready: Condvar,
}

impl OutQueue {
    /// An empty queue of `capacity`.
    pub fn new(capacity: Capacity) -> Self {
        let room = |s: Stream| VecDeque::with_capacity(capacity.of(s));
        Self {
            capacity,
            state: Mutex::new(State {
                waiting: Stream::ALL.map(room),
                counts: [StreamCounts::default(); 4],
                closed: false,
            }),
            ready: Condvar::new(),
        }
    }

    /// The queue's capacity.
    pub fn capacity(&self) -> Capacity {
        self.capacity
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A publisher that panicked left counts that are still counts.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Hands over one poll's messages and wakes the publisher once for all of them (one
    /// wake-up per poll, not per message: the bridge shares its cores with the loops).
    /// Never waits for the publisher: a message whose stream's queue is full is refused
    /// and counted as dropped, as is everything offered after [`OutQueue::close`]. Returns
    /// how many were dropped.
    pub fn offer(&self, messages: impl IntoIterator<Item = (Stream, Vec<u8>)>) -> u64 {
        let mut dropped = 0;
        let mut any = false;
        {
            let mut state = self.lock();
            for (stream, payload) in messages {
                let i = stream.index();
                if state.closed || state.waiting[i].len() >= self.capacity.of(stream) {
                    state.counts[i].dropped += 1;
                    dropped += 1;
                } else {
                    state.waiting[i].push_back(payload);
                    state.counts[i].queued += 1;
                    any = true;
                }
            }
        }
        if any {
            self.ready.notify_one();
        }
        dropped
    }

    /// The next message to publish (in [`Stream::ALL`]'s order), waiting for one; `None`
    /// once the queue is closed and empty.
    pub fn take(&self) -> Option<(Stream, Vec<u8>)> {
        let mut state = self.lock();
        loop {
            for stream in Stream::ALL {
                if let Some(payload) = state.waiting[stream.index()].pop_front() {
                    return Some((stream, payload));
                }
            }
            if state.closed {
                return None;
            }
            state = self.ready.wait(state).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// Counts the outcome of a [`OutQueue::take`]n message's `put`.
    pub fn sent(&self, stream: Stream, ok: bool) {
        let mut state = self.lock();
        let counts = &mut state.counts[stream.index()];
        if ok {
            counts.published += 1;
        } else {
            counts.put_errors += 1;
        }
    }

    /// No more messages: the publisher publishes what waits and then ends
    /// ([`OutQueue::take`] returns `None`); later offers are dropped.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Closes the queue and drops what still waits, counting it (the bridge stops and the
    /// network has not taken it in time); returns how many were dropped.
    pub fn discard(&self) -> u64 {
        let mut state = self.lock();
        state.closed = true;
        let mut dropped = 0;
        for stream in Stream::ALL {
            let i = stream.index();
            let n = state.waiting[i].len() as u64;
            state.waiting[i].clear();
            state.counts[i].dropped += n;
            dropped += n;
        }
        drop(state);
        self.ready.notify_all();
        dropped
    }

    /// The counts of `stream`.
    pub fn counts(&self, stream: Stream) -> StreamCounts {
        self.lock().counts[stream.index()]
    }

    /// Every stream's counts, its capacity and how many of its messages wait now, as the
    /// `status` message's `bridge.keys` (docs/zenoh.md):
    /// `{"<key>": {"capacity", "waiting", "queued", "dropped", "published", "put_errors"}}`.
    pub fn counts_json(&self) -> Value {
        let state = self.lock();
        let mut keys = serde_json::Map::new();
        for stream in Stream::ALL {
            let i = stream.index();
            let c = state.counts[i];
            keys.insert(
                stream.name().to_owned(),
                json!({
                    "capacity": self.capacity.of(stream),
                    "waiting": state.waiting[i].len(),
                    "queued": c.queued,
                    "dropped": c.dropped,
                    "published": c.published,
                    "put_errors": c.put_errors,
                }),
            );
        }
        Value::Object(keys)
    }
}

/// The publisher thread's loop: takes each message and hands it to `put` (which may block
/// on a slow network: the intake does not wait for it, the queue fills and drops), counts
/// the outcome, and ends when the queue is closed and empty.
pub fn publish_all<E>(queue: &OutQueue, mut put: impl FnMut(Stream, Vec<u8>) -> Result<(), E>) {
    while let Some((stream, payload)) = queue.take() {
        let ok = put(stream, payload).is_ok();
        queue.sent(stream, ok);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;
    use std::time::Duration;

    fn capacity() -> Capacity {
        Capacity {
            status: 3,
            events: 4,
            telemetry: 5,
            timing: 2,
        }
    }

    /// The payload of the `k`-th message of `stream`, to tell which messages got out.
    fn payload(stream: Stream, k: u64) -> Vec<u8> {
        format!("{}-{k}", stream.name()).into_bytes()
    }

    /// A publisher that stalls on its first message (the network does not take it) until
    /// released: the intake goes on offering, and every message beyond the one in the
    /// publisher's hands and the queue's room is dropped at the queue and counted for its
    /// key, exactly; once released, everything the queue took gets out, in order.
    #[test]
    fn a_stalled_publisher_makes_the_queue_drop_and_count_exactly_per_key() {
        let queue = OutQueue::new(capacity());
        let (took_tx, took_rx) = mpsc::channel::<(Stream, Vec<u8>)>();
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let offered: [(Stream, u64); 4] = [
            (Stream::Status, 10),
            (Stream::Events, 7),
            (Stream::Telemetry, 100),
            (Stream::Timing, 2),
        ];
        let queue_ref = &queue;
        std::thread::scope(|s| {
            s.spawn(move || {
                let mut stalled = false;
                publish_all(queue_ref, |stream, payload| {
                    took_tx.send((stream, payload)).unwrap();
                    if !stalled {
                        stalled = true;
                        release_rx.recv().unwrap();
                    }
                    Ok::<(), ()>(())
                });
            });
            // The first telemetry block goes to the publisher, which stalls on it.
            assert_eq!(
                queue.offer([(Stream::Telemetry, payload(Stream::Telemetry, 0))]),
                0
            );
            let (stream, first) = took_rx.recv_timeout(Duration::from_secs(5)).unwrap();
            assert_eq!(
                (stream, &first),
                (Stream::Telemetry, &payload(Stream::Telemetry, 0))
            );
            // Then the rest, in polls of one message per stream, as the intake would.
            let mut next = offered.map(|(stream, _)| u64::from(stream == Stream::Telemetry));
            let mut dropped = 0;
            loop {
                let poll: Vec<(Stream, Vec<u8>)> = offered
                    .iter()
                    .zip(next.iter_mut())
                    .filter(|((_, n), k)| **k < *n)
                    .map(|((stream, _), k)| {
                        *k += 1;
                        (*stream, payload(*stream, *k - 1))
                    })
                    .collect();
                if poll.is_empty() {
                    break;
                }
                dropped += queue.offer(poll);
            }
            // Nothing more got out while the publisher stalled.
            assert!(took_rx.try_recv().is_err());
            let json = queue.counts_json();
            for (stream, n) in offered {
                let room = queue.capacity().of(stream) as u64;
                let in_hands = u64::from(stream == Stream::Telemetry);
                let c = queue.counts(stream);
                assert_eq!(c.queued, n.min(room + in_hands), "{stream:?}");
                assert_eq!(c.dropped, n - c.queued, "{stream:?}");
                assert_eq!(c.published, 0, "{stream:?}");
                assert_eq!(json[stream.name()]["dropped"], c.dropped, "{json}");
                assert_eq!(
                    json[stream.name()]["waiting"],
                    room.min(n - in_hands),
                    "{json}"
                );
            }
            // 10 statuses in 3 places, 7 events in 4, 100 blocks in 5 plus the one
            // published, 2 timing in 2: 7 + 3 + 94 + 0 dropped.
            assert_eq!(dropped, 7 + 3 + 94);
            release_tx.send(()).unwrap();
            // Everything the queue took gets out: the first messages of each stream, in
            // order (a full queue refuses the newest).
            let mut got: Vec<(Stream, Vec<u8>)> = vec![(stream, first)];
            while got.len() < 1 + 3 + 4 + 5 + 2 {
                got.push(took_rx.recv_timeout(Duration::from_secs(5)).unwrap());
            }
            for (stream, n) in offered {
                let mine: Vec<Vec<u8>> = got
                    .iter()
                    .filter(|(s, _)| *s == stream)
                    .map(|(_, p)| p.clone())
                    .collect();
                let expected: Vec<Vec<u8>> = (0..queue.counts(stream).queued)
                    .map(|k| payload(stream, k))
                    .collect();
                assert_eq!(mine, expected, "{stream:?} of {n}");
            }
            queue.close();
        });
        for (stream, n) in offered {
            let c = queue.counts(stream);
            assert_eq!(c.published, c.queued, "{stream:?}");
            assert_eq!(c.published + c.dropped, n, "{stream:?}");
            assert_eq!(c.put_errors, 0);
        }
        // Closed: an offer is dropped and counted.
        assert_eq!(queue.offer([(Stream::Status, Vec::new())]), 1);
        assert_eq!(queue.counts(Stream::Status).dropped, 8);
    }

    /// When several streams wait, events go first and telemetry last; a put that fails is
    /// counted as a put error, not as published.
    #[test]
    fn the_publisher_serves_events_first_and_counts_put_errors() {
        let queue = OutQueue::new(capacity());
        queue.offer([
            (Stream::Telemetry, b"block".to_vec()),
            (Stream::Timing, b"timing".to_vec()),
            (Stream::Status, b"status".to_vec()),
            (Stream::Events, b"trip".to_vec()),
        ]);
        queue.close();
        let mut order = Vec::new();
        publish_all(&queue, |stream, _| {
            order.push(stream);
            if stream == Stream::Timing {
                Err("closed")
            } else {
                Ok(())
            }
        });
        assert_eq!(order, Stream::ALL);
        assert_eq!(queue.counts(Stream::Timing).put_errors, 1);
        assert_eq!(queue.counts(Stream::Timing).published, 0);
        assert_eq!(queue.counts(Stream::Events).published, 1);
    }

    /// At the bridge's stop, what the network did not take in time is dropped and counted.
    #[test]
    fn discarding_counts_what_still_waits_as_dropped() {
        let queue = OutQueue::new(capacity());
        queue.offer((0..3).map(|k| (Stream::Telemetry, payload(Stream::Telemetry, k))));
        queue.offer([(Stream::Events, Vec::new())]);
        assert_eq!(queue.discard(), 4);
        assert_eq!(queue.counts(Stream::Telemetry).dropped, 3);
        assert_eq!(queue.counts(Stream::Events).dropped, 1);
        assert_eq!(queue.take(), None);
    }

    #[test]
    fn the_capacity_holds_the_given_seconds_of_each_stream() {
        // 1 kHz in blocks of 50: 20 blocks/s; status 2 Hz; timing 10 Hz; 2 s.
        let c = Capacity::for_seconds(2.0, 20.0, 2.0, 10.0);
        assert_eq!(
            c,
            Capacity {
                status: 4,
                events: MIN_CAPACITY,
                telemetry: 40,
                timing: 20,
            }
        );
        let c = Capacity::for_seconds(0.1, 1.0, 1.0, 10.0);
        assert_eq!(
            (c.status, c.telemetry, c.timing),
            (MIN_CAPACITY, MIN_CAPACITY, MIN_CAPACITY)
        );
        // A floor raises only what lies below it.
        let floor = Capacity {
            status: 1,
            events: 1028,
            telemetry: 21,
            timing: 4,
        };
        assert_eq!(
            c.at_least(floor),
            Capacity {
                status: MIN_CAPACITY,
                events: 1028,
                telemetry: 21,
                timing: 4,
            }
        );
    }
}
