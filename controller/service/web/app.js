// powderbot operator page: plain JS, no build step, nothing but this daemon.
// The token (if the daemon has one) is entered once and kept in sessionStorage; every request
// sends it as a bearer token, so the event stream is read with fetch (EventSource sends no headers).
"use strict";

const TOKEN_KEY = "powderbot.token";
const SVG_NS = "http://www.w3.org/2000/svg";
const FINISHED = new Set(["done", "failed", "aborted", "cancelled", "interrupted"]);
const STATE_POLL_MS = 5000; // a hold or resume from another client shows within this
const view = {
  state: null,        // the statechart state the drawn chart shows
  zoom: "active",     // the chart: "active" (the active state, readable) or "whole"
  job: null,          // the job the panel shows (running, or the last one)
  phase: "none",      // none, running, ended
  trace: null,        // {points: [[t_s, mg]], target, tolerance, t}
  vials: 1,           // a batch's vial count
  lastSeq: null,      // the last event seen, to resume the stream after it
};
const $ = (id) => document.getElementById(id);

function token() { return sessionStorage.getItem(TOKEN_KEY) || ""; }

function headers(extra) {
  const h = Object.assign({ Accept: "application/json, application/problem+json" }, extra || {});
  if (token()) h.Authorization = "Bearer " + token();
  return h;
}

async function api(method, path, body) {
  const init = { method, headers: headers(body === undefined ? {} : { "Content-Type": "application/json" }) };
  if (body !== undefined) init.body = JSON.stringify(body);
  const resp = await fetch(path, init);
  const type = resp.headers.get("Content-Type") || "";
  const data = type.includes("json") ? await resp.json() : await resp.text();
  if (!resp.ok) {
    const err = new Error((data && data.detail) || resp.statusText);
    err.status = resp.status;
    err.field = data && data.field;
    throw err;
  }
  return data;
}

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.dataset.kind = kind || "error";
}

function connection(status, text) {
  const c = $("connection");
  c.dataset.status = status;
  c.textContent = text;
}

function num(v, digits) {
  return v === null || v === undefined ? "—" : Number(v).toFixed(digits === undefined ? 2 : digits);
}

function signed(v) { return v === null || v === undefined ? "—" : (v >= 0 ? "+" : "") + Number(v).toFixed(2); }

// --- the cell, its hold and its statechart ---------------------------------------------------------
async function refreshState() {
  try { showState(await api("GET", "/state")); } catch (err) { if (err.status !== 401) say(err.message); }
}

function showState(state) {
  $("state").textContent = state.state;
  $("lab").textContent = state.lab + (state.simulated ? " (simulated ×" + state.speedup + ")" : "");
  document.body.dataset.state = state.state;
  const hold = state.held ? "held" : state.hold_pending ? "pending" : "none";
  if (hold !== document.body.dataset.hold && $("message").textContent.startsWith("hold pending")) say("", "ok");
  document.body.dataset.hold = hold;
  $("hold-status").textContent = hold === "held" ? "held" + (state.held_reason ? ": " + state.held_reason : "")
    : hold === "pending" ? "hold pending: the cell holds when the running job ends" : "";
  if (state.current_job && state.current_job !== view.job) startJob(state.current_job);
  drawChart(state.state);
}

async function drawChart(state) {
  if (state === view.state) return;
  view.state = state;
  const resp = await fetch("/statechart.svg", { headers: headers() });
  if (!resp.ok || view.state !== state) return;
  const doc = new DOMParser().parseFromString(await resp.text(), "image/svg+xml");
  const svg = document.importNode(doc.documentElement, true);
  svg.removeAttribute("width");
  svg.removeAttribute("height");
  // The daemon draws the state it is in when it answers, which may already be a later one.
  const lit = litNode(svg);
  svg.dataset.active = lit ? lit.querySelector("title").textContent.replace(/^cluster_/, "") : state;
  svg.dataset.whole = svg.getAttribute("viewBox");
  $("statechart").replaceChildren(svg);
  zoomChart();
}

