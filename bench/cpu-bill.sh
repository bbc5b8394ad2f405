#!/usr/bin/env bash
# What the set costs in CPU at 20 kHz (issue 19): plant-sim (the sample clock,
# core 0) and rt-loop (track-peaks, core 1) with the two that watch a set on a
# bench beside them, as `./run.sh --interactive` starts them: the analyzer's
# live view (its terminal view with its defaults, in a pseudo-terminal from
# script(1)) and `supervisor watch`, both at nice 19. Four configurations,
# interleaved for ROUNDS rounds (A B C D A B C D ...):
#
#   spin        every loop busy-polls the whole period (the default)
#   sleep-spin  the loops sleep until --spin-margin-us before each deadline
#   each without and with the standard RT tuning (`rt-tune hold --shield-core
#   1`: RT throttling off, cpu_dma_latency 0, core 1 shielded; rt-loop
#   SCHED_FIFO 80), as ./run.sh --no-tune and --tune
#
# Per configuration and process: CPU in % of one core (user + system time over
# the measured wall time, /proc/PID/stat), median over the rounds with its range,
# and the loop's deadline misses beside it. Writes DIR/cpu-bill.json and every
# stage's results (DIR/<config>/round-K/).
#
#   bench/cpu-bill.sh [--seconds N] [--rounds N] [--spin-margin-us N] [--json FILE] [--out DIR]
#   --seconds N    per stage (default 5)
#   --rounds N     interleaved rounds (default 3)
#
# Exit status: 0 done; 1 a stage failed; 2 bad arguments.
source "$(dirname "$0")/prelude.sh"
seconds=5 rounds=3 margin=20 json="" out=out/cpu-bill
need() { [ $# -ge 2 ] || { echo "bench/cpu-bill.sh: $1 needs a value" >&2; exit 2; }; }
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) need "$@"; seconds="$2"; shift ;;
    --rounds) need "$@"; rounds="$2"; shift ;;
    --spin-margin-us) need "$@"; margin="$2"; shift ;;
    --json) need "$@"; json="$2"; shift ;;
    --out) need "$@"; out="$2"; shift ;;
    -h|--help) sed -n '2,24p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "bench/cpu-bill.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done
[[ "$seconds" =~ ^[0-9]+([.][0-9]+)?$ ]] || { echo "bench/cpu-bill.sh: --seconds '$seconds': a number of seconds" >&2; exit 2; }
[[ "$rounds" =~ ^[1-9][0-9]*$ ]] || { echo "bench/cpu-bill.sh: --rounds '$rounds': a whole number >= 1" >&2; exit 2; }
[[ "$margin" =~ ^[0-9]+$ ]] || { echo "bench/cpu-bill.sh: --spin-margin-us '$margin': a whole number of µs" >&2; exit 2; }
command -v script >/dev/null || { echo "bench/cpu-bill.sh: script(1) (util-linux) is needed for the analyzer's terminal view" >&2; exit 2; }
cargo build --release --bins --quiet
bin=target/release
rm -rf "$out"; mkdir -p "$out"
for round in $(seq "$rounds"); do
  for wait in spin sleep-spin; do
    for tune in no-tune tune; do
      config="$wait-$tune"
      dir="$out/$config/round-$round"
      mkdir -p "$dir"
      echo "round $round: $wait, $tune" >&2
      stage=("$bin/latency-bench" process-set --bin "$bin" --duration "$seconds" --out "$dir" --observers
             --core 0 --rt-core 1 --wait "$wait" --spin-margin-us "$margin")
      if [ "$tune" = tune ]; then
        "$bin/rt-tune" hold --quiet --shield-core 1 -- "${stage[@]}" --rt-sched fifo > "$dir/stage.log" 2>&1
      else
        "${stage[@]}" --rt-sched other > "$dir/stage.log" 2>&1
      fi || { echo "bench/cpu-bill.sh: $config failed:" >&2; tail -5 "$dir/stage.log" >&2; exit 1; }
    done
  done
done
python3 tools/cpu_bill_report.py "$out" "${json:-$out/cpu-bill.json}"
