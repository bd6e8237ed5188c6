// A sensor: its calibration history (each angle over the sets, with its sigma as error bars;
// which job made each set; how each set differs from the one before), a set added by hand,
// and a period of its flights reprocessed.

import { api, listAll } from "../api.js";
import { angleChart } from "../chart.js";
import { errorBox, field, h, localToIso, num, say, showError, when } from "../util.js";

const ANGLES = ["roll", "pitch", "heading"];
const ARCSEC = 3600;

function historyTable(sets) {
  return h("table", { class: "list history" },
    h("caption", {}, "Calibration sets, oldest first; Δ is the change from the set before, in arc-seconds"),
    h("thead", {}, h("tr", {},
      h("th", { scope: "col" }, "Set"), h("th", { scope: "col" }, "Valid from"),
      ANGLES.map((a) => h("th", { scope: "col" }, a + " (deg) ± σ")),
      ANGLES.map((a) => h("th", { scope: "col" }, "Δ" + a + " (″)")),
      h("th", { scope: "col" }, "Made by"), h("th", { scope: "col" }, "Note"))),
    h("tbody", {}, sets.map((c, i) => {
      const prev = sets[i - 1];
      return h("tr", { dataset: { version: c.version } },
        h("th", { scope: "row" }, "v" + c.version),
        h("td", { class: "when" }, when(c.valid_from)),
        ANGLES.map((a) => h("td", { class: "num" }, num(c.boresight_deg[a], 5), c.sigma_deg ? h("span", { class: "sigma" }, " ± " + num(c.sigma_deg[a], 5)) : null)),
        ANGLES.map((a) => h("td", { class: "num" }, prev ? signed((c.boresight_deg[a] - prev.boresight_deg[a]) * ARCSEC) : "—")),
        h("td", {}, c.source === "job" && c.source_job_id
          ? [c.method + " by ", h("a", { href: "#/jobs/" + c.source_job_id }, "job " + c.source_job_id.slice(-6))]
          : c.source === "sensor" ? "sensor.json" : c.method),
        h("td", {}, c.note || ""));
    })));
}

function signed(v) {
  return (v > 0 ? "+" : v < 0 ? "−" : "") + Math.abs(v).toFixed(1);
}

export async function render(main, [id]) {
  const sensor = await api("/v1/sensors/" + encodeURIComponent(id));
  const historyBox = h("div", { id: "history" });
  async function showHistory() {
    const sets = await listAll("/v1/sensors/" + encodeURIComponent(id) + "/calibrations?limit=1000");
    historyBox.replaceChildren(
      h("div", { class: "charts" }, ANGLES.map((a) => angleChart(sets, a))),
      h("p", { class: "muted legend-note" }, "■ entered (sensor.json or by hand)  ● estimated by a job; bars: one sigma."),
      historyTable(sets));
    versionSel.replaceChildren(h("option", { value: "" }, "the set valid at each flight's time"),
      ...sets.map((c) => h("option", { value: c.version }, "v" + c.version + " (" + when(c.valid_from) + ")")));
    return sets;
  }

  // a set by hand
  const inputs = Object.fromEntries(ANGLES.map((a) => [a, h("input", { type: "number", step: "any", id: "set-" + a, required: true, min: -45, max: 45 })]));
  const sigmas = Object.fromEntries(ANGLES.map((a) => [a, h("input", { type: "number", step: "any", id: "sigma-" + a, min: 0 })]));
  const validFrom = h("input", { type: "datetime-local", id: "set-valid-from", required: true });
  const note = h("input", { id: "set-note", maxlength: 2000 });
  const setError = errorBox();
  const setForm = h("form", { class: "card", "aria-labelledby": "add-set-h" },
    h("h2", { id: "add-set-h" }, "Add a set by hand"),
    h("fieldset", {}, h("legend", {}, "Boresight (deg)"), h("div", { class: "row" }, ANGLES.map((a) => field(a, inputs[a])))),
    h("fieldset", {}, h("legend", {}, "Sigma (deg, optional)"), h("div", { class: "row" }, ANGLES.map((a) => field("σ " + a, sigmas[a])))),
    h("div", { class: "row" }, field("Valid from (UTC)", validFrom), field("Note", note)),
    setError, h("button", { type: "submit" }, "Add set"));
  setForm.addEventListener("submit", async (e) => {
    e.preventDefault();
    setError.hidden = true;
    const body = {
      boresight_deg: Object.fromEntries(ANGLES.map((a) => [a, Number(inputs[a].value)])),
      valid_from: localToIso(validFrom.value),
    };
    if (ANGLES.every((a) => sigmas[a].value !== "")) body.sigma_deg = Object.fromEntries(ANGLES.map((a) => [a, Number(sigmas[a].value)]));
    if (note.value) body.note = note.value;
    try {
      const c = await api("/v1/sensors/" + encodeURIComponent(id) + "/calibrations", { method: "POST", body });
      say("Set v" + c.version + " added");
      setForm.reset();
      await showHistory();
    } catch (err) { showError(setError, err); }
  });

  // reprocess a period
  const from = h("input", { type: "date", id: "re-from", required: true });
  const to = h("input", { type: "date", id: "re-to", required: true });
  const versionSel = h("select", { id: "re-version" });
  const reError = errorBox();
  const reOut = h("div", { "aria-live": "polite" });
  const reForm = h("form", { class: "card", "aria-labelledby": "re-h" },
    h("h2", { id: "re-h" }, "Reprocess a period"),
    h("p", { class: "muted" }, "Queues a georeference job for every flight of this sensor flown in the period."),
    h("div", { class: "row" }, field("Flown from", from), field("Flown before", to), field("Calibration set", versionSel)),
    reError, h("button", { type: "submit" }, "Reprocess"), reOut);
  reForm.addEventListener("submit", async (e) => {
    e.preventDefault();
    reError.hidden = true;
    const body = { from: from.value + "T00:00:00Z", to: to.value + "T00:00:00Z" };
    if (versionSel.value) body.calibration_version = Number(versionSel.value);
    try {
      const r = await api("/v1/sensors/" + encodeURIComponent(id) + "/reprocess", { method: "POST", body });
      const jobs = r.jobs || r.items || [];
      reOut.replaceChildren(h("p", {}, jobs.length + " job" + (jobs.length === 1 ? "" : "s") + " queued"),
        h("ul", {}, jobs.map((j) => h("li", {}, h("a", { href: "#/jobs/" + j.id }, j.type + " " + j.id.slice(-6))))));
    } catch (err) { showError(reError, err); }
  });

  const cfg = sensor.config || {};
  main.append(
    h("div", { class: "head" }, h("p", { class: "crumbs" }, h("a", { href: "#/sensors" }, "Sensors"), " / "), h("h1", {}, sensor.name)),
    h("dl", { class: "facts wide" }, h("dt", {}, "Id"), h("dd", {}, h("code", {}, sensor.id)),
      h("dt", {}, "Created"), h("dd", {}, when(sensor.created_at)),
      cfg.name || cfg.model ? [h("dt", {}, "Model"), h("dd", {}, cfg.model || cfg.name)] : null),
    h("section", { "aria-labelledby": "history-h" }, h("h2", { id: "history-h" }, "Calibration history"), historyBox),
    h("div", { class: "columns even" }, setForm, reForm));
  await showHistory();
}
