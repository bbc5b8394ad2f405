#!/usr/bin/env bash
# How fast the loop can go (issue 19): the process set (plant-sim ⇄ rt-loop,
# track-peaks with C_mp, servo on; the controllers re-discretised at each rate
# from the same continuous design: config/paper.toml with sampling.fs_hz set) at
# 20, 40, 50 and 100 kHz, each beside the bare pacing loop at the same period, on
# the same core, class and wait strategy, with the RT core kept as busy as rt-loop
# keeps it (a spinning thread in rt-loop's class: a second busy vCPU costs the
# first on this VM class), interleaved: for ROUNDS rounds, for
# each rate, the set then the bare loop. Per rate (medians over the rounds, with
# their range): the I/O process's tick lateness p50/p99/p99.9 and its ratio to the
# bare loop's lateness (1 µs floor on the denominator), rt-loop's period p99,
# rt-loop's deadline misses (count and per cent of its cycles), sample→command
# latency percentiles, and the CPU of each process. A rate the settings refuse
# (the design's proof at that rate, a limit of the sampling section) is reported
# with the reason and skipped. Writes DIR/rate-scan.json, DIR/rate-scan.svg/png
# (lateness percentiles against the rate) and every stage's results.
#
#   bench/rate-scan.sh [--seconds N] [--rounds N] [--rates 20000,40000,...]
#                      [--json FILE] [--tune] [--out DIR]
#   --seconds N    per stage (default 5)
#   --rounds N     interleaved rounds (default 3)
#   --tune         the standard RT tuning (rt-loop SCHED_FIFO on core 1), as
#                  bench/latency.sh --tune
#
# NANOTRACK_BIN_DIR=DIR takes the binaries from DIR and does not build (the
# tests, as run.sh); otherwise they are built into target/release.
#
# Exit status: 0 done (targets are reported, not enforced); 1 a stage failed;
# 2 bad arguments.
source "$(dirname "$0")/prelude.sh"
seconds=5 rounds=3 rates=20000,40000,50000,100000 json="" tune=0 out=out/rate-scan
need() { [ $# -ge 2 ] || { echo "bench/rate-scan.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) need "$@"; seconds="$2"; shift ;;
    --rounds) need "$@"; rounds="$2"; shift ;;
    --rates) need "$@"; rates="$2"; shift ;;
    --json) need "$@"; json="$2"; shift ;;
    --tune) tune=1 ;;
    --out) need "$@"; out="$2"; shift ;;
    -h|--help) sed -n '2,29p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "bench/rate-scan.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done
[[ "$seconds" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "bench/rate-scan.sh: --seconds '$seconds': a number of seconds" >&2; exit 2; }
[[ "$rounds" =~ ^[1-9][0-9]*$ ]] || { echo "bench/rate-scan.sh: --rounds '$rounds': a whole number >= 1" >&2; exit 2; }
if [ -n "${NANOTRACK_BIN_DIR:-}" ]; then
  bin=$NANOTRACK_BIN_DIR
else
  cargo build --release --bins --quiet
  bin=target/release
fi
pids=()
cleanup() { for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
rt_sched=other
if [ $tune -eq 1 ]; then
  # The tuning held for the whole scan (restored when this script ends), as bench/latency.sh.
  hold_tuning "$bin"
  pids+=("$tuning_pid")
  rt_sched=fifo
fi
rm -rf "$out"; mkdir -p "$out"
accepted=()
for rate in ${rates//,/ }; do
  [[ "$rate" =~ ^[0-9]+$ ]] || { echo "bench/rate-scan.sh: rate '$rate': a whole number of Hz" >&2; exit 2; }
  config="$out/config-$rate.toml"
  sed -E "s/^fs_hz = [0-9.eE+-]+/fs_hz = $rate.0/" config/paper.toml > "$config"
  # The settings at this rate: validated and the four loops proven, as rt-loop will.
  if ! "$bin/analyzer" design --config "$config" --json > "$out/design-$rate.json" 2> "$out/design-$rate.err"; then
    echo "rate $rate Hz: refused: $(tail -1 "$out/design-$rate.err")" | tee -a "$out/refused.txt" >&2
    continue
  fi
  accepted+=("$rate")
done
[ ${#accepted[@]} -gt 0 ] || { echo "bench/rate-scan.sh: every rate was refused" >&2; exit 1; }
for round in $(seq "$rounds"); do
  for rate in "${accepted[@]}"; do
    period_us=$(python3 -c "print(1e6 / $rate)")
    dir="$out/$rate/round-$round"
    mkdir -p "$dir/set" "$dir/bare"
    echo "round $round, $rate Hz: the process set, then the bare pacing loop at $period_us µs" >&2
    "$bin/latency-bench" process-set --bin "$bin" --config "$out/config-$rate.toml" --duration "$seconds" \
      --out "$dir/set" --core 0 --rt-core 1 --rt-sched "$rt_sched" > "$dir/set.log" 2>&1 \
      || { echo "bench/rate-scan.sh: the set at $rate Hz failed:" >&2; tail -5 "$dir/set.log" >&2; exit 1; }
    "$bin/latency-bench" pacing --period-us "$period_us" --duration "$seconds" --out "$dir/bare" \
      --core 0 --busy-core 1 --busy-sched "$rt_sched" > "$dir/bare.log" 2>&1 \
      || { echo "bench/rate-scan.sh: the bare loop at $rate Hz failed:" >&2; tail -5 "$dir/bare.log" >&2; exit 1; }
  done
done
python3 tools/rate_scan_report.py "$out" "${json:-$out/rate-scan.json}"
"$bin/latency-bench" rate-plot --input "${json:-$out/rate-scan.json}" --out "$out/rate-scan" \
  || echo "bench/rate-scan.sh: warning: no plot" >&2
