# shellcheck shell=bash
# Sourced first by every benchmark: bash's strict mode, the machine lock, and the
# workspace root as the working directory.
#
# The benchmark runs under the machine lock, /tmp/nanotrack-machine.lock (testkit's
# MACHINE_LOCK, the lock rt-tune's own tests take). Two benchmarks, or a benchmark and a tuned test, then never overlap:
# rt-tune shares the machine's tuning between concurrent holders, so an overlap would
# not fail, it would quietly measure the other run's load.
#
# The script is run again by flock(1), which alone holds the lock (`-o`: the set's
# processes, which can outlive a killed benchmark, do not inherit it) until the script
# ends. The lock is not taken again where it is already ours:
# - NANOTRACK_MACHINE_LOCK_HELD=1: a benchmark run by another (wait-strategies.sh runs
#   latency.sh);
# - a descriptor of the lock file handed down by the caller: the benchmark was started
#   as `flock /tmp/nanotrack-machine.lock bench/…`.
set -euo pipefail
nanotrack_machine_lock=/tmp/nanotrack-machine.lock
nanotrack_lock_ours() {
  [ -n "${NANOTRACK_MACHINE_LOCK_HELD:-}" ] && return 0
  local fd
  for fd in /proc/$$/fd/*; do
    [ "$(readlink "$fd" 2>/dev/null)" = "$nanotrack_machine_lock" ] && return 0
  done
  return 1
}
if ! nanotrack_lock_ours; then
  if command -v flock >/dev/null; then
    export NANOTRACK_MACHINE_LOCK_HELD=1
    if ! flock -n "$nanotrack_machine_lock" true; then
      echo "$0: waiting for the machine lock ($nanotrack_machine_lock: another benchmark or tuned test is running)" >&2
    fi
    exec flock -o "$nanotrack_machine_lock" bash "$0" "$@"
  fi
  echo "$0: warning: no flock(1): this benchmark is not kept apart from other tuned runs" >&2
fi
cd "$(dirname "${BASH_SOURCE[0]}")/.."

# Shared steps of the benchmarks.

# Stops each process named (SIGTERM) and reaps it; one already gone is skipped.
stop_and_reap() {
  local pid
  for pid in "$@"; do
    kill -TERM "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
  done
}

# Waits (up to 10 s) for rt-loop (pid $1) to be gone with its timing table written in
# directory $2: bash may already have reaped it while it was still writing.
await_rt_loop_table() {
  local _
  for _ in $(seq 100); do
    kill -0 "$1" 2>/dev/null || [ ! -e "$2/rt-loop-timing.txt" ] || break
    sleep 0.1
  done
}

# Holds the standard RT tuning (`rt-tune hold`, binaries in $1) in the background until
# the benchmark stops it: its pid is left in `tuning_pid`.
hold_tuning() {
  "$1/rt-tune" hold --quiet -- sleep 1000000 &
  tuning_pid=$!
  sleep 0.2
}
