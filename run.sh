#!/usr/bin/env bash
# nanotrack: start the process set and run the paper's experiment.
#
#   ./run.sh                 real time at 20 kHz: plant-sim (I/O, the sample
#                            clock) and rt-loop (the controller) on their own
#                            cores, analyzer and supervisor beside them; runs
#                            `supervisor experiment paper`, prints the table,
#                            writes out/report.md, out/paper.json, out/*.hlog.
#                            Exit 0 when every figure is within tolerance.
#   ./run.sh --lockstep      the same, as fast as it can go (bit-reproducible)
#   ./run.sh --interactive   start the set and leave it running until Ctrl-C
#                            (drive it with ./target/release/supervisor)
#   ./run.sh --tune          also apply the standard RT tuning for the run
#                            (RT throttling off, cpu_dma_latency held at 0;
#                            restored on exit) and run rt-loop SCHED_FIFO
#   --instance NAME          iceoryx2 instance (default nanotrack)
#   --out DIR                where results go (default out)
#   --io 'COMMAND'           start this I/O process instead of plant-sim, e.g.
#                            a hardware driver, or io-replay playing a recording:
#                            --io 'target/release/io-replay --trace off.npy
#                                  --trace-servo-on on.npy'
#                            It is run as sh -c 'exec COMMAND --instance NAME'
#                            (plus --pace lockstep with --lockstep), stderr in
#                            DIR/io.log; docs/io-driver.md is its contract and
#                            `io-conformance --driver 'COMMAND'` checks it.
set -euo pipefail
cd "$(dirname "$0")"

lockstep=0 interactive=0 tune=0 instance=nanotrack out=out io_cmd=""
while [ $# -gt 0 ]; do
  case "$1" in
    --lockstep) lockstep=1 ;;
    --interactive) interactive=1 ;;
    --tune) tune=1 ;;
    --instance) instance="$2"; shift ;;
    --out) out="$2"; shift ;;
    --io) io_cmd="$2"; shift ;;
    -h|--help) sed -n '2,25p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "run.sh: unknown argument '$1' (see ./run.sh --help)" >&2; exit 2 ;;
  esac
  shift
done

echo "run.sh: building (release)…" >&2
cargo build --release --workspace --bins --quiet
bin=target/release
mkdir -p "$out"
rm -f "$out/paper.json" "$out/report.md" "$out"/*.hlog

pids=()
cleanup() {
  local rc=$?
  trap - EXIT INT TERM
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for _ in $(seq 50); do
    local alive=0
    for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [ $alive -eq 0 ] && break
    sleep 0.1
  done
  for pid in "${pids[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
  wait 2>/dev/null || true
  "$bin/supervisor" --instance "$instance" cleanup >/dev/null 2>&1 || true
  exit $rc
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# Shared memory of a crashed earlier run of this instance: remove it.
"$bin/supervisor" --instance "$instance" cleanup >&2 || {
  echo "run.sh: cannot use instance '$instance'" >&2; exit 2; }

sched=other io_sched=other
if [ $tune -eq 1 ]; then
  "$bin/rt-tune" hold --quiet -- sleep 1000000 &
  pids+=($!)
  sleep 0.2
  # rt-loop SCHED_FIFO, the I/O process SCHED_OTHER: measured side by side
  # this halves rt-loop's missed samples, while FIFO for both does not
  # (BENCHMARKS.md); a stall of the simulator only delays its clock.
  sched=fifo
fi

pace=realtime
[ $lockstep -eq 1 ] && pace=lockstep
# Core layout (BENCHMARKS.md): the I/O process on core 0, rt-loop on core 1,
# both spinning; analyzer and supervisor sleep between polls and share the
# cores at nice 19, so that their wake-ups do not preempt the two loops.
"$bin/rt-loop" --instance "$instance" --core 1 --sched "$sched" --out "$out" 2>"$out/rt-loop.log" &
pids+=($!)
sleep 0.3
if [ -n "$io_cmd" ]; then
  io_pace=""
  [ $lockstep -eq 1 ] && io_pace="--pace lockstep"
  # exec: the pid run.sh stops is the I/O process itself.
  sh -c "exec $io_cmd --instance $instance $io_pace" 2>"$out/io.log" &
  io_pid=$!
  pids+=($io_pid)
  # A driver may take a while to open its device (io-replay: to load its
  # traces); the experiment starts when its heartbeat is there.
  for _ in $(seq 600); do
    "$bin/supervisor" --instance "$instance" status 2>/dev/null | grep -Eq '^plant-sim +running' && break
    if ! kill -0 "$io_pid" 2>/dev/null; then
      echo "run.sh: the I/O process '$io_cmd' exited; its stderr:" >&2
      cat "$out/io.log" >&2
      exit 2
    fi
    sleep 0.1
  done
else
  "$bin/plant-sim" --instance "$instance" --pace "$pace" --core 0 --sched "$io_sched" --out "$out" 2>"$out/plant-sim.log" &
  pids+=($!)
fi
if [ "${NANOTRACK_NO_ANALYZER:-0}" != 1 ]; then
  nice -n 19 "$bin/analyzer" live --instance "$instance" --no-tui >"$out/analyzer.log" 2>&1 &
  pids+=($!)
fi

if [ $interactive -eq 1 ]; then
  echo "run.sh: the set runs as instance '$instance'; e.g." >&2
  echo "  $bin/supervisor --instance $instance watch" >&2
  echo "  $bin/supervisor --instance $instance mode analyze" >&2
  echo "run.sh: Ctrl-C stops everything" >&2
  while true; do sleep 1; done
fi

set +e
nice -n 19 "$bin/supervisor" --instance "$instance" experiment paper --json "$out/paper.json" --report "$out"
rc=$?
set -e
exit $rc
