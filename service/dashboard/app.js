// RIDE dashboard: plain JS, no build step, nothing from a CDN. Talks to the HTTP API of the
// server that serves this page (docs/service.md "HTTP API").
"use strict";

const $ = (id) => document.getElementById(id);
const state = { session: null, demo: null, playing: false, frames: 0, lastTs: 0 };

// ---- colour maps ------------------------------------------------------------------------------

// Turbo (Google, 2019), polynomial approximation by Ruofei Du; x in [0, 1] → [r, g, b] in 0..255.
function turbo(x) {
  x = Math.min(1, Math.max(0, x));
  const r = 0.13572138 + x * (4.61539260 + x * (-42.66032258 + x * (132.13108234 + x * (-152.94239396 + x * 59.28637943))));
  const g = 0.09140261 + x * (2.19418839 + x * (4.84296658 + x * (-14.18503333 + x * (4.27729857 + x * 2.82956604))));
  const b = 0.10667330 + x * (12.64194608 + x * (-60.58204836 + x * (110.36276771 + x * (-89.90310912 + x * 27.34824973))));
  return [r, g, b].map((c) => Math.round(255 * Math.min(1, Math.max(0, c))));
}
const TURBO = Array.from({ length: 256 }, (_, i) => turbo(i / 255));   // lookup table
const INVALID_RGB = [110, 110, 110];   // grey: no turbo colour is grey

// ---- HTTP -------------------------------------------------------------------------------------

function headers(extra = {}) {
  const key = $("api-key").value.trim();
  return key ? { ...extra, "x-api-key": key } : extra;
}

async function api(path, opts = {}) {
  const resp = await fetch(path, { ...opts, headers: headers(opts.headers || {}) });
  if (!resp.ok) {
    let msg = resp.statusText;
    try { const j = await resp.json(); msg = `${j.code}: ${j.detail}`; } catch (e) { /* not JSON */ }
    throw new Error(`${resp.status} ${msg}`);
  }
  return resp;
}

function showError(e) { $("error").textContent = e ? String(e.message || e) : ""; }

async function checkReady() {
  try {
    const r = await fetch("/readyz");
    $("ready").textContent = r.ok ? "ready" : "loading…";
    $("ready").className = "pill " + (r.ok ? "ok" : "bad");
    return r.ok;
  } catch (e) {
    $("ready").textContent = "unreachable"; $("ready").className = "pill bad";
    return false;
  }
}

async function loadMaps() {
  const maps = await (await api("/v1/maps")).json();
  const sel = $("map-select");
  sel.innerHTML = "";
  for (const m of maps) {
    const o = document.createElement("option");
    o.value = m.map_id; o.textContent = `${m.map_id} (${m.n_gaussians.toLocaleString()} Gaussians)`;
    sel.appendChild(o);
  }
  try {
    state.demo = await (await api("/v1/demo")).json();
    sel.value = state.demo.map_id;
    fillCamera(state.demo.camera);
  } catch (e) { state.demo = null; }   // no bundled route on this server
}

function fillCamera(c) { for (const k of ["fx", "fy", "cx", "cy", "width", "height"]) $(k).value = c[k]; }

// ---- session ----------------------------------------------------------------------------------

async function startSession() {
  showError(null);
  const body = { map_id: $("map-select").value, options: { frame_policy: $("policy").value, depth_encoding: "FLOAT32_M" } };
  for (const k of ["fx", "fy", "cx", "cy"]) body[k] = parseFloat($(k).value);
  for (const k of ["width", "height"]) body[k] = parseInt($(k).value, 10);
  try {
    const info = await (await api("/v1/sessions", { method: "POST", body: JSON.stringify(body),
                                                    headers: { "content-type": "application/json" } })).json();
    state.session = info; state.frames = 0; state.lastTs = 0;
    $("session").textContent = `session ${info.session_id} on ${info.map_id}, ${info.camera.width}×${info.camera.height}`;
    $("close-btn").disabled = false; $("file-input").disabled = false;
    $("play-btn").disabled = !(state.demo && state.demo.map_id === info.map_id);
    setFrames(0);
  } catch (e) { showError(e); }
}

