// The node's live page: draws the state the node's view streams on /events (Server-Sent
// Events: `snapshot` first, then `tick`, `cloud` and `alarm`). No library; every value from the
// node is written with textContent or as SVG attributes, never parsed as HTML.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const PALETTE = ["#1565c0", "#ef6c00", "#2e7d32", "#8e24aa", "#00838f", "#c62828", "#6d4c41", "#455a64"];
const BACKGROUND = "#9e9e9e";
// Counters that count normal traffic; every other fault counter is highlighted when above 0.
const NORMAL_COUNTS = new Set(["received", "accepted", "controls", "episodes"]);

const view = { task: null, ticks: [], latest: null, cloud: null, alarm: null, deadline: null, historyS: 30, built: null };
let drawPending = false;

function $(id) { return document.getElementById(id); }

function el(tag, attrs, parent) {
  const node = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function colour(entity) { return entity === 255 ? BACKGROUND : PALETTE[entity % PALETTE.length]; }
function ms(ns) { return (ns / 1e6).toFixed(2) + " ms"; }
function clock(tMs) {
  const d = new Date(tMs);
  return d.toLocaleTimeString("en-GB", { hour12: false }) + "." + String(d.getMilliseconds()).padStart(3, "0");
}

function applySnapshot(s) {
  view.task = s.task;
  view.ticks = s.ticks || [];
  view.latest = s.latest;
  view.cloud = s.cloud;
  view.alarm = s.alarm;
  view.deadline = s.deadline;
  view.historyS = s.history_s || 30;
  schedule();
}

function applyLatest(data) {
  view.latest = data.latest;
  view.deadline = data.deadline;
  schedule();
}

function applyTick(data) {
  view.ticks.push(data.tick);
  const horizon = data.tick.t_ms - view.historyS * 1000;
  while (view.ticks.length && view.ticks[0].t_ms < horizon) view.ticks.shift();
  schedule();
}

function schedule() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => { drawPending = false; draw(); });
}

// ---- layout, built once per task -------------------------------------------------------------

function build(task) {
  const root = $("relationships");
  root.textContent = "";
  const cards = task.relationships.map((r, i) => {
    const card = el("div", { class: "rel", id: "rel-" + i, "data-name": r.name }, root);
    const h = el("h3", {}, card);
    el("span", {}, h).textContent = r.name;
    const gate = el("span", { class: "gate" }, h);
    const numbers = el("div", { class: "numbers" }, card);
    const row = el("div", { class: "row" }, card);
    el("span", { class: "label" }, row).textContent = "importance";
    const imp = el("div", { class: "imp" }, row);
    const fill = el("div", { class: "fill" }, imp);
    const theta = el("div", { class: "theta" }, imp);
    theta.style.left = (100 * task.theta_imp) + "%";
    const trace = el("svg:svg", { class: "trace", viewBox: "0 0 400 110", preserveAspectRatio: "none" }, card);
    const bands = el("svg:g", {}, trace);
    const threshold = el("svg:polyline", { class: "threshold", points: "" }, trace);
    const score = el("svg:polyline", { class: "score", points: "" }, trace);
    const scale = el("svg:text", { x: 4, y: 10 }, trace);
    const top = el("svg:svg", { class: "proj top", viewBox: "0 0 200 120" }, card);
    const side = el("svg:svg", { class: "proj side", viewBox: "0 0 200 120" }, card);
    return { card, gate, numbers, fill, bands, threshold, score, scale, top, side, rel: r };
  });
  const legend = $("legend");
  legend.textContent = "";
  task.entities.forEach((name, i) => {
    const item = el("span", {}, legend);
    el("i", {}, item).style.background = colour(i);
    item.appendChild(document.createTextNode(name));
  });
  const scene = $("scene");
  scene.textContent = "";
  const sceneTop = el("svg:svg", { class: "proj top", viewBox: "0 0 300 200" }, scene);
  const sceneSide = el("svg:svg", { class: "proj side", viewBox: "0 0 300 200" }, scene);
  $("task").textContent = task.name + " (" + task.rate_hz + " Hz, spec " + task.spec_hash + ")";
  $("gate").textContent = task.gate_mode +
    (task.gate_mode === "gate" ? ", theta_imp " + task.theta_imp : "") +
    (task.combine === "sum" ? ", relationships summed" : "");
  return { name: task.name, cards, sceneTop, sceneSide };
}

// ---- drawing ---------------------------------------------------------------------------------

