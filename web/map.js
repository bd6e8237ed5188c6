// The flight drawn from its own data, in its projected CRS, without map tiles: the trajectory
// (GET /v1/flights/{id}/track) as a line, each scan line's stretch of it (from its time span),
// and, once a report exists, each line's footprint: its stretch widened by the report's swath
// width across the heading.

import { h, svg } from "./util.js";

const WEEK_S = 604800;
const GPS_ADJUSTED_OFFSET_S = 1e9;

/** A scan's time span in the trajectory's GPS seconds of week, or null. */
export function spanSow(summary) {
  const span = summary && summary.time_span_s;
  if (!Array.isArray(span) || span.length !== 2) return null;
  const adjusted = summary.time_system === "gps_adjusted" || summary.time_base === "adjusted_standard";
  if (!adjusted) return span;
  return span.map((t) => ((t + GPS_ADJUSTED_OFFSET_S) % WEEK_S + WEEK_S) % WEEK_S);
}

function stretch(track, [t0, t1]) {
  const pts = [];
  for (let i = 0; i < track.time_s.length; i++) {
    const t = track.time_s[i];
    if (t >= t0 && t <= t1) pts.push([track.e_m[i], track.n_m[i], track.heading_deg[i]]);
  }
  return pts;
}

/** The stretch widened by `half_m` to each side, as a closed ring. */
function ribbon(pts, half_m) {
  const left = [], right = [];
  for (let i = 0; i < pts.length; i++) {
    const a = pts[Math.max(0, i - 1)], b = pts[Math.min(pts.length - 1, i + 1)];
    let de = b[0] - a[0], dn = b[1] - a[1];
    const len = Math.hypot(de, dn);
    if (len > 0) { de /= len; dn /= len; } else {
      const hd = (pts[i][2] * Math.PI) / 180;
      de = Math.sin(hd); dn = Math.cos(hd);
    }
    // across the direction of flight: starboard is (dn, -de)
    left.push([pts[i][0] - dn * half_m, pts[i][1] + de * half_m]);
    right.push([pts[i][0] + dn * half_m, pts[i][1] - de * half_m]);
  }
  return left.concat(right.reverse());
}

/** A grid line's coordinate in km, with as many decimals as the grid's step needs. */
function coord(v, step) {
  const digits = Math.max(0, Math.ceil(-Math.log10(step / 1000) - 1e-9));
  return (v / 1000).toFixed(digits) + " km";
}

function niceStep(span) {
  const raw = span / 5, p = 10 ** Math.floor(Math.log10(raw));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

/**
 * The map as an SVG element. `lines`: [{name, span: [t0, t1] (sow), swath_m?}].
 */
export function drawMap(track, lines) {
  const W = 640, H = 460, pad = 48;
  const stretches = lines.map((l) => ({ ...l, pts: l.span ? stretch(track, l.span) : [] }));
  const rings = stretches.map((s) => (s.swath_m && s.pts.length > 1 ? ribbon(s.pts, s.swath_m / 2) : null));
  let minE = Infinity, maxE = -Infinity, minN = Infinity, maxN = -Infinity;
  const grow = ([e, n]) => { minE = Math.min(minE, e); maxE = Math.max(maxE, e); minN = Math.min(minN, n); maxN = Math.max(maxN, n); };
  for (let i = 0; i < track.e_m.length; i++) grow([track.e_m[i], track.n_m[i]]);
  for (const r of rings) if (r) r.forEach(grow);
  const spanE = Math.max(maxE - minE, 1), spanN = Math.max(maxN - minN, 1);
  const scale = Math.min((W - 2 * pad) / spanE, (H - 2 * pad) / spanN);
  const ox = pad + ((W - 2 * pad) - spanE * scale) / 2, oy = pad + ((H - 2 * pad) - spanN * scale) / 2;
  const X = (e) => ox + (e - minE) * scale, Y = (n) => H - (oy + (n - minN) * scale);
  const path = (pts) => pts.map(([e, n], i) => (i ? "L" : "M") + X(e).toFixed(1) + " " + Y(n).toFixed(1)).join("");

  const title = "Map of the flight: the trajectory and " + lines.length + " lines, in " + track.crs;
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "map", role: "img", "aria-labelledby": "map-title" },
    svg("title", { id: "map-title" }, title));
  // grid with eastings and northings
  const step = niceStep(Math.max(spanE, spanN));
  const grid = svg("g", { class: "grid" });
  for (let e = Math.ceil(minE / step) * step; e <= maxE; e += step) {
    grid.append(svg("line", { x1: X(e), x2: X(e), y1: pad / 2, y2: H - pad / 2 }),
      svg("text", { x: X(e), y: H - 8, "text-anchor": "middle" }, coord(e, step) + " E"));
  }
  for (let n = Math.ceil(minN / step) * step; n <= maxN; n += step) {
    grid.append(svg("line", { x1: pad / 2, x2: W - pad / 2, y1: Y(n), y2: Y(n) }),
      svg("text", { x: 4, y: Y(n) - 3 }, coord(n, step) + " N"));
  }
  root.append(grid);
  const colours = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];
  stretches.forEach((s, i) => {
    const c = colours[i % colours.length];
    const g = svg("g", { class: "line", "data-line": s.name }, svg("title", {}, s.name + (s.swath_m ? ", swath " + s.swath_m.toFixed(0) + " m" : "")));
    if (rings[i]) g.append(svg("path", { d: path(rings[i]) + "Z", fill: c, "fill-opacity": 0.1, stroke: c, "stroke-width": 1.8 }));
    if (s.pts.length > 1) g.append(svg("path", { d: path(s.pts), fill: "none", stroke: c, "stroke-width": 3 }));
    root.append(g);
  });
  const all = track.e_m.map((e, i) => [e, track.n_m[i]]);
  root.append(svg("path", { d: path(all), class: "trajectory", fill: "none" }));
  if (all.length) {
    root.append(svg("circle", { cx: X(all[0][0]), cy: Y(all[0][1]), r: 4, class: "start" }, svg("title", {}, "start of the trajectory")));
  }
  // scale bar and north arrow
  const barM = niceStep(spanE) , barPx = barM * scale;
  root.append(svg("g", { class: "scale" },
    svg("line", { x1: W - pad - barPx, x2: W - pad, y1: pad / 2, y2: pad / 2 }),
    svg("text", { x: W - pad - barPx / 2, y: pad / 2 - 6, "text-anchor": "middle" }, barM >= 1000 ? barM / 1000 + " km" : barM + " m")));
  root.append(svg("g", { class: "north" },
    svg("path", { d: `M ${pad} ${pad / 2 + 18} L ${pad + 6} ${pad / 2 + 30} L ${pad} ${pad / 2 + 27} L ${pad - 6} ${pad / 2 + 30} Z` }),
    svg("text", { x: pad, y: pad / 2 + 14, "text-anchor": "middle" }, "N")));

  const legend = h("ul", { class: "legend" },
    h("li", {}, h("span", { class: "swatch trajectory-swatch", "aria-hidden": "true" }), "trajectory (" + track.file + ", " + track.time_s.length + " of " + track.records + " records)"),
    stretches.map((s, i) => h("li", {}, h("span", { class: "swatch", style: null, dataset: { c: i % colours.length }, "aria-hidden": "true" }),
      s.name + (s.swath_m ? " — footprint " + s.swath_m.toFixed(0) + " m wide" : s.pts.length ? " — its stretch of the trajectory" : " — outside the trajectory"))));
  return h("figure", { class: "map-figure" }, root, h("figcaption", {}, title + ". ", legend));
}