async function closeSession() {
  if (!state.session) return;
  state.playing = false;
  try { await api(`/v1/sessions/${state.session.session_id}`, { method: "DELETE" }); } catch (e) { showError(e); }
  $("session").textContent = `session ${state.session.session_id} closed`;
  state.session = null;
  for (const id of ["close-btn", "play-btn", "stop-btn", "file-input"]) $(id).disabled = true;
}

function setFrames(n) { state.frames = n; $("frame-count").textContent = n; document.body.dataset.frames = n; }

// ---- frames -----------------------------------------------------------------------------------

async function sendFrame(blob, T_cw_coarse, timestamp_ns) {
  const form = new FormData();
  form.append("image", blob, "frame.png");
  // timestamps are int64 ns: JSON.stringify of a BigInt is not allowed, so splice the digits in
  const meta = JSON.stringify({ T_cw_coarse, timestamp_ns: 0, depth_format: "float32" })
    .replace('"timestamp_ns":0', `"timestamp_ns":${timestamp_ns.toString()}`);
  form.append("meta", meta);
  const resp = await api(`/v1/sessions/${state.session.session_id}/frames`, { method: "POST", body: form });
  return resp.json();
}

async function playDemo() {
  if (!state.session || !state.demo) return;
  showError(null);
  state.playing = true;
  $("stop-btn").disabled = false; $("play-btn").disabled = true;
  try {
    for (let i = state.frames; i < state.demo.n_frames && state.playing; i++) {
      const f = await (await api(`/v1/demo/frames/${i}`)).json();
      const blob = await (await api(f.image_url)).blob();
      // timestamp_ns_text: the digits (a JSON number > 2^53 would lose precision in JS)
      const res = await sendFrame(blob, f.T_cw_coarse, f.timestamp_ns_text);
      await render(blob, res);
    }
  } catch (e) { showError(e); }
  state.playing = false;
  $("stop-btn").disabled = true;
  $("play-btn").disabled = !state.session;
}

async function uploadFiles(files) {
  if (!state.session) return;
  showError(null);
  const T = $("pose-input").value.trim().split(/[\s,]+/).map(Number);
  if (T.length !== 16 || T.some((x) => !Number.isFinite(x))) { showError("T_cw coarse must be 16 numbers"); return; }
  for (const file of files) {
    // strictly increasing nanoseconds: wall clock in ms, bumped past the previous frame
    let ts = BigInt(Date.now()) * 1000000n;
    if (ts <= BigInt(state.lastTs)) ts = BigInt(state.lastTs) + 1n;
    state.lastTs = ts.toString();
    try { await render(file, await sendFrame(file, T, ts)); } catch (e) { showError(e); return; }
  }
}

// ---- drawing ----------------------------------------------------------------------------------

function b64bytes(b64) {
  const s = atob(b64);
  const out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out;
}

function decodeDepth(res) {
  if (res.depth.format !== "float32") throw new Error("the dashboard asks for float32 depth");
  const bytes = b64bytes(res.depth.data);
  return new Float32Array(bytes.buffer, 0, res.width * res.height);   // little-endian, as every browser is
}

function depthRange(depth) {
  const vals = [];
  const step = Math.max(1, Math.floor(depth.length / 20000));
  for (let i = 0; i < depth.length; i += step) if (depth[i] > 0) vals.push(depth[i]);
  if (!vals.length) return null;
  vals.sort((a, b) => a - b);
  const lo = vals[Math.floor(0.02 * (vals.length - 1))], hi = vals[Math.floor(0.98 * (vals.length - 1))];
  return hi > lo ? [lo, hi] : [lo, lo + 1e-3];
}

function colourOf(z, range) {
  if (!(z > 0) || !range) return INVALID_RGB;
  return TURBO[Math.round(255 * Math.min(1, Math.max(0, (z - range[0]) / (range[1] - range[0]))))];
}