function draw() {
  if (!view.task) return;
  if (!view.built || view.built.name !== view.task.name) view.built = build(view.task);
  $("history").textContent = view.historyS;
  drawSummary();
  drawAlarm();
  view.built.cards.forEach((c, i) => drawRelationship(c, i));
  drawTables();
  drawScene();
}

// The newest tick that evaluated an observation: a stale tick computes nothing, so the cards
// and the progress keep showing what the detector last saw.
function lastEvaluated() {
  for (let k = view.ticks.length - 1; k >= 0; k--) if (view.ticks[k].status === "Evaluated") return view.ticks[k];
  return null;
}

function drawSummary() {
  const t = view.latest;
  const episode = $("episode");
  if (!t || t.episode === null || t.episode === undefined) {
    episode.textContent = "no episode";
  } else {
    episode.textContent = "episode " + t.episode + (t.alarm ? " · ALARM" : " · running");
  }
  if (!t) return;
  const seen = lastEvaluated();
  if (seen) {
    $("progress-bar").style.width = (100 * Math.max(0, Math.min(1, seen.progress))) + "%";
    $("progress-value").textContent = seen.progress.toFixed(3);
    const held = t.status === "Evaluated" ? "" : ", last evaluated tick";
    $("progress-source").textContent = "(" + seen.progress_source + held + ")";
    $("importance-source").textContent = seen.importance_source;
  }
  $("status").textContent = t.status;
  $("tick").textContent = t.tick + " / " + t.seq;
}

function drawAlarm() {
  const banner = $("alarm-banner");
  const a = view.alarm;
  if (!a) {
    banner.classList.add("hidden");
    banner.removeAttribute("data-relationship");
    banner.textContent = "";
    return;
  }
  banner.classList.remove("hidden");
  banner.setAttribute("data-relationship", a.relationship);
  banner.textContent = "ALARM: " + a.relationship + " fired at " + clock(a.t_ms) +
    " (episode " + a.episode + ", tick " + a.alarm.tick + ", seq " + a.alarm.seq +
    (view.task && view.task.combine === "sum" ? ", summed evidence/threshold " : ", score/threshold ") +
    a.alarm.ratio.toFixed(2) + ")";
}

function gateOpen(r) {
  const mode = view.task.gate_mode;
  return mode !== "gate" || r.importance > view.task.theta_imp;
}

function drawRelationship(c, i) {
  const ticks = view.ticks;
  const t = lastEvaluated();
  const r = t ? t.relationships[i] : null;
  c.card.classList.toggle("fired", !!(t && t.alarm && t.alarm.relationship === i));
  if (r) {
    const open = gateOpen(r);
    c.gate.textContent = view.task.gate_mode === "weight"
      ? "weighted x" + r.importance.toFixed(2)
      : open ? "gate open" : "gated out";
    c.gate.classList.toggle("open", open);
    c.fill.style.width = (100 * r.importance) + "%";
    c.numbers.textContent = r.observed
      ? "score " + r.score.toPrecision(3) + " / threshold " + r.threshold.toPrecision(3) +
        " = " + r.ratio.toFixed(2) + ", importance " + r.importance.toFixed(2)
      : "not observed (an entity has too few points)";
  }
  if (!ticks.length) return;
  const end = ticks[ticks.length - 1].t_ms;
  const start = end - view.historyS * 1000;
  let top = 0;
  for (const k of ticks) {
    const q = k.relationships[i];
    if (q && q.observed) top = Math.max(top, q.score, q.threshold);
  }
  top = top > 0 ? top * 1.1 : 1;
  const x = (tMs) => (400 * (tMs - start) / (end - start || 1)).toFixed(1);
  const y = (v) => (108 - 100 * Math.min(v, top) / top).toFixed(1);
  const score = [];
  const threshold = [];
  c.bands.textContent = "";
  let band = null;
  for (const k of ticks) {
    const q = k.relationships[i];
    if (!q || !q.observed) { band = null; continue; }
    score.push(x(k.t_ms) + "," + y(q.score));
    threshold.push(x(k.t_ms) + "," + y(q.threshold));
    if (gateOpen(q)) {
      if (!band) band = el("svg:rect", { class: q.fired ? "gated firing" : "gated", x: x(k.t_ms), y: 0, height: 110, width: 0 }, c.bands);
      band.setAttribute("width", Math.max(1, x(k.t_ms) - band.getAttribute("x")).toFixed(1));
    } else {
      band = null;
    }
  }
  c.score.setAttribute("points", score.join(" "));
  c.threshold.setAttribute("points", threshold.join(" "));
  c.score.setAttribute("data-count", String(score.length));
  c.scale.textContent = "max " + top.toPrecision(3);
  drawProjections([c.rel.a, c.rel.b], c.top, c.side);
}

