// The /v1 API as the page uses it: the key from the tab's session storage in `Authorization`
// (never a cookie or the URL), problem documents turned into errors, lists followed page by
// page, and a job's event stream read with fetch (EventSource cannot send the key).

const KEY = "lidarmill.key";

export const session = {
  key: () => sessionStorage.getItem(KEY),
  set: (k) => sessionStorage.setItem(KEY, k),
  clear: () => {
    sessionStorage.removeItem(KEY);
    for (const k of Object.keys(sessionStorage)) if (k.startsWith("lidarmill.")) sessionStorage.removeItem(k);
  },
};

export class ApiError extends Error {
  constructor(status, problem) {
    super((problem && (problem.detail || problem.title)) || "HTTP " + status);
    this.status = status;
    this.detail = this.message;
    this.problem = problem;
  }
}

/** Called when the service says the key is not (or no longer) good. */
let onUnauthorized = () => {};
export function whenUnauthorized(f) { onUnauthorized = f; }

export function authHeaders(extra = {}) {
  return { Authorization: "Bearer " + session.key(), ...extra };
}

/**
 * One call. `body`: an object (sent as JSON) or a Blob. `raw`: the Response itself.
 * Errors: ApiError with the problem document's detail.
 */
export async function api(path, { method = "GET", body, headers = {}, raw = false, signal, key } = {}) {
  const h = { Authorization: "Bearer " + (key || session.key()), ...headers };
  let payload = body;
  if (body !== undefined && !(body instanceof Blob)) {
    h["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const r = await fetch(path, { method, headers: h, body: payload, signal, cache: "no-store", credentials: "omit" });
  if (!r.ok) {
    let problem = null;
    try { problem = await r.json(); } catch { /* not a problem document */ }
    if (r.status === 401 && !key) onUnauthorized();
    throw new ApiError(r.status, problem);
  }
  if (raw) return r;
  if (r.status === 204 || method === "HEAD") return null;
  return r.json();
}

/** Every item of a collection, following `next`; at most `max` items. */
export async function listAll(path, max = 5000) {
  const items = [];
  let url = path;
  while (url && items.length < max) {
    const page = await api(url);
    items.push(...page.items);
    url = page.next || null;
  }
  return items;
}

/**
 * Follows a job's server-sent events, calling `onJob(job)` for each `job` event, until the
 * stream ends (after the final state) or `signal` aborts. Returns the event that ended it.
 */
export async function followJob(jobId, onJob, signal) {
  const r = await api("/v1/jobs/" + encodeURIComponent(jobId) + "/events", {
    raw: true, signal, headers: { Accept: "text/event-stream" },
  });
  const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "", last = null;
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return last;
    buffer += value.replace(/\r\n?/g, "\n");
    let cut;
    while ((cut = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, cut);
      buffer = buffer.slice(cut + 2);
      let event = "message", data = [];
      for (const line of block.split("\n")) {
        if (line.startsWith(":")) continue;
        const colon = line.indexOf(":");
        const name = colon < 0 ? line : line.slice(0, colon);
        const val = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
        if (name === "event") event = val;
        else if (name === "data") data.push(val);
      }
      if (!data.length) continue;
      last = event;
      if (event === "job") onJob(JSON.parse(data.join("\n")));
    }
  }
}

/** Fetches an artifact with the key and hands it to the browser as a download. */
export async function download(path, name) {
  const r = await api(path, { raw: true });
  const blob = await r.blob();
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}
