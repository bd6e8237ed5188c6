#!/usr/bin/env bash
# Builds the fuzz targets on stable Rust (libFuzzer through libfuzzer-sys, coverage by LLVM's
# sancov pass) and runs each for SECONDS (default 600) on its corpus, one after another.
#
#   fuzz/run.sh [SECONDS] [TARGET...]      every target when none is named
#
# Exits 1 when a target found a crash (a panic or an abort), a hang (an input over -timeout), an
# allocation over the bound (-malloc_limit_mb, enforced by the targets' allocator) or memory over
# -rss_limit_mb, printing which and the input that did it (under fuzz/artifacts/TARGET/); 2 when
# the build fails or a target is unknown.
#
# Environment: FUZZ_JOBS (cargo build jobs, default 1), CARGO_TARGET_DIR (default fuzz/target),
# FUZZ_MERGE=1 (after the runs, minimise each target's committed corpus with -merge=1 over it
# and the inputs the run found).
set -u

cd "$(dirname "$0")" || exit 2
FUZZ_DIR=$PWD

ALL_TARGETS=(lmr sbet smrmsg poq sensor calibration targets checkpoints rinex csd trajtext las_lines info)

SECONDS_EACH=${1:-600}
if [ $# -gt 0 ]; then shift; fi
case $SECONDS_EACH in
'' | *[!0-9]*)
    echo "usage: fuzz/run.sh [SECONDS] [TARGET...]" >&2
    exit 2
    ;;
esac
if [ $# -gt 0 ]; then TARGETS=("$@"); else TARGETS=("${ALL_TARGETS[@]}"); fi
for t in "${TARGETS[@]}"; do
    if [ ! -f "fuzz_targets/$t.rs" ]; then
        echo "fuzz/run.sh: no target $t (targets: ${ALL_TARGETS[*]})" >&2
        exit 2
    fi
done

# What cargo-fuzz passes (`cargo fuzz build --sanitizer none`), without a sanitizer: those need
# nightly. Debug assertions and overflow checks come from Cargo.toml's release profile. The explicit --target keeps these flags off build scripts and proc macros.
export RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares --cfg fuzzing"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$FUZZ_DIR/target}"
TRIPLE=$(rustc -vV | sed -n 's/^host: //p')
BIN_ARGS=()
for t in "${TARGETS[@]}"; do BIN_ARGS+=(--bin "$t"); done
echo "== building ${TARGETS[*]} for $TRIPLE"
if ! nice -n 10 cargo build --release -j "${FUZZ_JOBS:-1}" --target "$TRIPLE" "${BIN_ARGS[@]}"; then
    echo "fuzz/run.sh: the build failed" >&2
    exit 2
fi
BIN_DIR="$CARGO_TARGET_DIR/$TRIPLE/release"
# a panic's message and where (libFuzzer's own report has no Rust frames)
export RUST_BACKTRACE=1 RUST_LIB_BACKTRACE=0

mkdir -p logs
FAILED=()
SUMMARY=()
for t in "${TARGETS[@]}"; do
    seeds="corpus/$t"
    found="$CARGO_TARGET_DIR/corpus/$t"
    mkdir -p "$seeds" "$found" "artifacts/$t"
    dict=()
    if [ -f "dict/$t.dict" ]; then dict=(-dict="dict/$t.dict"); fi
    log="logs/$t.log"
    echo "== $t: ${SECONDS_EACH} s on $seeds (log $log)"
    # new inputs go to the first directory, under target/: the committed corpus is only read
    nice -n 10 "$BIN_DIR/$t" -max_total_time="$SECONDS_EACH" -rss_limit_mb=2048 \
        -malloc_limit_mb=512 -timeout=10 -print_final_stats=1 \
        -artifact_prefix="artifacts/$t/" "${dict[@]}" "$found" "$seeds" >"$log" 2>&1
    rc=$?
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log" | tail -1)
    corpus=$(grep -o 'corp: [0-9]*' "$log" | tail -1 | sed 's/corp: //')
    secs=$(sed -n 's/^Done [0-9]* runs in \([0-9]*\) second.*/\1/p' "$log" | tail -1)
    what=""
    if grep -q '==lidarmill-fuzz== over-limit allocation' "$log"; then
        what="over-limit allocation"
    elif grep -q 'ERROR: libFuzzer: out-of-memory' "$log"; then
        what="out of memory (over -rss_limit_mb)"
    elif grep -q 'ERROR: libFuzzer: timeout' "$log"; then
        what="hang (over -timeout)"
    elif [ $rc -ne 0 ]; then
        what="crash"
    fi
    line="$t: ${secs:-?} s, ${execs:-?} executions, corpus ${corpus:-?} entries"
    if [ -n "$what" ]; then
        artifact=$(sed -n 's/.*Test unit written to \(.*\)$/\1/p' "$log" | tail -1)
        reason=$(grep -m1 -E "panicked at|over-limit allocation|ERROR: libFuzzer" "$log")
        line="$line: FOUND $what${artifact:+ ($FUZZ_DIR/$artifact)}"
        FAILED+=("$t: $what${artifact:+, input $FUZZ_DIR/$artifact}${reason:+: $reason}")
        sed -n '/panicked at/,+3p' "$log" | head -8
        tail -n 25 "$log"
    fi
    echo "$line"
    SUMMARY+=("$line")
    if [ "${FUZZ_MERGE:-0}" = 1 ] && [ -z "$what" ]; then
        merged="$CARGO_TARGET_DIR/merged/$t"
        rm -rf "$merged" && mkdir -p "$merged"
        if nice -n 10 "$BIN_DIR/$t" -merge=1 -rss_limit_mb=2048 -malloc_limit_mb=512 -timeout=10 \
            "$merged" "$seeds" "$found" >"logs/$t.merge.log" 2>&1; then
            rm -rf "$seeds" && mv "$merged" "$seeds"
            echo "$t: corpus merged to $(find "$seeds" -type f | wc -l) entries"
        else
            echo "$t: merge failed (logs/$t.merge.log); corpus left as it was"
        fi
    fi
done
# the input files of the targets run here (another run's targets may be running)
for t in "${TARGETS[@]}"; do rm -f /dev/shm/lidarmill-fuzz-"$t"-*; done

echo "== summary"
printf '%s\n' "${SUMMARY[@]}"
if [ ${#FAILED[@]} -gt 0 ]; then
    echo "== found"
    printf '%s\n' "${FAILED[@]}"
    exit 1
fi
