// The dashboard: sessions, start/stop controls, and the live view of the selected session
// (texture preview, 3D view, plots and figures) fed by its Server-Sent Event stream.
"use strict";

// With a token, the service set an HttpOnly cookie at the page's first load (/?token=..., redirected to /):
// the page's requests, its event stream and its downloads carry that cookie, never the token itself.
const $ = (id) => document.getElementById(id);
const ui = {
  selected: null,
  sessions: [],
  source: null,
  t0: null,
  plots: null,
  view: null,
  previewUpdates: 0,
};

async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    let detail = data && data.detail;
    if (Array.isArray(detail)) detail = detail.map((d) => `${(d.loc || []).join(".")}: ${d.msg}`).join("; ");
    throw new Error(detail || `${method} ${path}: HTTP ${r.status}`);
  }
  return data;
}

function notice(text, isError) {
  const el = $("notice");
  el.textContent = text || "";
  el.className = isError ? "error" : "muted";
}

function b64(text, Type) {
  const bin = atob(text), bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  return new Type(bytes.buffer);
}

// ------------------------------------------------------------------ sessions

async function refreshSessions() {
  const data = await api("GET", "/api/sessions");
  ui.sessions = data.sessions;
  const list = $("sessions");
  list.replaceChildren();
  for (const s of ui.sessions) {
    const li = document.createElement("li");
    li.dataset.name = s.name;
    li.className = s.name === ui.selected ? "selected" : "";
    const name = document.createElement("span");
    name.textContent = s.name;
    const state = document.createElement("span");
    state.className = `badge ${s.state}`;
    state.textContent = s.state;
    li.append(name, state);
    li.addEventListener("click", () => select(s.name));
    list.append(li);
  }
  const sel = $("replay-source"), keep = sel.value;
  sel.replaceChildren();
  for (const s of ui.sessions.filter((s) => s.recording && !RUNNING.has(s.state))) {
    const o = document.createElement("option");
    o.value = s.name;
    o.textContent = `${s.name} (${s.recording.n_frames ?? "?"} frames)`;
    sel.append(o);
  }
  if ([...sel.options].some((o) => o.value === keep)) sel.value = keep;
  const cur = ui.sessions.find((s) => s.name === ui.selected);
  if (cur) showSession(cur);
}

const RUNNING = new Set(["recording", "tracking", "replaying", "batch", "stopping"]);
const DOWNLOADS = ["meshes.h5", "meshes_obj.zip", "meshes_ply.zip", "parameters.json", "parameters.csv",
  "markers.json", "markers.csv"];

function showSession(s) {
  $("session-panel").hidden = false;
  $("session-name").textContent = s.name;
  const st = $("session-state");
  st.textContent = s.state;
  st.className = `badge ${s.state}`;
  const err = $("session-error");
  err.hidden = !s.error;
  err.textContent = s.error || "";
  const running = RUNNING.has(s.state);
  $("btn-record").disabled = running || !!s.recording;
  $("btn-track").disabled = running || !!s.results;
  $("btn-replay").disabled = running || $("replay-source").options.length === 0;
  $("btn-stop").disabled = !running || s.state === "stopping";
  const files = $("files");
  files.replaceChildren();
  const links = [];
  if (s.recording && !running) links.push([`/api/sessions/${s.name}/recording.h5`, `recording.h5 (${s.recording.n_frames ?? "?"} frames)`]);
  if (s.results && !running) for (const f of DOWNLOADS) links.push([`/api/sessions/${s.name}/results/${f}`, f]);
  for (const [href, text] of links) {
    const a = document.createElement("a");
    a.href = href;
    a.textContent = text;
    a.download = "";
    files.append(a);
  }
}

function select(name) {
  if (ui.selected === name && ui.source) return;
  ui.selected = name;
  for (const li of $("sessions").children) li.className = li.dataset.name === name ? "selected" : "";
  const cur = ui.sessions.find((s) => s.name === name);
  if (cur) showSession(cur);
  connect(name);
}

// ------------------------------------------------------------------ live stream

function connect(name) {
  if (ui.source) ui.source.close();
  ui.plots.clear();
  ui.t0 = null;
  ui.view.setMesh(null); ui.view.setCloud(null); ui.view.setFaces(null); ui.view.reset();
  const es = new EventSource(`/api/sessions/${encodeURIComponent(name)}/events`);
  ui.source = es;
  const conn = $("connection");
  es.onopen = () => { conn.textContent = "live"; conn.className = "badge on"; };
  es.onerror = () => { conn.textContent = "reconnecting"; conn.className = "badge off"; };
  const on = (kind, fn) => es.addEventListener(kind, (e) => {
    if (ui.source !== es) return;
    try { fn(JSON.parse(e.data)); } catch (err) { console.error(kind, err); }
  });
  on("session", (s) => {
    const i = ui.sessions.findIndex((x) => x.name === s.name);
    const changed = i < 0 || ui.sessions[i].state !== s.state;
    if (i >= 0) ui.sessions[i] = s;
    if (s.name === ui.selected) showSession(s);
    if (changed) refreshSessions().catch((e) => notice(e.message, true));
  });
  on("status", onStatus);
  on("preview", onPreview);
  on("topology", (d) => ui.view.setFaces(b64(d.faces, Int32Array)));
  on("mesh", (d) => {
    ui.view.setMesh(b64(d.vertices, Float32Array));
    $("view3d").dataset.meshFrame = String(d.frame);
  });
  on("cloud", (d) => {
    ui.view.setCloud(b64(d.points, Float32Array));
    $("view3d").dataset.cloudPoints = String(d.n);
  });
  on("message", (d) => {
    const li = document.createElement("li");
    li.textContent = `${new Date(d.time * 1000).toLocaleTimeString()} ${d.text}`;
    $("messages").prepend(li);
    while ($("messages").children.length > 8) $("messages").lastChild.remove();
  });
}

