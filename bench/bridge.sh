#!/usr/bin/env bash
# The Zenoh bridge's cost to the loop with the network cut (issue 18): one real-time
# set started by `./run.sh --headless` (as root tuned: rt-loop SCHED_FIFO on the
# shielded core 1, the analyzer at nice 19), analyze mode, then ROUNDS pairs of
# SECONDS-long phases (default 3 x 30 s), alternating: no bridge, then
# `nanotrack-bridge` at nice 19 (as run.sh --zenoh starts it) listening on loopback
# and connecting to an endpoint no packet reaches (192.0.2.1, TEST-NET-1: the network
# cut; CONNECT=ENDPOINT another one). For each phase: rt-loop's deadline misses and
# stalls and samples per second (its heartbeat counters), the samples the bridge read and lost, the blocks it
# published, what it dropped at its own queue per key, and its CPU; compare the two kinds
# with the spread within one kind.
#   bench/bridge.sh [SECONDS] [ROUNDS] [OUT]      TUNE=--no-tune  CONNECT=ENDPOINT
source "$(dirname "$0")/prelude.sh"
seconds=${1:-30}
rounds=${2:-3}
out=${3:-out/bridge-bench}
connect=${CONNECT:-tcp/192.0.2.1:7447}
cargo build --release --bins --quiet
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
instance="bridgebench$$"
rm -rf "$out"; mkdir -p "$out"
NANOTRACK_BIN_DIR=target/release ./run.sh --headless ${TUNE:-} \
  --instance "$instance" --out "$out/run" >"$out/run.sh.log" 2>&1 &
run_pid=$!
trap 'stop_and_reap "$run_pid"' EXIT
python3 - "$port" "$seconds" "$rounds" "$instance" "$connect" "$out" <<'PY'
import json, re, subprocess, sys, time
port, seconds, rounds, instance, connect, out = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5], sys.argv[6]
sup = "target/release/supervisor"
def status():
    r = subprocess.run([sup, "--instance", instance, "status", "--json"], capture_output=True, text=True)
    return json.loads(r.stdout) if r.stdout.strip() else {}
deadline = time.time() + 90
# Up: rt-loop's heartbeat, and the I/O process's (the supervisor switches a loop on only
# with a running sample clock; asking at rt-loop's first heartbeat was refused at times).
while True:
    v = status()
    processes = v.get("processes") or {}
    if (v.get("rt_loop") or {}).get("mode") is not None and (processes.get("io") or {}).get("alive"):
        switched = subprocess.run([sup, "--instance", instance, "mode", "analyze"],
                                  capture_output=True, text=True)
        if switched.returncode == 0:
            break
    if time.time() > deadline:
        sys.exit("bench/bridge.sh: the set did not come up in analyze within 90 s (see run.sh.log "
                 "beside the results)")
    time.sleep(0.5)
time.sleep(3)
def counters():
    rt = status().get("rt_loop") or {}
    return {"misses": rt.get("deadline_misses", 0), "stalls": (rt.get("stalls") or {}).get("count", 0),
            "cycles": rt.get("cycles", 0), "t": time.time()}
def cpu_s(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / 100.0
rows = []
for rnd in range(rounds):
    for kind in ("none", "bridge, network cut"):
        bridge = None
        if kind != "none":
            log = open(f"{out}/bridge-{rnd + 1}.log", "w")
            bridge = subprocess.Popen(["nice", "-n", "19", "target/release/nanotrack-bridge", "--instance", instance,
                                       "--listen", f"tcp/127.0.0.1:{port}", "--connect", connect,
                                       "--duration", str(seconds + 4)], stderr=log)
            time.sleep(2)
        a = counters(); cpu_a = cpu_s(bridge.pid) if bridge else 0.0
        time.sleep(seconds)
        b = counters(); cpu_b = cpu_s(bridge.pid) if bridge else 0.0
        dt = b["t"] - a["t"]
        row = {"round": rnd + 1, "kind": kind, "seconds": round(dt, 1),
               "deadline_misses": b["misses"] - a["misses"], "stalls": b["stalls"] - a["stalls"],
               # The loop's samples per second over the phase: below 20 000 the host took the
               # I/O process's core (the sample clock ran late), in either kind of phase.
               "samples_per_s": round((b["cycles"] - a["cycles"]) / dt)}
        if bridge:
            bridge.wait(timeout=30)
            text = open(f"{out}/bridge-{rnd + 1}.log").read()
            m = re.search(r"(\d+) samples read \((\d+) lost\), (\d+) blocks", text)
            queue = re.search(r"dropped at the bridge's queue: ([^(]+) \(", text)
            row.update({"bridge_exit": bridge.returncode, "bridge_cpu_percent": round(100 * (cpu_b - cpu_a) / dt, 1),
                        "samples_read": int(m.group(1)) if m else None, "samples_lost": int(m.group(2)) if m else None,
                        "blocks_published": int(m.group(3)) if m else None,
                        "dropped_at_queue": queue.group(1).strip() if queue else None})
        rows.append(row)
        extra = "" if not bridge else (f", bridge read {row['samples_read']} samples ({row['samples_lost']} lost), "
                                       f"{row['blocks_published']} blocks, dropped at its queue: {row['dropped_at_queue']}, "
                                       f"cpu {row['bridge_cpu_percent']} %, exit {row['bridge_exit']}")
        print(f"round {row['round']} {kind:>19}: {row['seconds']} s, rt-loop deadline misses {row['deadline_misses']}, "
              f"stalls {row['stalls']}, {row['samples_per_s']} samples/s{extra}", flush=True)
json.dump(rows, open(f"{out}/bridge-bench.json", "w"), indent=1)
print("written", f"{out}/bridge-bench.json")
PY
