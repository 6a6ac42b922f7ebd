// The agdo operator's console: follows the run over server-sent events, draws the strategy
// graph with each step's state, the current frame with its overlay and grasp points, the
// arms, and sends the confirm answers and the stop. Served from the agdo binary; no CDN.
"use strict";

const token = new URLSearchParams(location.search).get("token");
const withToken = (url) => (token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : url);
const $ = (id) => document.getElementById(id);
const SVG = "http://www.w3.org/2000/svg";

const ui = { client: null, controller: null, run: null, arms: null, connected: false, firstRun: null };
window.agdo = ui;

function el(tag, attrs, text) {
  const e = tag.startsWith("svg:") ? document.createElementNS(SVG, tag.slice(4)) : document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

const fmt = (x, d = 3) => (typeof x === "number" ? x.toFixed(d) : "-");
const vec = (v, d = 3) => (Array.isArray(v) ? "(" + v.map((x) => fmt(x, d)).join(", ") + ")" : "-");
const isControl = () => ui.client !== null && ui.client === ui.controller;

async function post(path, body) {
  const headers = { "content-type": "application/json", "x-agdo-client": ui.client || "" };
  if (token) headers["x-agdo-token"] = token;
  const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body) });
  let data = null;
  try { data = await r.json(); } catch (_) { data = null; }
  return { status: r.status, data };
}

// ---- the strategy graph ----
function layout(plan) {
  const layer = {};
  for (const s of plan.steps) {
    const deps = [...(s.after || []), ...(s.continues ? [s.continues] : [])];
    layer[s.id] = deps.reduce((m, d) => Math.max(m, (layer[d] ?? -1) + 1), 0);
  }
  const rows = {};
  const pos = {};
  for (const s of plan.steps) {
    const l = layer[s.id];
    rows[l] = (rows[l] || 0) + 1;
    pos[s.id] = { x: 10 + l * 190, y: 10 + (rows[l] - 1) * 64 };
  }
  const width = 20 + (Math.max(0, ...Object.values(layer)) + 1) * 190;
  const height = 20 + Math.max(1, ...Object.values(rows)) * 64;
  return { pos, width, height };
}

function drawGraphs(run) {
  const box = $("graphs");
  box.textContent = "";
  const stepState = Object.fromEntries(run.steps.map((s) => [s.id, s]));
  const planState = Object.fromEntries((run.plan_states || []).map((p) => [p.id, p.state]));
  for (const plan of run.plans || []) {
    const st = planState[plan.id] || "pending";
    box.append(el("div", { class: "plan-title", "data-plan": plan.id, "data-state": st },
      `plan ${plan.id} (preference ${plan.preference}) - ${st}` + (plan.id === run.plan ? " - current" : "")));
    const { pos, width, height } = layout(plan);
    const svg = el("svg:svg", { width, height, "data-plan": plan.id, role: "img", "aria-label": `graph of plan ${plan.id}` });
    const defs = el("svg:defs");
    const marker = el("svg:marker", { id: "arrow", viewBox: "0 0 10 10", refX: 10, refY: 5, markerWidth: 7, markerHeight: 7, orient: "auto" });
    marker.append(el("svg:path", { d: "M0,0 L10,5 L0,10 z", fill: "#667" }));
    defs.append(marker);
    svg.append(defs);
    for (const s of plan.steps) {
      const edges = [...(s.after || []).map((a) => [a, "after"]), ...(s.continues ? [[s.continues, "continues"]] : [])];
      for (const [from, kind] of edges) {
        const a = pos[from], b = pos[s.id];
        if (!a || !b) continue;
        const x1 = a.x + 160, y1 = a.y + 23, x2 = b.x, y2 = b.y + 23, mx = (x1 + x2) / 2;
        svg.append(el("svg:path", { class: `edge ${kind}`, d: `M${x1},${y1} C${mx},${y1} ${mx},${y2} ${x2},${y2}`, "marker-end": "url(#arrow)" }));
      }
    }
    for (const s of plan.steps) {
      const v = stepState[s.id] || { state: "pending" };
      const p = pos[s.id];
      const g = el("svg:g", { class: "node", "data-step": s.id, "data-state": v.state, transform: `translate(${p.x},${p.y})` });
      g.append(el("svg:rect", { width: 160, height: 46 }));
      g.append(el("svg:text", { x: 8, y: 16 }, `${s.id}`));
      g.append(el("svg:text", { x: 8, y: 30 }, `${s.prompt} · ${s.arms} · ${s.action}${s.optional ? " · optional" : ""}`));
      const label = v.state.replace("_", " ") + (v.attempts > 1 ? ` · attempt ${v.attempts}` : "");
      g.append(el("svg:text", { x: 8, y: 42, class: "state" }, label));
      g.append(el("svg:title", {}, `${s.id}: ${v.state}${v.reason ? " - " + v.reason : ""}`));
      svg.append(g);
    }
    box.append(svg);
  }
}

// ---- the frame, the grasp points and the gate ----
const fileUrl = (run, rel) => withToken(`/files/${run.run}/${rel}`);

