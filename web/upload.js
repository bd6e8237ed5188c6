// A resumable upload of one file: hashed in a worker (SHA-256 in slices), made with
// POST /v1/flights/{id}/uploads, then sent in chunks with PATCH /v1/uploads/{id}. When the
// connection drops, it asks HEAD /v1/uploads/{id} where to resume (the service keeps what
// arrived of a cut chunk) and goes on from there, waiting a little longer after each failure.
// The upload's id and hash are kept in the tab's session storage, so that the same file
// dropped again after a reload resumes instead of starting over.

import { ApiError, api, authHeaders } from "./api.js";

const CHUNK_BYTES = 16 << 20;
const MAX_FAILURES_IN_A_ROW = 40;

/** The kind a file's name suggests, or null when it says nothing sure. */
export function guessKind(name) {
  const n = name.toLowerCase();
  if (/checkpoint|check_point|control/.test(n) && n.endsWith(".csv")) return "checkpoints";
  if (n.endsWith(".geojson") || /targets?\.json$/.test(n)) return "targets";
  if (/\.(lmr|las|laz|csd)$/.test(n) || /^strip.*\.csv$/.test(n)) return "scan";
  if (/\.(sbet|out)$/.test(n) || /^(sbet|trajectory).*\.(txt|csv)$/.test(n)) return "trajectory";
  if (/\.(smrmsg|poq)$/.test(n) || /smrmsg/.test(n)) return "trajectory_accuracy";
  if (/\.(obs|rnx|crx|\d\d[od]|\d\d[od]\.gz|rnx\.gz|crx\.gz)$/.test(n)) return "gnss_base";
  return null;
}

export const KINDS = ["scan", "trajectory", "trajectory_accuracy", "gnss_base", "checkpoints", "targets"];

function memoKey(flightId, file) {
  return "lidarmill.upload:" + flightId + ":" + file.name + ":" + file.size + ":" + file.lastModified;
}

function hashFile(file, onProgress) {
  return new Promise((resolve, reject) => {
    const worker = new Worker("/ui/hash-worker.js", { type: "module" });
    worker.onmessage = (e) => {
      if (e.data.progress !== undefined) onProgress(e.data.progress);
      else {
        worker.terminate();
        if (e.data.sha256) resolve(e.data.sha256);
        else reject(new Error("hashing " + file.name + ": " + e.data.error));
      }
    };
    worker.onerror = (e) => { worker.terminate(); reject(new Error("hashing " + file.name + ": " + e.message)); };
    worker.postMessage({ file });
  });
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

/**
 * Sends one chunk with XMLHttpRequest (fetch tells nothing of an upload's progress).
 * Resolves {status, offset, body}; rejects on a network error (a dropped connection).
 */
function patchChunk(uploadId, offset, blob, onSent) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("PATCH", "/v1/uploads/" + encodeURIComponent(uploadId));
    for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
    xhr.setRequestHeader("Upload-Offset", String(offset));
    xhr.setRequestHeader("Content-Type", "application/offset+octet-stream");
    xhr.upload.onprogress = (e) => onSent(e.loaded);
    xhr.onload = () => {
      let body = null;
      try { body = xhr.responseText ? JSON.parse(xhr.responseText) : null; } catch { /* empty */ }
      resolve({ status: xhr.status, offset: Number(xhr.getResponseHeader("Upload-Offset")), body });
    };
    xhr.onerror = () => reject(new Error("the connection dropped"));
    xhr.ontimeout = () => reject(new Error("the connection timed out"));
    xhr.send(blob);
  });
}

export class ResumableUpload {
  /** `onChange(this)` is called at each step; read `phase`, `fraction`, `message`. */
  constructor(flightId, file, kind, onChange) {
    this.flightId = flightId;
    this.file = file;
    this.kind = kind;
    this.onChange = onChange;
    this.phase = "waiting"; // waiting, hashing, uploading, checking, stored, failed
    this.fraction = 0;
    this.message = "";
    this.resumes = 0; // times it went on from HEAD's offset after a dropped connection
    this.drops = 0;
    this.stored = null;
  }

  set(phase, fraction, message) {
    this.phase = phase;
    if (fraction !== undefined) this.fraction = fraction;
    if (message !== undefined) this.message = message;
    this.onChange(this);
  }

  async run() {
    try {
      await this.go();
    } catch (e) {
      this.set("failed", this.fraction, (e && (e.detail || e.message)) || String(e));
    }
    return this;
  }

