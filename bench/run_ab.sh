#!/usr/bin/env bash
# Two oxemix binaries (say the release builds of two commits) side by side, in alternating
# rounds, on the inputs and build commands of bench/run_copy.sh (an OXE-AugE-shaped LeRobot
# dataset, copied and re-encoded, --jobs 2) and bench/run_build.sh (a Bridge-sized RLDS
# dataset, --jobs 1 and 2): each line `ROUND BINARY BUILD WALL_S USER_S SYS_S`, then the median
# per binary and build. Run those two scripts once first: they write the inputs this reads.
# Usage: bench/run_ab.sh OLD_BINARY NEW_BINARY [ROUNDS]   (default 3; `ORDER="b a"` starts
# each round with the second binary, to see an order effect)
set -euo pipefail
cd "$(dirname "$0")/.."
a="${1:?the first oxemix binary}"
b="${2:?the second oxemix binary}"
rounds="${3:-3}"
copy_data="${COPY_BENCH_DIR:-/tmp/oxemix-copy-bench}/auge_bench"
rlds_data="${BUILD_BENCH_DIR:-/tmp/oxemix-build-bench}/bridge_bench/1.0.0"
for d in "$copy_data" "$rlds_data"; do
  [ -d "$d" ] || { echo "$d: run bench/run_copy.sh and bench/run_build.sh first" >&2; exit 2; }
done
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cat > "$work/copy.toml" <<TOML
[mixture]
name = "copy-bench"

[[dataset]]
manifest = "$PWD/manifests/oxe_auge_ur5e.toml"
data = "$copy_data"
name = "auge_bench__ur5e"
fps = 15
TOML
cat > "$work/build.toml" <<TOML
[mixture]
name = "bench"

[[dataset]]
manifest = "$PWD/manifests/bridge_orig.toml"
data = "$rlds_data"
TOML
TIMEFORMAT='%R %U %S'
run() { # BINARY MIXTURE JOBS [FLAG]
  rm -rf "$work/out"
  { time SVT_LOG=1 "$1" build --manifest "$2" --out "$work/out" --jobs "$3" --json ${4:-} >/dev/null 2>"$work/err"; } 2>&1
}
for r in $(seq "$rounds"); do
  for which in ${ORDER:-a b}; do
    bin=$a; [ "$which" = b ] && bin=$b
    echo "$r $which copy $(run "$bin" "$work/copy.toml" 2)"
    echo "$r $which reencode $(run "$bin" "$work/copy.toml" 2 --reencode)"
    echo "$r $which rlds-j1 $(run "$bin" "$work/build.toml" 1)"
    echo "$r $which rlds-j2 $(run "$bin" "$work/build.toml" 2)"
  done
done | tee "$work/times"
python3 - "$work/times" <<'PY'
import collections, statistics, sys
d = collections.defaultdict(list)
for line in open(sys.argv[1]):
    r, which, build, wall, user, sys_ = line.split()
    d[(build, which)].append((float(wall), float(user) + float(sys_)))
for (build, which), xs in sorted(d.items()):
    walls = [x[0] for x in xs]
    print(f"{build:9} {which}: wall median {statistics.median(walls):.2f} s "
          f"({min(walls):.2f}-{max(walls):.2f}), CPU median {statistics.median(x[1] for x in xs):.2f} s, n={len(xs)}")
PY
