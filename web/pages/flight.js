// A flight: its files (kind, size, hash, what validation found), uploads of many files at
// once by drag and drop with a progress bar each, its jobs, and a map drawn from its data.

import { ApiError, api } from "../api.js";
import { drawMap, spanSow } from "../map.js";
import { KINDS, ResumableUpload, guessKind } from "../upload.js";
import { badge, bar, bytes, errorBox, field, h, say, showError, when } from "../util.js";

/** The few facts of a file's summary worth a glance, by kind and form. */
function summaryFacts(f) {
  const s = f.summary || {};
  const out = [];
  const add = (k, v) => { if (v !== undefined && v !== null && v !== "") out.push([k, v]); };
  add("form", s.format);
  if (f.kind === "scan") {
    add("strip", s.strip);
    add("pulses", s.pulses ?? s.points);
    add("returns", s.returns);
    if (Array.isArray(s.time_span_s)) add("time", s.time_span_s.map((t) => t.toFixed(1)).join(" – ") + " s" + (s.time_system ? " " + s.time_system : ""));
    if (s.crs) add("crs", s.crs);
  } else if (f.kind === "trajectory" || f.kind === "trajectory_accuracy") {
    add("records", s.records);
    if (s.rate_hz) add("rate", Number(s.rate_hz).toFixed(1) + " Hz");
    if (s.start_s !== undefined) add("time", Number(s.start_s).toFixed(1) + " – " + Number(s.end_s).toFixed(1) + " s of week");
    if (s.gaps) add("gaps", s.gaps.count);
  } else if (f.kind === "gnss_base") {
    add("version", s.version);
    add("marker", s.marker);
    add("epochs", s.epochs);
    add("interval", s.interval_s !== undefined ? s.interval_s + " s" : undefined);
    add("from", s.first_epoch);
    add("to", s.last_epoch);
  } else if (f.kind === "checkpoints") {
    add("points", s.points);
  } else if (f.kind === "targets") {
    add("features", s.features);
    if (s.by_type) add("by type", Object.entries(s.by_type).map(([k, v]) => k + " " + v).join(", "));
  }
  return out;
}

function filesTable(files) {
  if (!files.length) return h("p", { class: "muted", id: "no-files" }, "No files yet: drop them below.");
  return h("table", { class: "list files" },
    h("caption", { class: "visually-hidden" }, "Files of the flight"),
    h("thead", {}, h("tr", {}, ["File", "Kind", "Size", "SHA-256", "Validation", "Uploaded"].map((c) => h("th", { scope: "col" }, c)))),
    h("tbody", {}, files.map((f) => h("tr", { dataset: { file: f.name } },
      h("th", { scope: "row" }, f.name),
      h("td", {}, f.kind.replace("_", " ")),
      h("td", { class: "num" }, bytes(f.bytes)),
      h("td", {}, h("code", { class: "hash", title: f.sha256 }, f.sha256)),
      h("td", {}, h("dl", { class: "facts" }, summaryFacts(f).map(([k, v]) => h("div", {}, h("dt", {}, k), h("dd", {}, String(v)))))),
      h("td", { class: "when" }, when(f.uploaded_at))))));
}

function jobsTable(jobs) {
  if (!jobs.length) return h("p", { class: "muted" }, "No jobs yet.");
  return h("table", { class: "list" },
    h("caption", { class: "visually-hidden" }, "Jobs of the flight"),
    h("thead", {}, h("tr", {}, ["Job", "State", "Progress", "Attempts", "Created"].map((c) => h("th", { scope: "col" }, c)))),
    h("tbody", {}, jobs.slice().reverse().map((j) => h("tr", {},
      h("th", { scope: "row" }, h("a", { href: "#/jobs/" + j.id }, j.type + " " + j.id.slice(-6))),
      h("td", {}, badge(j.state), j.stage && j.state === "running" ? h("div", { class: "muted" }, j.stage) : null),
      h("td", { class: "when" }, bar(j.progress, j.type + " progress"), " ", Math.round(j.progress * 100) + " %"),
      h("td", { class: "num" }, j.attempts + " / " + j.max_attempts),
      h("td", {}, when(j.created_at))))));
}

