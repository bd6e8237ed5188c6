// The organisation's sensors, and a new one from its sensor.json.

import { api, listAll } from "../api.js";
import { errorBox, field, h, localToIso, num, showError, when } from "../util.js";

export async function render(main) {
  const sensors = await listAll("/v1/sensors?limit=1000");
  const name = h("input", { id: "sensor-name", required: true, maxlength: 200 });
  const file = h("input", { type: "file", id: "sensor-config", accept: ".json,application/json", required: true });
  const validFrom = h("input", { type: "datetime-local", id: "sensor-valid-from" });
  const error = errorBox();
  const form = h("form", { class: "card", "aria-labelledby": "new-sensor-h" },
    h("h2", { id: "new-sensor-h" }, "New sensor"),
    h("p", { class: "muted" }, "Its sensor.json's calibration values become set 1, valid from the time given (1970-01-01 when none)."),
    h("div", { class: "row" }, field("Name", name), field("sensor.json", file), field("Set 1 valid from (UTC)", validFrom)),
    error, h("button", { type: "submit" }, "Create sensor"));
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    error.hidden = true;
    let config;
    try {
      if (!file.files[0]) throw new Error("Choose the sensor's sensor.json.");
      config = JSON.parse(await file.files[0].text());
    } catch (err) { return showError(error, { detail: "sensor.json: " + err.message }); }
    try {
      const body = { name: name.value, config };
      if (validFrom.value) body.valid_from = localToIso(validFrom.value);
      const s = await api("/v1/sensors", { method: "POST", body });
      location.hash = "#/sensors/" + s.id;
    } catch (err) { showError(error, err); }
  });
  const table = sensors.length ? h("table", { class: "list" },
    h("caption", { class: "visually-hidden" }, "Sensors"),
    h("thead", {}, h("tr", {}, ["Sensor", "Latest set", "Boresight roll / pitch / heading (deg)", "Valid from", "Created"].map((c) => h("th", { scope: "col" }, c)))),
    h("tbody", {}, sensors.map((s) => {
      const c = s.calibration;
      return h("tr", {},
        h("th", { scope: "row" }, h("a", { href: "#/sensors/" + s.id }, s.name)),
        h("td", { class: "num" }, c ? "v" + c.version : ""),
        h("td", { class: "num" }, c ? [c.boresight_deg.roll, c.boresight_deg.pitch, c.boresight_deg.heading].map((v) => num(v, 4)).join(" / ") : ""),
        h("td", {}, c ? when(c.valid_from) : ""),
        h("td", { class: "when" }, when(s.created_at)));
    }))) : h("p", { class: "muted" }, "No sensors yet.");
  main.append(h("div", { class: "head" }, h("h1", {}, "Sensors")), table, form);
}