// The whole chart is ~2200 × 600 pt: at a page's width its text is a few pixels high. Following
// the active state shows the region around it at about its natural size (14 pt text ≈ 14 px).
function zoomChart() {
  const box = $("statechart"), svg = box.querySelector("svg");
  box.dataset.zoom = view.zoom;
  $("chart-zoom").textContent = view.zoom === "active" ? "whole chart" : "follow the active state";
  $("chart-zoom").setAttribute("aria-pressed", String(view.zoom === "whole"));
  if (!svg) return;
  svg.setAttribute("viewBox", svg.dataset.whole);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  if (view.zoom === "whole") return;
  const node = litNode(svg);
  if (!node) return;
  const toUser = svg.getScreenCTM().inverse().multiply(node.getScreenCTM());
  const b = node.getBBox();
  const corners = [[b.x, b.y], [b.x + b.width, b.y + b.height]].map(([x, y]) => {
    const p = svg.createSVGPoint();
    p.x = x; p.y = y;
    return p.matrixTransform(toUser);
  });
  const cx = (corners[0].x + corners[1].x) / 2, cy = (corners[0].y + corners[1].y) / 2;
  const bw = Math.abs(corners[1].x - corners[0].x), bh = Math.abs(corners[1].y - corners[0].y);
  const px = box.clientWidth || 600, py = box.clientHeight || 260;
  const scale = Math.min(1, px / (bw + 40), py / (bh + 40)); // 1 user unit per pixel unless the state is bigger
  const w = px / scale, h = py / scale;
  svg.setAttribute("viewBox", [cx - w / 2, cy - h / 2, w, h].map((v) => v.toFixed(1)).join(" "));
  node.classList.add("active-node");
}

// The highlighted state (statecharts/diagram.py fills it darksalmon): a node, or a cluster for a compound state.
function litNode(svg) {
  const shape = svg.querySelector('g.node [fill="darksalmon"], g.cluster [fill="darksalmon"]');
  return shape ? shape.closest("g.node, g.cluster") : null;
}

// --- scale traces: mass against dispensing time, target and tolerance band --------------------------
function niceStep(range, count) {
  const raw = range / Math.max(1, count);
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const f = raw / mag;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * mag;
}

function ticks(max, count) {
  const step = niceStep(max, count);
  const top = Math.ceil(max / step - 1e-9) * step;
  const out = [];
  for (let i = 0; i * step <= top + step / 1e6; i++) out.push(+(i * step).toPrecision(12));
  return { ticks: out, step, top, digits: Math.max(0, -Math.floor(Math.log10(step))) };
}

function el(name, attrs, text) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

// Drawn in the element's own pixels (viewBox = its size), so text is never stretched.
function renderTrace(svg, trace) {
  const W = Math.max(200, svg.clientWidth || 600), H = Math.max(160, svg.clientHeight || 240);
  const L = 46, R = W - 12, T = 26, B = H - 36;
  const pts = trace.points;
  const band = trace.target ? trace.target + (trace.tolerance || 0) : 0;
  const y = ticks(Math.max(1, band * 1.15, ...pts.map((p) => p[1])), Math.max(2, Math.floor((B - T) / 40)));
  const x = ticks(Math.max(1, ...pts.map((p) => p[0])), Math.max(2, Math.floor((R - L) / 80)));
  const X = (t) => L + (R - L) * t / x.top, Y = (m) => B - (B - T) * Math.max(0, m) / y.top;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const parts = [];
  for (const v of y.ticks) {
    parts.push(el("line", { class: "grid", x1: L, x2: R, y1: Y(v), y2: Y(v) }));
    parts.push(el("text", { class: "ytick", x: L - 6, y: Y(v) + 4, "text-anchor": "end" }, v.toFixed(y.digits)));
  }
  for (const v of x.ticks) {
    parts.push(el("line", { class: "axis", x1: X(v), x2: X(v), y1: B, y2: B + 4 }));
    parts.push(el("text", { class: "xtick", x: X(v), y: B + 16, "text-anchor": "middle" }, v.toFixed(x.digits)));
  }
  parts.push(el("line", { class: "axis", x1: L, x2: R, y1: B, y2: B }));
  if (trace.target) {
    const tol = trace.tolerance || 0;
    if (tol > 0) {
      parts.push(el("rect", { class: "band", x: L, width: R - L, y: Y(trace.target + tol),
        height: Math.max(1, Y(trace.target - tol) - Y(trace.target + tol)) }));
    }
    parts.push(el("line", { class: "target", x1: L, x2: R, y1: Y(trace.target), y2: Y(trace.target) }));
  }
  parts.push(el("polyline", { class: "line",
    points: pts.map((p) => X(p[0]).toFixed(1) + "," + Y(p[1]).toFixed(1)).join(" ") }));
  parts.push(el("text", { class: "ylabel", x: 4, y: 13 }, "mass (mg)"));
  parts.push(el("text", { class: "xlabel", x: R, y: H - 4, "text-anchor": "end" }, "dispensing time (robot s)"));
  svg.replaceChildren(...parts);
  svg.dataset.points = String(pts.length);
  svg.dataset.maxMg = pts.length ? String(Math.max(...pts.map((p) => p[1]))) : "0";
  svg.dataset.target = trace.target ? String(trace.target) : "";
  svg.dataset.tolerance = trace.tolerance ? String(trace.tolerance) : "";
  svg.dataset.yticks = y.ticks.join(",");
  svg.dataset.xticks = x.ticks.join(",");
}

