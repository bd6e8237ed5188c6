#!/usr/bin/env bash
# The dashboard in a real browser: Debian's Chromium, driven by playwright-core (pinned in
# package-lock.json, installed here with npm ci), against a live `lidarmill serve` with a
# simulated flight (README "The dashboard"):
#   tests/browser/run.sh BIN          # what .ci/run runs: a 256 MB upload cut twice
#   tests/browser/run.sh BIN --big    # the long version: a 2 GB upload cut twice
# LIDARMILL_SCREENSHOTS: where the screenshots go (default target/browser-screenshots);
# LIDARMILL_CHROMIUM: the browser (default chromium on the PATH); LIDARMILL_BROWSER_KEEP=1
# keeps the work folder (the service's log, its data).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
bin="$(realpath "$1")"
big_bytes=$((256 * 1024 * 1024))
[ "${2:-}" = "--big" ] && big_bytes=$((2 * 1024 * 1024 * 1024))
shots="${LIDARMILL_SCREENSHOTS:-$root/target/browser-screenshots}"
chromium="${LIDARMILL_CHROMIUM:-$(command -v chromium || true)}"
if [ -z "$chromium" ]; then
    echo "no chromium (Debian's chromium package; .ci/run installs it)" >&2
    exit 1
fi

# playwright-core from the lock file, once per change of it
stamp="$here/node_modules/.installed-from-lock"
if ! cmp -s "$here/package-lock.json" "$stamp" 2>/dev/null; then
    (cd "$here" && npm ci --no-audit --no-fund --ignore-scripts --loglevel=error > /dev/null)
    cp "$here/package-lock.json" "$stamp"
fi

work="$(mktemp -d)"
serve_pid=""
cleanup() {
    [ -n "$serve_pid" ] && kill "$serve_pid" 2>/dev/null && wait "$serve_pid" 2>/dev/null
    if [ "${LIDARMILL_BROWSER_KEEP:-}" = "" ]; then rm -rf "$work"; else echo "kept $work"; fi
}
trap cleanup EXIT

"$bin" simulate --scenario "${LIDARMILL_BROWSER_SCENARIO:-uav-120}" --out "$work/flight" > /dev/null
cp "$root/tests/data/rinex/07590920.05o" "$work/flight/base.obs"
node "$here/make-lmr.mjs" "$work/big.lmr" "$big_bytes"

data="$work/data"
key_a="$("$bin" token create --org survey-alpha --data "$data")"
key_b="$("$bin" token create --org survey-beta --data "$data")"
port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
api="http://127.0.0.1:$port"
LIDARMILL_DASHBOARD_DIR="${LIDARMILL_DASHBOARD_DIR:-}" "$bin" serve --bind "127.0.0.1:$port" --data "$data" --workers 1 \
    --rate-limit-per-s 1000 --rate-burst 5000 > "$work/serve.log" 2>&1 &
serve_pid=$!
for _ in $(seq 100); do
    curl -fs "$api/readyz" > /dev/null 2>&1 && break
    sleep 0.1
done

# the other organisation: a sensor and a flight the first must never see
flight_b="beta's confidential block"
sensor_b="$(curl -fsS -H "Authorization: Bearer $key_b" -H 'content-type: application/json' "$api/v1/sensors" \
    -d "{\"name\": \"beta scanner\", \"config\": $(cat "$work/flight/sensor.json")}" | python3 -c 'import json,sys; print(json.load(sys.stdin)["id"])')"
curl -fsS -H "Authorization: Bearer $key_b" -H 'content-type: application/json' "$api/v1/flights" \
    -d "{\"name\": \"$flight_b\", \"sensor_id\": \"$sensor_b\", \"flown_at\": \"2026-05-01T09:00:00Z\"}" > /dev/null

rm -rf "$shots"
status=0
PROXY_TARGET_PORT="$port" KEY_A="$key_a" KEY_B="$key_b" FLIGHT_DIR="$work/flight" SHOTS="$shots" \
    FLIGHT_B_NAME="$flight_b" BIG_FILE="$work/big.lmr" CHROMIUM="$chromium" \
    node "$here/dashboard.test.mjs" || status=$?
if [ "$status" -ne 0 ]; then
    tail -30 "$work/serve.log" >&2
    echo "the browser test failed (screenshots in $shots)" >&2
    exit "$status"
fi
