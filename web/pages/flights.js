// The organisation's flights: found by name, sensor and date, each with its latest job's
// state at a glance; and a new flight.

import { api, listAll } from "../api.js";
import { badge, bar, errorBox, field, h, localToIso, showError, when } from "../util.js";

export async function render(main) {
  const sensors = await listAll("/v1/sensors?limit=1000");
  const sensorName = Object.fromEntries(sensors.map((s) => [s.id, s.name]));

  const q = h("input", { type: "search", id: "q", placeholder: "part of the name" });
  const sensorSel = h("select", { id: "sensor" }, h("option", { value: "" }, "any sensor"),
    sensors.map((s) => h("option", { value: s.id }, s.name)));
  const from = h("input", { type: "date", id: "from" });
  const to = h("input", { type: "date", id: "to" });
  const filters = h("form", { class: "filters", role: "search", "aria-label": "Find flights" },
    field("Name", q), field("Sensor", sensorSel), field("Flown from", from), field("Flown before", to));
  const tbody = h("tbody");
  const more = h("button", { type: "button", class: "quiet", hidden: true }, "More flights");
  const count = h("p", { class: "muted", "aria-live": "polite" });
  const table = h("table", { class: "list" },
    h("caption", { class: "visually-hidden" }, "Flights"),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Flight"), h("th", { scope: "col" }, "Sensor"),
      h("th", { scope: "col" }, "Flown"), h("th", { scope: "col" }, "CRS"),
      h("th", { scope: "col" }, "Latest job"), h("th", { scope: "col" }, "Jobs"))),
    tbody);

  let next = null, shown = 0, latest = {};
  async function jobsByFlight() {
    // the newest jobs across flights, grouped: the latest of each flight and the counts
    const page = await api("/v1/jobs?order=-created_at&limit=1000");
    const by = {};
    for (const j of page.items) {
      const b = by[j.flight_id] || (by[j.flight_id] = { latest: j, count: 0 });
      b.count++;
    }
    return by;
  }
  function row(f) {
    const j = latest[f.id];
    return h("tr", {},
      h("th", { scope: "row" }, h("a", { href: "#/flights/" + f.id }, f.name)),
      h("td", {}, sensorName[f.sensor_id] ? h("a", { href: "#/sensors/" + f.sensor_id }, sensorName[f.sensor_id]) : f.sensor_id),
      h("td", { class: "when" }, when(f.flown_at)),
      h("td", {}, f.crs),
      h("td", {}, j ? [badge(j.latest.state), " ", j.latest.type,
        j.latest.state === "running" ? [" ", bar(j.latest.progress, j.latest.type + " progress")] : null] : badge(null)),
      h("td", { class: "num" }, j ? j.count : 0));
  }
  async function load(reset) {
    if (reset) { tbody.replaceChildren(); shown = 0; next = null; }
    const params = new URLSearchParams({ limit: "50", order: "-flown_at" });
    if (q.value.trim()) params.set("q", q.value.trim());
    if (sensorSel.value) params.set("sensor_id", sensorSel.value);
    if (from.value) params.set("flown_from", from.value + "T00:00:00Z");
    if (to.value) params.set("flown_to", to.value + "T00:00:00Z");
    const page = await api(next || "/v1/flights?" + params);
    for (const f of page.items) tbody.append(row(f));
    shown += page.items.length;
    next = page.next || null;
    more.hidden = !next;
    count.textContent = shown ? shown + (next ? "+" : "") + " flight" + (shown === 1 ? "" : "s") : "No flight matches.";
  }
  let timer = null;
  const again = () => { clearTimeout(timer); timer = setTimeout(() => load(true).catch(() => {}), 250); };
  for (const el of [q, sensorSel, from, to]) el.addEventListener("input", again);
  filters.addEventListener("submit", (e) => { e.preventDefault(); again(); });
  more.addEventListener("click", () => load(false));

  main.append(h("div", { class: "head" }, h("h1", {}, "Flights")), filters, count, table, more,
    newFlight(sensors));
  latest = await jobsByFlight();
  await load(true);
  const live = setInterval(async () => {
    try { latest = await jobsByFlight(); } catch { return; }
    // refresh the states in place: the rows keep their order
    await load(true).catch(() => {});
  }, 15_000);
  return () => { clearInterval(live); clearTimeout(timer); };
}

function newFlight(sensors) {
  const name = h("input", { id: "new-flight-name", required: true, maxlength: 200 });
  const sensor = h("select", { id: "new-flight-sensor", required: true },
    sensors.map((s) => h("option", { value: s.id }, s.name)));
  const flown = h("input", { type: "datetime-local", id: "new-flight-flown", required: true });
  const crs = h("input", { id: "new-flight-crs", value: "auto", pattern: "auto|EPSG:[1-9][0-9]{0,5}" });
  const error = errorBox();
  const form = h("form", { class: "card", "aria-labelledby": "new-flight-h" },
    h("h2", { id: "new-flight-h" }, "New flight"),
    sensors.length ? null : h("p", {}, "Make a sensor first: ", h("a", { href: "#/sensors" }, "Sensors"), "."),
    h("div", { class: "row" }, field("Name", name), field("Sensor", sensor),
      field("Flown at (UTC)", flown), field("CRS (auto or EPSG:N)", crs)),
    error, h("button", { type: "submit", disabled: !sensors.length }, "Create flight"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    error.hidden = true;
    try {
      const f = await api("/v1/flights", { method: "POST", body: {
        name: name.value, sensor_id: sensor.value, flown_at: localToIso(flown.value), crs: crs.value || "auto",
      } });
      location.hash = "#/flights/" + f.id;
    } catch (err) { showError(error, err); }
  });
  return form;
}
