// One angle of a sensor's calibration history: each set a point at its place in time order,
// with its one-sigma error bar when the set was estimated, in SVG.

import { day, h, svg } from "./util.js";

function niceTicks(lo, hi, count = 5) {
  const span = hi - lo || Math.abs(hi) || 1;
  const raw = span / count, p = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw);
  const ticks = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) ticks.push(+v.toFixed(12));
  return { ticks, step };
}

/** `sets`: the calibrations oldest first; `angle`: roll, pitch or heading. */
export function angleChart(sets, angle) {
  const W = 440, H = 230, left = 58, right = 40, top = 14, bottom = 44;
  const pts = sets.map((c, i) => ({
    i, v: c.boresight_deg[angle], s: c.sigma_deg ? c.sigma_deg[angle] : null, c,
  }));
  let lo = Math.min(...pts.map((p) => p.v - (p.s || 0))), hi = Math.max(...pts.map((p) => p.v + (p.s || 0)));
  if (hi - lo < 1e-6) { lo -= 0.05; hi += 0.05; }
  const margin = (hi - lo) * 0.12;
  lo -= margin; hi += margin;
  const { ticks, step } = niceTicks(lo, hi);
  const digits = Math.max(0, -Math.floor(Math.log10(step)));
  const X = (i) => left + (pts.length === 1 ? (W - left - right) / 2 : (i * (W - left - right)) / (pts.length - 1));
  const Y = (v) => top + ((hi - v) / (hi - lo)) * (H - top - bottom);
  const id = "chart-" + angle;
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart", role: "img", "aria-labelledby": id + "-t" },
    svg("title", { id: id + "-t" }, angle + " (deg) of " + sets.length + " calibration sets, oldest first, with one-sigma error bars"));
  for (const t of ticks) {
    root.append(svg("line", { class: "gridline", x1: left, x2: W - right, y1: Y(t), y2: Y(t) }),
      svg("text", { x: left - 6, y: Y(t) + 4, "text-anchor": "end" }, t.toFixed(digits)));
  }
  if (pts.length > 1) {
    root.append(svg("path", { class: "series", d: pts.map((p, k) => (k ? "L" : "M") + X(p.i) + " " + Y(p.v)).join(" ") }));
  }
  for (const p of pts) {
    const g = svg("g", { class: "set" + (p.c.source === "job" ? " estimated" : "") },
      svg("title", {}, "v" + p.c.version + ", valid from " + day(p.c.valid_from) + ": " + p.v.toFixed(5) + " deg" + (p.s ? " ± " + p.s.toFixed(5) : "") + " (" + p.c.method + ")"));
    if (p.s) {
      g.append(svg("line", { class: "errorbar", x1: X(p.i), x2: X(p.i), y1: Y(p.v - p.s), y2: Y(p.v + p.s) }),
        svg("line", { class: "errorbar", x1: X(p.i) - 5, x2: X(p.i) + 5, y1: Y(p.v - p.s), y2: Y(p.v - p.s) }),
        svg("line", { class: "errorbar", x1: X(p.i) - 5, x2: X(p.i) + 5, y1: Y(p.v + p.s), y2: Y(p.v + p.s) }));
    }
    g.append(svg(p.c.source === "job" ? "circle" : "rect", p.c.source === "job"
      ? { cx: X(p.i), cy: Y(p.v), r: 5 } : { x: X(p.i) - 4.5, y: Y(p.v) - 4.5, width: 9, height: 9 }));
    g.append(svg("text", { x: X(p.i), y: H - bottom + 16, "text-anchor": "middle" }, "v" + p.c.version),
      svg("text", { x: X(p.i), y: H - bottom + 30, "text-anchor": "middle", class: "small" }, day(p.c.valid_from)));
    root.append(g);
  }
  return h("figure", { class: "chart-figure" }, root, h("figcaption", {}, angle + " (deg)"));
}
