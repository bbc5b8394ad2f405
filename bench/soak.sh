#!/usr/bin/env bash
# Soak: the whole set in real time (plant-sim core 0, rt-loop core 1, both
# spinning as in run.sh; analyzer live and supervisor watch at nice 19;
# track-peaks) for DURATION seconds (default 600). Prints and writes
# OUT/summary.txt (telemetry lost, RSS per process, deadline misses) and
# OUT/rss.csv. It is tests/tests/soak.rs (the CI test runs the same for 20 s
# with sleep-spin) with the length and layout given here.
#   bench/soak.sh [DURATION] [OUT]    environment: NANOTRACK_SOAK_WAIT, NANOTRACK_SOAK_MODE,
#                                     NANOTRACK_SOAK_SCHED (other | fifo)
# The tuned layout of run.sh (rt-loop SCHED_FIFO alone on a shielded core 1):
#   NANOTRACK_SOAK_SCHED=fifo target/release/rt-tune hold --shield-core 1 -- bench/soak.sh 600
source "$(dirname "$0")/prelude.sh"
duration=${1:-600}
out=${2:-out/soak}
mkdir -p "$out"
out=$(cd "$out" && pwd)
cargo build --release --bins --quiet
NANOTRACK_SOAK_SECONDS="$duration" NANOTRACK_SOAK_OUT="$out" \
NANOTRACK_SOAK_WAIT="${NANOTRACK_SOAK_WAIT:-spin}" NANOTRACK_SOAK_MODE="${NANOTRACK_SOAK_MODE:-track-peaks}" \
  cargo test --release -p nanotrack-tests --test soak -- --nocapture --test-threads 1
echo "written: $out/summary.txt $out/rss.csv $out/rt-loop-timing.txt $out/plant-sim-timing.txt"
