//! Heap allocations on the publishing / receiving thread, counted with the thread-local counting
//! global allocator of `testkit`.
//!
//! * `plain_ipc_loan_allocates_once_per_sample` proves the counter works: iceoryx2 0.10.0's
//!   `ipc::Service` allocates once per loan (the `Rc::new` in `ChunkMutSharedState::new`).
//! * `rt_ipc_cycle_is_allocation_free` proves the path the real-time thread uses
//!   (`bus::RtIpc` ports via `Bus`, the next chunk loaned ahead after each publish) makes 0
//!   allocations over 100 000 iterations.

use bus::iceoryx2::prelude::*;
use bus::{ActuatorCommand, Bus, Mode, ModeRequest, ModeResponse, Role, SensorSample};
use bus::{CommandFlags, TelemetryFlags};
use bus::{RtLoopStatus, TelemetryBatch, TelemetrySample};
use testkit::alloc::CountingAllocator;
use testkit::unique_instance;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator::new();

/// The allocations (`alloc`, `alloc_zeroed`, `realloc`) `f` makes on this thread.
fn count_allocations<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let (r, stats) = testkit::alloc::count_allocations(f);
    (r, stats.allocations)
}

const ITERATIONS: u64 = 100_000;

#[test]
fn counter_counts_only_this_thread() {
    const N: usize = 1000;
    // exactly what this thread allocates is counted
    let ((), n) = count_allocations(|| {
        for i in 0..N {
            std::hint::black_box(Box::new(i));
        }
    });
    assert_eq!(n, N as u64, "{N} boxes on this thread");
    let ((), n) = count_allocations(|| {
        std::hint::black_box(1 + 1);
    });
    assert_eq!(n, 0);
    // another thread's allocations are not: spawning a thread that
    // allocates N boxes counts what spawning one that allocates nothing
    // counts (the spawn machinery on this thread), while that thread itself
    // counts its N
    let spawn = |boxes: usize| {
        count_allocations(|| {
            std::thread::spawn(move || {
                count_allocations(|| {
                    for i in 0..boxes {
                        std::hint::black_box(Box::new(i));
                    }
                })
                .1
            })
            .join()
            .expect("the allocating thread panicked")
        })
    };
    let (other_idle, here_idle) = spawn(0);
    let (other_busy, here_busy) = spawn(N);
    println!(
        "spawn + join: {here_idle} allocations here (other thread: {other_idle}), \
         {here_busy} with {other_busy} on the other thread"
    );
    assert_eq!((other_idle, other_busy), (0, N as u64));
    assert!(
        here_idle >= 1,
        "spawning allocates on this thread: {here_idle}"
    );
    assert_eq!(
        here_busy, here_idle,
        "the other thread's {N} boxes were counted here"
    );
}

#[test]
fn plain_ipc_loan_allocates_once_per_sample() {
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let name = format!("nanotrack/{}/plain-loan", unique_instance("pl"));
    let service = node
        .service_builder(&ServiceName::new(&name).unwrap())
        .publish_subscribe::<SensorSample>()
        .history_size(0)
        .subscriber_max_buffer_size(2)
        .enable_safe_overflow(true)
        .create()
        .unwrap();
    let publisher = service
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .unwrap();
    let subscriber = service.subscriber_builder().create().unwrap();
    let cycle = |seq: u64| {
        let sample = publisher.loan_uninit().unwrap();
        sample
            .write_payload(SensorSample {
                seq,
                ..Default::default()
            })
            .send()
            .unwrap();
        let got = subscriber.receive().unwrap().unwrap();
        assert_eq!(got.seq, seq);
    };
    for seq in 0..100 {
        cycle(seq);
    }
    const N: u64 = 10_000;
    let ((), allocs) = count_allocations(|| {
        for seq in 0..N {
            cycle(seq);
        }
    });
    println!("ipc::Service loan_uninit+send+receive: {allocs} allocations / {N} cycles");
    assert!(
        allocs >= N,
        "expected >= 1 allocation per loan, got {allocs} for {N}"
    );

    // send_copy goes through loan_uninit as well
    let ((), allocs) = count_allocations(|| {
        for seq in 0..N {
            publisher
                .send_copy(SensorSample {
                    seq,
                    ..Default::default()
                })
                .unwrap();
            subscriber.receive().unwrap().unwrap();
        }
    });
    assert!(allocs >= N, "send_copy: {allocs} for {N}");

    // receive alone does not allocate
    let ((), allocs) = count_allocations(|| {
        for _ in 0..N {
            assert!(subscriber.receive().unwrap().is_none());
        }
    });
    assert_eq!(allocs, 0);
}