function drawFrame(run) {
  const step = run.steps.find((s) => s.id === (run.gate ? run.gate.step : run.current));
  const img = $("frame-img");
  let rel = null, caption = "";
  if (run.gate && run.gate.overlay) { rel = run.gate.overlay; caption = `${run.gate.step}: overlay, awaiting confirmation`; }
  else if (step && step.overlay) { rel = step.overlay; caption = `${step.id}: overlay (heatmap, candidates, left blue, right red)`; }
  else if (step && typeof step.frame === "number") { rel = `frames/${step.frame}/rgb.png`; caption = `${step.id}: frame ${step.frame}, grounding`; }
  const src = rel ? fileUrl(run, rel) : "";
  if (img.dataset.rel !== (rel || "") || img.dataset.run !== String(run.run)) {
    img.dataset.rel = rel || "";
    img.dataset.run = String(run.run);
    if (src) img.src = src; else img.removeAttribute("src");
  }
  $("frame-caption").textContent = caption;
  $("confidence").textContent = step && typeof step.confidence === "number" ? fmt(step.confidence) : "-";
  $("min-confidence").textContent = step && typeof step.min_confidence === "number" ? `(minimum ${fmt(step.min_confidence)})` : "";
  let solver = "-";
  if (run.gate) solver = "solved (awaiting confirmation)";
  else if (step && step.solver_status) solver = step.solver_status;
  else if (step && step.grasps) solver = "solved";
  else if (step && step.outcome === "infeasible") solver = "infeasible";
  $("solver").textContent = solver;
  const list = $("grasps");
  list.textContent = "";
  for (const arm of ["left", "right"]) {
    const g = step && step.grasps && step.grasps[arm];
    if (!g) continue;
    list.append(el("li", { class: `grasp ${arm}`, "data-arm": arm },
      `${arm} (${arm === "left" ? "blue" : "red"}): pixel ${vec(g.pixel, 0)}, world ${vec(g.point_world)} m`));
  }
  if (step && Array.isArray(step.candidates)) list.append(el("li", { class: "candidates" }, `${step.candidates.length} candidates`));
  const why = step && (step.outcome === "infeasible" || step.state === "failed" || step.state === "retried") ? step.reason || "" : "";
  $("explanation").textContent = why || "";
  const gate = $("gate");
  gate.hidden = !run.gate;
  if (run.gate) {
    gate.dataset.step = run.gate.step;
    $("gate-summary").textContent = run.gate.summary;
  } else delete gate.dataset.step;
  for (const b of gate.querySelectorAll("button")) b.disabled = !isControl() || !run.gate;
}

function drawSteps(run) {
  const box = $("step-frames");
  box.textContent = "";
  for (const s of run.steps.filter((s) => s.state !== "pending")) {
    const card = el("div", { class: "step-card", "data-step": s.id, "data-state": s.state });
    card.append(el("div", {}, `${s.id} (${s.prompt}): ${s.state.replace("_", " ")}` + (typeof s.confidence === "number" ? `, confidence ${fmt(s.confidence)}` : "")));
    const pair = el("div", { class: "pair" });
    const shots = s.frames && s.frames.before !== undefined
      ? [["before", `frames/${s.frames.before}/rgb.png`], ["after", `frames/${s.frames.after}/rgb.png`]]
      : [["grounding frame", typeof s.frame === "number" ? `frames/${s.frame}/rgb.png` : null], ["overlay", s.overlay || null]];
    for (const [name, rel] of shots) {
      if (!rel) continue;
      const f = el("figure", { "data-kind": name });
      f.append(el("img", { src: fileUrl(run, rel), alt: `${s.id} ${name}`, loading: "lazy" }));
      f.append(el("figcaption", {}, name));
      pair.append(f);
    }
    card.append(pair);
    box.append(card);
  }
}

function drawRun(run) {
  ui.run = run;
  if (ui.firstRun === null) ui.firstRun = performance.now();
  $("category").textContent = run.category || "-";
  $("plan").textContent = "plan " + (run.plan || "-");
  const badge = $("run-state");
  badge.textContent = run.state.replace("_", " ");
  badge.dataset.state = run.state;
  document.title = `agdo ${run.category || ""} - ${run.state}`;
  drawGraphs(run);
  drawFrame(run);
  drawSteps(run);
  drawLive();
  const out = $("outcome");
  const o = run.outcome;
  let text = `${run.category} with plugin ${run.plugin}, ${run.robot}, ${run.source}` + (run.confirm ? ", confirm on" : "");
  if (o) text += ` - ${o.outcome}` + (o.reason ? `: ${o.reason}` : "");
  if (run.scored) text += ` - scored: ${run.scored.success ? "success" : "failure"}`;
  if (run.report) text += ` - report ${run.report}`;
  if (run.stops.length) text += ` - ${run.stops.length} stop(s) recorded`;
  out.textContent = text;
  out.dataset.outcome = o ? o.outcome : "";
  const log = $("log");
  log.textContent = "";
  for (const l of run.log) log.append(el("li", { "data-event": l.event }, l.text));
  log.scrollTop = log.scrollHeight;
}