// Points of `entities` from the latest cloud, as [x, y, z, entity].
function cloudPoints(entities) {
  const cloud = view.cloud;
  const out = [];
  if (!cloud || !cloud.entity) return out;
  for (let k = 0; k < cloud.entity.length; k++) {
    const e = cloud.entity[k];
    if (entities === null || entities.includes(e)) out.push([cloud.xyz[3 * k], cloud.xyz[3 * k + 1], cloud.xyz[3 * k + 2], e]);
  }
  return out;
}

function project(svg, points, u, v, label) {
  svg.textContent = "";
  const [w, h] = svg.getAttribute("viewBox").split(" ").slice(2).map(Number);
  el("svg:text", { x: 3, y: 11 }, svg).textContent = label;
  if (!points.length) return;
  let lo = [Infinity, Infinity], hi = [-Infinity, -Infinity];
  for (const p of points) {
    lo = [Math.min(lo[0], p[u]), Math.min(lo[1], p[v])];
    hi = [Math.max(hi[0], p[u]), Math.max(hi[1], p[v])];
  }
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], 0.02);
  const s = 0.9 * Math.min(w, h) / span;
  const cx = (lo[0] + hi[0]) / 2, cy = (lo[1] + hi[1]) / 2;
  for (const p of points) {
    el("svg:circle", {
      cx: (w / 2 + s * (p[u] - cx)).toFixed(1), cy: (h / 2 - s * (p[v] - cy)).toFixed(1), r: 1.3, fill: colour(p[3]),
    }, svg);
  }
}

function drawProjections(entities, top, side) {
  const points = cloudPoints(entities);
  project(top, points, 0, 1, "top (x-y)");
  project(side, points, 0, 2, "side (x-z)");
}

function drawScene() {
  const points = cloudPoints(null).filter((p) => p[3] !== 255);
  project(view.built.sceneTop, points, 0, 1, "top (x-y), seq " + (view.cloud ? view.cloud.seq : "-"));
  project(view.built.sceneSide, points, 0, 2, "side (x-z)");
}

function table(id, rows) {
  const t = $(id);
  t.textContent = "";
  for (const [name, value, warn] of rows) {
    const tr = el("tr", warn ? { class: "nonzero" } : {}, t);
    el("td", {}, tr).textContent = name;
    el("td", { class: "n" }, tr).textContent = value;
  }
}

function drawTables() {
  const d = view.deadline;
  const t = view.latest;
  if (d) {
    table("deadline", [
      ["deadline", ms(d.deadline_ns), false],
      ["ticks", String(d.ticks), false],
      ["missed", String(d.missed), d.missed > 0],
      ["worst response", ms(d.worst_response_ns), d.worst_response_ns > d.deadline_ns],
      ["mean response", ms(d.mean_response_ns), false],
      ["worst compute", ms(d.worst_compute_ns), false],
      ["last response", t ? ms(t.timing.end_ns - t.timing.release_ns) : "-", false],
    ]);
  }
  if (t) {
    table("faults", Object.entries(t.faults).map(([k, v]) => [k, String(v), v > 0 && !NORMAL_COUNTS.has(k)]));
  }
}

// ---- connection ------------------------------------------------------------------------------

function connect() {
  const pill = $("connection");
  const source = new EventSource("/events");
  source.addEventListener("open", () => { pill.textContent = "live"; pill.className = "pill live"; });
  source.addEventListener("error", () => { pill.textContent = "reconnecting"; pill.className = "pill lost"; });
  source.addEventListener("snapshot", (e) => applySnapshot(JSON.parse(e.data)));
  source.addEventListener("tick", (e) => applyTick(JSON.parse(e.data)));
  source.addEventListener("latest", (e) => applyLatest(JSON.parse(e.data)));
  source.addEventListener("cloud", (e) => { view.cloud = JSON.parse(e.data); schedule(); });
  source.addEventListener("alarm", (e) => { view.alarm = JSON.parse(e.data); schedule(); });
}

fetch("/state").then((r) => r.json()).then(applySnapshot).catch(() => {});
connect();
