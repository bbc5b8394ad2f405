#!/usr/bin/env bash
# The test command of the README: every unit, golden and process-level test.
set -euo pipefail
cd "$(dirname "$0")"
cargo build --workspace --release --bins
cargo test --workspace --release --no-fail-fast "$@"
