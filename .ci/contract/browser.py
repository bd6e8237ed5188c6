"""A page on another origin, in headless Chromium, calling the API as a dashboard would.

    browser.py PORT API KEY CHROMIUM PROFILE_DIR [TIMEOUT_S]

Serves one page at http://127.0.0.1:PORT/ (the origin `serve` was given as --cors-origin),
opens it in headless Chromium and waits for the page's report, POSTed back to this origin.
The page:

- finds the client flow's flight by name, makes a second flight (a preflighted POST), then
  lists the organisation's flights one a page through the `next` links, reading the exposed
  `X-Request-Id` and `Location` headers;
- queues a process job and then a georeference job on the client flow's flight, with JSON
  bodies and `Idempotency-Key`s (both need a CORS preflight); the service's one worker runs
  the first while the page follows the second;
- follows the job's event stream with `fetch` and a stream reader (EventSource cannot send
  `Authorization`), event by event, to its end;
- tries one call without the key (401, whose problem document it can read).

The run fails unless the report says the flights were listed, the events arrived one by one
before the stream ended and ended in `succeeded`, and every answer was readable cross-origin.
The key reaches the page in the URL's fragment, which the browser never sends to a server.
"""

import http.server
import json
import subprocess
import sys
import threading
import time

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>lidarmill cross-origin check</title></head>
<body><pre id="log"></pre><script>
const args = new URLSearchParams(location.hash.slice(1));
const api = args.get("api"), key = args.get("key");
const auth = {Authorization: "Bearer " + key};
const report = {origin: location.origin, steps: []};
const log = (m) => { report.steps.push(m); document.getElementById("log").textContent += m + "\\n"; };

async function run() {
  // the client flow's flight, found by name, and a second flight made from the page
  const found = await fetch(api + "/v1/flights?q=" + encodeURIComponent("client flight"),
                            {headers: auth});
  const flight = (await found.json()).items[0];
  if (!flight) throw new Error("no flight named 'client flight'");
  const second = await fetch(api + "/v1/flights", {
    method: "POST",
    headers: {...auth, "Content-Type": "application/json"},
    body: JSON.stringify({name: "browser flight", sensor_id: flight.sensor_id,
                          flown_at: "2026-05-02T10:00:00Z"}),
  });
  report.flight_status = second.status;

  // every flight, one a page, through the `next` links
  let url = api + "/v1/flights?limit=1", flights = [], requestIds = [];
  while (url) {
    const r = await fetch(url, {headers: auth});
    if (r.status !== 200) throw new Error("list flights: " + r.status);
    requestIds.push(r.headers.get("X-Request-Id"));
    const page = await r.json();
    flights.push(...page.items);
    url = page.next ? api + page.next : null;
  }
  report.flights = flights.map(f => f.name);
  report.pages = requestIds.length;
  report.request_ids = requestIds;
  log(flights.length + " flights in " + requestIds.length + " pages");

  // two jobs, with JSON bodies and idempotency keys (preflighted requests): the one worker
  // runs the first while the page follows the second from its queued state to its end
  const queue = async (body) => {
    const r = await fetch(api + "/v1/flights/" + flight.id + "/jobs", {
      method: "POST",
      headers: {...auth, "Content-Type": "application/json",
                "Idempotency-Key": "browser-" + body.type + "-" + Date.now()},
      body: JSON.stringify(body),
    });
    return [r, await r.json()];
  };
  await queue({type: "process", params: {method: "planes"}});
  const [created, job] = await queue({type: "georeference", params: {format: "laz"}});
  report.create_status = created.status;
  report.location = created.headers.get("Location");
  log("job " + job.id + ": " + created.status);

  // its events, read as they come
  const events = await fetch(api + "/v1/jobs/" + job.id + "/events", {headers: auth});
  report.events_status = events.status;
  report.events_type = events.headers.get("Content-Type");
  const reader = events.body.getReader();
  const decoder = new TextDecoder();
  let buffer = "", reads = 0;
  report.states = [];
  for (;;) {
    const {value, done} = await reader.read();
    if (done) break;
    reads += 1;
    buffer += decoder.decode(value, {stream: true});
    let end;
    while ((end = buffer.indexOf("\\n\\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      for (const line of block.split("\\n")) {
        if (line.startsWith("data:")) report.states.push(JSON.parse(line.slice(5)).state);
      }
    }
  }
  report.reads = reads;
  log("states: " + report.states.join(" "));

  // an answer without the key is a problem document the page can read
  const anon = await fetch(api + "/v1/flights");
  report.anonymous_status = anon.status;
  report.anonymous_type = anon.headers.get("Content-Type");
  report.anonymous_detail = (await anon.json()).detail;
}

run().catch(e => { report.error = String(e); }).finally(() =>
  fetch("/report", {method: "POST", body: JSON.stringify(report)}));
</script></body></html>
"""


def main():
    port, api, key, chromium, profile = sys.argv[1:6]
    timeout_s = float(sys.argv[6]) if len(sys.argv) > 6 else 180.0
    got = {}
    done = threading.Event()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = PAGE.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_POST(self):
            n = int(self.headers.get("Content-Length", "0"))
            got.update(json.loads(self.rfile.read(n) or b"{}"))
            self.send_response(204)
            self.end_headers()
            done.set()

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", int(port)), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{port}/#api={api}&key={key}"
    browser = subprocess.Popen(
        [
            chromium,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            f"--user-data-dir={profile}",
            "--remote-debugging-port=0",
            url,
        ],
        stdout=subprocess.DEVNULL,
        stderr=open(f"{profile}.log", "w"),
    )
    start = time.time()
    try:
        if not done.wait(timeout_s):
            raise SystemExit(f"browser: no report from the page in {timeout_s:.0f} s")
    finally:
        browser.terminate()
        try:
            browser.wait(10)
        except subprocess.TimeoutExpired:
            browser.kill()
        server.shutdown()
    print(json.dumps(got, indent=1))

    def check(cond, what):
        if not cond:
            raise SystemExit(f"browser: {what}: {json.dumps(got)}")

    check("error" not in got, "the page failed")
    check(got.get("flight_status") == 201, "a flight made from the page")
    names = got.get("flights", [])
    check("client flight" in names and "browser flight" in names, "both flights listed")
    check(got.get("pages", 0) == len(names) >= 2, "one flight a page, through the next links")
    check(len(set(got.get("request_ids", []))) == got.get("pages"), "a request id per page")
    check(all(got.get("request_ids", [None])), "X-Request-Id readable (exposed)")
    check(got.get("create_status") == 201 and got.get("location"), "job created, Location read")
    check(got.get("events_status") == 200, "event stream opened")
    check((got.get("events_type") or "").startswith("text/event-stream"), "an event stream")
    states = got.get("states", [])
    check(states and states[-1] == "succeeded", "the events end in success")
    check(len(states) >= 2 and states[0] == "queued", "the job followed from its queued state")
    check(got.get("reads", 0) >= 2, "the events arrived as they came, not in one piece")
    check(got.get("anonymous_status") == 401, "401 without a key")
    check("application/problem+json" in (got.get("anonymous_type") or ""), "a problem document")
    print(f"browser: ok in {time.time() - start:.1f} s")


if __name__ == "__main__":
    main()
