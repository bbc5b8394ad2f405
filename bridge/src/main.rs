//! `nanotrack-bridge`: publishes a running set's status, events, decimated telemetry and
//! timing on Zenoh, read-only (the crate doc; docs/zenoh.md). A thin shell: the iceoryx2
//! subscribers on one side, the Zenoh publishers on the other, the pure parts in the
//! library. One plain thread polls the bus every 20 ms and hands what it read to the
//! bridge's bounded queue ([`OutQueue`]); one publisher thread puts it on Zenoh (with
//! congestion control `Block`: it may wait on a slow network, the intake never does).

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use app::{ConfigArg, Exit, Fail, InstanceArg};
use bus::Role;
use clap::Parser;
use nanotrack_bridge::{
    BridgeSettings, DEFAULT_LISTEN, Decimator, Keys, MissBursts, OutQueue, Stream, io_timing,
    loopback_only, publish_all, session_config,
};
use recfile::bus_records::{event_record, timing_snapshot};
use serde_json::json;
use zenoh::Wait;

const EXIT_STATUS_HELP: &str = "\
EXIT STATUS
  0  stopped by SIGINT/SIGTERM or --duration (the pending block and what waits in the
     queue sent first, for at most 2 s; the rest dropped and counted)
  1  a signal handler, a Zenoh publisher or the publisher thread could not be made
  2  bad command line or config (the message names the option or field), instance
     name, contract version mismatch, or a Zenoh endpoint that cannot be listened on
  4  the bus failed (an iceoryx2 node, service or port could not be created)";

/// How often the bus is polled: every wake-up of the bridge on the I/O process's core
/// delays its sample clock a little (bench/bridge.sh: polling every 2 ms doubled
/// rt-loop's deadline misses in real time), and the telemetry queue holds 1 s
/// (`bus::ports`), the heartbeats' 4 (0.4 s): 20 ms loses nothing.
const POLL_INTERVAL: Duration = Duration::from_millis(20);

/// At the stop, how long the publisher may take to get out what still waits in the queue
/// before it is dropped (and counted): a cut network must not hold the bridge's exit.
const STOP_GRACE: Duration = Duration::from_secs(2);

/// Publishes a nanotrack set on Zenoh, read-only: `nanotrack/<instance>/status`,
/// `/events`, `/telemetry` (decimated blocks) and `/timing`.
#[derive(Debug, Parser)]
#[command(name = "nanotrack-bridge", version, after_long_help = EXIT_STATUS_HELP)]
struct Cli {
    #[command(flatten)]
    instance: InstanceArg,
    #[command(flatten)]
    config: ConfigArg,
    /// Zenoh endpoint to listen on (repeatable); anything but loopback is warned about.
    #[arg(long, value_name = "ENDPOINT", default_values_t = [DEFAULT_LISTEN.to_owned()])]
    listen: Vec<String>,
    /// Zenoh endpoint to connect to as well (repeatable; a router or a peer elsewhere).
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// The decimated telemetry's rate (Hz): a whole fraction of the sample rate.
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    decimation_hz: f64,
    /// Decimated samples per telemetry block.
    #[arg(long, value_name = "N", default_value_t = 50)]
    block_samples: usize,
    /// How often the status is published (Hz, 1-10).
    #[arg(long, value_name = "HZ", default_value_t = 2.0)]
    status_hz: f64,
    /// Deadline misses within one rt-loop heartbeat interval that make a burst event.
    #[arg(long, value_name = "N", default_value_t = 20)]
    miss_burst: u64,
    /// How many seconds of each key's messages the bridge's queue holds while the network
    /// does not take them; beyond that they are dropped and counted (`status`,
    /// `bridge.keys`).
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    queue_seconds: f64,
    /// Stop after this many seconds (default: until SIGINT / SIGTERM).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
}