function fmt(v, digits = 1, unit = "") {
  return typeof v === "number" && isFinite(v) ? `${v.toFixed(digits)}${unit}` : "-";
}

function onStatus(s) {
  $("f-fps").textContent = fmt(s.fps);
  $("f-capture_fps").textContent = fmt(s.capture_fps);
  $("f-latency").textContent = `${fmt(s.latency_p50_ms, 0)} / ${fmt(s.latency_p99_ms, 0)} ms`;
  $("f-residual").textContent = fmt(s.residual_rms_mm, 3, " mm");
  $("f-frames").textContent = `${s.frames} / ${s.recorded_frames}`;
  $("f-scans").textContent = `${s.scans} / ${s.tracked}`;
  $("f-dropped_frames").textContent = String(s.dropped_frames);
  $("f-dropped").textContent = `${s.dropped_lossless} / ${s.dropped_preview}`;
  $("f-worker_restarts").textContent = String(s.worker_restarts);
  if (!s.running) return;
  const now = performance.now() / 1000;
  if (ui.t0 === null) ui.t0 = now - s.elapsed_s;
  ui.plots.push(now - ui.t0, {
    fps: s.fps, capture_fps: s.capture_fps, p50: s.latency_p50_ms, p99: s.latency_p99_ms,
    residual: s.residual_rms_mm,
  });
}

function onPreview(d) {
  const canvas = $("preview");
  const img = new Image();
  img.onload = () => {
    if (canvas.width !== d.width || canvas.height !== d.height) { canvas.width = d.width; canvas.height = d.height; }
    canvas.getContext("2d").drawImage(img, 0, 0);
    ui.previewUpdates += 1;
    canvas.dataset.frame = String(d.frame);
    canvas.dataset.updates = String(ui.previewUpdates);
    $("preview-info").textContent = `frame ${d.frame}`;
  };
  img.src = `data:image/jpeg;base64,${d.jpeg}`;
}

// ------------------------------------------------------------------ controls

async function act(path, body) {
  if (!ui.selected) return;
  try {
    const s = await api("POST", `/api/sessions/${encodeURIComponent(ui.selected)}${path}`, body);
    showSession(s);
    notice("");
    await refreshSessions();
  } catch (e) {
    notice(e.message, true);
  }
}

function wire() {
  $("create-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const name = $("new-name").value.trim();
    try {
      await api("POST", "/api/sessions", { name });
      $("new-name").value = "";
      await refreshSessions();
      select(name);
      notice(`created ${name}`);
    } catch (err) {
      notice(err.message, true);
    }
  });
  $("btn-record").addEventListener("click", () => act("/recording/start", {}));
  $("btn-track").addEventListener("click", () => act("/tracking/start", { record: true }));
  $("btn-stop").addEventListener("click", () => act("/stop"));
  $("btn-replay").addEventListener("click", () =>
    act("/replay", { source: $("replay-source").value || null, realtime: $("replay-realtime").checked, overwrite: true }));
  $("show-mesh").addEventListener("change", (e) => { ui.view.showMesh = e.target.checked; ui.view.dirty = true; });
  $("show-cloud").addEventListener("change", (e) => { ui.view.showCloud = e.target.checked; ui.view.dirty = true; });
}

function frame() {
  ui.view.render();
  ui.plots.draw();
  requestAnimationFrame(frame);
}

async function start() {
  ui.plots = new TimePlots($("plots"), [
    { title: "frame rate", unit: "fps", series: [
      { key: "fps", label: "tracked", color: "#4fa3e0" }, { key: "capture_fps", label: "decoded", color: "#9bd06a" }] },
    { title: "latency, camera frame to tracked mesh", unit: "ms", digits: 0, series: [
      { key: "p50", label: "p50", color: "#e0b04f" }, { key: "p99", label: "p99", color: "#e0604f" }] },
    { title: "tracker residual", unit: "mm", digits: 3, series: [
      { key: "residual", label: "RMS", color: "#c07fe0" }] },
  ]);
  ui.view = new View3D($("view3d"));
  wire();
  requestAnimationFrame(frame);
  try {
    const h = await api("GET", "/api/health");
    $("controller").textContent = h.controller;
    await refreshSessions();
    const running = ui.sessions.find((s) => RUNNING.has(s.state));
    const last = running || ui.sessions[ui.sessions.length - 1];
    if (last) select(last.name);
  } catch (e) {
    notice(e.message, true);
  }
}

start();
