#!/usr/bin/env bash
# The paper experiment with io-replay in place of plant-sim, fed by a
# recording of plant-sim's disturbance (issue 8's acceptance run).
#
#   bench/io-replay.sh [--realtime] [--seed N] [--seconds S] [--out DIR]
#
# 1. records plant-sim's output disturbance at the sensor (the disturbance_um
#    column of --record: what the sensor reads at 0 A with the plant at rest),
#    one trace with the robot servo off and one with it on, S seconds each
#    (default 110 s, longer than the experiment, so the traces do not loop),
#    both in real time and at the same time (no controller: 0 A);
# 2. runs ./run.sh --lockstep (or real time with --realtime) with
#    --io 'io-replay --trace off.npy --trace-servo-on on.npy'; the servo of
#    each command chooses the trace. Prints the experiment's table; exit
#    status is run.sh's.
# --seed N records with another disturbance seed than config/paper.toml's.
source "$(dirname "$0")/prelude.sh"

pace=--lockstep seed="" seconds=110 out=out/io-replay
while [ $# -gt 0 ]; do
  case "$1" in
    --realtime) pace="" ;;
    --seed) seed="--seed $2"; shift ;;
    --seconds) seconds="$2"; shift ;;
    --out) out="$2"; shift ;;
    -h|--help) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "io-replay.sh: unknown argument '$1'" >&2; exit 2 ;;
  esac
  shift
done

cargo build --release --workspace --bins --quiet
mkdir -p "$out"
bin=target/release
echo "io-replay.sh: recording ${seconds} s of plant-sim's disturbance (servo off and on)…" >&2
pids=()
trap 'for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done' EXIT
for servo in off on; do
  # shellcheck disable=SC2086
  "$bin/plant-sim" --instance "iorec-$servo-$$" --quiet --servo "$servo" $seed \
    --duration "$seconds" --wait sleep-spin --record "$out/$servo.npy" 2>"$out/record-$servo.log" &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
pids=()
./run.sh $pace --instance "ioreplay$$" --out "$out" \
  --io "$bin/io-replay --lockstep-timeout 30 --trace $out/off.npy --trace-servo-on $out/on.npy"