/// One 50 µs cycle of the real-time thread, with every port it uses:
/// receive sensor, publish command, batch telemetry (published every 20 cycles to a
/// subscriber that never reads, so the overflow path runs), status every 2000 cycles.
/// The I/O side (sensor publisher, command subscriber) is driven on the same thread.
#[test]
fn rt_ipc_cycle_is_allocation_free() {
    let instance = unique_instance("af");
    let io = Bus::open(&instance, Role::Io).unwrap();
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let sensor_pub = io.sensor_publisher().unwrap();
    let command_sub = io.command_subscriber().unwrap();
    let sensor_sub = rt.sensor_subscriber().unwrap();
    let command_pub = rt.command_publisher().unwrap();
    let telemetry_pub = rt.telemetry_publisher().unwrap();
    let status_pub = rt.rt_status_publisher().unwrap();
    let analyzer = Bus::open(&instance, Role::Analyzer).unwrap();
    let telemetry_sub = analyzer.telemetry_subscriber().unwrap(); // never read: overflow

    let mut batch = TelemetryBatch::default();
    let mut status = RtLoopStatus::default();
    let mut cycle = |seq: u64| {
        let now = bus::monotonic_ns();
        sensor_pub
            .publish(SensorSample {
                seq,
                sample_time_ns: now,
                published_ns: now,
                distance_um: seq as f64 * 1e-3,
                ..Default::default()
            })
            .unwrap();
        // As plant-sim and rt-loop do: the next publish's chunk loaned right after this one.
        sensor_pub.loan_ahead().unwrap();
        let (s, _skipped) = sensor_sub.receive_latest().unwrap().unwrap();
        assert_eq!(s.seq, seq);
        let cmd = ActuatorCommand {
            answers_seq: s.seq,
            sample_time_ns: s.sample_time_ns,
            published_ns: bus::monotonic_ns(),
            current_a: -s.distance_um,
            flags: CommandFlags::empty(),
            mode: Mode::Track.into(),
        };
        command_pub.publish(cmd).unwrap();
        command_pub.loan_ahead().unwrap();
        batch.push(TelemetrySample {
            seq: s.seq,
            time_ns: s.sample_time_ns,
            measurement_um: s.distance_um,
            command_a: cmd.current_a,
            excitation_um: 0.0,
            mode: cmd.mode,
            flags: TelemetryFlags::from_bits_retain(0),
        });
        if batch.is_full() {
            telemetry_pub.publish(batch).unwrap();
            batch.count = 0;
        }
        if seq.is_multiple_of(2000) {
            status.status_seq += 1;
            status.cycles = seq;
            status.last_seq = seq;
            status_pub.publish(status).unwrap();
        }
        let (c, _) = command_sub.receive_latest().unwrap().unwrap();
        assert_eq!(c.answers_seq, seq);
    };

    // start-up: the first loans of each port fill the per-thread block cache
    for seq in 1..=1000 {
        cycle(seq);
    }
    let ((), allocs) = count_allocations(|| {
        for seq in 1001..=1000 + ITERATIONS {
            cycle(seq);
        }
    });
    println!("RtIpc full cycle: {allocs} allocations / {ITERATIONS} cycles");
    assert_eq!(allocs, 0, "{allocs} allocations in {ITERATIONS} cycles");

    // the analyzer did not read: it holds the newest 1000 batches, the rest was overwritten
    let mut n = 0;
    let mut last = 0;
    telemetry_sub
        .drain(|b| {
            n += 1;
            last = b.first_seq;
        })
        .unwrap();
    assert_eq!(n, bus::QOS_TELEMETRY.buffer);
    assert_eq!(last + 19, 1000 + ITERATIONS);
}

