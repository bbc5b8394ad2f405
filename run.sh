#!/usr/bin/env bash
# nanotrack: start the process set and run the paper's experiment.
#
#   ./run.sh                 real time at 20 kHz: plant-sim (I/O, the sample
#                            clock) on core 0, rt-loop (the controller) on
#                            core 1, analyzer and supervisor beside them; runs
#                            `supervisor experiment paper`, prints the table,
#                            writes out/report.md, out/paper.json, out/*.hlog.
#                            Each tracking row is judged on its clean 100 ms
#                            blocks (no stall of >= 4 periods, nor the loop's
#                            settling after one); each window's stalls, the
#                            host's steal of the RT core and the RT thread's
#                            run delay are printed beside the table. A trip
#                            re-arms the loop and repeats the phase.
#                            As root it applies the standard real-time tuning
#                            for the run and restores it on exit (see --tune).
#   ./run.sh --lockstep      the same, as fast as it can go (bit-reproducible)
#   ./run.sh --interactive   start the set with the analyzer's live view in
#                            this terminal; drive it with the supervisor from
#                            another one; q or Ctrl-C stops everything
#   ./run.sh --headless      start the set with no user interface and keep it
#                            running until SIGINT or SIGTERM (scripts, tests)
#   --tune                   the standard RT tuning (the default as root): RT
#                            throttling off, cpu_dma_latency held at 0, core 1
#                            shielded (every other task and IRQ moved to core
#                            0), rt-loop SCHED_FIFO 80; all restored on exit
#                            The tuning is shared with other tuned runs where
#                            it can be; core 1 cannot: while another tuned run
#                            holds it, this one is refused (exit 3). A run
#                            killed by SIGKILL is restored by rt-tune's guardian
#                            or the next run (`target/release/rt-tune restore`)
#   --no-tune                leave the system as it is; rt-loop SCHED_OTHER
#   --experiment NAME        which experiment: paper (the default: the table
#                            above, out/paper.json, out/report.md) or identify
#                            (only the identification with C_60, the fit of
#                            the plant's modes and the notch proposal:
#                            out/identify.json, out/identify.md, out/plant.toml
#                            with the fitted [plant], Fig. 4, each pass's
#                            record out/identify-pass-K.npy) or auto-peaks
#                            (robot servo on: C_m, the configured C_mp, then
#                            peak filters designed for the lines found in
#                            0.5 s of C_m's error, gated and switched in:
#                            out/auto-peaks.json, out/auto-peaks.md; with
#                            --track the filters follow lines that move) or
#                            autotune (the crossover and γ of eq. (4)-(7)
#                            chosen for the measured disturbance under the
#                            margin floors, switched in, measured, reverted
#                            if worse: out/autotune.json, out/autotune.md)
#   --track                  with --experiment auto-peaks: the filters go in
#                            tracked (their frequency follows the line within
#                            a range rt-loop proves first), the error followed
#                            to 1 s past a configured sweep's end
#   --plant FILE             with --experiment autotune: d̂ and the predictions
#                            on this fitted [plant] (the plant.toml of
#                            --experiment identify) instead of the config's
#   --web [ADDR]             the analyzer as the web view, `analyzer serve`, on
#                            ADDR (default 127.0.0.1:8080; docs/web.md): the
#                            error PSD, |S|, loop timing and health in a
#                            browser, JSON under /api/; read-only; its log
#                            in DIR/web.log
#   --allow-control          with --web: mode changes from the page, with the
#                            token it prints (also in DIR/web-token, 0600)
#   --zenoh [ENDPOINT]       also start nanotrack-bridge: the set's status,
#                            events, decimated telemetry and timing on Zenoh
#                            under nanotrack/<instance>/, read-only, listening
#                            on ENDPOINT (default tcp/127.0.0.1:7447;
#                            docs/zenoh.md); its log in DIR/bridge.log
#   --config FILE            the settings the set runs with (default
#                            config/paper.toml): rt-loop, plant-sim and the
#                            experiment all read it
#   --instance NAME          iceoryx2 instance (default nanotrack)
#   --out DIR                where results go (default out); one run at a time:
#                            DIR/.run.lock is held while this run or anything
#                            it started lives, a second run on DIR is refused
#                            (exit 2) and nothing of the first one's is removed
#   --io 'COMMAND'           start this I/O process instead of plant-sim, e.g.
#                            a hardware driver, or io-replay playing a recording:
#                            --io 'target/release/io-replay --trace off.npy
#                                  --trace-servo-on on.npy'
#                            It is run as sh -c 'exec COMMAND --instance NAME'
#                            (plus --pace lockstep with --lockstep), stderr in
#                            DIR/io.log; docs/io-driver.md is its contract and
#                            `io-conformance --driver 'COMMAND'` checks it.
#
# Exit status of a run of the experiment:
#   0  every figure within tolerance
#   1  a figure out of tolerance on the blocks the machine left clean: the
#      controller (the software) is wrong
#   2  bad arguments, --out held by another run, or the I/O process died
#   3  the machine: fewer than half of a tracking window's blocks were clean
#      (the host took the time), or core 1 is held by another tuned run
#   5  the set stopped running during the experiment (no telemetry)
#   6  the experiment was stopped by a signal (the loop left in analyze,
#      the excitation off); run.sh itself exits 130/143 on SIGINT/SIGTERM
#
# Every process the set starts dies with this script (SIGTERM when its
# parent dies: NANOTRACK_PARENT_PID, realtime::launcher), so a SIGKILLed
# run.sh leaves nothing running. NANOTRACK_BIN_DIR=DIR takes the binaries
# from DIR and does not build (the tests); otherwise they are built into
# ${CARGO_TARGET_DIR:-target}/release.
set -euo pipefail
cd "$(dirname "$0")"