  async go() {
    const file = this.file;
    const memo = memoKey(this.flightId, file);
    let saved = null;
    try { saved = JSON.parse(sessionStorage.getItem(memo) || "null"); } catch { saved = null; }
    let sha256 = saved && saved.sha256;
    if (!sha256) {
      this.set("hashing", 0, "hashing");
      sha256 = await hashFile(file, (f) => this.set("hashing", f, "hashing " + Math.round(f * 100) + " %"));
    }
    let id = saved && saved.kind === this.kind ? saved.id : null;
    let offset = 0;
    if (id) {
      try {
        offset = await this.where(id);
      } catch (e) {
        if (!(e instanceof ApiError)) throw e;
        id = null; // gone, or ended: start over
      }
    }
    if (!id) {
      const u = await api("/v1/flights/" + encodeURIComponent(this.flightId) + "/uploads", {
        method: "POST",
        body: { name: file.name, kind: this.kind, bytes: file.size, sha256 },
      });
      id = u.id;
      offset = 0;
    }
    this.uploadId = id;
    sessionStorage.setItem(memo, JSON.stringify({ id, sha256, kind: this.kind }));
    let failures = 0;
    for (;;) {
      this.set("uploading", offset / file.size, this.progressText(offset));
      if (offset >= file.size) {
        // every byte is in: the last chunk's answer was lost; ask how the check ended
        const done = await this.awaitEnd(id);
        if (done) return this.finish(memo, done);
      }
      const end = Math.min(file.size, offset + CHUNK_BYTES);
      let answer;
      try {
        answer = await patchChunk(id, offset, file.slice(offset, end), (sent) => {
          const at = offset + sent;
          this.set(at >= file.size ? "checking" : "uploading", at / file.size,
            at >= file.size ? "checking the file" : this.progressText(at));
        });
      } catch (e) {
        // the connection dropped: wait, then ask where to go on from, until the service answers
        this.drops++;
        for (;;) {
          failures++;
          if (failures > MAX_FAILURES_IN_A_ROW) throw e;
          this.set("uploading", this.fraction, e.message + "; resuming");
          await sleep(Math.min(10_000, 250 * 2 ** Math.min(failures, 6)));
          try {
            offset = await this.where(id);
            break;
          } catch (e2) {
            if (e2 instanceof ApiError) throw e2;
          }
        }
        this.resumes++;
        continue;
      }
      if (answer.status === 204) {
        failures = 0;
        offset = answer.offset;
      } else if (answer.status === 200) {
        return this.finish(memo, answer.body);
      } else if (answer.status === 409) {
        // another offset, or the cut chunk still being written: look again shortly
        await sleep(200);
        offset = await this.where(id);
      } else if (answer.status === 429 || answer.status === 503) {
        await sleep(1000);
        offset = await this.where(id);
      } else {
        sessionStorage.removeItem(memo);
        throw new ApiError(answer.status, answer.body);
      }
    }
  }

  progressText(at) {
    const pct = Math.floor((at / this.file.size) * 100);
    return "uploading " + pct + " %" + (this.resumes ? " (resumed " + this.resumes + "×)" : "");
  }

  /** Where the upload stands: HEAD's Upload-Offset. */
  async where(id) {
    const r = await api("/v1/uploads/" + encodeURIComponent(id), { method: "HEAD", raw: true });
    const state = r.headers.get("Upload-State");
    if (state && state !== "open") {
      const u = await api("/v1/uploads/" + encodeURIComponent(id));
      if (u.state === "complete") return this.file.size;
      throw new ApiError(422, { detail: u.error || "the upload " + u.state });
    }
    return Number(r.headers.get("Upload-Offset"));
  }

  /** After the last byte: waits for the upload to be complete or failed. */
  async awaitEnd(id) {
    for (let i = 0; i < 600; i++) {
      let u;
      try { u = await api("/v1/uploads/" + encodeURIComponent(id)); } catch (e) {
        if (e instanceof ApiError) throw e;
        await sleep(1000);
        continue;
      }
      if (u.state === "complete") return u;
      if (u.state === "failed") throw new ApiError(422, { detail: u.error || "refused" });
      if (u.offset < this.file.size) return null; // not all in after all: send the rest
      await sleep(1000);
    }
    throw new Error("the service did not finish checking " + this.file.name);
  }

  finish(memo, view) {
    sessionStorage.removeItem(memo);
    this.stored = view.file || view;
    this.set("stored", 1, "stored, SHA-256 checked" + (this.resumes ? " (resumed " + this.resumes + "×)" : ""));
    return this;
  }
}