/// The rt-loop polls the mode server every cycle. Polling with nothing pending must not
/// allocate. Serving a request makes exactly one allocation in iceoryx2 0.10.0, which no
/// service flavour can avoid: `Server::receive()` creates the `ActiveRequest` with a hard-coded
/// `Arc::new(AtomicUsize::new(0))` (`iceoryx2-0.10.0/src/port/server.rs` line 648). The response
/// loan + send (through `RtIpc`'s recycled policy) does not allocate. Mode requests are rare
/// operator actions, not per-cycle traffic; see README.
#[test]
fn rt_ipc_mode_server_poll_is_allocation_free_and_serving_costs_one() {
    let instance = unique_instance("ms");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let sup = Bus::open(&instance, Role::Supervisor).unwrap();
    let server = rt.mode_server().unwrap();
    let client = sup.mode_client().unwrap();

    let serve = |seq: u64| -> usize {
        let mut served = 0;
        while let Some(req) = server.receive().unwrap() {
            let r = *req.payload();
            let resp = ModeResponse::accepted(r.request_id, seq, Mode::Track);
            req.loan_uninit()
                .unwrap()
                .write_payload(resp)
                .send()
                .unwrap();
            served += 1;
        }
        served
    };

    let mut total = 0;
    let mut allocs = 0;
    for round in 0..2_000u64 {
        let pending = client
            .send_copy(ModeRequest::new(round).with_mode(Mode::Track))
            .unwrap();
        let (served, n) = count_allocations(|| serve(round));
        assert_eq!(served, 1);
        if round >= 10 {
            allocs += n;
            total += 1;
        }
        let resp = pending.receive().unwrap().unwrap();
        assert_eq!(resp.request_id, round);
        assert_eq!(resp.effective_seq, round);
    }
    println!("RtIpc mode server: {allocs} allocations / {total} requests served");
    assert_eq!(
        allocs, total,
        "expected exactly the ActiveRequest Arc per request"
    );

    let (served, allocs) = count_allocations(|| (0..ITERATIONS).map(serve).sum::<usize>());
    assert_eq!(served, 0);
    assert_eq!(allocs, 0, "polling an idle mode server allocated");
}

/// Evaluated alternative: the blackboard. Its write (`update_with_copy`) and read (`get`,
/// `is_up_to_date`) paths are allocation-free even with plain `ipc::Service`.
#[test]
fn blackboard_write_and_read_are_allocation_free() {
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let name = format!("nanotrack/{}/bb", unique_instance("bb"));
    let service = node
        .service_builder(&ServiceName::new(&name).unwrap())
        .blackboard_creator::<u64>()
        .add::<SensorSample>(0, SensorSample::default())
        .create()
        .unwrap();
    let writer = service.writer_builder().create().unwrap();
    let reader = service.reader_builder().create().unwrap();
    let w = writer.entry::<SensorSample>(&0).unwrap();
    let r = reader.entry::<SensorSample>(&0).unwrap();
    let mut last = r.get();
    let ((), allocs) = count_allocations(|| {
        for seq in 1..=ITERATIONS {
            w.update_with_copy(SensorSample {
                seq,
                ..Default::default()
            });
            assert!(!r.is_up_to_date(&last), "reader must see a new value");
            last = r.get();
            assert_eq!(last.seq, seq);
            assert!(r.is_up_to_date(&last));
        }
    });
    assert_eq!(allocs, 0);
}

/// Known limitation, documented here so a change in iceoryx2 is noticed: when a subscriber
/// joins, the publisher sets up the new connection (maps shared memory, allocates) inside its
/// next `publish`/`loan`. After that one call, publishing is allocation-free again.
#[test]
fn a_joining_subscriber_costs_the_next_publish_some_allocations() {
    let instance = unique_instance("jn");
    let rt = Bus::open(&instance, Role::RtLoop).unwrap();
    let tx = rt.telemetry_publisher().unwrap();
    for _ in 0..100 {
        tx.publish(TelemetryBatch::default()).unwrap();
    }
    let analyzer = Bus::open(&instance, Role::Analyzer).unwrap();
    let rx = analyzer.telemetry_subscriber().unwrap();
    let (reached, join_allocs) =
        count_allocations(|| tx.publish(TelemetryBatch::default()).unwrap());
    assert_eq!(reached, 1);
    let ((), steady) = count_allocations(|| {
        for _ in 0..1000 {
            tx.publish(TelemetryBatch::default()).unwrap();
        }
    });
    println!("publish after a subscriber joined: {join_allocs} allocations; then {steady} in 1000");
    assert!(join_allocs > 0);
    assert_eq!(steady, 0);
    // 1001 batches sent since joining, the queue keeps the newest 1000
    assert_eq!(rx.drain(|_| {}).unwrap(), bus::QOS_TELEMETRY.buffer);
}
