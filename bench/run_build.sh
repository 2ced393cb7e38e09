#!/usr/bin/env bash
# The whole-build benchmark: `oxemix build` at --jobs 1 and 2 against the Python path (TFDS
# reading + the same mapping + lerobot's writer, bench/python_port.py) on the same Bridge-sized
# RLDS dataset (256x256 JPEG cameras, 8 shards, written by TFDS's own builder); then
# `oxemix verbalize` on the built corpus.
# Usage: bench/run_build.sh [EPISODES]   (default 120). Needs a Python >= 3.12 with lerobot 0.6.1,
# tensorflow-cpu and tensorflow-datasets: set PORT_PYTHON to it.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes="${1:-120}"
work="${BENCH_DIR:-/tmp/oxemix-build-bench}"
py="${PORT_PYTHON:?set PORT_PYTHON to a python with lerobot, tensorflow and tensorflow-datasets}"
data="$work/bridge_bench/1.0.0"
if [ ! -d "$data" ]; then
  "$py" tests/fixtures/rlds/generate_rlds_fixtures.py --bench "$work" "$episodes"
fi
cat > "$work/mixture.toml" <<TOML
[mixture]
name = "bench"

[[dataset]]
manifest = "$PWD/manifests/bridge_orig.toml"
data = "$data"
TOML
cargo build --release -p oxemix --locked
bin="${CARGO_TARGET_DIR:-target}/release/oxemix"
TIMEFORMAT='{"wall_s": %R, "user_s": %U, "sys_s": %S}'
for jobs in 1 2; do
  rm -rf "$work/corpus"
  echo "== oxemix build --jobs $jobs"
  time "$bin" build --manifest "$work/mixture.toml" --out "$work/corpus" --jobs "$jobs" --json > "$work/summary.json"
  grep -E '"(episodes|frames)"' "$work/summary.json" | head -2
done
echo "== oxemix verbalize (on the --jobs 2 corpus)"
time "$bin" verbalize --corpus "$work/corpus" --json | grep -E '"(frames|descriptions_per_second)"' | tail -2
echo "== python: tensorflow-datasets + lerobot writer"
"$py" bench/python_port.py "$data" "$work/port"
