#!/usr/bin/env bash
# The API contract, tried as its clients would (README "The API contract"):
#   1. schemathesis, driven by the served OpenAPI document, with all its checks, the stateful
#      phase and two organisations (object-level authorisation), for SECONDS (default 240);
#   2. a Python client generated from the document (openapi-python-client) running the
#      README's flow: sensor, flight, uploads, a process job followed to its end, artifacts;
#   3. a page on another origin in headless Chromium (Debian's chromium, or LIDARMILL_CHROMIUM)
#      listing flights and following a job's events over CORS (browser.py).
# Usage: .ci/contract/run.sh BIN [SECONDS]     (BIN: the lidarmill binary to try)
# The tools go into a venv of their own (target/contract-venv, or LIDARMILL_CONTRACT_VENV);
# LIDARMILL_CONTRACT_KEEP=1 keeps the work folder (logs, the generated client).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
bin="$(realpath "$1")"
seconds="${2:-240}"

venv="${LIDARMILL_CONTRACT_VENV:-$root/target/contract-venv}"
stamp="$venv/.requirements"
if ! cmp -s "$here/requirements.txt" "$stamp" 2>/dev/null; then
    rm -rf "$venv"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
    cp "$here/requirements.txt" "$stamp"
fi

work="$(mktemp -d)"
serve_pid=""
cleanup() {
    [ -n "$serve_pid" ] && kill "$serve_pid" 2>/dev/null && wait "$serve_pid" 2>/dev/null
    if [ "${LIDARMILL_CONTRACT_KEEP:-}" = "" ]; then rm -rf "$work"; else echo "kept $work"; fi
}
trap cleanup EXIT

# a small simulated flight: the files the PUT cases and the client flow upload
"$bin" simulate --scenario tiny --out "$work/flight" > /dev/null
cp "$root/tests/data/rinex/07590920.05o" "$work/flight/base.obs"

data="$work/data"
key_a="$("$bin" token create --org contract-alpha --data "$data")"
key_b="$("$bin" token create --org contract-beta --data "$data")"
port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
web_port="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')"
api="http://127.0.0.1:$port"
"$bin" serve --bind "127.0.0.1:$port" --data "$data" --workers 1 \
    --rate-limit-per-s 1000 --rate-burst 5000 --cors-origin "http://127.0.0.1:$web_port" \
    --callback-allow-private > "$work/serve.log" 2>&1 &
serve_pid=$!
for _ in $(seq 100); do
    curl -fs "$api/readyz" > /dev/null 2>&1 && break
    sleep 0.1
done
curl -fs "$api/openapi.json" > "$work/openapi.json"
cmp -s "$work/openapi.json" "$root/openapi/openapi.json" || {
    echo "the served document differs from openapi/openapi.json" >&2
    exit 1
}

cat > "$work/auth.json" <<JSON
{"auth": [
  {"name": "alpha", "fixedHeaders": [{"name": "Authorization", "value": "Bearer $key_a"}]},
  {"name": "beta", "fixedHeaders": [{"name": "Authorization", "value": "Bearer $key_b"}]}
]}
JSON

echo "== schemathesis, ${seconds} s"
# One worker: schemathesis's workers are threads, and CPython 3.11 keeps the AST constructor's
# recursion depth in state its threads share, so two workers parsing sources at once (hypothesis
# describes a strategy's lambdas by parsing their module) can fail the run with "SystemError:
# AST constructor recursion depth mismatch" (python/cpython#106905) although the API is fine.
status=0
(cd "$work" && LIDARMILL_CONTRACT_FILES="$work/flight" PYTHONPATH="$here" SCHEMATHESIS_HOOKS=hooks \
    "$venv/bin/schemathesis" run "$work/openapi.json" --url "$api" --auth-wfc "$work/auth.json" \
    --checks all --max-time "$seconds" --workers 1 --no-color \
    --suppress-health-check too_slow,filter_too_much,data_too_large \
    > "$work/schemathesis.log" 2>&1) || status=$?
tail -40 "$work/schemathesis.log"
if [ "$status" -ne 0 ]; then
    cp "$work/schemathesis.log" "$root/target/contract-schemathesis.log" 2>/dev/null || true
    echo "schemathesis found failures (whole log: target/contract-schemathesis.log)" >&2
    exit 1
fi

echo "== a generated client runs the README's flow"
"$venv/bin/openapi-python-client" generate --path "$root/openapi/openapi.json" --meta none \
    --config "$here/client-config.yaml" \
    --output-path "$work/client/lidarmill_client" > "$work/generate.log" 2>&1 || {
    cat "$work/generate.log" >&2
    exit 1
}
# a warning names an operation or a model the generator could not make
if grep -qi "warning" "$work/generate.log"; then
    cat "$work/generate.log" >&2
    echo "openapi-python-client could not generate the whole document" >&2
    exit 1
fi
PYTHONPATH="$work/client" "$venv/bin/python" "$here/client_flow.py" "$api" "$key_a" "$key_b" "$work/flight"

echo "== a browser on another origin lists flights and follows a job's events"
chromium="${LIDARMILL_CHROMIUM:-$(command -v chromium || true)}"
if [ -z "$chromium" ]; then
    echo "no chromium (Debian's chromium package; .ci/run installs it)" >&2
    exit 1
fi
"$venv/bin/python" "$here/browser.py" "$web_port" "$api" "$key_a" "$chromium" "$work/chromium" 180
