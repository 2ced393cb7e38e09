#!/usr/bin/env bash
# The trainer benchmark, release build, this machine's cores:
#   1. `oxemix bench train` (full steps on one fixed batch) beside bench/train_torch.py (the same
#      model in PyTorch, tests/python/trainer_torch.py) for the default model, pi and lwpi;
#   2. `oxemix bench train --corpus` on an OXE-AugE-shaped corpus with 256x256 AV1 video (built
#      as bench/run_copy.sh builds it, latents from the tiny test encoder): the data loader alone
#      (frames decoded and scaled to 64x64, latents read, actions normalised) and training steps
#      fed by it beside the same steps on a fixed batch.
# Usage: bench/run_train.sh [STEPS]   (default 10). Needs LEROBOT_PYTHON (scripts/setup-python),
# whose torch runs the PyTorch side.
set -euo pipefail
cd "$(dirname "$0")/.."
steps="${1:-10}"
work="${BENCH_DIR:-/tmp/oxemix-train-bench}"
py="${LEROBOT_PYTHON:?set LEROBOT_PYTHON to a python with lerobot 0.6.1 (scripts/setup-python)}"
mkdir -p "$work"
cargo build --release -p oxemix --locked
bin="${CARGO_TARGET_DIR:-target}/release/oxemix"
corpus="$work/corpus"
if [ ! -f "$corpus/oxemix.json" ]; then
  data="$work/auge_bench"
  [ -d "$data" ] || SVT_LOG=1 "$py" tests/fixtures/generate_auge_fixture.py --bench "$work" 40 60 256 >/dev/null
  cat > "$work/mixture.toml" <<TOML
[mixture]
name = "train-bench"

[[dataset]]
manifest = "$PWD/manifests/oxe_auge_ur5e.toml"
data = "$data"
name = "auge_bench__ur5e"
fps = 15
TOML
  "$bin" build --manifest "$work/mixture.toml" --out "$corpus" --jobs 2 --json >/dev/null
  "$bin" latents --corpus "$corpus" --weights tests/fixtures/latents/two_tubelets/model.safetensors \
    --offset 2 --json >/dev/null
fi
threads=$(nproc)
for paradigm in pi lwpi; do
  echo "== fixed batch, $paradigm (oxemix, then PyTorch)"
  "$bin" bench train --paradigm "$paradigm" --steps "$steps" --json
  "$py" bench/train_torch.py --paradigm "$paradigm" --steps "$steps" --threads "$threads"
done
for paradigm in pi lwpi; do
  echo "== real samples, $paradigm"
  rm -rf "$work/run-$paradigm"
  "$bin" bench train --paradigm "$paradigm" --steps "$steps" --corpus "$corpus" --out "$work/run-$paradigm" --json
done
