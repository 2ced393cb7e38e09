#!/usr/bin/env bash
# The LeRobot-source benchmark: `oxemix build` of an OXE-AugE-shaped LeRobot v3.0 dataset written
# by lerobot 0.6.1 (tests/fixtures/generate_auge_fixture.py --bench: three AV1 cameras), mapped
# for one rendered robot (manifests/oxe_auge_ur5e.toml), once copying the source's video packets
# (the default) and once with --reencode; both at --jobs 2, release build.
# Usage: bench/run_copy.sh [EPISODES [LENGTH [SIZE]]]   (default 40 60 256). Needs a Python with
# lerobot 0.6.1: set LEROBOT_PYTHON to it (scripts/setup-python prints one).
set -euo pipefail
cd "$(dirname "$0")/.."
episodes="${1:-40}"
length="${2:-60}"
size="${3:-256}"
work="${BENCH_DIR:-/tmp/oxemix-copy-bench}"
py="${LEROBOT_PYTHON:?set LEROBOT_PYTHON to a python with lerobot 0.6.1 (scripts/setup-python)}"
data="$work/auge_bench"
if [ ! -d "$data" ]; then
  SVT_LOG=1 "$py" tests/fixtures/generate_auge_fixture.py --bench "$work" "$episodes" "$length" "$size" >/dev/null
fi
cat > "$work/mixture.toml" <<TOML
[mixture]
name = "copy-bench"

[[dataset]]
manifest = "$PWD/manifests/oxe_auge_ur5e.toml"
data = "$data"
name = "auge_bench__ur5e"
fps = 15
TOML
cargo build --release -p oxemix --locked
bin="${CARGO_TARGET_DIR:-target}/release/oxemix"
TIMEFORMAT='{"wall_s": %R, "user_s": %U, "sys_s": %S}'
for how in copy reencode; do
  rm -rf "$work/corpus-$how"
  flag=()
  [ "$how" = reencode ] && flag=(--reencode)
  echo "== oxemix build ($how)"
  time "$bin" build --manifest "$work/mixture.toml" --out "$work/corpus-$how" --jobs 2 --json "${flag[@]}" > "$work/summary-$how.json"
  grep -E '"(episodes|frames|copied|encoded)"' "$work/summary-$how.json" | head -4
  du -sb "$work/corpus-$how/auge_bench__ur5e/videos" | cut -f1 | sed 's/^/video bytes: /'
done
du -sb "$data/videos/observation.images.ur5e" | cut -f1 | sed 's/^/source video bytes (the ur5e camera): /'
