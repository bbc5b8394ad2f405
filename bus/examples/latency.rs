//! One-way publish → receive latency in one process with busy polling.
//!
//! 1. Same thread (robust against scheduling noise): publish one sample, busy-poll `receive`
//!    until it arrives; the time from before the publish to the received sample. Identical
//!    service settings for `RtIpc` and plain `ipc::Service`; the rounds are interleaved.
//! 2. Two threads (`--threads`): publisher thread publishes every 50 µs (the rt-loop's rate),
//!    subscriber thread busy-polls; also the cost of the publish call. Needs two idle cores.
//!
//! Variants: `RtIpc` (nanotrack's allocation-free flavour; raw and via `Bus`), plain
//! `ipc::Service` `loan_uninit` (one heap allocation per sample), blackboard write → read.
//!
//! `cargo run --release -p bus --example latency [samples] [--threads]`

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Barrier};
use std::thread;

use bus::iceoryx2::prelude::*;
use bus::iceoryx2::service::Service;
use bus::iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use bus::{Bus, Role, SensorSample, monotonic_ns};

const PERIOD_NS: u64 = 50_000;

fn spin_until(t: u64) {
    while monotonic_ns() < t {
        std::hint::spin_loop();
    }
}

fn stats(name: &str, what: &str, mut v: Vec<u64>) {
    v.sort_unstable();
    let q = |p: f64| v[((v.len() as f64 - 1.0) * p) as usize];
    println!(
        "{name:<28} {what:<13} n={:<7} p50={:>6} ns  p99={:>6} ns  p99.9={:>7} ns  max={:>8} ns",
        v.len(),
        q(0.5),
        q(0.99),
        q(0.999),
        v[v.len() - 1]
    );
}

/// Runs publisher and subscriber threads. `make_pub` returns a closure that publishes one
/// sample; `make_sub` one that polls and returns the `published_ns` of a new sample.
fn run<P, S>(name: &str, n: usize, make_pub: P, make_sub: S)
where
    P: FnOnce() -> Box<dyn FnMut(SensorSample)> + Send + 'static,
    S: FnOnce() -> Box<dyn FnMut() -> Option<SensorSample>> + Send + 'static,
{
    let ready = Arc::new(Barrier::new(2));
    let done = Arc::new(AtomicBool::new(false));
    let (r2, d2) = (ready.clone(), done.clone());
    let sub = thread::spawn(move || {
        let mut poll = make_sub();
        r2.wait();
        let mut lat = Vec::with_capacity(n);
        let mut last = 0;
        while !d2.load(Ordering::Relaxed) || lat.len() < n {
            if let Some(s) = poll() {
                let now = monotonic_ns();
                if s.seq != last {
                    last = s.seq;
                    lat.push(now - s.published_ns);
                }
            } else if d2.load(Ordering::Relaxed) {
                break;
            }
        }
        lat
    });
    let publ = thread::spawn(move || {
        let mut publish = make_pub();
        ready.wait();
        thread::sleep(std::time::Duration::from_millis(50));
        let mut cost = Vec::with_capacity(n);
        let mut next = monotonic_ns() + PERIOD_NS;
        for seq in 1..=n as u64 + 1000 {
            spin_until(next);
            next += PERIOD_NS;
            let t0 = monotonic_ns();
            publish(SensorSample {
                seq,
                published_ns: t0,
                ..Default::default()
            });
            if seq > 1000 {
                cost.push(monotonic_ns() - t0);
            }
        }
        thread::sleep(std::time::Duration::from_millis(20));
        done.store(true, Ordering::Relaxed);
        cost
    });
    let cost = publ.join().unwrap();
    let mut lat = sub.join().unwrap();
    let skip = lat.len().saturating_sub(n);
    lat.drain(..skip); // warm-up
    stats(name, "one-way", lat);
    stats(name, "publish call", cost);
}

/// A node of flavour `S` and the sensor service `name` on it without `Bus` (no contract
/// check, no limits beyond these): the same settings for every flavour compared.
fn plain_service<S: Service>(name: &str) -> (Node<S>, PubSubFactory<S, SensorSample, ()>) {
    let node = NodeBuilder::new().create::<S>().unwrap();
    let service = node
        .service_builder(&ServiceName::new(name).unwrap())
        .publish_subscribe::<SensorSample>()
        .history_size(0)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .unwrap();
    (node, service)
}

/// Same-thread publish → receive with identical settings for any service flavour.
fn same_thread<S: Service>(name: &str, rounds: usize, n: usize) -> Vec<u64> {
    let (_node, service) = plain_service::<S>(name);
    let tx = service
        .publisher_builder()
        .max_loaned_samples(2)
        .create()
        .unwrap();
    let rx = service.subscriber_builder().create().unwrap();
    let mut out = Vec::with_capacity(n);
    for seq in 0..(n + 1000 * rounds) as u64 {
        let t0 = monotonic_ns();
        let s = SensorSample {
            seq,
            published_ns: t0,
            ..Default::default()
        };
        tx.loan_uninit().unwrap().write_payload(s).send().unwrap();
        let got = loop {
            if let Some(r) = rx.receive().unwrap() {
                break r.seq;
            }
        };
        let t1 = monotonic_ns();
        debug_assert_eq!(got, seq);
        if seq >= 1000 {
            out.push(t1 - t0);
        }
        if out.len() == n {
            break;
        }
    }
    out
}

