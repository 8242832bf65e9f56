// powderbot live view: plain JS, no build step, nothing but this daemon.
// The token (if the daemon has one) is entered once and kept in sessionStorage; every request
// sends it as a bearer token, so the event stream is read with fetch (EventSource sends no headers).
"use strict";

const TOKEN_KEY = "powderbot.token";
const FINISHED = new Set(["done", "failed", "aborted", "cancelled", "interrupted"]);
const view = {
  state: null,       // the statechart state the drawn chart shows
  job: null,         // the running job's id
  target: null,      // its target, mg
  t: 0,              // its dispensing time so far, robot s
  points: [],        // [t_s, mass_mg] of its trace
  lastSeq: null,     // the last event seen, to resume the stream after it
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
    const detail = (data && data.detail) || resp.statusText;
    const err = new Error(detail);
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

// --- the cell and its statechart --------------------------------------------------------------
async function showState(state) {
  $("state").textContent = state.state;
  $("held-reason").textContent = state.held_reason ? "(" + state.held_reason + ")" : "";
  $("lab").textContent = state.lab + (state.simulated ? " (simulated ×" + state.speedup + ")" : "");
  document.body.dataset.state = state.state;
  if (state.current_job && state.current_job !== view.job) startJob(state.current_job);
  await drawChart(state.state);
}

async function drawChart(state) {
  if (state === view.state) return;
  view.state = state;
  const resp = await fetch("/statechart.svg", { headers: headers() });
  if (!resp.ok || view.state !== state) return;
  const doc = new DOMParser().parseFromString(await resp.text(), "image/svg+xml");
  const svg = doc.documentElement;
  svg.removeAttribute("width");
  svg.removeAttribute("height");
  svg.dataset.active = state;
  $("statechart").replaceChildren(document.importNode(svg, true));
}

// --- the running job's scale trace -------------------------------------------------------------
function startJob(id) {
  view.job = id;
  view.t = 0;
  view.points = [];
  view.target = null;
  $("job-id").textContent = id;
  $("job-state").textContent = "running";
  $("job-mass").textContent = "—";
  drawTrace();
  api("GET", "/jobs/" + encodeURIComponent(id)).then((job) => {
    view.target = job.request.target_mg;
    $("job-target").textContent = view.target + " mg";
    drawTrace();
  }).catch(() => {});
}

function addPoint(t, mass) {
  view.points.push([t, mass]);
  $("job-mass").textContent = mass.toFixed(1) + " mg";
  drawTrace();
}

function drawTrace() {
  const svg = $("trace"), W = 600, H = 260, L = 40, R = 590, T = 10, B = 236;
  const pts = view.points;
  const tMax = Math.max(1, ...pts.map((p) => p[0]));
  const mMax = Math.max(1, (view.target || 0) * 1.25, ...pts.map((p) => p[1]));
  const x = (t) => L + (R - L) * t / tMax;
  const y = (m) => B - (B - T) * Math.max(0, m) / mMax;
  $("trace-line").setAttribute("points", pts.map((p) => x(p[0]).toFixed(1) + "," + y(p[1]).toFixed(1)).join(" "));
  const target = $("trace-target");
  target.setAttribute("visibility", view.target ? "visible" : "hidden");
  if (view.target) { target.setAttribute("y1", y(view.target)); target.setAttribute("y2", y(view.target)); }
  const grid = $("trace-grid");
  grid.replaceChildren();
  for (let i = 0; i <= 4; i++) {
    const m = mMax * i / 4, line = document.createElementNS("http://www.w3.org/2000/svg", "line");
    line.setAttribute("x1", L); line.setAttribute("x2", R); line.setAttribute("y1", y(m)); line.setAttribute("y2", y(m));
    const label = document.createElementNS("http://www.w3.org/2000/svg", "text");
    label.setAttribute("x", 4); label.setAttribute("y", y(m) + 4); label.textContent = m.toFixed(0);
    grid.append(line, label);
  }
  svg.dataset.points = String(pts.length);
  svg.dataset.maxMg = pts.length ? String(Math.max(...pts.map((p) => p[1]))) : "0";
}

// --- queue and results -------------------------------------------------------------------------
let listsPending = null;
function refreshLists() {
  if (listsPending) return;
  listsPending = setTimeout(async () => {
    listsPending = null;
    try {
      const page = await api("GET", "/jobs?order=desc&limit=30");
      const queue = page.jobs.filter((j) => !FINISHED.has(j.status)).reverse();
      const done = page.jobs.filter((j) => FINISHED.has(j.status)).slice(0, 15);
      fill($("queue"), queue.map((j) => [j.id, j.status, j.request.material, j.request.target_mg]));
      fill($("results"), done.map((j) => [j.id, j.status, j.outcome || "—", j.request.material, j.request.target_mg,
        num(j.final_mg), num(j.error_mg)]), (j) => j[2] === "ok" ? "ok" : "bad");
    } catch (err) { say(err.message); }
  }, 150);
}

function num(v) { return v === null || v === undefined ? "—" : Number(v).toFixed(2); }

function fill(table, rows, cls) {
  const body = table.tBodies[0];
  body.replaceChildren(...rows.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.id = r[0];
    for (const cell of r) {
      const td = document.createElement("td");
      td.textContent = String(cell);
      tr.append(td);
    }
    if (cls) tr.cells[2].className = cls(r);
    return tr;
  }));
}

// --- the event stream ---------------------------------------------------------------------------
function onEvent(kind, ev) {
  if (typeof ev.seq === "number") view.lastSeq = ev.seq;
  const d = ev.data || {};
  if (kind === "state") { showState(ev); return; }
  if (kind === "job_status") {
    refreshLists();
    if (d.status === "running") startJob(ev.job_id);
    if (ev.job_id === view.job) $("job-state").textContent = d.status;
    if (FINISHED.has(d.status) || d.status === "queued") api("GET", "/state").then(showState).catch(() => {});
    return;
  }
  if (ev.job_id !== view.job) return;
  if (kind === "transition" && d.state) {
    $("job-state").textContent = d.state;
    $("state").textContent = d.state;
    document.body.dataset.state = d.state;
    drawChart(d.state);
  } else if (kind === "scale_reading" && typeof d.mass_mg === "number") {
    addPoint(view.t, d.mass_mg);
  } else if (kind === "dispense_step" && typeof d.reading_mg === "number") {
    view.t += Number(d.duration_s || 0);
    addPoint(view.t, d.reading_mg);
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

// --- controls ------------------------------------------------------------------------------------
function control(id, method, path, body, text) {
  $(id).addEventListener("click", async () => {
    try {
      const data = await api(method, path, body);
      say(text(data), "ok");
      if (data && data.state) showState(data);
    } catch (err) { say(err.message + (err.field ? " (" + err.field + ")" : "")); }
  });
}

function start() {
  $("token").value = token();
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    location.reload();
  });
  control("hold", "POST", "/hold", { reason: "held from the web view" }, (s) => "cell " + s.state);
  control("resume", "POST", "/resume", undefined, (s) => "cell " + s.state);
  control("abort", "POST", "/abort", undefined, (r) => "aborting job " + r.aborting);
  drawTrace();
  api("GET", "/state").then(showState).catch((err) => say(err.message));
  refreshLists();
  stream();
}

document.addEventListener("DOMContentLoaded", start);
