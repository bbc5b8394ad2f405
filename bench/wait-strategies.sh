#!/usr/bin/env bash
# Wait strategies compared: bench/latency.sh with --wait spin and
# --wait sleep-spin, each without and with the standard RT tuning (--tune),
# then one table of jitter against CPU use.
#
#   bench/wait-strategies.sh [SECONDS] [latency.sh options…]
#
# SECONDS per stage (default 10); results in out/wait/<strategy>-<tuning>/.
# Exit status: that of the first bench/latency.sh run that failed, else 0.
source "$(dirname "$0")/prelude.sh"
seconds=10
if [ $# -gt 0 ] && [[ "$1" != --* ]]; then seconds="$1"; shift; fi
runs=()
for wait in spin sleep-spin; do
  for tune in plain tune; do
    dir="out/wait/$wait-$tune"
    mkdir -p "$dir"
    flags=(--wait "$wait" --out "$dir" --json "$dir/report.json" --no-plot)
    [ "$tune" = tune ] && flags+=(--tune)
    echo "== $wait, $tune" >&2
    bench/latency.sh "$seconds" "${flags[@]}" "$@" >"$dir.txt" 2>&1 ||
      { rc=$?; cat "$dir.txt" >&2; exit $rc; }
    runs+=("$dir")
  done
done
python3 - "${runs[@]}" <<'PY'
import json, os, sys
us = lambda ns: ns / 1e3
print(f"{'run':<18} {'rt_loop_period p99/p99.9 (µs)':>30} {'bare pacing p99/p99.9':>22} "
      f"{'round trip p50':>15} {'missing':>8} {'CPU plant-sim/rt-loop/bare %':>30}")
for d in sys.argv[1:]:
    r = json.load(open(os.path.join(d, "report.json")))
    p, b, rt = r["rt_loop_period"], r["bare_pacing"], r["rt_loop_round_trip"]
    c, m = r["cpu_percent"], r["deadline_misses"]
    print(f"{os.path.basename(d):<18} {us(p['p99_ns']):>14.1f} / {us(p['p999_ns']):>13.1f} "
          f"{us(b['p99_ns']):>10.1f} / {us(b['p999_ns']):>9.1f} {us(rt['p50_ns']):>15.2f} "
          f"{m['process_set.plant_sim_commands_missing']:>8} "
          f"{c.get('process_set.plant-sim', 0):>12.0f} / {c.get('process_set.rt-loop', 0):>4.0f} / "
          f"{c.get('bare_pacing.latency-bench', 0):>4.0f}")
PY
