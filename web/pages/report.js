// A job's report: pass or fail per standard (in colour and in words), then the HTML report
// itself with its plots, inside the page. The report is fetched with the key and placed in a
// shadow root: its own style sheet applies there through the CSSOM, and nothing of it runs
// (no script, no event handler, no link outside the page survives the copy).

import { api, download } from "../api.js";
import { h, num } from "../util.js";

function verdict(passes) {
  return h("span", { class: "verdict " + (passes ? "pass" : "fail") }, passes ? "pass" : "fail");
}

function standards(report) {
  const rows = [];
  const acc = report.accuracy || {};
  for (const x of (acc.interswath && acc.interswath.usgs_lbs) || []) {
    rows.push([x.standard || "USGS Lidar Base Specification, relative accuracy (RMSDz)", x.quality_level,
      num(x.value_m, 3) + " m", "≤ " + num(x.limit_m, 3) + " m", x.passes]);
  }
  const cp = acc.checkpoints;
  if (cp) {
    for (const x of cp.usgs_lbs_nva || []) {
      rows.push([x.standard || "USGS Lidar Base Specification, absolute accuracy (NVA)", x.quality_level,
        num(x.value_m, 3) + " m", "≤ " + num(x.limit_m, 3) + " m", x.passes]);
    }
  }
  const table = rows.length ? h("table", { class: "list standards" },
    h("caption", {}, "Pass or fail per standard"),
    h("thead", {}, h("tr", {}, ["Standard", "Quality level", "Value", "Limit", "Verdict"].map((c) => h("th", { scope: "col" }, c)))),
    h("tbody", {}, rows.map(([s, m, v, l, p]) => h("tr", { class: p ? "row-pass" : "row-fail" },
      h("th", { scope: "row" }, s), h("td", {}, m), h("td", { class: "num" }, v), h("td", { class: "num" }, l), h("td", {}, verdict(p))))))
    : h("p", { class: "muted" }, "The report states no verdict against a standard.");
  const statement = cp && cp.asprs_2023 && cp.asprs_2023.statement;
  return [table, statement ? h("p", { class: "statement" }, statement) : null];
}

/**
 * The report's HTML, kept to markup, images embedded as data and its style sheet. The style
 * sheet and the style attributes are taken out of the text before it is parsed, so that the
 * page's policy (no inline style) has nothing to refuse.
 */
function sanitise(html) {
  let css = "";
  const text = html
    .replace(/<style[^>]*>([\s\S]*?)<\/style>/gi, (_, sheet) => { css += sheet + "\n"; return ""; })
    .replace(/\sstyle\s*=\s*("[^"]*"|'[^']*')/gi, "");
  const doc = new DOMParser().parseFromString(text, "text/html");
  for (const el of doc.querySelectorAll("script, style, iframe, object, embed, link, meta, base, form")) el.remove();
  for (const el of doc.body.querySelectorAll("*")) {
    for (const a of [...el.attributes]) {
      const n = a.name.toLowerCase();
      if (n.startsWith("on") || n === "style") el.removeAttribute(a.name);
      else if ((n === "src" || n === "href") && !/^(data:image\/png;|#)/i.test(a.value)) el.removeAttribute(a.name);
    }
  }
  return { css, body: doc.body };
}

export async function render(main, [id]) {
  const job = await api("/v1/jobs/" + encodeURIComponent(id));
  const flight = await api("/v1/flights/" + encodeURIComponent(job.flight_id)).catch(() => null);
  const list = await api("/v1/jobs/" + encodeURIComponent(id) + "/artifacts?limit=1000");
  const names = new Set(list.items.map((a) => a.name));
  main.append(h("div", { class: "head" }, h("p", { class: "crumbs" }, h("a", { href: "#/flights" }, "Flights"), " / ",
    h("a", { href: "#/flights/" + job.flight_id }, flight ? flight.name : "flight"), " / ",
    h("a", { href: "#/jobs/" + id }, job.type + " job"), " / "), h("h1", {}, "Accuracy report")));
  if (!names.has("report.html")) {
    main.append(h("p", {}, "This job has no report."));
    return;
  }
  const report = names.has("report.json") ? await api("/v1/jobs/" + encodeURIComponent(id) + "/artifacts/report.json") : null;
  const plots = list.items.filter((a) => a.kind === "plot");
  if (report) main.append(h("section", { "aria-labelledby": "std-h" }, h("h2", { id: "std-h" }, "Standards"), standards(report)));
  main.append(h("p", { class: "actions" },
    h("button", { type: "button", class: "quiet", onclick: () => download("/v1/jobs/" + id + "/artifacts/report.html", "report.html") }, "Download report.html"),
    plots.length ? " " + plots.length + " plots: " : null,
    plots.map((p) => h("button", { type: "button", class: "link", onclick: () => download(p.url, p.name), "aria-label": "Download plot " + p.name }, p.name))));
  const r = await api("/v1/jobs/" + encodeURIComponent(id) + "/artifacts/report.html", { raw: true });
  const { css, body } = sanitise(await r.text());
  const host = h("section", { class: "report-host", id: "report", "aria-label": "The report" });
  const shadow = host.attachShadow({ mode: "open" });
  const sheet = new CSSStyleSheet();
  sheet.replaceSync(css + "\n:host{display:block} .report-body{max-width:none;margin:0;padding:0}");
  shadow.adoptedStyleSheets = [sheet];
  const wrap = document.createElement("div");
  wrap.className = "report-body";
  wrap.append(...[...body.childNodes].map((n) => document.importNode(n, true)));
  shadow.append(wrap);
  main.append(host);
}