lockstep=0 interactive=0 headless=0 instance=nanotrack out=out io_cmd=""
experiment=paper config=config/paper.toml track=() plant=()
tune=auto tuned=0 web="" allow_control=0 zenoh=""
args=("$@")
while [ $# -gt 0 ]; do
  case "$1" in
    --lockstep) lockstep=1 ;;
    --interactive) interactive=1 ;;
    --headless) headless=1 ;;
    --tune) tune=1 ;;
    --no-tune) tune=0 ;;
    --tuned-child) tuned=1 ;;
    --instance) instance="$2"; shift ;;
    --out) out="$2"; shift ;;
    --io) io_cmd="$2"; shift ;;
    --experiment) experiment="$2"; shift ;;
    --config) config="$2"; shift ;;
    --track) track=(--track) ;;
    --plant) plant=(--plant "$2"); shift ;;
    --web)
      # An optional address follows (anything that is not the next option).
      if [ $# -gt 1 ] && [ "${2#--}" = "$2" ]; then web="$2"; shift; else web=127.0.0.1:8080; fi ;;
    --allow-control) allow_control=1 ;;
    --zenoh)
      # An optional endpoint follows (anything that is not the next option).
      if [ $# -gt 1 ] && [ "${2#--}" = "$2" ]; then zenoh="$2"; shift; else zenoh=tcp/127.0.0.1:7447; fi ;;
    -h|--help) awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit 0 ;;
    *) echo "run.sh: unknown argument '$1' (see ./run.sh --help)" >&2; exit 2 ;;
  esac
  shift
done
case "$experiment" in
  paper|identify|auto-peaks|autotune) ;;
  *) echo "run.sh: unknown experiment '$experiment' (paper, identify, auto-peaks or autotune)" >&2; exit 2 ;;
esac
if [ "${#track[@]}" -gt 0 ] && [ "$experiment" != auto-peaks ]; then
  echo "run.sh: --track goes with --experiment auto-peaks only" >&2; exit 2
fi
if [ "${#plant[@]}" -gt 0 ] && [ "$experiment" != autotune ]; then
  echo "run.sh: --plant goes with --experiment autotune" >&2; exit 2
fi
if [ ! -r "$config" ]; then
  echo "run.sh: cannot read the config '$config'" >&2; exit 2
fi
if [ $allow_control -eq 1 ] && [ -z "$web" ]; then
  echo "run.sh: --allow-control goes with --web only" >&2; exit 2
fi
if [ $interactive -eq 1 ] && [ $headless -eq 1 ]; then
  echo "run.sh: --interactive and --headless exclude each other" >&2; exit 2