fn same_thread_bus(instance: &str, n: usize) -> Vec<u64> {
    let bus = Bus::open(instance, Role::Tool).unwrap();
    let tx = bus.sensor_publisher().unwrap();
    let rx = bus.sensor_subscriber().unwrap();
    let mut out = Vec::with_capacity(n);
    for seq in 0..(n + 1000) as u64 {
        let t0 = monotonic_ns();
        tx.publish(SensorSample {
            seq,
            published_ns: t0,
            ..Default::default()
        })
        .unwrap();
        while rx.receive().unwrap().is_none() {}
        let t1 = monotonic_ns();
        if seq >= 1000 {
            out.push(t1 - t0);
        }
    }
    out
}

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(100_000);
    let threads = std::env::args().any(|a| a == "--threads");
    let instance = format!("lat{}", std::process::id());
    bus::iceoryx2::prelude::set_log_level(LogLevel::Error);

    println!("same thread, publish + busy-poll receive, {n} samples per variant:");
    let rounds = 5;
    let (mut rt, mut plain) = (Vec::new(), Vec::new());
    for r in 0..rounds {
        rt.extend(same_thread::<bus::RtIpc>(
            &format!("nanotrack/{instance}/st-rt{r}"),
            1,
            n / rounds,
        ));
        plain.extend(same_thread::<ipc::Service>(
            &format!("nanotrack/{instance}/st-ipc{r}"),
            1,
            n / rounds,
        ));
    }
    stats("RtIpc (alloc-free)", "pub->recv", rt);
    stats("ipc::Service (allocates)", "pub->recv", plain);
    stats("RtIpc via Bus", "pub->recv", same_thread_bus(&instance, n));
    if !threads {
        return;
    }
    println!("two threads, one sample every 50 us:");

    {
        let (i1, i2) = (instance.clone(), instance.clone());
        run(
            "RtIpc Bus publish (alloc-free)",
            n,
            move || {
                let bus = Bus::open(&i1, Role::Io).unwrap();
                let tx = bus.sensor_publisher().unwrap();
                Box::new(move |s| {
                    let _ = &bus;
                    tx.publish(s).unwrap();
                })
            },
            move || {
                let bus = Bus::open(&i2, Role::RtLoop).unwrap();
                let rx = bus.sensor_subscriber().unwrap();
                Box::new(move || {
                    let _ = &bus;
                    rx.receive_latest().unwrap().map(|(s, _)| s)
                })
            },
        );
    }

    let plain = format!("nanotrack/{instance}/plain");
    let open_plain = plain_service::<ipc::Service>;
    {
        let (p1, p2) = (plain.clone(), plain.clone());
        run(
            "ipc::Service loan (allocates)",
            n,
            move || {
                let (node, service) = open_plain(&p1);
                let tx = service
                    .publisher_builder()
                    .max_loaned_samples(2)
                    .create()
                    .unwrap();
                Box::new(move |s| {
                    let _ = (&node, &service);
                    tx.loan_uninit().unwrap().write_payload(s).send().unwrap();
                })
            },
            move || {
                let (node, service) = open_plain(&p2);
                let rx = service.subscriber_builder().create().unwrap();
                Box::new(move || {
                    let _ = (&node, &service);
                    let mut latest = None;
                    while let Some(s) = rx.receive().unwrap() {
                        latest = Some(*s.payload());
                    }
                    latest
                })
            },
        );
    }

    let bb = format!("nanotrack/{instance}/blackboard");
    let creator_node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let _bb_service = creator_node
        .service_builder(&ServiceName::new(&bb).unwrap())
        .blackboard_creator::<u64>()
        .add::<SensorSample>(0, SensorSample::default())
        .create()
        .unwrap();
    {
        let (b1, b2) = (bb.clone(), bb.clone());
        run(
            "blackboard (ipc::Service)",
            n,
            move || {
                let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
                let service = node
                    .service_builder(&ServiceName::new(&b1).unwrap())
                    .blackboard_opener::<u64>()
                    .open()
                    .unwrap();
                let writer = service.writer_builder().create().unwrap();
                let entry = writer.entry::<SensorSample>(&0).unwrap();
                Box::new(move |s| {
                    let _ = (&node, &service, &writer);
                    entry.update_with_copy(s);
                })
            },
            move || {
                let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
                let service = node
                    .service_builder(&ServiceName::new(&b2).unwrap())
                    .blackboard_opener::<u64>()
                    .open()
                    .unwrap();
                let reader = service.reader_builder().create().unwrap();
                let entry = reader.entry::<SensorSample>(&0).unwrap();
                let mut last = entry.get();
                Box::new(move || {
                    let _ = (&node, &service, &reader);
                    if entry.is_up_to_date(&last) {
                        return None;
                    }
                    last = entry.get();
                    Some(*last)
                })
            },
        );
    }
}
