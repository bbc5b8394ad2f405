#!/usr/bin/env bash
# Latency and jitter of the process set against the floors of this machine, on
# the same cores, class and wait strategy. The three stages that are compared
# run interleaved, ROUNDS times (A B C A B C ...), so the host's noise falls on
# them alike, and every ratio is the median over the rounds with its range:
#
#   1. the real process set at 20 kHz: plant-sim (the sample clock) on the
#      I/O core, rt-loop (track-peaks) on the RT core, as ./run.sh starts them
#   2. the bare pacing loop: the same pacer, class, core and wait, no IPC,
#      with the RT core kept busy in the controller's class (a spinning
#      thread), as rt-loop keeps it: a second busy vCPU costs the first one
#      on this VM class, so a bare loop alone is not like the set
#   3. a raw iceoryx2 ping-pong (stock ipc::Service, SensorSample out,
#      ActuatorCommand back), ping paced at 20 kHz like plant-sim, pong
#      answering like rt-loop, pinned like them
#
# then, once, as references:
#
#   4. cyclictest at a 50 µs interval on the I/O core (installed from rt-tests
#      with apt-get when missing)
#   5. the same loop over a Unix domain socket (busy-polled), and once more
#      with the pong waiting for each sample in poll(2), as an event loop does
#   6. the raw iceoryx2 ping-pong with the bus's service limits (the sensor
#      queue 2048 deep, 8 subscribers, 16 nodes) instead of the stock ones
#
# Like is compared with like: the set's round trip with the raw ping-pong's
# (both command received minus the tick's wake-up), the I/O process's tick
# lateness with the bare loop's (both wake-up minus deadline), each ratio's
# denominator floored at 1 µs. The set's round trip is also taken apart into its
# hops (plant-sim's work before the sample leaves, the transport, rt-loop's
# compute, the command's hop back). Prints every distribution (p50 … max),
# deadline misses, CPU per process and the ratios against the targets
# (BENCHMARKS.md), writes the HdrHistogram logs (*.hlog, ns), the stage results
# (*.json; DIR/round-K/ for the rounds) and the HDR percentile plot
# (latency-percentiles.svg/png, the rounds together) into --out.
#
#   bench/latency.sh [SECONDS] [options]   SECONDS per stage (default 5)
#   --rounds N           interleaved rounds (default 3)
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
source "$(dirname "$0")/prelude.sh"

usage() { sed -n '2,52p' "$0" | sed 's/^# \{0,1\}//'; }
seconds=5 rounds=3 json="" tune=0 wait=spin margin=20 io_sched=other io_core=0 rt_core=1 out=out/latency plot=1
if [ $# -gt 0 ] && [[ "$1" != --* ]]; then seconds="$1"; shift; fi
need() { [ $# -ge 2 ] || { echo "bench/latency.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --rounds) need "$@"; rounds="$2"; shift ;;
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
[[ "$rounds" =~ ^[1-9][0-9]*$ ]] || { echo "bench/latency.sh: --rounds '$rounds': a whole number >= 1" >&2; exit 2; }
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
rm -rf "$out"/*.json "$out"/*.hlog "$out"/cyclictest.txt "$out"/latency-percentiles.* "$out"/process_set "$out"/round-*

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
  hold_tuning "$bin"
  pids+=("$tuning_pid")
  rt_sched=fifo
fi
io=(--core "$io_core" --sched "$io_sched" --wait "$wait" --spin-margin-us "$margin")
lb="$bin/latency-bench"
echo "bench/latency.sh: $seconds s per stage, $rounds interleaved round(s); wait $wait; I/O core $io_core ($io_sched), RT core $rt_core ($rt_sched); tune $tune" >&2
for round in $(seq "$rounds"); do
  dir="$out/round-$round"
  mkdir -p "$dir"
  echo "[round $round/$rounds] process set, bare pacing loop, raw iceoryx2 ping-pong" >&2
  "$lb" process-set --bin "$bin" --duration "$seconds" --out "$dir" "${io[@]}" --rt-core "$rt_core" --rt-sched "$rt_sched"
  "$lb" pacing --duration "$seconds" --out "$dir" "${io[@]}" --busy-core "$rt_core" --busy-sched "$rt_sched"
  "$lb" ping-pong --transport iceoryx2 --duration "$seconds" --out "$dir" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"
done
echo "[references] raw iceoryx2 ping-pong with the bus's service limits" >&2
"$lb" ping-pong --transport iceoryx2-bus-qos --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"
echo "[references] cyclictest" >&2
"$lb" cyclictest --duration "$seconds" --out "$out" "${io[@]}"
echo "[references] Unix domain socket ping-pong (busy-polled)" >&2
"$lb" ping-pong --transport uds --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"
echo "[references] Unix domain socket ping-pong (the pong waits in poll(2))" >&2
"$lb" ping-pong --transport uds-blocking --duration "$seconds" --out "$out" "${io[@]}" --pong-core "$rt_core" --pong-sched "$rt_sched"

report=(report --dir "$out")
[ -n "$json" ] && report+=(--json "$json")
[ $plot -eq 0 ] && report+=(--no-plot)
"$lb" "${report[@]}"
