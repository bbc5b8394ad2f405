#!/usr/bin/env bash
# rt-loop's timing with the recorder off and on (issue 16): the set in real time
# (plant-sim core 0, rt-loop core 1, analyze mode, the analyzer at nice 19),
# SECONDS per run (default 15), ROUNDS pairs (default 3), alternating: a run with
# `analyzer live --no-flight` alone, then a run with the flight recorder on, an
# `analyzer record --out run.mcap` of the whole run beside it (also nice 19) and a
# `supervisor snapshot` every 3 s (each one writes 10 s of every stream to
# DIR/events). Prints rt-loop's p50/p99/p99.9/max of the period and
# sample-to-command histograms of each run (rt-loop-timing.txt) and the
# analyzer's peak resident memory (VmHWM); compare the two kinds with the spread
# within one kind.
#   bench/recorder.sh [SECONDS] [ROUNDS] [OUT]
# RT_SCHED=fifo runs rt-loop SCHED_FIFO (priority 80) as the tuned run.sh does,
# IO_SCHED=fifo plant-sim as well (run.sh's real-time set: both loops FIFO);
# SNAPSHOTS=0 leaves the snapshots out, RECORD=0 the `analyzer record` (with
# both: the flight recorder as a set runs it every day, its rings filled and a file
# written only on an event). ANALYZER_CORE=0 pins the analyzer (and the recorder) to core 0, off rt-loop's
# core, as `rt-tune hold --shield-core 1` does for everything but rt-loop.
source "$(dirname "$0")/prelude.sh"
seconds=${1:-15}
rounds=${2:-3}
out=${3:-out/recorder}
mkdir -p "$out"
cargo build --release --bins --quiet
bin=./target/release
pids=()
cleanup() { for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

pin=()
[ -n "${ANALYZER_CORE:-}" ] && pin=(taskset -c "$ANALYZER_CORE")

hwm_kb() { awk '/^VmHWM/ {print $2}' "/proc/$1/status" 2>/dev/null || echo 0; }

one_run() { # kind run-index
  local kind=$1 i=$2 instance="rcb$$x$2$1" dir="$out/$1-$2"
  rm -rf "$dir"; mkdir -p "$dir"
  "$bin/supervisor" --instance "$instance" cleanup >/dev/null 2>&1 || true
  "$bin/rt-loop" --instance "$instance" --core 1 --sched "${RT_SCHED:-other}" --out "$dir" 2>"$dir/rt-loop.log" &
  local rt=$!; pids+=("$rt")
  local flight=(--no-flight) rec=""
  [ "$kind" = on ] && flight=(--flight-dir "$dir/events")
  "${pin[@]}" nice -n 19 "$bin/analyzer" live --instance "$instance" --no-tui "${flight[@]}" >"$dir/analyzer.log" 2>&1 &
  local an=$!; pids+=("$an")
  if [ "$kind" = on ] && [ "${RECORD:-1}" != 0 ]; then
    "${pin[@]}" nice -n 19 "$bin/analyzer" record --instance "$instance" --out "$dir/run.mcap" --hlog-dir "$dir" >"$dir/record.log" 2>&1 &
    rec=$!; pids+=("$rec")
  fi
  sleep 1
  "$bin/plant-sim" --instance "$instance" --core 0 --sched "${IO_SCHED:-other}" --servo on --duration "$seconds" --quiet 2>"$dir/plant-sim.log" &
  local io=$!; pids+=("$io")
  sleep 0.5
  "$bin/supervisor" --instance "$instance" mode analyze >/dev/null 2>&1 || echo "  (mode analyze refused in $kind-$i)"
  local snaps=0 an_hwm=0 rec_hwm=0
  while kill -0 "$io" 2>/dev/null; do
    sleep 3
    if [ "$kind" = on ] && [ "${SNAPSHOTS:-1}" != 0 ] && kill -0 "$io" 2>/dev/null; then
      "$bin/supervisor" --instance "$instance" snapshot >/dev/null 2>&1 && snaps=$((snaps + 1))
    fi
    an_hwm=$(hwm_kb "$an")
    [ -n "$rec" ] && rec_hwm=$(hwm_kb "$rec")
  done
  wait "$io" || true
  sleep 2.5 # the last snapshot's after-window
  an_hwm=$(hwm_kb "$an")
  stop_and_reap "$an" ${rec:+"$rec"} "$rt"
  await_rt_loop_table "$rt" "$dir"
  "$bin/supervisor" --instance "$instance" cleanup >/dev/null 2>&1 || true
  local misses files
  misses=$(grep -o "deadline misses [0-9]*" "$dir/rt-loop.log" | tail -1 || true)
  files=$( (ls "$dir/events" 2>/dev/null || true) | wc -l)
  awk -v k="$kind" -v i="$i" -v m="$misses" -v s="$snaps" -v f="$files" -v a="$an_hwm" -v r="$rec_hwm" '
    $1=="period" || $1=="sample_to_command" {
      printf "%-3s run %d  %-18s p50 %8s  p99 %8s  p99.9 %9s  max %10s µs  %s; analyzer VmHWM %d kB, record %d kB, %d snapshots, %d event files\n", k, i, $1, $3, $5, $6, $8, m, a, r, s, f }' \
    "$dir/rt-loop-timing.txt"
}

for r in $(seq 1 "$rounds"); do
  one_run off "$r"
  one_run on "$r"
done
