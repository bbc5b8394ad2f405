//! The bridge's access control, on the wire (issue 18: "read-only ... Zenoh's access
//! control"). A session opened with [`nanotrack_bridge::session_config`], the function the
//! binary opens its session with, listens on a free loopback port; a second, plain peer
//! session in this process connects to it, as a watcher elsewhere would. The watcher sees
//! the bridge's puts under `nanotrack/<instance>/`, and nothing the access control denies
//! gets through: a put of the bridge's session outside its instance, a put from the
//! watcher towards a subscriber declared on the bridge's session, and a query towards a
//! queryable declared there. The bridge itself declares neither; they stand for what a
//! mistake in the bridge (or a session configured without the access control) would
//! expose, which is why removing the access control fails this test.

use std::sync::mpsc;
use std::time::{Duration, Instant};

mod common;

use common::{bridge_on_loopback, watcher};
use nanotrack_bridge::publisher;
use zenoh::Wait;

/// How long what is allowed may take to arrive, and how long what is denied is waited
/// for once the link is known to carry the allowed: loopback delivers in well under a
/// millisecond, so a second is ample for both and keeps the test short.
const ARRIVE: Duration = Duration::from_secs(5);
const DENIED_WINDOW: Duration = Duration::from_secs(1);

/// Every sample of `key_expr` that reaches `session` from the network (not the
/// session's own puts, which Zenoh delivers locally without any access control), as
/// (key, payload text), through an unbounded channel (the callback never blocks Zenoh).
fn collect(session: &zenoh::Session, key_expr: &str) -> mpsc::Receiver<(String, String)> {
    let (tx, rx) = mpsc::channel();
    session
        .declare_subscriber(key_expr.to_owned())
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |sample| {
            let _ = tx.send((
                sample.key_expr().as_str().to_owned(),
                String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned(),
            ));
        })
        .background()
        .wait()
        .expect("a subscriber");
    rx
}

#[test]
fn the_access_control_lets_out_the_instances_puts_and_nothing_else_in_or_out() {
    let instance = "acl-test";
    let (keys, endpoint, bridge) = bridge_on_loopback(instance);

    // What the bridge's session must never take from the network: a subscriber on a key
    // a watcher might put to (a command key, were there one) and a queryable of its
    // instance.
    let bridge_in = collect(&bridge, &format!("nanotrack/{instance}/command"));
    let (query_tx, queries_in) = mpsc::channel();
    bridge
        .declare_queryable(keys.all.clone())
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |query| {
            let _ = query_tx.send(query.key_expr().as_str().to_owned());
            let _ = query.reply(query.key_expr().clone(), "answered").wait();
        })
        .background()
        .wait()
        .expect("a queryable");

    let watcher = watcher(&endpoint);
    let seen = collect(&watcher, "**");
    let status = publisher(&bridge, &keys.status).expect("the bridge's status publisher");
    let outside_instance = "nanotrack/another-cell/status";
    let outside_tree = "elsewhere/status";

    // (a) The bridge's puts under nanotrack/<instance>/ reach the watcher. They are sent
    // until one arrives: the link and the watcher's subscriber declaration take a moment.
    let started = Instant::now();
    let mut first = None;
    while first.is_none() && started.elapsed() < ARRIVE {
        status.put("status").wait().expect("a put of the status");
        if let Ok(got) = seen.recv_timeout(Duration::from_millis(20)) {
            first = Some(got);
        }
    }
    let first = first.expect("no status of the bridge's session reached the watcher");
    assert_eq!(
        first,
        (keys.status.clone(), "status".to_owned()),
        "the first sample the watcher saw"
    );

    // (b) With the link known to work, what the access control denies, for a while, with
    // the allowed put interleaved: the watcher must keep seeing the status and nothing
    // else; the bridge's session must take no put and answer no query from the watcher.
    let replies = watcher
        .get(keys.all.clone())
        .allowed_destination(zenoh::sample::Locality::Remote)
        .timeout(DENIED_WINDOW)
        .wait()
        .expect("a query");
    let started = Instant::now();
    let mut statuses = 0u32;
    let mut leaked = Vec::new();
    while started.elapsed() < DENIED_WINDOW {
        for key in [outside_instance, outside_tree] {
            // A put the access control drops is not an error to the caller: Zenoh returns
            // Ok (the bridge cannot count such a drop either, docs/zenoh.md).
            bridge.put(key, "denied").wait().expect("a put");
        }
        status.put("status").wait().expect("a put of the status");
        watcher
            .put(format!("nanotrack/{instance}/command"), "mode off")
            .wait()
            .expect("the watcher's put");
        std::thread::sleep(Duration::from_millis(20));
        while let Ok((key, payload)) = seen.try_recv() {
            if key == keys.status {
                statuses += 1;
            } else {
                leaked.push((key, payload));
            }
        }
    }
    assert!(
        statuses >= 10,
        "only {statuses} statuses reached the watcher while the denied was tried"
    );
    // Every breach at once (distinct keys, with counts), so that a failure shows which
    // rules did not hold.
    let distinct = |v: Vec<(String, String)>| {
        let mut counts = std::collections::BTreeMap::<(String, String), usize>::new();
        for k in v {
            *counts.entry(k).or_default() += 1;
        }
        counts
    };
    let mut breaches = Vec::new();
    if !leaked.is_empty() {
        breaches.push(format!(
            "the bridge's session published outside nanotrack/{instance}/: {:?}",
            distinct(leaked)
        ));
    }
    let taken: Vec<_> = bridge_in.try_iter().collect();
    if !taken.is_empty() {
        breaches.push(format!(
            "a put from the network reached the bridge's session: {:?}",
            distinct(taken)
        ));
    }
    let answered: Vec<String> = replies
        .iter()
        .map(|r| match r.result() {
            Ok(sample) => format!(
                "{}: {}",
                sample.key_expr(),
                String::from_utf8_lossy(&sample.payload().to_bytes())
            ),
            Err(e) => format!("error reply {:?}", e.payload().to_bytes()),
        })
        .collect();
    if !answered.is_empty() {
        breaches.push(format!(
            "the bridge's session answered a query from the network: {answered:?}"
        ));
    }
    let asked: Vec<_> = queries_in.try_iter().collect();
    if !asked.is_empty() {
        breaches.push(format!(
            "a query from the network reached the bridge's session: {asked:?}"
        ));
    }
    assert!(breaches.is_empty(), "{}", breaches.join("\n"));

    drop(status);
    let _ = watcher.close().wait();
    let _ = bridge.close().wait();
}
