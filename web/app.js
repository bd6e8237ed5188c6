// The dashboard's frame: the key (asked once, kept in session storage), the routes of the
// location's fragment, and the header. Each page is a module exporting
// `render(main, params) -> cleanup?`.

import { api, session, whenUnauthorized } from "./api.js";
import { h, say } from "./util.js";

const routes = [
  [/^#\/login$/, () => import("./pages/login.js"), "Log in"],
  [/^#\/flights$/, () => import("./pages/flights.js"), "Flights"],
  [/^#\/flights\/([\w-]+)$/, () => import("./pages/flight.js"), "Flight"],
  [/^#\/jobs\/([\w-]+)$/, () => import("./pages/job.js"), "Job"],
  [/^#\/jobs\/([\w-]+)\/report$/, () => import("./pages/report.js"), "Report"],
  [/^#\/sensors$/, () => import("./pages/sensors.js"), "Sensors"],
  [/^#\/sensors\/([\w-]+)$/, () => import("./pages/sensor.js"), "Sensor"],
];

let cleanup = null;
let generation = 0;

async function showHeader() {
  const signedIn = !!session.key();
  document.getElementById("nav").hidden = !signedIn;
  document.getElementById("who").hidden = !signedIn;
  if (signedIn && !document.getElementById("org").textContent) {
    try {
      const org = await api("/v1/organisation");
      document.getElementById("org").textContent = org.name;
    } catch { /* the page says what is wrong */ }
  }
  for (const a of document.querySelectorAll("#nav a")) {
    const current = location.hash.startsWith(a.getAttribute("href"));
    if (current) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  }
}

async function route() {
  const mine = ++generation;
  if (cleanup) { try { cleanup(); } catch { /* already gone */ } cleanup = null; }
  let hash = location.hash || "#/flights";
  if (!session.key() && hash !== "#/login") {
    sessionStorage.setItem("lidarmill.after-login", hash);
    location.replace("#/login");
    return;
  }
  if (session.key() && hash === "#/login") hash = "#/flights";
  const found = routes.find(([re]) => re.test(hash));
  const main = document.getElementById("main");
  await showHeader();
  if (!found) {
    main.replaceChildren(h("h1", {}, "Not found"), h("p", {}, h("a", { href: "#/flights" }, "Back to the flights")));
    return;
  }
  const [re, load, title] = found;
  const params = hash.match(re).slice(1);
  const page = await load();
  if (mine !== generation) return;
  const fresh = h("div", { class: "page" });
  main.replaceChildren(fresh);
  document.title = title + " · lidarmill";
  try {
    cleanup = (await page.render(fresh, params)) || null;
  } catch (e) {
    fresh.replaceChildren(h("h1", {}, title), h("p", { class: "error", role: "alert" }, (e && (e.detail || e.message)) || String(e)));
  }
  if (mine !== generation) return;
  const heading = main.querySelector("h1");
  document.title = (heading ? heading.textContent : title) + " · lidarmill";
  main.focus({ preventScroll: true });
  say(document.title);
}

whenUnauthorized(() => {
  session.clear();
  document.getElementById("org").textContent = "";
  location.hash = "#/login";
});

document.getElementById("logout").addEventListener("click", () => {
  session.clear();
  document.getElementById("org").textContent = "";
  location.hash = "#/login";
});

addEventListener("hashchange", route);
route();