fi
if [ "$tune" = auto ]; then
  # Lockstep has no clock to protect; real time is tuned where permitted.
  if [ $lockstep -eq 0 ] && [ "$(id -u)" = 0 ]; then tune=1; else tune=0; fi
fi

if [ -n "${NANOTRACK_BIN_DIR:-}" ]; then
  bin=$NANOTRACK_BIN_DIR
else
  echo "run.sh: building (release)…" >&2
  cargo build --release --workspace --bins --quiet
  bin=${CARGO_TARGET_DIR:-target}/release
fi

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
if [ $tune -eq 1 ] && [ $tuned -eq 0 ]; then
  # Re-run under rt-tune, which applies the tuning, forwards signals and
  # restores everything when this script's child copy exits.
  echo "run.sh: applying the real-time tuning for this run (restored on exit; --no-tune skips it)" >&2
  trap - EXIT INT TERM
  exec "$bin/rt-tune" hold --instance "$instance" --shield-core 1 -- "$0" "${args[@]}" --tuned-child
fi

# The output directory is this run's while it (or anything it started) lives:
# the lock is on fd 9, which every child inherits.
mkdir -p "$out"
if command -v flock >/dev/null; then
  exec 9<>"$out/.run.lock"
  if ! flock -n 9; then
    echo "run.sh: $out is in use by another run (pid $(cat "$out/.run.lock" 2>/dev/null || echo '?')); use another --out" >&2
    exit 2
  fi
  echo "$$" >"$out/.run.lock"
else
  echo "run.sh: warning: no flock(1): $out is not protected against a concurrent run" >&2
