#!/usr/bin/env bash
# Lockstep simulation throughput through the processes: plant-sim --pace
# lockstep with rt-loop in track-peaks, N samples (default 1 000 000 = 50 s
# of simulated time); prints wall time and the multiple of real time.
# The in-process figure is the criterion bench `lockstep_one_second`
# (cargo bench -p control --bench controller_step).
source "$(dirname "$0")/prelude.sh"
samples=${1:-1000000}
cargo build --release -p rt-loop -p plant-sim --quiet
instance="lsbench$$"
./target/release/rt-loop --instance "$instance" --mode track-peaks --sched other --core 1 2>/dev/null &
rt=$!
trap 'kill -TERM $rt 2>/dev/null || true; wait 2>/dev/null || true' EXIT
sleep 0.3
start=$(date +%s.%N)
./target/release/plant-sim --instance "$instance" --pace lockstep --samples "$samples" --servo on --core 0 --quiet 2>/dev/null
end=$(date +%s.%N)
python3 - "$start" "$end" "$samples" <<'PY'
import sys
start, end, n = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
wall = end - start
print(f"lockstep through the processes: {n} samples ({n/20000:.1f} s simulated) in {wall:.2f} s wall: "
      f"{n/wall:,.0f} samples/s = {n/20000/wall:.1f} x real time")
PY
