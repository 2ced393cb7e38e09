#!/usr/bin/env bash
# Reading RLDS where it lives: `oxemix bench read-rlds` on the Bridge-sized benchmark dataset
# (256x256 JPEG cameras, 8 shards, written by TFDS's own builder) from local disk, and from a
# local S3 server (moto, no proxy) with an empty cache and with a warm one; then TFDS on the
# same files from disk, and TFDS asked to read the same bucket.
# Usage: bench/run_remote.sh [EPISODES] [RUNS]   (defaults 120, 3). Needs TFDS_PYTHON (a Python
# with tensorflow-cpu 2.22, tensorflow-datasets 4.9.10 and pillow) and OXEMIX_SERVERS_PYTHON
# (scripts/setup-servers).
set -euo pipefail
cd "$(dirname "$0")/.."
episodes="${1:-120}"
runs="${2:-3}"
work="${BENCH_DIR:-/tmp/oxemix-rlds-bench}"
py="${TFDS_PYTHON:?set TFDS_PYTHON to a python with tensorflow-datasets}"
spy="${OXEMIX_SERVERS_PYTHON:-$(scripts/setup-servers)}"
data="$work/bridge_bench/1.0.0"
if [ ! -d "$data" ]; then
  "$py" tests/fixtures/rlds/generate_rlds_fixtures.py --bench "$work" "$episodes"
fi
cargo build --release -p oxemix --locked
bin="${CARGO_TARGET_DIR:-target}/release/oxemix"

coproc SRV { "$spy" tests/python/object_servers.py s3 --upload "$work/bridge_bench=bridge_bench" --direct; }
read -r line <&"${SRV[0]}"
endpoint=$(python3 -c 'import json, sys; print(json.loads(sys.argv[1])["endpoint"])' "$line")
export AWS_ENDPOINT_URL="$endpoint" AWS_ACCESS_KEY_ID=test AWS_SECRET_ACCESS_KEY=test
url="s3://oxemix/bridge_bench/1.0.0"
echo "S3 server (moto) at $endpoint holds $url"

for run in $(seq "$runs"); do
  echo "== run $run: local disk"
  "$bin" bench read-rlds "$data" --jobs 2 --json
  cache="$work/cache-$run"
  rm -rf "$cache"
  echo "== run $run: S3, empty cache"
  "$bin" --cache-dir "$cache" bench read-rlds "$url" --jobs 2 --json
  echo "== run $run: S3, warm cache"
  "$bin" --cache-dir "$cache" bench read-rlds "$url" --jobs 2 --json
done
echo "== TFDS, local disk"
"$py" bench/tfds_read.py "$data"
echo "== TFDS, the same bucket"
"$py" - "$url" <<'PY' || true
import os, sys
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import tensorflow as tf
try:
    print("tf.io.gfile.exists:", tf.io.gfile.exists(sys.argv[1] + "/dataset_info.json"))
except Exception as e:
    print(f"TensorFlow {tf.__version__} cannot read {sys.argv[1]}: {type(e).__name__}: {e}")
PY
exec {SRV[1]}>&-
wait
