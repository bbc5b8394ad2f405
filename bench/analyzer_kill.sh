#!/usr/bin/env bash
# rt-loop's timing with and without an analyzer being SIGKILLed: the set in
# real time (plant-sim core 0, rt-loop core 1, both spinning, analyze mode,
# analyzer live at nice 19), SECONDS per run (default 20), ROUNDS pairs
# (default 3), alternating: a run with the analyzer left alone, then a run in
# which the analyzer is SIGKILLed and restarted every 2 s. Prints rt-loop's
# p50/p99/p99.9 of the period and sample-to-command histograms of each run
# (from rt-loop-timing.txt); the differences between the two kinds of runs
# are to be compared with the spread within one kind.
#   bench/analyzer_kill.sh [SECONDS] [ROUNDS] [OUT]
# RT_SCHED=fifo runs rt-loop SCHED_FIFO (priority 80) as the tuned run.sh
# does; under `target/release/rt-tune hold --shield-core 1 -- bench/analyzer_kill.sh`
# rt-loop then starts in $NANOTRACK_RT_CPUSET, the cpuset with core 1, and
# everything else (analyzer included) runs on core 0.
source "$(dirname "$0")/prelude.sh"
seconds=${1:-20}
rounds=${2:-3}
out=${3:-out/analyzer-kill}
mkdir -p "$out"
cargo build --release --bins --quiet
bin=./target/release
pids=()
cleanup() { for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

one_run() { # kind run-index
  local kind=$1 i=$2 instance="akb$$x$2$1" dir="$out/$1-$2"
  mkdir -p "$dir"
  "$bin/supervisor" --instance "$instance" cleanup >/dev/null 2>&1 || true
  (
    [ -n "${NANOTRACK_RT_CPUSET:-}" ] && echo "$BASHPID" >"$NANOTRACK_RT_CPUSET/cgroup.procs"
    exec "$bin/rt-loop" --instance "$instance" --core 1 --sched "${RT_SCHED:-other}" --out "$dir"
  ) 2>"$dir/rt-loop.log" &
  local rt=$!; pids+=("$rt")
  nice -n 19 "$bin/analyzer" live --instance "$instance" --no-tui >"$dir/analyzer.log" 2>&1 &
  local an=$!; pids+=("$an")
  sleep 1
  "$bin/plant-sim" --instance "$instance" --core 0 --sched other --servo on --duration "$seconds" --quiet 2>"$dir/plant-sim.log" &
  local io=$!; pids+=("$io")
  sleep 0.5
  "$bin/supervisor" --instance "$instance" mode analyze >/dev/null 2>&1 || echo "  (mode analyze refused in $kind-$i)"
  local kills=0
  while kill -0 "$io" 2>/dev/null; do
    sleep 2
    if [ "$kind" = kill ] && kill -0 "$io" 2>/dev/null; then
      kill -KILL "$an" 2>/dev/null || true; wait "$an" 2>/dev/null || true
      nice -n 19 "$bin/analyzer" live --instance "$instance" --no-tui >>"$dir/analyzer.log" 2>&1 &
      an=$!; pids+=("$an"); kills=$((kills + 1))
    fi
  done
  wait "$io" || true
  stop_and_reap "$an" "$rt"
  await_rt_loop_table "$rt" "$dir"
  "$bin/supervisor" --instance "$instance" cleanup >/dev/null 2>&1 || true
  local misses
  misses=$(grep -o "deadline misses [0-9]*" "$dir/rt-loop.log" | tail -1 || true)
  awk -v k="$kind" -v i="$i" -v n="$kills" -v m="$misses" '
    $1=="period" || $1=="sample_to_command" {
      printf "%-5s run %d (%2d analyzer kills)  %-18s p50 %8s  p99 %8s  p99.9 %9s  max %10s µs  %s\n", k, i, n, $1, $3, $5, $6, $8, m }' \
    "$dir/rt-loop-timing.txt"
}

for r in $(seq 1 "$rounds"); do
  one_run none "$r"
  one_run kill "$r"
done
