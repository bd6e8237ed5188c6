// A job: its stage and progress live from the event stream, its attempts (and each line's,
// for a job split by line), cancel and retry, and its artifacts to download.

import { api, download, followJob } from "../api.js";
import { badge, bar, bytes, errorBox, h, say, showError, when } from "../util.js";

const FINAL = ["succeeded", "failed", "canceled"];

export async function render(main, [id]) {
  let job = await api("/v1/jobs/" + encodeURIComponent(id));
  const flight = await api("/v1/flights/" + encodeURIComponent(job.flight_id)).catch(() => null);
  const stateBox = h("div", { id: "job-state", "aria-live": "polite" });
  const actions = h("div", { class: "actions" });
  const actionError = errorBox();
  const linesBox = h("div", { id: "lines" });
  // what the event stream said, a line per change of state or stage
  const events = h("ol", { class: "events", id: "events", "aria-label": "Changes seen" });
  let lastSeen = "";
  function note(j) {
    const what = j.state + (j.stage ? " · " + j.stage : "");
    if (what === lastSeen) return;
    lastSeen = what;
    events.append(h("li", { dataset: { state: j.state } },
      h("time", {}, new Date().toISOString().slice(11, 19)), " ", what, " · ", Math.round(j.progress * 100) + " %"));
  }
  const artifactsBox = h("div", { id: "artifacts" });

  function showState() {
    const pct = Math.round(job.progress * 100);
    stateBox.replaceChildren(...[
      h("p", { class: "big-state" }, badge(job.state), " ", job.stage ? h("span", { class: "stage" }, "stage: " + job.stage) : null),
      h("div", { class: "progress-row" }, bar(job.progress, "Progress of the job"), h("span", { class: "pct" }, pct + " %")),
      h("dl", { class: "facts wide" },
        h("dt", {}, "Attempts"), h("dd", {}, job.attempts + " of " + job.max_attempts),
        h("dt", {}, "Created"), h("dd", {}, when(job.created_at)),
        h("dt", {}, "Started"), h("dd", {}, when(job.started_at) || "—"),
        h("dt", {}, "Finished"), h("dd", {}, when(job.finished_at) || "—"),
        job.state === "queued" && job.attempts > 0 ? [h("dt", {}, "Next attempt"), h("dd", {}, when(job.run_after))] : null),
      job.error ? h("p", { class: "error", role: "alert" }, job.error) : null,
      job.result ? h("details", {}, h("summary", {}, "Result"), h("pre", {}, JSON.stringify(job.result, null, 2))) : null,
    ].filter(Boolean));
    actions.replaceChildren();
    if (!FINAL.includes(job.state)) {
      actions.append(h("button", { type: "button", class: "danger", onclick: () => act("cancel") }, job.cancel_requested ? "Cancel asked…" : "Cancel"));
    } else if (job.state !== "succeeded") {
      actions.append(h("button", { type: "button", onclick: () => act("retry") }, "Retry"));
    }
  }
  async function act(what) {
    actionError.hidden = true;
    try {
      job = await api("/v1/jobs/" + encodeURIComponent(id) + "/" + what, { method: "POST" });
      showState();
      say("Job " + what + (what === "cancel" ? "ed" : "ied"));
      if (what === "retry") follow();
    } catch (e) { showError(actionError, e); }
  }

  async function showLines() {
    let lines;
    try { lines = await api("/v1/jobs/" + encodeURIComponent(id) + "/lines"); } catch { return; }
    const items = lines.items || lines.lines || [];
    if (!items.length) { linesBox.replaceChildren(); return; }
    const attempts = (l) => h("ol", { class: "log" }, (l.log || []).map((a) =>
      h("li", {}, "#" + a.attempt + " " + when(a.started_at) + " " + (a.outcome || "running") + (a.error ? ": " + a.error : ""))));
    const row = (l) => h("tr", {},
      h("th", { scope: "row" }, l.line),
      h("td", {}, l.name),
      h("td", {}, badge(l.state), l.error ? [" ", h("span", { class: "error" }, l.error)] : null),
      h("td", {}, bar(l.progress, "line " + l.line)),
      h("td", {}, attempts(l)));
    linesBox.replaceChildren(h("h2", { id: "lines-h" }, "Lines and their attempts"),
      h("table", { class: "list" }, h("caption", { class: "visually-hidden" }, "Lines of the job"),
        h("thead", {}, h("tr", {}, ["Line", "File", "State", "Progress", "Attempts"].map((c) => h("th", { scope: "col" }, c)))),
        h("tbody", {}, items.map(row))));
  }

  async function showArtifacts() {
    if (job.state !== "succeeded") {
      artifactsBox.replaceChildren(h("p", { class: "muted" }, "Artifacts appear when the job has succeeded."));
      return;
    }
    const list = await api("/v1/jobs/" + encodeURIComponent(id) + "/artifacts?limit=1000");
    const hasReport = list.items.some((a) => a.name === "report.html");
    const table = (items, caption) => h("table", { class: "list" }, h("caption", { class: "visually-hidden" }, caption),
      h("thead", {}, h("tr", {}, ["Artifact", "Kind", "Size", "SHA-256", ""].map((c) => h("th", { scope: "col" }, c)))),
      h("tbody", {}, items.map((a) => h("tr", {},
        h("th", { scope: "row" }, a.name), h("td", {}, a.kind.replace("_", " ")), h("td", { class: "num" }, bytes(a.bytes)),
        h("td", {}, h("code", { class: "hash", title: a.sha256 }, a.sha256)),
        h("td", {}, h("button", { type: "button", class: "quiet", "aria-label": "Download " + a.name,
          onclick: () => download(a.url, a.name).catch((e) => say("Download failed: " + e.message)) }, "Download"))))));
    const plots = list.items.filter((a) => a.kind === "plot");
    const others = list.items.filter((a) => a.kind !== "plot");
    artifactsBox.replaceChildren(...[
      hasReport ? h("p", {}, h("a", { href: "#/jobs/" + id + "/report", class: "button", id: "open-report" }, "Open the report")) : null,
      others.length ? table(others, "Artifacts") : null,
      plots.length ? h("details", { class: "plots" }, h("summary", {}, plots.length + " plots (PNG)"), table(plots, "Plots")) : null,
    ].filter(Boolean));
  }

  const stop = new AbortController();
  let following = false;
  async function follow() {
    if (following) return;
    following = true;
    try {
      while (!stop.signal.aborted && !FINAL.includes(job.state)) {
        try {
          await followJob(id, (j) => { job = j; note(j); showState(); }, stop.signal);
        } catch (e) {
          if (stop.signal.aborted) return;
          await new Promise((r) => setTimeout(r, 2000)); // dropped: reconnect
          job = await api("/v1/jobs/" + encodeURIComponent(id)).catch(() => job);
          showState();
        }
      }
    } finally { following = false; }
    if (stop.signal.aborted) return;
    say("Job " + job.state);
    await showLines();
    await showArtifacts();
  }

  main.append(
    h("div", { class: "head" }, h("p", { class: "crumbs" }, h("a", { href: "#/flights" }, "Flights"), " / ",
      flight ? h("a", { href: "#/flights/" + flight.id }, flight.name) : job.flight_id, " / "),
      h("h1", {}, job.type + " job")),
    h("p", { class: "muted" }, h("code", {}, job.id)),
    stateBox, actions, actionError,
    h("details", { open: true }, h("summary", {}, "Live from the event stream"), events),
    h("details", {}, h("summary", {}, "Parameters"), h("pre", {}, JSON.stringify(job.params, null, 2))),
    linesBox,
    h("section", { "aria-labelledby": "artifacts-h" }, h("h2", { id: "artifacts-h" }, "Artifacts"), artifactsBox),
    );
  showState();
  note(job);
  await showLines();
  await showArtifacts();
  follow();
  const lineTimer = setInterval(() => { if (!FINAL.includes(job.state)) showLines(); }, 3000);
  return () => { stop.abort(); clearInterval(lineTimer); };
}
