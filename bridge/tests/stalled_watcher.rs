//! A watcher that stops reading, on the wire (issue 18: "a slow or lost network costs the
//! bridge samples, counted and published"). A session opened with the bridge's
//! configuration ([`nanotrack_bridge::session_config`]) publishes through the bridge's
//! queue and publisher thread ([`OutQueue`], [`publish_all`], [`publisher`]: congestion
//! control `Block`), as the binary does; a watcher peer in this process stalls in its
//! callback on the first block. TCP's buffers and Zenoh's transmission queue fill, `put`
//! blocks, the bridge's queue fills, and every further block is dropped there, by the
//! bridge, where it is counted. Once the watcher reads again it receives exactly the
//! blocks the bridge did not drop, in order: nothing is lost uncounted inside Zenoh (with
//! congestion control `Drop` the blocks Zenoh drops are missing from what the watcher
//! receives and this test fails).

use std::sync::mpsc;
use std::time::{Duration, Instant};

mod common;

use common::{bridge_on_loopback, watcher};
use nanotrack_bridge::{Capacity, OutQueue, Stream, publish_all, publisher};
use zenoh::Wait;

/// Blocks offered: 600 of 32 KiB, 19 MB, far more than loopback TCP's buffers (a few MB
/// each way) and Zenoh's transmission queue (a few 64 KiB batches) hold.
const BLOCKS: u32 = 600;
const BLOCK_BYTES: usize = 32 * 1024;

/// The bridge's queue for this test: 8 blocks (the binary sizes it by `--queue-seconds`).
const QUEUE_BLOCKS: usize = 8;

/// How long the watcher stalls: well past the time the offers take (about 0.6 s), and
/// well short of Zenoh's `wait_before_close` (5 s), after which Zenoh would close the
/// watcher's link instead of waiting.
const STALL: Duration = Duration::from_millis(1500);

/// The block numbered `k`: its number in the first four bytes, then filler.
fn block(k: u32) -> Vec<u8> {
    let mut payload = vec![0xA5; BLOCK_BYTES];
    payload[..4].copy_from_slice(&k.to_le_bytes());
    payload
}

#[test]
fn a_stalled_watcher_costs_blocks_the_bridge_drops_and_counts_and_nothing_else() {
    let instance = "stall-test";
    let (keys, endpoint, bridge) = bridge_on_loopback(instance);
    let telemetry = publisher(&bridge, &keys.telemetry).expect("the telemetry publisher");

    let watcher = watcher(&endpoint);
    let (got_tx, got) = mpsc::channel::<u32>();
    let (release, released) = mpsc::channel::<()>();
    // (Zenoh's callbacks must be `Sync`.)
    let released = std::sync::Mutex::new(released);
    let mut stalled = false;
    watcher
        .declare_subscriber(keys.telemetry.clone())
        .callback_mut(move |sample| {
            let bytes = sample.payload().to_bytes();
            let _ = got_tx.send(u32::from_le_bytes(bytes[..4].try_into().unwrap()));
            if !stalled {
                stalled = true;
                let _ = released
                    .lock()
                    .unwrap()
                    .recv_timeout(Duration::from_secs(30));
            }
        })
        .background()
        .wait()
        .expect("the watcher's subscriber");

    // The link is up and the watcher's interest known to the bridge's session.
    let started = Instant::now();
    while !telemetry.matching_status().wait().unwrap().matching() {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the watcher's subscriber did not reach the bridge's session within 10 s"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let queue = OutQueue::new(Capacity {
        status: 2,
        events: 2,
        telemetry: QUEUE_BLOCKS,
        timing: 2,
    });
    std::thread::scope(|s| {
        s.spawn(|| {
            publish_all(&queue, |_, payload| telemetry.put(payload).wait());
        });
        // Block 0 reaches the watcher, which stalls on it.
        assert_eq!(queue.offer([(Stream::Telemetry, block(0))]), 0);
        let first = got
            .recv_timeout(Duration::from_secs(10))
            .expect("block 0 within 10 s");
        assert_eq!(first, 0);
        let stalled_at = Instant::now();

        // The intake's side: one block a millisecond, never waiting; which ones the queue
        // refused is known from what `offer` returns.
        let mut dropped = Vec::new();
        for k in 1..=BLOCKS {
            if queue.offer([(Stream::Telemetry, block(k))]) == 1 {
                dropped.push(k);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        std::thread::sleep(STALL.saturating_sub(stalled_at.elapsed()));
        release.send(()).unwrap();
        queue.close();
        // (The publisher ends once everything queued is out.)
        let counts = loop {
            let c = queue.counts(Stream::Telemetry);
            if c.published + c.put_errors == c.queued {
                break c;
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let offered = u64::from(BLOCKS) + 1;
        assert_eq!(counts.put_errors, 0, "{counts:?}");
        assert_eq!(counts.queued + counts.dropped, offered, "{counts:?}");
        assert_eq!(counts.dropped, dropped.len() as u64, "{counts:?}");
        assert!(
            counts.dropped > u64::from(BLOCKS) / 2,
            "the stalled watcher made the bridge drop most blocks: {counts:?}"
        );

        // Everything published after block 0 arrives, in order: every block the queue took.
        let expected: Vec<u32> = (1..=BLOCKS).filter(|k| !dropped.contains(k)).collect();
        let mut received = Vec::new();
        while received.len() < expected.len() {
            match got.recv_timeout(Duration::from_secs(10)) {
                Ok(k) => received.push(k),
                Err(_) => break,
            }
        }
        assert_eq!(
            received.len(),
            expected.len(),
            "the watcher received {} of the {} blocks published after the first ({counts:?})",
            received.len(),
            expected.len()
        );
        assert_eq!(received, expected);
        println!(
            "{offered} blocks offered, {} published, {} dropped at the bridge's queue \
             ({QUEUE_BLOCKS} places) while the watcher stalled {STALL:?}",
            counts.published, counts.dropped
        );
    });
    watcher.close().wait().unwrap();
    bridge.close().wait().unwrap();
}
