#!/usr/bin/env bash
# Latency and jitter of the process set against the floors of this machine,
# one stage after the other on the same cores, class and wait strategy:
#
#   1. the real process set at 20 kHz: plant-sim (the sample clock) on the
#      I/O core, rt-loop (track-peaks) on the RT core, as ./run.sh starts them
#   2. cyclictest at a 50 µs interval on the I/O core (installed from rt-tests
#      with apt-get when missing)
#   3. the bare pacing loop: the same pacer, class, core and wait, no IPC
#   4. a raw iceoryx2 ping-pong (stock ipc::Service, SensorSample out,
#      ActuatorCommand back), ping paced at 20 kHz like plant-sim, pong
#      answering like rt-loop, pinned like them
#   5. the same loop over a Unix domain socket (busy-polled), and once more
#      with the pong waiting for each sample in poll(2), as an event loop does
#
# then prints every distribution (p50 … max), deadline misses, CPU per
# process and the ratios against the targets (BENCHMARKS.md), writes the
# HdrHistogram logs (*.hlog, ns), the stage results (*.json) and the HDR
# percentile plot (latency-percentiles.svg/png) into --out.
#
#   bench/latency.sh [SECONDS] [options]   SECONDS per stage (default 10)
#   --json FILE          also write the report as JSON
#   --tune               the standard RT tuning for the run (RT throttling
#                        off, cpu_dma_latency held at 0; restored on exit) and
#                        the controller side SCHED_FIFO, as ./run.sh --tune
#   --wait spin|sleep-spin   wait strategy of every loop (default spin)
#   --spin-margin-us N   spin margin of sleep-spin (default 20)
#   --io-sched other|fifo    class of the I/O side: plant-sim, cyclictest, the
#                        bare pacing loop, the ping (default other, as run.sh)
#   --io-core N / --rt-core N    cores (default 0 and 1)
#   --out DIR            results (default out/latency)
#   --no-plot            skip the plot
#
# Exit status: 0 done (targets are reported, not enforced); 1 a stage failed;
# 2 bad arguments or cyclictest cannot be installed.
set -euo pipefail
cd "$(dirname "$0")/.."

usage() { sed -n '2,35p' "$0" | sed 's/^# \{0,1\}//'; }
seconds=10 json="" tune=0 wait=spin margin=20 io_sched=other io_core=0 rt_core=1 out=out/latency plot=1
if [ $# -gt 0 ] && [[ "$1" != --* ]]; then seconds="$1"; shift; fi
need() { [ $# -ge 2 ] || { echo "bench/latency.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --json) need "$@"; json="$2"; shift ;;
    --tune) tune=1 ;;
    --wait) need "$@"; wait="$2"; shift ;;
    --spin-margin-us) need "$@"; margin="$2"; shift ;;
    --io-sched) need "$@"; io_sched="$2"; shift ;;
    --io-core) need "$@"; io_core="$2"; shift ;;
    --rt-core) need "$@"; rt_core="$2"; shift ;;
    --out) need "$@"; out="$2"; shift ;;
    --no-plot) plot=0 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "bench/latency.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
[[ "$seconds" =~ ^[0-9]+([.][0-9]+)?$ ]] && awk -v s="$seconds" 'BEGIN { exit !(s > 0) }' ||
  { echo "bench/latency.sh: SECONDS must be a positive number, not '$seconds'" >&2; exit 2; }
case "$wait" in spin|sleep-spin) ;; *) echo "bench/latency.sh: --wait spin or sleep-spin, not '$wait'" >&2; exit 2 ;; esac
case "$io_sched" in other|fifo) ;; *) echo "bench/latency.sh: --io-sched other or fifo, not '$io_sched'" >&2; exit 2 ;; esac
for v in "$margin" "$io_core" "$rt_core"; do
  [[ "$v" =~ ^[0-9]+$ ]] || { echo "bench/latency.sh: '$v' is not a non-negative integer" >&2; exit 2; }
done

if ! command -v cyclictest >/dev/null; then
  echo "bench/latency.sh: cyclictest missing: installing rt-tests" >&2
  if [ "$(id -u)" = 0 ]; then apt-get install -y rt-tests >&2 || true
  else sudo apt-get install -y rt-tests >&2 || true; fi
  command -v cyclictest >/dev/null ||
    { echo "bench/latency.sh: cannot install rt-tests (apt-get install rt-tests)" >&2; exit 2; }
fi

echo "bench/latency.sh: building (release)…" >&2
cargo build --release -p latency-bench -p rt-loop -p plant-sim -p realtime --bins --quiet
bin=target/release
mkdir -p "$out"
rm -f "$out"/*.json "$out"/*.hlog "$out"/cyclictest.txt "$out"/latency-percentiles.* "$out"/process_set/*

pids=()
cleanup() {
  local rc=$?
  trap - EXIT INT TERM
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  wait 2>/dev/null || true
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

rt_sched=other
if [ $tune -eq 1 ]; then
  "$bin/rt-tune" hold --quiet -- sleep 1000000 &
  pids+=($!)
  sleep 0.2
  rt_sched=fifo
fi
io=(--core "$io_core" --sched "$io_sched" --wait "$wait" --spin-margin-us "$margin")
lb="$bin/latency-bench"
echo "bench/latency.sh: $seconds s per stage; wait $wait; I/O core $io_core ($io_sched), RT core $rt_core ($rt_sched); tune $tune" >&2
echo "[1/6] process set" >&2
"$lb" process-set --bin "$bin" --duration "$seconds" --out "$out" "${io[@]}" --rt-core "$rt_core" --rt-sched "$rt_sched"
echo "[2/6] cyclictest" >&2
"$lb" cyclictest --duration "$seconds" --out "$out" "${io[@]}"
echo "[3/6] bare pacing loop" >&2
"$lb" pacing --duration "$seconds" --out "$out" "${io[@]}"
echo "[4/6] raw iceoryx2 ping-pong" >&2
"$lb" ping-pong --transport iceoryx2 --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"
echo "[5/6] Unix domain socket ping-pong (busy-polled)" >&2
"$lb" ping-pong --transport uds --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"
echo "[6/6] Unix domain socket ping-pong (the pong waits in poll(2))" >&2
"$lb" ping-pong --transport uds-blocking --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"

report=(report --dir "$out")
[ -n "$json" ] && report+=(--json "$json")
[ $plot -eq 0 ] && report+=(--no-plot)
"$lb" "${report[@]}"