// ---- arms and liveliness ----
function drawArms(arms) {
  ui.arms = arms;
  for (const arm of ["left", "right"]) {
    const box = $("arm-" + arm);
    box.textContent = "";
    box.append(el("h3", {}, `${arm} arm`));
    const a = arms[arm];
    if (!a) { box.append(el("div", { class: "muted" }, arms.link === "none" ? "no arms (dry run)" : "link " + arms.link)); box.dataset.mode = ""; continue; }
    const s = a.state || {};
    const moving = Array.isArray(s.dq) && s.dq.some((x) => Math.abs(x) > 1e-6);
    box.dataset.mode = s.mode || "";
    box.dataset.active = s.active_command || "";
    box.dataset.moving = String(moving);
    const dl = el("dl");
    const row = (k, v) => { dl.append(el("dt", {}, k)); dl.append(el("dd", { "data-field": k }, v)); };
    row("mode", s.mode || "-");
    row("tcp (base)", s.tcp ? vec(s.tcp.position) + " m" : "-");
    row("gripper", s.gripper ? `${fmt(s.gripper.width, 4)} m${s.gripper.is_grasped ? ", grasped" : ""}` : "-");
    row("command", s.active_command || "none");
    row("errors", s.errors && s.errors.length ? s.errors.join(", ") : "none");
    row("driver", a.alive ? "alive" : "gone");
    row("state", a.fresh ? `fresh (${a.state_age_ms} ms, seq ${s.seq})` : `stale (${a.state_age_ms ?? "-"} ms)`);
    box.append(dl);
  }
  drawLive();
}

function drawLive() {
  const list = $("live");
  list.textContent = "";
  const item = (name, ok, text) => list.append(el("li", { "data-name": name, "data-ok": String(ok) }, `${name}: ${text}`));
  item("console", ui.connected, ui.connected ? "connected" : "disconnected (the run may have ended)");
  const arms = ui.arms || {};
  for (const arm of ["left", "right"]) {
    const a = arms[arm];
    if (!a) item(`${arm} driver`, "unknown", arms.link === "none" ? "not used (dry run)" : `link ${arms.link || "-"}`);
    else item(`${arm} driver`, a.alive && a.fresh, `${a.alive ? "token present" : "token gone"}, state ${a.fresh ? "fresh" : "stale"}`);
  }
  if (arms.halted) item("arms halted", false, arms.halted);
  const live = ui.run && ui.run.live;
  if (live) {
    const c = live.camera, g = live.grounding;
    item("camera", c.failed ? false : c.last_frame === null ? "unknown" : true,
      `${c.source}` + (c.last_frame !== null ? `, frame ${c.last_frame} ${c.age_s} s ago` : ", no frame yet"));
    item("grounding", g.failed ? false : g.last_confidence === null ? "unknown" : true,
      `${g.plugin}` + (g.last_confidence !== null ? `, last answer ${g.age_s} s ago (confidence ${fmt(g.last_confidence)})` : ", no answer yet"));
  }
}

// ---- control ----
function drawRole() {
  const role = $("role");
  const control = isControl();
  role.dataset.role = ui.client === null ? "connecting" : control ? "control" : "viewer";
  role.textContent = ui.client === null ? "connecting..." : control ? "this page controls the run"
    : "read-only viewer: another page controls the run";
  $("stop").disabled = !control;
  for (const b of document.querySelectorAll("#gate button")) b.disabled = !control || !(ui.run && ui.run.gate);
}

$("stop").addEventListener("click", async () => {
  const clicked = performance.timeOrigin + performance.now();
  const r = await post("/api/stop", { clicked_at_ms: clicked });
  const t = r.data && r.data.timings_ms;
  const res = $("stop-result");
  res.dataset.status = String(r.status);
  if (r.status === 200 && t) res.textContent = `stop sent ${fmt(t.sent_after_click, 1)} ms after the click; both arms answered after ${fmt(t.answered_after_click, 1)} ms`;
  else res.textContent = `stop: ${(r.data && (r.data.error || r.data.arms)) || r.status}`;
  ui.lastStop = r.data;
});

for (const b of document.querySelectorAll("#gate button")) {
  b.addEventListener("click", async () => {
    if (!ui.run || !ui.run.gate) return;
    const r = await post("/api/confirm", { step: ui.run.gate.step, choice: b.dataset.choice });
    if (r.status !== 200) $("gate-summary").textContent = (r.data && r.data.error) || `error ${r.status}`;
  });
}

// ---- the event stream ----
function connect() {
  const es = new EventSource(withToken("/events"));
  es.addEventListener("hello", (e) => { ui.client = JSON.parse(e.data).client; ui.connected = true; drawRole(); drawLive(); });
  es.addEventListener("run", (e) => { drawRun(JSON.parse(e.data)); drawRole(); });
  es.addEventListener("arms", (e) => drawArms(JSON.parse(e.data)));
  es.addEventListener("clients", (e) => { const c = JSON.parse(e.data); ui.controller = c.controller; ui.pages = c.pages; drawRole(); });
  es.onerror = () => { ui.connected = false; ui.client = null; drawRole(); drawLive(); };
}
connect();