function emptyTrace(target, tolerance) { return { points: [], target: target || null, tolerance: tolerance || null, t: 0 }; }

// One event into a trace: the tare's reading at the current time, each dispense step after its duration.
function feed(trace, kind, d) {
  if (kind === "scale_reading" && typeof d.mass_mg === "number") trace.points.push([trace.t, d.mass_mg]);
  else if (kind === "dispense_step" && typeof d.reading_mg === "number") {
    trace.t += Number(d.duration_s || 0);
    trace.points.push([trace.t, d.reading_mg]);
  } else return false;
  return true;
}

// A stored job's traces, one per vial (a batch re-tares for each).
function tracesOf(job, events) {
  const request = job.request || {}, result = job.result || {};
  const traces = [];
  let current = null;
  for (const ev of events) {
    const d = ev.data || {};
    if (ev.kind === "job_started") {
      current = emptyTrace(d.target_mg, d.tolerance_mg);
      current.vial = d.vial || 0;
      traces.push(current);
    } else if (current) feed(current, ev.kind, d);
  }
  const vials = result.vials || [];
  for (const tr of traces) {
    const v = vials[tr.vial];
    if (!tr.tolerance) tr.tolerance = (v && (v.tolerance_mg || (v.result && v.result.tolerance_mg))) || result.tolerance_mg || request.tolerance_mg;
  }
  return traces;
}

// --- the job panel ---------------------------------------------------------------------------------
function startJob(id) {
  view.job = id;
  view.phase = "running";
  view.trace = emptyTrace();
  $("job").dataset.phase = "running";
  $("job-title").textContent = "Running job";
  $("job-id").textContent = id;
  $("job-vial").textContent = "";
  $("job-state").textContent = "starting";
  $("job-mass").textContent = "—";
  $("job-outcome").textContent = "";
  drawLive();
  api("GET", "/jobs/" + encodeURIComponent(id)).then((job) => {
    if (view.job !== id) return;
    const vials = job.request.vials;
    view.vials = vials ? vials.length : 1;
    if (!view.trace.target) {
      view.trace.target = vials ? vials[0].target_mg : job.request.target_mg;
      view.trace.tolerance = view.trace.tolerance || (vials ? vials[0].tolerance_mg : null) || job.request.tolerance_mg;
    }
    showTarget();
    drawLive();
  }).catch(() => {});
}

function showTarget() {
  const tr = view.trace;
  $("job-target").textContent = tr.target ? num(tr.target, 1) + " mg" + (tr.tolerance ? " ± " + num(tr.tolerance, 1) : "") : "—";
}

function drawLive() { renderTrace($("trace"), view.trace || emptyTrace()); }

async function endJob(id, status) {
  view.phase = "ended";
  $("job").dataset.phase = "ended";
  $("job-title").textContent = "Job ended";
  $("job-state").textContent = status;
  try {
    const job = await api("GET", "/jobs/" + encodeURIComponent(id));
    if (view.job !== id) return;
    const r = job.result || {};
    $("job-outcome").textContent = status + (job.outcome ? " · " + job.outcome : "")
      + (r.final_mg !== undefined && r.final_mg !== null ? " · " + num(r.final_mg, 1) + " mg (error " + signed(r.error_mg) + ")" : "")
      + (job.note ? " · " + job.note : "");
  } catch (err) { say(err.message); }
}

