// The dashboard in a real browser (Debian's Chromium, driven by playwright-core) against a
// live `lidarmill serve`, through a proxy that can cut the connections. Started by run.sh,
// which gives everything in the environment:
//   PROXY_TARGET_PORT  the port `serve` listens on
//   KEY_A, KEY_B       keys of two organisations; B's flight is FLIGHT_B_NAME
//   FLIGHT_DIR         a simulated flight (lidarmill simulate) with base.obs
//   SHOTS              where the screenshots go
//   BIG_FILE           a large .lmr to upload with the connection cut twice
//   CHROMIUM           the browser
// Fails (exit 1) at the first thing that is not as it should be.

import assert from "node:assert/strict";
import crypto from "node:crypto";
import fs from "node:fs";
import path from "node:path";
import { chromium } from "playwright-core";
import { CuttingProxy } from "./proxy.mjs";

const env = (k) => { const v = process.env[k]; if (!v) throw new Error("run.sh sets " + k); return v; };
const KEY_A = env("KEY_A"), KEY_B = env("KEY_B"), FLIGHT_DIR = env("FLIGHT_DIR"), SHOTS = env("SHOTS");
const FLIGHT_B_NAME = env("FLIGHT_B_NAME"), BIG_FILE = env("BIG_FILE");
const started = Date.now();
const log = (m) => console.log(`[${((Date.now() - started) / 1000).toFixed(1).padStart(6)} s] ${m}`);

const proxy = new CuttingProxy(Number(env("PROXY_TARGET_PORT")));
const port = await proxy.listen();
const base = `http://127.0.0.1:${port}`;
fs.mkdirSync(SHOTS, { recursive: true });

async function apiA(p, init = {}) {
  const r = await fetch(base + p, { ...init, headers: { Authorization: "Bearer " + KEY_A, ...(init.headers || {}) } });
  if (!r.ok) throw new Error(`${p}: ${r.status} ${await r.text()}`);
  return r.json();
}

function sha256File(file) {
  return new Promise((resolve, reject) => {
    const h = crypto.createHash("sha256");
    fs.createReadStream(file).on("data", (d) => h.update(d)).on("end", () => resolve(h.digest("hex"))).on("error", reject);
  });
}

const browser = await chromium.launch({
  executablePath: env("CHROMIUM"),
  headless: true,
  args: ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"],
});
const context = await browser.newContext({ viewport: { width: 1280, height: 800 } });
const page = await context.newPage();
const problems = [];
page.on("pageerror", (e) => problems.push("page error: " + e.message));
page.on("console", (m) => {
  if (m.type() === "error" && !/Failed to load resource|net::ERR_/.test(m.text())) problems.push("console: " + m.text());
});

/** The key must be nowhere but the tab's session storage. */
async function keyNowhere(where) {
  const found = await page.evaluate((key) => {
    const inputs = [...document.querySelectorAll("input")].map((i) => i.value).join("\n");
    return {
      dom: document.documentElement.outerHTML.includes(key) || inputs.includes(key) || document.body.innerText.includes(key),
      url: location.href.includes(key),
      cookie: document.cookie.includes(key),
      local: Object.keys(localStorage).some((k) => (localStorage.getItem(k) || "").includes(key)),
      session: Object.keys(sessionStorage).filter((k) => sessionStorage.getItem(k) === key).length,
    };
  }, KEY_A);
  const cookies = await context.cookies();
  assert.ok(!found.dom, where + ": the key is in the page");
  assert.ok(!found.url, where + ": the key is in the URL");
  assert.ok(!found.cookie && !cookies.some((c) => c.value.includes(KEY_A)), where + ": the key is in a cookie");
  assert.ok(!found.local, where + ": the key is in localStorage");
  assert.equal(found.session, 1, where + ": the key is kept once in sessionStorage");
  const text = await page.evaluate(() => document.body.innerText);
  assert.ok(!text.includes(FLIGHT_B_NAME), where + ": another organisation's flight shows");
}

const shots = [];
/** The whole page, and its first screen apart when the page is long. */
async function shot(name) {
  const size = `${page.viewportSize().width}x${page.viewportSize().height}`;
  const file = path.join(SHOTS, `${name}-${size}.png`);
  await page.screenshot({ path: file, fullPage: true });
  shots.push(file);
  const tall = await page.evaluate(() => document.documentElement.scrollHeight > 2.5 * innerHeight);
  if (tall) {
    const top = path.join(SHOTS, `${name}-${size}-top.png`);
    await page.screenshot({ path: top });
    shots.push(top);
  }
}

