#!/usr/bin/env bash
# The loader benchmark: samples/s and samples per CPU-second, with peak memory, reading one
# corpus dataset of two 256x256 AV1 cameras (an OXE-AugE-shaped dataset written by lerobot 0.6.1,
# tests/fixtures/generate_auge_fixture.py --bench, built by `oxemix build` with its ur5e and
# source cameras) with 16-step action chunks in batches of 32:
#   1. oxemix's loader from Python (oxemix.torch.CorpusStream: every core's threads in one
#      process, then one thread in each of two DataLoader workers; each with the DataLoader's
#      collate, and with batches the loader stacks);
#   2. LeRobotDataset with delta_timestamps and a DataLoader at 0, 2 and 8 workers (pyav, and
#      torchcodec where it loads);
#   3. the same loader inside `oxemix train` (`oxemix bench train --corpus`: batches made one
#      thread and every core, then training steps fed by them beside steps on a fixed batch).
# Release builds (the oxemix binary, the wheel). Usage: bench/run_loader.sh [BATCHES] (default 20).
# Needs LEROBOT_PYTHON (scripts/setup-python), into which the wheel is installed.
set -euo pipefail
cd "$(dirname "$0")/.."
batches="${1:-20}"
work="${BENCH_DIR:-/tmp/oxemix-loader-bench}"
py="${LEROBOT_PYTHON:?set LEROBOT_PYTHON to a python with lerobot 0.6.1 (scripts/setup-python)}"
mkdir -p "$work"
cargo build --release -p oxemix --locked
bin="${CARGO_TARGET_DIR:-target}/release/oxemix"
"$py" -m pip wheel -q --no-deps -w "$work/wheels" ./crates/python
"$py" -m pip install -q --force-reinstall --no-deps "$(ls -t "$work"/wheels/oxemix-*.whl | head -1)"
corpus="$work/corpus"
if [ ! -f "$corpus/oxemix.json" ]; then
  data="$work/auge_bench"
  [ -d "$data" ] || SVT_LOG=1 "$py" tests/fixtures/generate_auge_fixture.py --bench "$work" 40 60 256 >/dev/null
  # The ur5e manifest with the dataset's source camera as a second one.
  sed 's/^primary = "observation.images.ur5e"$/primary = "observation.images.ur5e"\nsecondary = "observation.images.image"/' \
    manifests/oxe_auge_ur5e.toml > "$work/oxe_auge_ur5e_two_cameras.toml"
  cat > "$work/mixture.toml" <<TOML
[mixture]
name = "loader-bench"

[[dataset]]
manifest = "$work/oxe_auge_ur5e_two_cameras.toml"
data = "$data"
name = "auge_bench__ur5e"
fps = 15
TOML
  "$bin" build --manifest "$work/mixture.toml" --out "$corpus" --jobs 2 --json >/dev/null
  "$bin" latents --corpus "$corpus" --weights tests/fixtures/latents/two_tubelets/model.safetensors \
    --offset 2 --json >/dev/null
fi
threads=$(nproc)
run() { SVT_LOG=1 "$py" bench/python_loader.py "$corpus" auge_bench__ur5e "$@" "$batches"; }
echo "== oxemix loader from Python"
run oxemix "$threads" 0
run oxemix-batched "$threads" 0
run oxemix 1 2
run oxemix-batched 1 2
echo "== LeRobotDataset + DataLoader"
for backend in pyav torchcodec; do
  if [ "$backend" = torchcodec ] && ! "$py" -c 'import torchcodec.decoders' 2>/dev/null; then
    echo "torchcodec does not load here; pyav only"
    continue
  fi
  for workers in 0 2 8; do
    run lerobot "$backend" "$workers"
  done
done
echo "== oxemix loader inside train (bench train --corpus, default model, pi)"
rm -rf "$work/run"
"$bin" bench train --corpus "$corpus" --out "$work/run" --steps 12 --json