// --- queue and history -----------------------------------------------------------------------------
let listsPending = null;
function refreshLists() {
  if (listsPending) return;
  listsPending = setTimeout(async () => {
    listsPending = null;
    try {
      const page = await api("GET", "/jobs?order=desc&limit=50");
      const queue = page.jobs.filter((j) => !FINISHED.has(j.status)).reverse();
      const done = page.jobs.filter((j) => FINISHED.has(j.status)).slice(0, 20);
      fill($("queue"), queue.map((j) => ({ id: j.id, cells: [j.id, j.status, j.request.material, target(j)],
        action: j.status === "queued" ? ["cancel", () => cancel(j.id)] : null })));
      fill($("results"), done.map((j) => ({ id: j.id,
        cells: [j.id, j.status, j.outcome || "—", j.request.material, target(j), num(j.final_mg), num(j.error_mg)],
        cls: j.outcome === "ok" ? "ok" : "bad", action: ["show", () => showDetail(j.id)] })));
    } catch (err) { if (err.status !== 401) say(err.message); }
  }, 150);
}

function target(j) {
  const v = j.request.vials;
  return v ? v.map((x) => x.target_mg).join(" + ") : j.request.target_mg;
}

function fill(table, rows) {
  table.tBodies[0].replaceChildren(...rows.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.id = r.id;
    for (const cell of r.cells) {
      const td = document.createElement("td");
      td.textContent = String(cell);
      tr.append(td);
    }
    if (r.cls) tr.cells[2].className = r.cls;
    const td = document.createElement("td");
    if (r.action) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = r.action[0];
      b.className = r.action[0];
      b.addEventListener("click", r.action[1]);
      td.append(b);
    }
    tr.append(td);
    return tr;
  }));
}

async function cancel(id) {
  try { await api("POST", "/jobs/" + encodeURIComponent(id) + "/cancel"); say("cancelled job " + id, "ok"); }
  catch (err) { say(err.message); }
  refreshLists();
}

async function showDetail(id) {
  try {
    const job = await api("GET", "/jobs/" + encodeURIComponent(id));
    const events = (await api("GET", "/jobs/" + encodeURIComponent(id) + "/events")).events;
    const r = job.result || {};
    $("detail").hidden = false;
    $("detail").dataset.id = id;
    $("detail-id").textContent = id;
    const tol = r.tolerance_mg !== undefined ? " ± " + num(r.tolerance_mg, 1) : "";
    $("detail-summary").textContent = [job.request.material, "target " + target(job) + " mg" + tol, job.status,
      job.outcome || "no outcome", "final " + num(r.final_mg, 1) + " mg", "error " + signed(r.error_mg) + " mg",
      r.total_s !== undefined ? num(r.total_s, 0) + " robot s" : null, r.reason || job.note || null]
      .filter((x) => x).join(" · ");
    const box = $("detail-traces");
    const traces = tracesOf(job, events);
    box.replaceChildren(...traces.map((tr, i) => {
      const fig = document.createElement("figure");
      const cap = document.createElement("figcaption");
      const v = (r.vials || [])[tr.vial];
      cap.textContent = traces.length > 1 ? "vial " + (i + 1) + ": " + num(tr.target, 1) + " mg"
        + (v ? " → " + num(v.final_mg, 1) + " mg, " + (v.outcome || v.status) : "") : "";
      const svg = document.createElementNS(SVG_NS, "svg");
      svg.setAttribute("class", "trace");
      svg.setAttribute("role", "img");
      fig.append(cap, svg);
      return fig;
    }));
    $("detail").scrollIntoView({ block: "nearest" });
    box.querySelectorAll("svg").forEach((svg, i) => renderTrace(svg, traces[i]));
    box.dataset.traces = String(traces.length);
  } catch (err) { say(err.message); }
}

// --- the event stream --------------------------------------------------------------------------------
function onEvent(kind, ev) {
  if (typeof ev.seq === "number") view.lastSeq = ev.seq;
  const d = ev.data || {};
  if (kind === "state") { showState(ev); return; }
  if (kind === "job_status") {
    refreshLists();
    if (d.status === "running") startJob(ev.job_id);
    else if (ev.job_id === view.job && FINISHED.has(d.status)) endJob(ev.job_id, d.status);
    if (FINISHED.has(d.status) || d.status === "queued") refreshState();
    return;
  }
  if (kind === "transition" && d.state) {
    $("state").textContent = d.state;
    document.body.dataset.state = d.state;
    drawChart(d.state);
    if (ev.job_id === view.job && view.phase === "running") $("job-state").textContent = d.state;
    if (d.state === "held" || d.state === "idle") refreshState();
    return;
  }
  if (ev.job_id !== view.job || view.phase !== "running") return;
  if (kind === "job_started") {
    view.trace = emptyTrace(d.target_mg, d.tolerance_mg);
    $("job-vial").textContent = d.vial !== undefined || view.vials > 1 ? "vial " + ((d.vial || 0) + 1) + " of " + view.vials : "";
    showTarget();
    drawLive();
  } else if (feed(view.trace, kind, d)) {
    const last = view.trace.points[view.trace.points.length - 1];
    $("job-mass").textContent = num(last[1], 1) + " mg";
    drawLive();
  }
}

