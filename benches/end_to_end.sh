#!/usr/bin/env bash
# End-to-end georef benchmark: a 20 M-pulse strip (and a 40 M-pulse one for the memory check)
# simulated, then `lidarmill georef` .lmr -> LAS timed with its peak memory, then the same
# strip through numpy + pyproj + laspy (benches/numpy_georef.py) in the same run.
#
#   bash benches/end_to_end.sh [WORKDIR]      (needs ~5 GB of free disk; python3 for the comparison)
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-/tmp/lidarmill-bench}"
mkdir -p "$work"
cargo build --release --quiet
bin="$PWD/target/release/lidarmill"
measure() { /usr/bin/time -f "  wall %e s, user %U s, sys %S s, peak RSS %M KB" "$@"; }

for n in 20m 40m; do
  [ -f "$work/$n/strip_1.lmr" ] || "$bin" simulate --scenario "benches/strip-$n.json" --out "$work/$n"
  rm -f "$work/$n/truth_1.bin"   # not needed here; saves disk
  echo "lidarmill georef, strip-$n:"
  measure "$bin" georef --sensor "$work/$n/sensor.json" --trajectory "$work/$n/trajectory.sbet" \
    --out "$work/$n/out" "$work/$n/strip_1.lmr"
done

if [ ! -x "$work/venv/bin/python" ]; then
  python3 -m venv "$work/venv"
  "$work/venv/bin/pip" install --quiet numpy pyproj laspy
fi
echo "numpy + pyproj + laspy, strip-20m:"
measure "$work/venv/bin/python" benches/numpy_georef.py --sensor "$work/20m/sensor.json" \
  --trajectory "$work/20m/trajectory.sbet" --out "$work/20m/numpy.las" --compare "$work/20m/out/1.las" \
  "$work/20m/strip_1.lmr"
