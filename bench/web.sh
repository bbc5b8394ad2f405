#!/usr/bin/env bash
# The web view's cost to the loop (issue 17): one real-time set started by
# `./run.sh --headless --web` (as root tuned: rt-loop SCHED_FIFO on the shielded
# core 1; the analyzers and `analyzer serve` at nice 19), analyze mode, then
# ROUNDS pairs of SECONDS-long phases (default 2 x 60 s), alternating: no web client,
# then CLIENTS (default 20) clients each polling /api/panels four times a second as
# the page does. For each phase: rt-loop's deadline misses and stalls (its
# heartbeat counters), the samples `analyzer serve` lost, its updates dropped for
# slow clients, and its CPU; compare the two kinds with the spread within one kind.
#   bench/web.sh [SECONDS] [ROUNDS] [OUT]      CLIENTS=N  TUNE=--no-tune
source "$(dirname "$0")/prelude.sh"
seconds=${1:-60}
rounds=${2:-2}
out=${3:-out/web-bench}
clients=${CLIENTS:-20}
cargo build --release --bins --quiet
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
instance="webbench$$"
rm -rf "$out"; mkdir -p "$out"
NANOTRACK_BIN_DIR=target/release ./run.sh --headless ${TUNE:-} --web "127.0.0.1:$port" \
  --instance "$instance" --out "$out/run" >"$out/run.sh.log" 2>&1 &
run_pid=$!
trap 'stop_and_reap "$run_pid"' EXIT
python3 - "$port" "$seconds" "$rounds" "$clients" "$instance" "$out/web-bench.json" <<'PY'
import json, subprocess, sys, threading, time, urllib.request
port, seconds, rounds, clients, instance = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
base = f"http://127.0.0.1:{port}"
def status():
    with urllib.request.urlopen(base + "/api/status", timeout=10) as r:
        return json.load(r)
deadline = time.time() + 90
while True:
    try:
        s = status()
        if s["processes"]["rt_loop"] == "running" and s["rms_nm"] is not None:
            break
    except Exception:
        pass
    if time.time() > deadline:
        sys.exit("bench/web.sh: the set did not come up (see run.sh.log beside the results)")
    time.sleep(0.5)
subprocess.run(["target/release/supervisor", "--instance", instance, "mode", "analyze"], check=True,
               stdout=subprocess.DEVNULL)
time.sleep(3)
serve_pid = int(subprocess.run(["pgrep", "-f", f"analyzer serve --instance {instance}"],
                               capture_output=True, text=True).stdout.split()[0])
def cpu_s(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / 100.0
def counters():
    s = status()
    rt = s["supervisor"]["rt_loop"] or {}
    return {"misses": rt.get("deadline_misses", 0), "stalls": (rt.get("stalls") or {}).get("count", 0),
            "lost": s["lost"], "dropped": s["web"]["dropped_updates"], "requests": s["web"]["requests"],
            "cpu": cpu_s(serve_pid), "t": time.time()}
def poller(i, stop, answered):
    since = 0
    while not stop.is_set():
        t0 = time.time()
        try:
            with urllib.request.urlopen(f"{base}/api/panels?since={since}&client=b{i}", timeout=10) as r:
                since = json.load(r)["generation"]
                answered[i] += 1
        except Exception:
            pass
        time.sleep(max(0.0, 0.25 - (time.time() - t0)))
rows = []
for rnd in range(rounds):
    for kind in ("none", f"{clients} clients"):
        stop = threading.Event(); answered = [0] * clients; threads = []
        if kind != "none":
            threads = [threading.Thread(target=poller, args=(i, stop, answered)) for i in range(clients)]
            for t in threads: t.start()
            time.sleep(2)
        a = counters(); time.sleep(seconds); b = counters()
        stop.set()
        for t in threads: t.join()
        dt = b["t"] - a["t"]
        rows.append({"round": rnd + 1, "kind": kind, "seconds": round(dt, 1),
                     "deadline_misses": b["misses"] - a["misses"], "stalls": b["stalls"] - a["stalls"],
                     "serve_lost": b["lost"] - a["lost"], "dropped_updates": b["dropped"] - a["dropped"],
                     "requests_per_s": round((b["requests"] - a["requests"]) / dt, 1),
                     "serve_cpu_percent": round(100 * (b["cpu"] - a["cpu"]) / dt, 1)})
        r = rows[-1]
        print(f"round {r['round']} {r['kind']:>11}: {r['seconds']} s, rt-loop deadline misses {r['deadline_misses']}, "
              f"stalls {r['stalls']}, serve lost {r['serve_lost']} samples, dropped updates {r['dropped_updates']}, "
              f"{r['requests_per_s']} requests/s, serve cpu {r['serve_cpu_percent']} %", flush=True)
json.dump(rows, open(sys.argv[6], "w"), indent=1)
print("written", sys.argv[6])
PY
