#!/usr/bin/env bash
# Real-time tracking error of one controller mode with only the two loop
# processes running (no analyzer, no supervisor): plant-sim on core 0,
# rt-loop on core 1, robot servo on.
#
#   bench/track_rt.sh [SECONDS] [MODE] [RT_SCHED] [IO_SCHED]
#
# MODE track | track-peaks (default track-peaks); RT_SCHED / IO_SCHED fifo |
# other (default: rt-loop fifo, plant-sim other, i.e. `run.sh --tune`'s
# classes). Run it under the tuning as run.sh does:
#   target/release/rt-tune hold --shield-core 1 -- bench/track_rt.sh
# (rt-loop then starts in $NANOTRACK_RT_CPUSET, the cpuset with core 1).
# BIN=DIR takes the binaries from DIR (A/B of two builds).
# Prints the rms of the sensor reading after the first second (nm) from
# plant-sim's recording, and the two processes' miss counters.
source "$(dirname "$0")/prelude.sh"
secs=${1:-6}; mode=${2:-track-peaks}; rt_sched=${3:-fifo}; io_sched=${4:-other}
bin=${BIN:-target/release}
instance="trackrt$$"
dir=$(mktemp -d)
trap 'kill $rt_pid $io_pid 2>/dev/null || true; rm -rf "$dir"' EXIT
(
  [ -n "${NANOTRACK_RT_CPUSET:-}" ] && echo "$BASHPID" >"$NANOTRACK_RT_CPUSET/cgroup.procs"
  exec "$bin/rt-loop" --instance "$instance" --mode "$mode" --core 1 --sched "$rt_sched"
) >"$dir/rt.log" 2>&1 &
rt_pid=$!
sleep 0.5
"$bin/plant-sim" --instance "$instance" --core 0 --sched "$io_sched" --servo on \
  --duration "$secs" --record "$dir/rec.npy" >"$dir/io.log" 2>&1 &
io_pid=$!
wait $io_pid || true
kill -INT $rt_pid 2>/dev/null || true
wait $rt_pid 2>/dev/null || true
python3 - "$dir/rec.npy" <<'PY'
# NPY v1/v2 float64 C-order reader (no numpy needed): column 1 is measured_um.
import sys, struct, array, ast, math
raw = open(sys.argv[1], "rb").read()
major = raw[6]
hlen, off = (struct.unpack("<H", raw[8:10])[0], 10) if major == 1 else (struct.unpack("<I", raw[8:12])[0], 12)
header = ast.literal_eval(raw[off:off + hlen].decode("latin1"))
assert header["descr"] == "<f8" and not header["fortran_order"], header
rows, cols = header["shape"]
data = array.array("d"); data.frombytes(raw[off + hlen:])
y = [data[r * cols + 1] for r in range(20000, rows)]
print(f"rms after 1 s: {math.sqrt(sum(v * v for v in y) / len(y)) * 1e3:.2f} nm over {len(y)} samples")
PY
grep -h -E "stopped|safe state \(|missing|late" "$dir/rt.log" "$dir/io.log" | head -6