function drawDepth(depth, W, H, range) {
  const c = $("depth-canvas");
  c.width = W; c.height = H;
  const ctx = c.getContext("2d");
  const img = ctx.createImageData(W, H);
  for (let i = 0; i < W * H; i++) {
    const rgb = colourOf(depth[i], range);
    img.data[4 * i] = rgb[0]; img.data[4 * i + 1] = rgb[1]; img.data[4 * i + 2] = rgb[2]; img.data[4 * i + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
}

function drawScale(range) {
  const c = $("scale-canvas"), ctx = c.getContext("2d");
  for (let x = 0; x < c.width; x++) {
    const rgb = TURBO[Math.round(255 * x / (c.width - 1))];
    ctx.fillStyle = `rgb(${rgb[0]},${rgb[1]},${rgb[2]})`;
    ctx.fillRect(x, 0, 1, c.height);
  }
  $("scale-min").textContent = range ? `${range[0].toFixed(2)} m` : "no metric depth yet";
  $("scale-mid").textContent = range ? `${((range[0] + range[1]) / 2).toFixed(2)} m` : "";
  $("scale-max").textContent = range ? `${range[1].toFixed(2)} m` : "";
}

async function drawImage(blob, res, range) {
  const bmp = await createImageBitmap(blob);
  const c = $("image-canvas");
  c.width = bmp.width; c.height = bmp.height;
  const ctx = c.getContext("2d");
  ctx.drawImage(bmp, 0, 0);
  const a = res.anchors;
  const zr = range || (a.z.length ? [Math.min(...a.z), Math.max(...a.z) + 1e-3] : null);
  for (let k = 0; k < a.u.length; k++) {
    const rgb = colourOf(a.z[k], zr);
    ctx.beginPath();
    ctx.arc(a.u[k] + 0.5, a.v[k] + 0.5, 2 + 2 * (a.reliability[k] || 0), 0, 2 * Math.PI);
    ctx.fillStyle = `rgb(${rgb[0]},${rgb[1]},${rgb[2]})`;
    ctx.strokeStyle = "#fff"; ctx.lineWidth = 0.7;
    ctx.fill(); ctx.stroke();
  }
}

async function render(blob, res) {
  const depth = decodeDepth(res);
  const range = depthRange(depth);
  drawDepth(depth, res.width, res.height, range);
  drawScale(range);
  await drawImage(blob, res, range);
  const q = res.quality;
  $("status").textContent = `frame ${res.index}: ${res.status}` + (res.message ? ` (${res.message})` : "") +
    (res.scale_initialised ? "" : " · scale not initialised") + (res.dropped_before ? ` · ${res.dropped_before} dropped` : "");
  const T = res.T_cw;
  $("pose").textContent = [0, 1, 2, 3].map((r) => T.slice(4 * r, 4 * r + 4).map((x) => x.toFixed(3).padStart(7)).join(" ")).join("\n");
  $("quality").textContent = q ? `${q.n_inliers}/${q.n_matches} inliers, ${(q.reproj_err_px_mean ?? NaN).toFixed(2)} px, ` +
    `α=${res.alpha_global.toFixed(3)}, ${res.anchors.z.length} anchors` : `no pose solved, ${res.anchors.z.length} anchors`;
  $("timings").textContent = Object.entries(res.timings_ms).map(([k, v]) => `${k} ${v.toFixed(0)}`).join(" · ") + " ms";
  setFrames(state.frames + 1);
}

// ---- fleet: every live session in the state store, one watched -------------------------------

const fleet = { timer: null, watched: null, previewUrl: null, busy: false };

function showView(viewId) {
  for (const tab of document.querySelectorAll(".tab")) {
    const on = tab.dataset.view === viewId;
    tab.classList.toggle("active", on);
    $(tab.dataset.view).hidden = !on;
  }
  if (viewId === "fleet-view") startFleet(); else stopFleet();
}

function startFleet() {
  if (fleet.timer) return;
  pollFleet();
  fleet.timer = setInterval(pollFleet, 1000);
}

function stopFleet() { clearInterval(fleet.timer); fleet.timer = null; }

function ago(s) {
  if (s < 1) return "now";
  if (s < 120) return `${s.toFixed(0)} s ago`;
  return `${(s / 60).toFixed(0)} min ago`;
}

function cell(tr, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  tr.appendChild(td);
  return td;
}

function renderFleet(js) {
  const rows = $("fleet-rows");
  rows.innerHTML = "";
  const replicas = new Set();
  for (const x of js.sessions) {
    if (x.holder) replicas.add(x.holder);
    const tr = document.createElement("tr");
    tr.dataset.sessionId = x.session_id;
    tr.dataset.holder = x.holder || "";
    if (x.session_id === fleet.watched) tr.classList.add("watched");
    cell(tr, x.session_id, "mono");
    cell(tr, x.map_id ?? "–");
    const held = cell(tr, x.holder ?? "free", x.holder ? "mono holder" : "holder free");
    if (x.holder && x.holder_ttl_s != null) held.title = `lease for ${x.holder_ttl_s.toFixed(1)} s more`;
    cell(tr, x.last_writer, "mono");
    cell(tr, String(x.frames_processed), "num frames");
    cell(tr, ago(x.age_s));
    tr.addEventListener("click", () => watch(x.session_id));
    rows.appendChild(tr);
  }
  if (!js.sessions.length) {
    const tr = document.createElement("tr");
    tr.className = "empty";
    const td = cell(tr, "no live session"); td.colSpan = 6;
    rows.appendChild(tr);
  }
  $("fleet-summary").textContent = `${js.sessions.length} sessions · ${replicas.size} replicas holding · ` +
    `answered by ${js.replica ?? "?"} · store ${js.state_store}`;
  const w = js.sessions.find((x) => x.session_id === fleet.watched);
  if (w) $("watch-holder").textContent = w.holder ?? "free (no lease)";
}

async function pollFleet() {
  if (fleet.busy) return;   // a slow answer: skip a beat instead of piling up requests
  fleet.busy = true;
  try {
    renderFleet(await (await api("/v1/fleet/sessions")).json());
    if (fleet.watched) await pollWatched();
    $("fleet-error").textContent = "";
  } catch (e) { $("fleet-error").textContent = String(e.message || e); }
  fleet.busy = false;
}

function watch(sid) {
  fleet.watched = sid;
  $("fleet-watch").hidden = false;
  $("watch-id").textContent = sid;
  for (const tr of document.querySelectorAll("#fleet-rows tr")) tr.classList.toggle("watched", tr.dataset.sessionId === sid);
  pollFleet();
}

async function pollWatched() {
  const sid = fleet.watched;
  let js;
  try { js = await (await api(`/v1/fleet/sessions/${sid}/frames`)).json(); }
  catch (e) { if (String(e.message).startsWith("404")) { $("watch-frame").textContent = "gone from the store"; return; } throw e; }
  if (sid !== fleet.watched) return;
  const fr = js.frames;
  drawPlot("plot-latency", fr.map((f) => f.total_ms), (v) => `${v.toFixed(0)} ms`);
  drawPlot("plot-anchors", fr.map((f) => f.n_anchors), (v) => v.toFixed(0));
  drawPlot("plot-scale", fr.map((f) => f.scale), (v) => v.toFixed(3));
  const last = fr[fr.length - 1];
  if (!last) { $("watch-frame").textContent = "no frame yet"; return; }
  const p = last.position;
  $("watch-frame").textContent = `${last.index}: ${last.status ?? "?"}` + (last.pose_source ? ` (${last.pose_source})` : "") +
    (last.replica ? ` on ${last.replica}` : "");
  $("watch-position").textContent = p ? p.map((x) => (x == null ? "–" : x.toFixed(3))).join("  ") : "–";
  $("watch-anchors").textContent = last.n_anchors ?? "–";
  $("watch-scale").textContent = last.scale == null ? "–" : `${last.scale.toFixed(4)} (α=${(last.alpha_global ?? NaN).toFixed(4)})`;
  $("watch-latency").textContent = last.total_ms == null ? "–" : `${last.total_ms.toFixed(1)} ms + queue ${(last.queue_ms ?? 0).toFixed(1)} ms`;
  if ($("fleet-preview").dataset.index !== String(last.index)) await loadPreview(sid, last.index);
}

async function loadPreview(sid, index) {
  // fetched (not an <img src>): an API key travels as a header
  let blob;
  try { blob = await (await api(`/v1/fleet/sessions/${sid}/preview.png`)).blob(); }
  catch (e) { if (String(e.message).startsWith("404")) return; throw e; }
  if (sid !== fleet.watched) return;
  if (fleet.previewUrl) URL.revokeObjectURL(fleet.previewUrl);
  fleet.previewUrl = URL.createObjectURL(blob);
  $("fleet-preview").src = fleet.previewUrl;
  $("fleet-preview").dataset.index = String(index);
}

function drawPlot(id, values, fmt) {
  const c = $(id), ctx = c.getContext("2d");
  const W = c.width, H = c.height, pad = 14;
  ctx.clearRect(0, 0, W, H);
  const pts = values.map((v, i) => [i, v]).filter(([, v]) => v != null && Number.isFinite(v));
  c.dataset.points = String(pts.length);
  ctx.font = "10px sans-serif"; ctx.fillStyle = "#667";
  if (!pts.length) { ctx.fillText("no data", 4, H / 2); return; }
  let lo = Math.min(...pts.map((p) => p[1])), hi = Math.max(...pts.map((p) => p[1]));
  if (hi - lo < 1e-9) { const d = 0.01 * Math.abs(hi) + 1e-6; lo -= d; hi += d; }   // a flat series
  const n = Math.max(values.length - 1, 1);
  const x = (i) => 2 + (W - 4) * (i / n), y = (v) => H - pad + (2 * pad - H) * ((v - lo) / (hi - lo));
  ctx.strokeStyle = "#dde"; ctx.beginPath(); ctx.moveTo(0, y(lo)); ctx.lineTo(W, y(lo)); ctx.moveTo(0, y(hi)); ctx.lineTo(W, y(hi)); ctx.stroke();
  ctx.strokeStyle = "#4a6fa5"; ctx.lineWidth = 1.5; ctx.beginPath();
  pts.forEach(([i, v], k) => (k ? ctx.lineTo(x(i), y(v)) : ctx.moveTo(x(i), y(v))));
  ctx.stroke();
  ctx.fillStyle = "#4a6fa5";
  for (const [i, v] of pts) ctx.fillRect(x(i) - 1.5, y(v) - 1.5, 3, 3);
  ctx.fillStyle = "#667";
  ctx.fillText(fmt(hi), 4, 10); ctx.fillText(fmt(lo), 4, H - 3);
  ctx.fillText(`${pts.length} frames`, W - 52, H - 3);
}

// ---- wiring -----------------------------------------------------------------------------------

async function init() {
  $("api-key").value = localStorage.getItem("ride-api-key") || "";
  $("api-key").addEventListener("change", () => { localStorage.setItem("ride-api-key", $("api-key").value); boot(); });
  $("start-btn").addEventListener("click", startSession);
  $("close-btn").addEventListener("click", closeSession);
  $("play-btn").addEventListener("click", playDemo);
  $("stop-btn").addEventListener("click", () => { state.playing = false; });
  $("file-input").addEventListener("change", (ev) => uploadFiles(Array.from(ev.target.files)));
  for (const tab of document.querySelectorAll(".tab")) tab.addEventListener("click", () => showView(tab.dataset.view));
  if (location.hash === "#fleet") showView("fleet-view");
  drawScale(null);
  await boot();
}

async function boot() {
  while (!(await checkReady())) await new Promise((r) => setTimeout(r, 1000));
  try { await loadMaps(); showError(null); } catch (e) { showError(e); }
}

init();