fi
rm -f "$out/paper.json" "$out/report.md" "$out/identify.json" "$out/identify.md" \
  "$out/auto-peaks.json" "$out/auto-peaks.md" "$out/autotune.json" "$out/autotune.md" \
  "$out/plant.toml" "$out"/identify-pass-*.npy "$out"/*.hlog "$out"/.*.partial "$out/web-token"
# Every process started from here gets SIGTERM when this script dies.
export NANOTRACK_PARENT_PID=$$
if [ $tuned -eq 1 ]; then
  # rt-loop SCHED_FIFO on the shielded core, the I/O process SCHED_OTHER:
  # a stall of the simulator only delays its clock (BENCHMARKS.md).
  sched=fifo
fi

pace=realtime
[ $lockstep -eq 1 ] && pace=lockstep
# Core layout (BENCHMARKS.md): the I/O process on core 0, rt-loop on core 1,
# both spinning; analyzer and supervisor sleep between polls and share the
# cores at nice 19, so that their wake-ups do not preempt the two loops.
(
  # On a shielded core 1 the RT process starts in the cpuset that still has it.
  if [ -n "${NANOTRACK_RT_CPUSET:-}" ]; then
    echo "$BASHPID" >"$NANOTRACK_RT_CPUSET/cgroup.procs" ||
      echo "run.sh: warning: cannot move rt-loop to $NANOTRACK_RT_CPUSET" >&2
  fi
  exec "$bin/rt-loop" --instance "$instance" --config "$config" --core 1 --sched "$sched" --out "$out"
) 2>"$out/rt-loop.log" &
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
    "$bin/supervisor" --instance "$instance" status 2>/dev/null | grep -Eq '^io +running' && break
    if ! kill -0 "$io_pid" 2>/dev/null; then
      echo "run.sh: the I/O process '$io_cmd' exited; its stderr:" >&2
      cat "$out/io.log" >&2
      exit 2
    fi
    sleep 0.1
  done
else
  "$bin/plant-sim" --instance "$instance" --config "$config" --pace "$pace" --core 0 --sched "$io_sched" --out "$out" 2>"$out/plant-sim.log" &
  pids+=($!)
fi
if [ $interactive -eq 1 ]; then
  echo "run.sh: the set runs as instance '$instance'; from another terminal e.g." >&2
  echo "  $bin/supervisor --instance $instance watch" >&2
  echo "  $bin/supervisor --instance $instance mode analyze" >&2
  echo "  $bin/supervisor --instance $instance experiment paper --report $out" >&2
  sleep 2
  # The live view in this terminal; quitting it stops the set.
  nice -n 19 "$bin/analyzer" live --instance "$instance" --config "$config" --flight-dir "$out/events" 2>"$out/analyzer.log"
  exit 0
fi
if [ "${NANOTRACK_NO_ANALYZER:-0}" != 1 ] && [ -z "$web" ]; then
  # In real time the analyzer yields to the two loops (nice 19); in lockstep
  # there is no clock to protect and it must keep up with a loop running at
  # 20x real time, so it runs at the loops' priority.
  analyzer_nice=19
  [ $lockstep -eq 1 ] && analyzer_nice=0
  # Its flight recorder writes the seconds around a trip, a burst of misses, a sensor
  # loss or `supervisor snapshot` to $out/events/<UTC>-<cause>.mcap (docs/recording.md).
  nice -n "$analyzer_nice" "$bin/analyzer" live --instance "$instance" --no-tui \
    --config "$config" --flight-dir "$out/events" >"$out/analyzer.log" 2>&1 &
  pids+=($!)
fi
if [ -n "$web" ]; then
  control_flag=()
  [ $allow_control -eq 1 ] && control_flag=(--allow-control)
  # Beside the loops like the analyzer (nice 19 in real time); its stderr says the URL.
  web_nice=19
  [ $lockstep -eq 1 ] && web_nice=0
  # It is the set's analyzer then (the same intake as `analyzer live --no-tui`, its
  # flight recorder and results service): one intake, not two, on the loops' cores.
  nice -n "$web_nice" "$bin/analyzer" serve --instance "$instance" --listen "$web" \
    --config "$config" --flight-dir "$out/events" --hlog-dir "$out" \
    --token-file "$out/web-token" "${control_flag[@]}" >"$out/web.log" 2>&1 &
  pids+=($!)
  for _ in $(seq 50); do grep -q "web view on" "$out/web.log" 2>/dev/null && break; sleep 0.1; done
  grep -E "web view on|WARNING" "$out/web.log" | sed 's/^analyzer: /run.sh: /' >&2 || {
    echo "run.sh: analyzer serve did not start; its output:" >&2; cat "$out/web.log" >&2; exit 2; }
fi
if [ -n "$zenoh" ]; then
  # Beside the loops like the analyzer (nice 19 in real time): a slow or cut network
  # costs the bridge samples (counted in its status), never the loops.
  bridge_nice=19
  [ $lockstep -eq 1 ] && bridge_nice=0
  nice -n "$bridge_nice" "$bin/nanotrack-bridge" --instance "$instance" --config "$config" \
    --listen "$zenoh" >"$out/bridge.log" 2>&1 &
  pids+=($!)
  for _ in $(seq 50); do grep -q "on Zenoh under" "$out/bridge.log" 2>/dev/null && break; sleep 0.1; done
  grep -E "on Zenoh under|warning" "$out/bridge.log" | sed 's/^nanotrack-bridge: /run.sh: /' >&2 || {
    echo "run.sh: nanotrack-bridge did not start; its output:" >&2; cat "$out/bridge.log" >&2; exit 2; }
fi
if [ $headless -eq 1 ]; then
  echo "run.sh: the set runs headless as instance '$instance' until SIGINT or SIGTERM" >&2
  # `wait` returns at once on a trapped signal (a foreground sleep would not);
  # a short sleep, so that one orphaned by a SIGKILL ends by itself.
  while true; do
    sleep 1 9>&- &
    wait $! || true
  done
fi

set +e
# The experiment reads the telemetry as the analyzer does: in lockstep it
# runs beside the loops at their priority, or it loses samples and renders
# its report while starved (nice 19 there cost 6 580 lost samples and a
# minute of rendering in one run).
supervisor_nice=19
[ $lockstep -eq 1 ] && supervisor_nice=0
# In the background and waited for, so that a signal (the parent-death
# SIGTERM from rt-tune, a SIGTERM) ends the run at once.
nice -n "$supervisor_nice" "$bin/supervisor" --instance "$instance" experiment "$experiment" \
  --config "$config" --json "$out/$experiment.json" --report "$out" "${track[@]}" "${plant[@]}" &
pids+=($!)
wait $!
rc=$?
set -e
exit $rc
