#!/usr/bin/env bash
# Delivered LAS lines re-georeferenced against the same lines from raw pulses, in paired runs.
#
# A 20 M-pulse strip (benches/strip-20m.json, and the 40 M one for the memory check) is simulated
# and georeferenced once from .lmr into a LAS 1.4 line (the "delivered" line, made with the
# sensor's calibration) and a LAZ copy. Then, RUNS times in alternation:
#   A: lidarmill georef  strip_1.lmr -> LAS            (read, georeference, write)
#   B: lidarmill georef  1.las       -> LAS            (read, invert, georeference, write)
# and the median of the B/A ratios is printed (target: at most 1.5), with the peak RSS of each.
# LAZ in and LAZ out are timed beside.
#
#   bash benches/delivered_las.sh [WORKDIR] [RUNS]      (needs ~8 GB of free disk)
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-/tmp/lidarmill-bench}"
runs="${2:-5}"
mkdir -p "$work"
cargo build --release --quiet
bin="$PWD/target/release/lidarmill"
# runs a command and leaves "wall_s peak_kb" in $work/time.txt; a command that fails stops
# the bench with its status (a failed run must never be timed as a fast one: the times are
# read from the file after the command, not through a process substitution, whose status
# `set -e` does not see)
timed() {
  /usr/bin/time -f "%e %M" -o "$work/time.txt" "$@" >/dev/null || {
    echo "failed (exit $?): $*" >&2
    exit 1
  }
}

for n in 20m 40m; do
  d="$work/$n"
  [ -f "$d/strip_1.lmr" ] || "$bin" simulate --scenario "benches/strip-$n.json" --out "$d" >/dev/null
  rm -f "$d/truth_1.bin"
  [ -f "$d/delivered/1.las" ] || "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
    --out "$d/delivered" "$d/strip_1.lmr" >/dev/null
  [ -f "$d/delivered-laz/1.laz" ] || "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
    --format laz --out "$d/delivered-laz" "$d/strip_1.lmr" >/dev/null
done

d="$work/20m"
ratios=()
for i in $(seq 1 "$runs"); do
  timed "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
    --out "$d/from-lmr" "$d/strip_1.lmr"
  read -r a_s a_kb < "$work/time.txt"
  timed "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
    --out "$d/from-las" "$d/delivered/1.las"
  read -r b_s b_kb < "$work/time.txt"
  r=$(python3 -c "print(f'{$b_s/$a_s:.3f}')")
  ratios+=("$r")
  echo "run $i: .lmr -> LAS ${a_s} s (${a_kb} KB), LAS -> LAS ${b_s} s (${b_kb} KB), ratio $r"
done
python3 -c "import statistics,sys; print('median ratio LAS/lmr:', statistics.median(map(float, sys.argv[1:])))" "${ratios[@]}"

timed "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
  --format laz --out "$d/las-to-laz" "$d/delivered/1.las"
read -r s kb < "$work/time.txt"
echo "LAS -> LAZ: ${s} s, peak ${kb} KB"
timed "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
  --out "$d/laz-to-las" "$d/delivered-laz/1.laz"
read -r s kb < "$work/time.txt"
echo "LAZ -> LAS: ${s} s, peak ${kb} KB"
d="$work/40m"
timed "$bin" georef --sensor "$d/sensor.json" --trajectory "$d/trajectory.sbet" \
  --out "$d/from-las" "$d/delivered/1.las"
read -r s kb < "$work/time.txt"
echo "40 M points LAS -> LAS: ${s} s, peak ${kb} KB"
