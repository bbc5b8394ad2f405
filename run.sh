#!/usr/bin/env bash
# nanotrack main job. Today: builds in release and prints the design report of
# the paper's four controllers (loop figures of the continuous and sampled
# loops, |S| at the robot's lines, discrete coefficients) and writes the
# design figures to out/design/. The real-time process set joins here as it
# lands (see the README).
set -euo pipefail
cd "$(dirname "$0")"
cargo build --release -p analyzer --quiet
mkdir -p out
./target/release/analyzer design --config config/paper.toml --plots out/design "$@"