export async function render(main, [id]) {
  const flight = await api("/v1/flights/" + encodeURIComponent(id));
  let sensor = null;
  try { sensor = await api("/v1/sensors/" + encodeURIComponent(flight.sensor_id)); } catch { /* shown by id */ }

  const filesBox = h("div", { id: "files" }, filesTable(flight.files));
  const jobsBox = h("div", { id: "jobs" }, jobsTable(flight.jobs));
  const mapBox = h("div", { id: "map" }, h("p", { class: "muted" }, "Drawing the map…"));

  async function refresh() {
    const f = await api("/v1/flights/" + encodeURIComponent(id));
    filesBox.replaceChildren(filesTable(f.files));
    jobsBox.replaceChildren(jobsTable(f.jobs));
    return f;
  }

  // uploads: a drop zone that is also a file chooser (keyboard: the button)
  const input = h("input", { type: "file", multiple: true, id: "file-input", class: "visually-hidden" });
  const choose = h("button", { type: "button", class: "quiet", "aria-controls": "file-input" }, "Choose files…");
  const zone = h("div", { class: "dropzone", id: "dropzone" },
    h("p", {}, h("strong", {}, "Drop the flight's files here"), " — scans, trajectory, its accuracy, GNSS base, check points, targets — or ", choose),
    h("label", { for: "file-input", class: "visually-hidden" }, "Files to upload"), input);
  const queue = h("ul", { class: "uploads", id: "uploads", "aria-label": "Uploads" });
  let running = 0;
  const waiting = [];
  const pump = () => {
    while (running < 2 && waiting.length) {
      const u = waiting.shift();
      running++;
      u.run().then(async () => {
        running--;
        pump();
        if (u.phase === "stored") { say(u.file.name + " stored"); await refresh().catch(() => {}); drawMapInto().catch(() => {}); }
        else if (u.phase === "failed") say(u.file.name + " refused: " + u.message);
      });
    }
  };
  function add(files) {
    for (const file of files) {
      const guess = guessKind(file.name);
      const kind = h("select", { "aria-label": "Kind of " + file.name },
        KINDS.map((k) => h("option", { value: k, selected: k === guess }, k.replace("_", " "))));
      const progress = h("progress", { max: 100, value: 0, "aria-label": "Upload of " + file.name });
      const text = h("span", { class: "upload-text" }, guess ? "waiting" : "choose its kind, then start");
      const start = h("button", { type: "button", class: "quiet", hidden: !!guess }, "Start");
      const li = h("li", { class: "upload", dataset: { name: file.name } },
        h("span", { class: "upload-name" }, file.name), h("span", { class: "muted" }, bytes(file.size)), kind, progress, text, start);
      queue.append(li);
      const go = () => {
        kind.disabled = true;
        start.hidden = true;
        const u = new ResumableUpload(id, file, kind.value, (u) => {
          progress.value = Math.round(u.fraction * 100);
          text.textContent = u.message;
          li.dataset.phase = u.phase;
        });
        waiting.push(u);
        pump();
      };
      start.addEventListener("click", go);
      if (guess) go();
    }
  }
  choose.addEventListener("click", () => input.click());
  input.addEventListener("change", () => { add([...input.files]); input.value = ""; });
  zone.addEventListener("dragover", (e) => { e.preventDefault(); zone.classList.add("over"); });
  zone.addEventListener("dragleave", () => zone.classList.remove("over"));
  zone.addEventListener("drop", (e) => {
    e.preventDefault();
    zone.classList.remove("over");
    add([...(e.dataTransfer ? e.dataTransfer.files : [])]);
  });

  // jobs
  const type = h("select", { id: "job-type" }, ["process", "georeference", "calibrate", "report"].map((t) => h("option", { value: t }, t)));
  const method = h("select", { id: "job-method" }, ["planes", "targets"].map((m) => h("option", { value: m }, m)));
  const jobError = errorBox();
  const jobForm = h("form", { class: "row inline", "aria-label": "Start a job" },
    field("Job", type), field("Method", method),
    h("button", { type: "submit" }, "Start job"));
  type.addEventListener("change", () => { method.disabled = !["process", "calibrate"].includes(type.value); });
  jobForm.addEventListener("submit", async (e) => {
    e.preventDefault();
    jobError.hidden = true;
    const params = ["process", "calibrate"].includes(type.value) ? { method: method.value } : {};
    try {
      const job = await api("/v1/flights/" + encodeURIComponent(id) + "/jobs", { method: "POST", body: { type: type.value, params } });
      location.hash = "#/jobs/" + job.id;
    } catch (err) { showError(jobError, err); }
  });

  async function drawMapInto() {
    let track;
    try {
      track = await api("/v1/flights/" + encodeURIComponent(id) + "/track?points=3000");
    } catch (e) {
      if (e instanceof ApiError && e.status === 404) {
        mapBox.replaceChildren(h("p", { class: "muted" }, "The map is drawn once the trajectory is uploaded."));
        return;
      }
      throw e;
    }
    const f = await api("/v1/flights/" + encodeURIComponent(id));
    const swaths = await reportSwaths(f.jobs);
    const lines = f.files.filter((x) => x.kind === "scan").map((x) => {
      const s = swaths.byFile[x.name] || swaths.byStrip[x.summary && x.summary.strip];
      return { name: x.name, span: spanSow(x.summary), swath_m: s };
    });
    mapBox.replaceChildren(drawMap(track, lines),
      h("p", { class: "muted" }, swaths.job
        ? ["Footprints: the swath widths of the report of ", h("a", { href: "#/jobs/" + swaths.job }, "job " + swaths.job.slice(-6)), "."]
        : "Footprints are drawn once a report job has measured the swaths; until then each line is its stretch of the trajectory."));
  }

  const sensorLink = sensor ? h("a", { href: "#/sensors/" + sensor.id }, sensor.name) : flight.sensor_id;
  main.append(
    h("div", { class: "head" }, h("p", { class: "crumbs" }, h("a", { href: "#/flights" }, "Flights"), " / "), h("h1", {}, flight.name)),
    h("dl", { class: "facts wide" }, h("dt", {}, "Sensor"), h("dd", {}, sensorLink), h("dt", {}, "Flown"), h("dd", {}, when(flight.flown_at)),
      h("dt", {}, "CRS"), h("dd", {}, flight.crs), h("dt", {}, "Id"), h("dd", {}, h("code", {}, flight.id))),
    h("section", { "aria-labelledby": "files-h" }, h("h2", { id: "files-h" }, "Files"), filesBox, zone, queue),
    h("div", { class: "columns" },
      h("section", { "aria-labelledby": "map-h" }, h("h2", { id: "map-h" }, "Map"), mapBox),
      h("section", { "aria-labelledby": "jobs-h" }, h("h2", { id: "jobs-h" }, "Jobs"), jobForm, jobError, jobsBox)));
  drawMapInto().catch((e) => mapBox.replaceChildren(h("p", { class: "error" }, "The map: " + (e.detail || e.message))));
  const live = setInterval(() => {
    if (flight.jobs.length || document.querySelector(".badge.state-running,.badge.state-queued")) refresh().catch(() => {});
  }, 5000);
  return () => clearInterval(live);
}

/** The swath widths (m) of the newest succeeded report of the flight's jobs, by file and strip. */
async function reportSwaths(jobs) {
  const empty = { byFile: {}, byStrip: {}, job: null };
  const done = jobs.filter((j) => j.state === "succeeded" && (j.type === "report" || j.type === "process"));
  for (const j of done.reverse()) {
    let report;
    try {
      report = await api("/v1/jobs/" + j.id + "/artifacts/report.json");
    } catch { continue; }
    const strips = (report.flight && report.flight.strips) || [];
    const out = { byFile: {}, byStrip: {}, job: j.id };
    for (const s of strips) {
      if (s.file) out.byFile[String(s.file).split("/").pop()] = s.swath_width_m;
      out.byStrip[s.id] = s.swath_width_m;
    }
    return out;
  }
  return empty;
}