async function stream() {
  for (;;) {
    try {
      const h = headers({ Accept: "text/event-stream" });
      if (view.lastSeq !== null) h["Last-Event-ID"] = String(view.lastSeq);
      const resp = await fetch("/events", { headers: h, cache: "no-store" });
      if (resp.status === 401) { connection("error", "token needed"); say("the daemon needs its token"); return; }
      if (!resp.ok) throw new Error("HTTP " + resp.status);
      connection("live", "live");
      const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const block = buffer.slice(0, cut);
          buffer = buffer.slice(cut + 2);
          let kind = "message", data = "";
          for (const line of block.split("\n")) {
            if (line.startsWith("event:")) kind = line.slice(6).trim();
            else if (line.startsWith("data:")) data += line.slice(5).trim();
          }
          if (data) onEvent(kind, JSON.parse(data));
        }
      }
      connection("connecting", "reconnecting…");
    } catch (err) {
      connection("error", "disconnected: " + err.message);
    }
    await new Promise((r) => setTimeout(r, 1000));
  }
}

// --- controls ----------------------------------------------------------------------------------------
function control(id, method, path, body, text) {
  $(id).addEventListener("click", async () => {
    try {
      const data = await api(method, path, body);
      say(text(data), "ok");
      if (data && data.state) showState(data);
    } catch (err) { say(err.message + (err.field ? " (" + err.field + ")" : "")); }
  });
}

function submission() {
  const f = $("submit-form");
  const number = (name) => (f.elements[name].value.trim() === "" ? null : Number(f.elements[name].value));
  const body = { material: f.elements.material.value.trim(), mode: f.elements.mode.value };
  const tolerance = number("tolerance_mg");
  if (tolerance !== null) body.tolerance_mg = tolerance;
  if (f.elements.label.value.trim()) body.label = f.elements.label.value.trim();
  const vials = f.elements.vials.value.split(/[\s,;]+/).filter((x) => x);
  if (vials.length) body.vials = vials.map((v) => ({ target_mg: Number(v) }));
  else body.target_mg = number("target_mg");
  return body;
}

async function submit(e) {
  e.preventDefault();
  const body = submission();
  try {
    const created = await api("POST", "/jobs", body);
    say("queued " + (body.vials ? "batch of " + body.vials.length + " vials, " : "") + "job " + created.id, "ok");
    $("message").dataset.job = created.id;
    refreshLists();
  } catch (err) { say(err.message + (err.field ? " (" + err.field + ")" : "")); }
}

async function loadModes() {
  try {
    const spec = await api("GET", "/openapi.json");
    const mode = spec.components.schemas.JobSubmission.properties.mode;
    const select = $("sub-mode");
    select.replaceChildren(...mode.enum.map((m) => new Option(m, m, m === mode.default, m === mode.default)));
  } catch (err) { /* the default mode stays offered */ }
}

function start() {
  $("token").value = token();
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    location.reload();
  });
  control("hold", "POST", "/hold", { reason: "held from the web page" },
    (s) => (s.hold_pending ? "hold pending: the cell holds when the running job ends" : "cell " + s.state));
  control("resume", "POST", "/resume", undefined, (s) => "cell " + s.state);
  control("abort", "POST", "/abort", undefined, (r) => "aborting job " + r.aborting);
  $("submit-form").addEventListener("submit", submit);
  $("chart-zoom").addEventListener("click", () => { view.zoom = view.zoom === "active" ? "whole" : "active"; zoomChart(); });
  $("detail-close").addEventListener("click", () => { $("detail").hidden = true; });
  let resizing = null;
  window.addEventListener("resize", () => {
    clearTimeout(resizing);
    resizing = setTimeout(() => { drawLive(); zoomChart(); }, 100);
  });
  drawLive();
  api("GET", "/state").then((s) => { showState(s); loadModes(); refreshLists(); stream(); setInterval(refreshState, STATE_POLL_MS); })
    .catch((err) => {
      if (err.status === 401) { connection("error", "token needed"); say("the daemon needs its token"); }
      else say(err.message);
    });
}

document.addEventListener("DOMContentLoaded", start);
