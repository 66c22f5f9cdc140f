// Drives Debian's headless Chromium (through playwright-core, no browser download) against a
// running `rafail node --http`: page A is opened before the episode (then `ready` is printed)
// and must show the alarm banner live; after a line `done` on stdin (the episode is over) page
// B connects and must get the same state from the snapshot. Prints one JSON line with what
// both pages show; saves a screenshot of A at the end.
//
// usage: node check_page.js URL SCREENSHOT.png
"use strict";
const { chromium } = require("playwright-core");

const FLAGS = [
  "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
];
const TIMEOUT_MS = Number(process.env.RAFAIL_PAGE_TIMEOUT_MS || 60000);

async function open(browser, url, errors) {
  const page = await browser.newPage({ viewport: { width: 1400, height: 1100 } });
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  await page.goto(url);
  return page;
}

async function shown(page) {
  await page.waitForSelector("#alarm-banner[data-relationship]", { timeout: TIMEOUT_MS });
  await page.waitForFunction(
    () => [...document.querySelectorAll("polyline.score")].some((p) => Number(p.dataset.count) > 1),
    null, { timeout: TIMEOUT_MS });
  return page.evaluate(() => ({
    banner: document.getElementById("alarm-banner").textContent,
    relationship: document.getElementById("alarm-banner").dataset.relationship,
    traces: [...document.querySelectorAll("polyline.score")].map((p) => Number(p.dataset.count)),
    thresholds: [...document.querySelectorAll("polyline.threshold")].map((p) => p.getAttribute("points").split(" ").filter(Boolean).length),
    fired_cards: [...document.querySelectorAll(".rel.fired")].map((c) => c.dataset.name),
    scene_points: document.querySelectorAll("#scene circle").length,
    task: document.getElementById("task").textContent,
    episode: document.getElementById("episode").textContent,
    connection: document.getElementById("connection").textContent,
    faults_rows: document.querySelectorAll("#faults tr").length,
    deadline_rows: document.querySelectorAll("#deadline tr").length,
  }));
}

function done() {
  return new Promise((resolve, reject) => {
    let input = "";
    const timer = setTimeout(() => reject(new Error("no `done` on stdin")), TIMEOUT_MS);
    process.stdin.on("data", (chunk) => {
      input += chunk;
      if (input.includes("done")) {
        clearTimeout(timer);
        process.stdin.destroy();
        resolve();
      }
    });
  });
}

(async () => {
  const [url, screenshot] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: process.env.RAFAIL_CHROMIUM || "/usr/bin/chromium", args: FLAGS, timeout: TIMEOUT_MS,
  });
  const errors = [];
  try {
    const early = await open(browser, url, errors);
    await early.waitForSelector("#connection.live", { timeout: TIMEOUT_MS });
    console.log("ready");
    console.error("page driver: waiting for the alarm");
    const live = await shown(early);
    console.error("page driver: alarm shown; waiting for the episode's end");
    await done();
    const late = await shown(await open(browser, url, errors));
    await early.screenshot({ path: screenshot, fullPage: true });
    console.log(JSON.stringify({ live, late, errors }));
  } finally {
    await browser.close();
  }
  process.exit(0);
})().catch((e) => { console.error(String(e && e.stack || e)); process.exit(1); });