async function heading(text, timeout = 15_000) {
  await page.locator("h1", { hasText: text }).first().waitFor({ timeout });
}

try {
  // --- log in
  await page.goto(base + "/");
  await page.locator("#key").waitFor();
  const csp = (await (await fetch(base + "/")).headers).get("content-security-policy");
  assert.match(csp, /script-src 'self'/, "the page has a strict CSP");
  await shot("login");
  await page.fill("#key", "not-a-key");
  await page.click("button[type=submit]");
  await page.locator(".error", { hasText: "not known" }).waitFor();
  await page.fill("#key", KEY_A);
  await page.click("button[type=submit]");
  await heading("Flights");
  await keyNowhere("after login");
  log("logged in; the key is only in sessionStorage");

  // --- a sensor from its sensor.json
  await page.click("nav >> text=Sensors");
  await heading("Sensors");
  await page.fill("#sensor-name", "VQ-780 #2");
  await page.setInputFiles("#sensor-config", path.join(FLIGHT_DIR, "sensor.json"));
  await page.click("text=Create sensor");
  await heading("VQ-780 #2");
  await page.locator("table.history tbody tr").first().waitFor();
  assert.equal(await page.locator("table.history tbody tr").count(), 1, "a new sensor has set 1");
  const sensorUrl = page.url();
  log("sensor made: " + sensorUrl);

  // --- a flight
  await page.click("nav >> text=Flights");
  await heading("Flights");
  await page.fill("#new-flight-name", "block 7");
  await page.selectOption("#new-flight-sensor", { label: "VQ-780 #2" });
  await page.fill("#new-flight-flown", "2026-05-01T10:00");
  await page.click("text=Create flight");
  await heading("block 7");
  const flightUrl = page.url();
  const flightId = flightUrl.split("/").pop();
  log("flight made: " + flightId);

  // --- its files: two dropped (a DataTransfer on the drop zone), the rest chosen
  const names = fs.readdirSync(FLIGHT_DIR);
  const dropped = ["checkpoints.csv", "targets.geojson"];
  const chosen = names.filter((n) => /^strip_\d+\.lmr$/.test(n)).concat(["trajectory.sbet", "trajectory.smrmsg", "base.obs"]);
  const payload = dropped.map((n) => ({ name: n, b64: fs.readFileSync(path.join(FLIGHT_DIR, n)).toString("base64") }));
  await page.evaluate((files) => {
    const dt = new DataTransfer();
    for (const f of files) {
      const bin = atob(f.b64), bytes = new Uint8Array(bin.length);
      for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
      dt.items.add(new File([bytes], f.name));
    }
    const zone = document.getElementById("dropzone");
    zone.dispatchEvent(new DragEvent("dragover", { dataTransfer: dt, bubbles: true, cancelable: true }));
    zone.dispatchEvent(new DragEvent("drop", { dataTransfer: dt, bubbles: true, cancelable: true }));
  }, payload);
  await page.setInputFiles("#file-input", chosen.map((n) => path.join(FLIGHT_DIR, n)));
  const all = dropped.length + chosen.length;
  await page.waitForFunction((n) => document.querySelectorAll(".upload[data-phase=stored]").length === n ||
    document.querySelector(".upload[data-phase=failed]"), all, { timeout: 120_000 });
  const failed = await page.locator(".upload[data-phase=failed]").allInnerTexts();
  assert.deepEqual(failed, [], "every upload is stored");
  await page.waitForFunction((n) => document.querySelectorAll("#files tbody tr").length === n, all);
  const shaShown = await page.locator('#files tr[data-file="trajectory.sbet"] code.hash').innerText();
  assert.equal(shaShown, await sha256File(path.join(FLIGHT_DIR, "trajectory.sbet")), "the page shows the stored SHA-256");
  await page.locator("svg.map path.trajectory").waitFor({ timeout: 20_000 });
  await keyNowhere("flight page");
  log(`${all} files uploaded (${dropped.length} dropped), the map drawn`);
  await shot("flight-before");

  // --- process, watched on the job page
  await page.selectOption("#job-type", "process");
  await page.selectOption("#job-method", "planes");
  await page.click("text=Start job");
  await heading("process job");
  const jobUrl = page.url();
  const jobId = jobUrl.split("/").pop();
  const seen = new Set();
  const deadline = Date.now() + 240_000;
  let midShot = false;
  for (;;) {
    const state = await page.locator("#job-state .badge").first().innerText();
    const stage = await page.locator("#job-state .stage").first().innerText().catch(() => "");
    seen.add(state + (stage ? " / " + stage : ""));
    if (state === "running" && !midShot && stage) { await shot("job-running"); midShot = true; }
    if (["succeeded", "failed", "canceled"].includes(state)) break;
    assert.ok(Date.now() < deadline, "the process job ends within 4 minutes");
    await page.waitForTimeout(250);
  }
  const final = await page.locator("#job-state .badge").first().innerText();
  assert.equal(final, "succeeded", "the process job succeeds: " + (await page.locator("#job-state").innerText()));
  const live = await page.locator("#events li").allInnerTexts();
  assert.ok(live.some((s) => / running · /.test(s)), "the event stream showed the job running: " + live.join("; "));
  assert.ok(/ succeeded /.test(live[live.length - 1]), "and its end: " + live.join("; "));
  await page.locator("#open-report").waitFor({ timeout: 20_000 });
  await keyNowhere("job page");
  log("process job succeeded; the event stream showed: " + live.map((l) => l.slice(9)).join(" → "));
  await shot("job");

  // --- the report inside the page
  await page.click("#open-report");
  await heading("Accuracy report");
  await page.waitForFunction(() => {
    const host = document.getElementById("report");
    return host && host.shadowRoot && host.shadowRoot.querySelector("h1") && host.shadowRoot.querySelector("img");
  }, null, { timeout: 30_000 });
  const verdicts = await page.locator(".verdict").allInnerTexts();
  assert.ok(verdicts.length > 0, "the report page states verdicts per standard");
  const plots = await page.evaluate(() => document.getElementById("report").shadowRoot.querySelectorAll("img").length);
  assert.ok(plots > 0, "the report's plots show");
  const reportStyled = await page.evaluate(() => {
    const cell = document.getElementById("report").shadowRoot.querySelector(".pass,.fail");
    return cell ? getComputedStyle(cell).color : null;
  });
  assert.ok(reportStyled && reportStyled !== "rgb(0, 0, 0)", "the report's own style applies: " + reportStyled);
  log(`report shown: ${verdicts.length} verdicts (${verdicts.join(", ")}), ${plots} plots`);
  await shot("report");

  // --- the flight again: footprints from the report
  await page.goto(flightUrl);
  await heading("block 7");
  await page.locator("svg.map g.line path[fill-opacity]").first().waitFor({ timeout: 20_000 });
  await shot("flight");

  // --- the sensor's history gained the job's set; one more by hand
  await page.goto(sensorUrl);
  await heading("VQ-780 #2");
  await page.waitForFunction(() => document.querySelectorAll("table.history tbody tr").length === 2);
  const byJob = await page.locator("table.history tbody tr").nth(1).innerText();
  assert.match(byJob, new RegExp("job " + jobId.slice(-6)), "set 2 names the job that made it");
  // as a field check after a hard landing might give: the job's set, moved a little
  const sets = await apiA("/v1/sensors/" + sensorUrl.split("/").pop() + "/calibrations");
  const b = sets.items[1].boresight_deg;
  await page.fill("#set-roll", (b.roll + 0.004).toFixed(5));
  await page.fill("#set-pitch", (b.pitch - 0.003).toFixed(5));
  await page.fill("#set-heading", (b.heading + 0.006).toFixed(5));
  await page.fill("#sigma-roll", "0.0010");
  await page.fill("#sigma-pitch", "0.0010");
  await page.fill("#sigma-heading", "0.0030");
  await page.fill("#set-valid-from", "2026-06-01T00:00");
  await page.fill("#set-note", "checked on the calibration field");
  await page.click("text=Add set");
  await page.waitForFunction(() => document.querySelectorAll("table.history tbody tr").length === 3);
  assert.equal(await page.locator("svg.chart").count(), 3, "one chart per angle");
  // the flight's day reprocessed with the set by hand: one georeference job
  await page.fill("#re-from", "2026-05-01");
  await page.fill("#re-to", "2026-05-02");
  await page.selectOption("#re-version", "3");
  await page.click("button:has-text(\"Reprocess\")");
  await page.locator("text=1 job queued").waitFor();
  await keyNowhere("sensor page");
  log("calibration history: set 2 by the job, set 3 by hand; the flight reprocessed with set 3");
  await shot("sensor");

  // --- the flights list, and another organisation's flight never shows
  await page.click("nav >> text=Flights");
  await heading("Flights");
  await page.locator("tbody tr", { hasText: "block 7" }).waitFor();
  await keyNowhere("flights page");
  const theirs = await (await fetch(base + "/v1/flights", { headers: { Authorization: "Bearer " + KEY_B } })).json();
  const theirId = theirs.items[0].id;
  await page.goto(base + "/#/flights/" + theirId);
  await page.locator(".error", { hasText: "not found" }).waitFor();
  await keyNowhere("another organisation's flight");
  await page.goto(base + "/#/flights");
  await page.locator("tbody tr", { hasText: "block 7" }).waitFor();
  await shot("flights");
  log("another organisation's flight: not listed, its page answers not found");

  // --- both screens, every page
  await page.setViewportSize({ width: 1920, height: 1080 });
  for (const [name, url, wait] of [["flights", base + "/#/flights", "Flights"], ["flight", flightUrl, "block 7"],
    ["job", jobUrl, "process job"], ["report", jobUrl + "/report", "Accuracy report"], ["sensor", sensorUrl, "VQ-780 #2"]]) {
    await page.goto(url);
    await heading(wait);
    if (name === "flight") await page.locator("svg.map g.line path[fill-opacity]").first().waitFor({ timeout: 20_000 });
    if (name === "report") await page.waitForFunction(() => document.getElementById("report")?.shadowRoot?.querySelector("img"));
    if (name === "sensor") await page.locator("svg.chart").first().waitFor();
    if (name === "job") await page.locator("#open-report").waitFor();
    await shot(name);
  }
  await page.setViewportSize({ width: 1280, height: 800 });

  // --- a large file with the connection cut twice in the middle
  const bigBytes = fs.statSync(BIG_FILE).size;
  const bigFlight = await apiA("/v1/flights", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ name: "large upload", sensor_id: (await apiA("/v1/flights/" + flightId)).sensor_id, flown_at: "2026-05-02T10:00:00Z" }),
  });
  await page.goto(base + "/#/flights/" + bigFlight.id);
  await heading("large upload");
  const expected = sha256File(BIG_FILE);
  const upStart = Date.now();
  await page.setInputFiles("#file-input", BIG_FILE);
  // cut once the upload is under way: a third and two thirds of the bytes in
  await page.waitForFunction(() => document.querySelector(".upload")?.dataset.phase === "uploading", null, { timeout: 600_000 });
  const hashedMs = Date.now() - upStart;
  proxy.cutAfter([Math.floor(bigBytes / 3), Math.floor((2 * bigBytes) / 3)]);
  // the page while the connection is away: the bar stays where it was and says it resumes
  while (proxy.cutsDone.length === 0) await new Promise((r) => setTimeout(r, 50));
  await page.locator(".upload .upload-text", { hasText: "resuming" }).waitFor({ timeout: 10_000 });
  await shot("upload-cut");
  await page.waitForFunction(() => ["stored", "failed"].includes(document.querySelector(".upload")?.dataset.phase), null, { timeout: 1_800_000, polling: 500 });
  const text = await page.locator(".upload .upload-text").innerText();
  assert.equal(await page.locator(".upload").getAttribute("data-phase"), "stored", "the large upload is stored: " + text);
  assert.equal(proxy.cutsDone.length, 2, "the connection was cut twice");
  const resumed = Number((text.match(/resumed (\d+)×/) || [0, 0])[1]);
  assert.ok(resumed >= 2, "the page resumed after each cut: " + text);
  const stored = (await apiA("/v1/flights/" + bigFlight.id)).files.find((f) => f.name === path.basename(BIG_FILE));
  assert.ok(stored, "the large file is a file of the flight");
  assert.equal(stored.bytes, bigBytes);
  assert.equal(stored.sha256, await expected, "the stored file's SHA-256 is the file's");
  log(`${(bigBytes / 1e6).toFixed(0)} MB uploaded in ${((Date.now() - upStart) / 1000).toFixed(1)} s (hashing ${(hashedMs / 1000).toFixed(1)} s), ` +
    `the connection cut ${proxy.cutsDone.length} times (${proxy.cutsDone.map((c) => c.reason).join("; ")}), resumed ${resumed}×, SHA-256 checked`);
  await shot("upload-large");

  assert.deepEqual(problems, [], "no script errors in the page");
  log(`passed; ${shots.length} screenshots in ${SHOTS}`);
} catch (e) {
  await shot("failure").catch(() => {});
  console.error(e);
  if (problems.length) console.error(problems.join("\n"));
  process.exitCode = 1;
} finally {
  await browser.close();
  await proxy.close();
}
