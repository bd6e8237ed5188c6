// Small helpers the pages share: building elements (text only: nothing a server says is ever
// parsed as HTML), formatting sizes, times and states.

/** An element: `h("a", {href: "#/x", class: "y"}, "text", child, ...)`. */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "class") el.className = v;
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const c of children) {
    if (c === undefined || c === null || c === false) continue;
    if (Array.isArray(c)) append(el, c);
    else el.append(c instanceof Node ? c : String(c));
  }
}

/** An SVG element, as `h`. */
export function svg(tag, attrs = {}, ...children) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v !== undefined && v !== null) el.setAttribute(k, String(v));
  }
  append(el, children);
  return el;
}

export function bytes(n) {
  if (n === null || n === undefined) return "";
  const units = ["B", "KB", "MB", "GB", "TB"];
  let i = 0, v = n;
  while (v >= 1000 && i < units.length - 1) { v /= 1000; i++; }
  return (i === 0 ? String(v) : v.toFixed(v < 10 ? 2 : 1)) + " " + units[i];
}

/** An RFC 3339 time as `2026-05-01 10:00 UTC`. */
export function when(t) {
  if (!t) return "";
  const d = new Date(t);
  if (isNaN(d)) return t;
  return d.toISOString().slice(0, 16).replace("T", " ") + " UTC";
}

export function day(t) {
  return t ? new Date(t).toISOString().slice(0, 10) : "";
}

export function num(v, digits = 3) {
  return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "";
}

/** A job or upload state as a badge: colour and the word (never the colour alone). */
export function badge(state) {
  return h("span", { class: "badge state-" + (state || "none") }, state || "no jobs");
}

/** A progress bar with its label for screen readers. */
export function bar(fraction, label) {
  const pct = Math.round(Math.max(0, Math.min(1, fraction || 0)) * 100);
  return h("progress", { max: 100, value: pct, "aria-label": label }, pct + " %");
}

/** A message in the page's live region, read out by screen readers. */
export function say(text) {
  const live = document.getElementById("status");
  if (live) {
    live.textContent = "";
    live.textContent = text;
  }
}

/** A problem's text: its detail (the service names the field, file, byte or line). */
export function problemText(e) {
  return (e && (e.detail || e.message)) || String(e);
}

/** A form's error area. */
export function errorBox() {
  return h("p", { class: "error", role: "alert", hidden: true });
}

export function showError(box, e) {
  box.textContent = problemText(e);
  box.hidden = false;
}

/** A labelled field: `field("Name", input)`. */
export function field(label, input, hint) {
  const id = input.id || (input.id = "f-" + Math.random().toString(36).slice(2, 9));
  const hintEl = hint ? h("span", { class: "hint", id: id + "-hint" }, hint) : null;
  if (hintEl) input.setAttribute("aria-describedby", hintEl.id);
  return h("div", { class: "field" }, h("label", { for: id }, label), input, hintEl);
}

/** `datetime-local` value (taken as UTC) to RFC 3339. */
export function localToIso(v) {
  return v ? new Date(v + (v.length === 16 ? ":00" : "") + "Z").toISOString() : null;
}