fn run(cli: Cli) -> Result<Exit, Fail> {
    let settings = app::load_settings(&cli.config.config)?;
    let bridge = BridgeSettings {
        sample_rate_hz: settings.sampling.fs_hz,
        decimation_hz: cli.decimation_hz,
        block_samples: cli.block_samples,
        status_hz: cli.status_hz,
        miss_burst: cli.miss_burst,
        queue_seconds: cli.queue_seconds,
    };
    let factor = bridge.validate().map_err(Fail::bad_input)?;
    if let Some(d) = cli.duration
        && !(d.is_finite() && d > 0.0)
    {
        return Err(Fail::bad_input(format!("--duration {d}: must be positive")));
    }
    if cli.listen.is_empty() {
        return Err(Fail::bad_input("--listen: at least one endpoint"));
    }
    if !loopback_only(&cli.listen) {
        eprintln!(
            "nanotrack-bridge: warning: listening on {:?}, not loopback only: the set's status, \
             events, telemetry and timing of instance {} are readable from the network",
            cli.listen, cli.instance.instance
        );
    }
    let stop = realtime::signals::StopSignals::install(true)
        .map(|s| std::sync::Arc::clone(s.flag()))
        .map_err(|e| Fail::failed(format!("cannot install a signal handler: {e}")))?;
    let instance = cli.instance.instance.clone();
    let keys = Keys::of(&instance);

    let mut observer = supervisor::Supervisor::observe(&instance, Role::Bridge)
        .map_err(|e| Fail::new(e.exit(), e.to_string()))?;
    let port_failed = |e: bus::BusError| Fail::new(app::bus_exit(&e), e.to_string());
    let telemetry = observer.bus().telemetry_subscriber().map_err(port_failed)?;
    let events = observer.bus().event_subscriber().map_err(port_failed)?;
    let rt_status = observer.bus().rt_status_subscriber().map_err(port_failed)?;
    let io_status = observer.bus().io_status_subscriber().map_err(port_failed)?;

    let config = session_config(&keys, &cli.listen, &cli.connect)
        .map_err(|e| Fail::bad_input(format!("--listen / --connect: {e}")))?;
    let session = zenoh::open(config)
        .wait()
        .map_err(|e| Fail::bad_input(format!("Zenoh on {:?}: {e}", cli.listen)))?;
    let publisher = |key: &str| {
        nanotrack_bridge::publisher(&session, key)
            .map_err(|e| Fail::failed(format!("Zenoh publisher {key}: {e}")))
    };
    let status_pub = publisher(&keys.status)?;
    let events_pub = publisher(&keys.events)?;
    let telemetry_pub = publisher(&keys.telemetry)?;
    let timing_pub = publisher(&keys.timing)?;
    let queue = Arc::new(OutQueue::new(bridge.queue_capacity()));
    let publisher_thread = {
        let queue = Arc::clone(&queue);
        std::thread::Builder::new()
            .name("zenoh-publish".into())
            .spawn(move || {
                publish_all(&queue, |stream, payload| {
                    let publisher = match stream {
                        Stream::Status => &status_pub,
                        Stream::Events => &events_pub,
                        Stream::Telemetry => &telemetry_pub,
                        Stream::Timing => &timing_pub,
                    };
                    publisher.put(payload).wait()
                })
            })
            .map_err(|e| Fail::failed(format!("cannot start the publisher thread: {e}")))?
    };
    let room = queue.capacity();
    eprintln!(
        "nanotrack-bridge: instance {instance} on Zenoh under nanotrack/{instance}/ \
         (listening on {:?}; telemetry every {factor}th sample, {} per block; queue of {} s \
         per key: telemetry {}, events {}, status {}, timing {})",
        cli.listen,
        cli.block_samples,
        cli.queue_seconds,
        room.telemetry,
        room.events,
        room.status,
        room.timing
    );

    let mut decimator = Decimator::new(factor, cli.block_samples, bridge.sample_rate_hz);
    let mut bursts = MissBursts::new(cli.miss_burst);
    let mut last_event_seq: Option<u64> = None;
    let mut events_lost = 0u64;
    let mut latest_io: Option<bus::IoStatus> = None;
    let status_every = Duration::from_secs_f64(1.0 / cli.status_hz);
    let started = Instant::now();
    let mut next_status = started;
    loop {
        let poll = Instant::now();
        let mut out: Vec<(Stream, Vec<u8>)> = Vec::new();
        telemetry
            .drain(|batch| {
                for s in batch.valid() {
                    if let Some(block) = decimator.push(s) {
                        out.push((Stream::Telemetry, block.encode()));
                    }
                }
            })
            .map_err(|e| Fail::bus(format!("telemetry: {e:?}")))?;
        let mut loop_events = Vec::new();
        events
            .drain(|e| loop_events.push(*e))
            .map_err(|e| Fail::bus(format!("events: {e:?}")))?;
        for e in loop_events {
            if let Some(last) = last_event_seq
                && e.event_seq > last + 1
            {
                events_lost += e.event_seq - last - 1;
            }
            last_event_seq = Some(e.event_seq);
            let text = serde_json::to_vec(&event_record(&e)).expect("an event record");
            out.push((Stream::Events, text));
        }
        if let Ok(Some((io, _))) = io_status.receive_latest() {
            latest_io = Some(io);
        }
        let mut beats = Vec::new();
        rt_status
            .drain(|s| beats.push(*s))
            .map_err(|e| Fail::bus(format!("rt-loop status: {e:?}")))?;
        for beat in beats {
            if let Some(burst) = bursts.observe(&beat) {
                out.push((Stream::Events, burst.to_string().into_bytes()));
            }
            let timing = json!({
                "rt_loop": timing_snapshot(&beat),
                "io": latest_io.as_ref().map(io_timing),
            });
            out.push((Stream::Timing, timing.to_string().into_bytes()));
        }
        if poll >= next_status {
            next_status += status_every;
            if next_status < poll {
                next_status = poll + status_every;
            }
            let mut status = observer.status().to_json();
            status["bridge"] = json!({
                "samples_in": decimator.samples_in,
                "samples_lost": decimator.samples_lost,
                "events_lost": events_lost,
                "decimation": factor,
                "queue_seconds": cli.queue_seconds,
                "keys": queue.counts_json(),
                "uptime_s": started.elapsed().as_secs_f64(),
            });
            out.push((Stream::Status, status.to_string().into_bytes()));
        }
        // One hand-over (one lock, one wake-up of the publisher) per poll; never a wait.
        queue.offer(out);
        if stop.load(Ordering::Relaxed)
            || cli
                .duration
                .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            break;
        }
        if let Some(rest) = POLL_INTERVAL.checked_sub(poll.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    if let Some(block) = decimator.take() {
        queue.offer([(Stream::Telemetry, block.encode())]);
    }
    queue.close();
    let closing = Instant::now();
    while !publisher_thread.is_finished() && closing.elapsed() < STOP_GRACE {
        std::thread::sleep(Duration::from_millis(10));
    }
    // What the network did not take within the grace is dropped (counted); a put still
    // blocked returns within Zenoh's wait_before_close.
    let late = queue.discard();
    if publisher_thread.join().is_err() {
        return Err(Fail::failed("the publisher thread panicked"));
    }
    let counts = |stream| queue.counts(stream);
    let dropped: Vec<String> = Stream::ALL
        .iter()
        .map(|&s| format!("{} {}", s.name(), counts(s).dropped))
        .collect();
    let put_errors: u64 = Stream::ALL.iter().map(|&s| counts(s).put_errors).sum();
    eprintln!(
        "nanotrack-bridge: {} samples read ({} lost), {} blocks, {} events, {} timing, {} status published; \
         dropped at the bridge's queue: {} ({late} still waiting at the stop); {put_errors} put errors",
        decimator.samples_in,
        decimator.samples_lost,
        counts(Stream::Telemetry).published,
        counts(Stream::Events).published,
        counts(Stream::Timing).published,
        counts(Stream::Status).published,
        dropped.join(", "),
    );
    let _ = session.close().wait();
    Ok(Exit::Ok)
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    if !realtime::launcher::die_with_parent_or_exit("nanotrack-bridge") {
        return std::process::ExitCode::from(Exit::Failed.code());
    }
    app::run("nanotrack-bridge", || run(cli))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 18: by default the bridge listens on loopback port 7447 only, and another
    /// endpoint only when given: `--listen` replaces the default, it does not add to it
    /// (a bridge told to listen on an interface is not also on 7447, and two sets on one
    /// host can each have their own endpoint).
    #[test]
    fn the_default_listen_endpoint_is_loopback_7447_and_listen_replaces_it() {
        assert_eq!(DEFAULT_LISTEN, "tcp/127.0.0.1:7447");
        let cli = Cli::try_parse_from(["nanotrack-bridge"]).expect("no option is required");
        assert_eq!(cli.listen, vec!["tcp/127.0.0.1:7447".to_owned()]);
        assert!(cli.connect.is_empty(), "{:?}", cli.connect);
        assert!(loopback_only(&cli.listen));

        let cli = Cli::try_parse_from([
            "nanotrack-bridge",
            "--listen",
            "tcp/127.0.0.1:7448",
            "--listen",
            "tcp/[::1]:7448",
        ])
        .unwrap();
        assert_eq!(cli.listen, ["tcp/127.0.0.1:7448", "tcp/[::1]:7448"]);
    }
}
