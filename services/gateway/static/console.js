// The operator's console: plain script against the gateway's /v1 API (no build step).
"use strict";
const $ = (id) => document.getElementById(id);
const WINDOW_S = 30;          // seconds of history in the plots
const TERMINAL = ["succeeded", "failed", "stopped"];
let token = sessionStorage.getItem("compvla-token") || "";
let taskId = null;
let history = [];             // {t, f: [fx, fy, fz], fn, k: [6], tank}
let timers = [];

async function api(method, path, body) {
  const headers = { "Authorization": "Bearer " + token };
  if (body !== undefined) headers["content-type"] = "application/json";
  const r = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const ctype = r.headers.get("content-type") || "";
  const data = ctype.includes("json") ? await r.json() : await r.blob();
  if (!r.ok) {
    let detail = data && data.detail !== undefined ? data.detail : r.statusText;
    if (typeof detail !== "string") detail = JSON.stringify(detail);
    const err = new Error(`HTTP ${r.status}: ${detail}`);
    err.status = r.status;
    throw err;
  }
  return data;
}

function say(text) { $("message").textContent = text || ""; }

async function login() {
  token = $("token").value.trim() || token;
  try {
    const info = await api("GET", "/v1/robots");
    sessionStorage.setItem("compvla-token", token);
    showConsole(info);
  } catch (e) {
    $("login-box").hidden = false;
    $("login-message").textContent = e.status === 401 ? "wrong token" : e.message;
  }
}

function fillTasks(info) {
  const robot = info.robots[$("robot").value] || {};
  const tasks = robot.tasks || ["erase", "pivot", "cup_dispense", "pick_place"];
  const sel = $("task"), keep = sel.value;
  sel.innerHTML = "";
  for (const t of tasks) sel.add(new Option(t, t));
  if (tasks.includes(keep)) sel.value = keep;
}

function showConsole(info) {
  $("login-box").hidden = true;
  $("controls").hidden = false;
  $("console").hidden = false;
  $("who").textContent = "logged in";
  const sel = $("robot");
  sel.innerHTML = "";
  for (const r of Object.keys(info.robots)) sel.add(new Option(r, r));
  sel.value = info.default in info.robots ? info.default : sel.options[0]?.value;
  fillTasks(info);
  sel.onchange = async () => { history = []; fillTasks(await api("GET", "/v1/robots")); };
  const active = (info.robots[sel.value] || {}).active_task;
  if (active) { taskId = active; }
  timers.forEach(clearInterval);
  timers = [setInterval(pollTask, 500), setInterval(pollTelemetry, 200), setInterval(pollCamera, 500)];
  pollTask();
}

async function start() {
  say("");
  const body = { task: $("task").value, robot: $("robot").value, instruction: $("instruction").value };
  if ($("seed").value !== "") body.seed = Number($("seed").value);
  try {
    const t = await api("POST", "/v1/tasks", body);
    taskId = t.task_id;
    showTask(t);
  } catch (e) { say(e.message); }
}

async function stop() {
  if (!taskId) return;
  try { showTask(await api("POST", `/v1/tasks/${taskId}/stop`)); } catch (e) { say(e.message); }
}

function showTask(t) {
  $("task-id").textContent = t.task_id + " (" + t.task + ")";
  const st = $("task-state");
  st.textContent = t.state;
  st.className = "state " + t.state;
  $("task-metric").textContent = (100 * t.metric).toFixed(0) + " %";
  $("task-force").textContent = t.peak_force_n.toFixed(1) + " N";
  $("task-elapsed").textContent = t.elapsed_s.toFixed(1) + " s";
  $("task-reason").textContent = t.reason || "-";
  const done = TERMINAL.includes(t.state);
  $("stop").disabled = done;
  $("start").disabled = !done;
}

async function pollTask() {
  if (!taskId) { $("start").disabled = false; $("stop").disabled = true; return; }
  try { showTask(await api("GET", `/v1/tasks/${taskId}`)); } catch (e) { say(e.message); }
}

async function pollTelemetry() {
  let m;
  try { m = await api("GET", `/v1/robots/${$("robot").value}/telemetry`); } catch (e) { return; }
  if (!m.force) return;
  const t = m.stamp_ns / 1e9;
  history.push({ t, f: m.force, fn: m.force_norm, k: m.stiffness || null, tank: m.energy_tank_j });
  while (history.length && history[0].t < t - WINDOW_S) history.shift();
  draw("force-plot", "force-legend", [
    ["|f|", "#1d2330", (h) => h.fn], ["fx", "#d35400", (h) => h.f[0]], ["fy", "#27ae60", (h) => h.f[1]],
    ["fz", "#2b6cdf", (h) => h.f[2]],
  ]);
  draw("stiffness-plot", "stiffness-legend", [
    ["k x", "#d35400", (h) => h.k && h.k[3]], ["k y", "#27ae60", (h) => h.k && h.k[4]],
    ["k z", "#2b6cdf", (h) => h.k && h.k[5]], ["k rot x10", "#8e44ad", (h) => h.k && 10 * h.k[0]],
  ]);
  if (m.energy_tank_j !== undefined) {
    $("tank").hidden = false;
    draw("tank-plot", null, [["tank", "#16a085", (h) => h.tank]]);
  }
}

function draw(canvasId, legendId, series) {
  const c = $(canvasId), g = c.getContext("2d"), W = c.width, H = c.height, pad = 28;
  g.clearRect(0, 0, W, H);
  if (!history.length) return;
  const t1 = history[history.length - 1].t, t0 = t1 - WINDOW_S;
  let lo = Infinity, hi = -Infinity;
  for (const h of history) for (const [, , f] of series) {
    const v = f(h);
    if (v === null || v === undefined || !isFinite(v)) continue;
    lo = Math.min(lo, v); hi = Math.max(hi, v);
  }
  if (!isFinite(lo)) return;
  if (hi - lo < 1e-6) { hi += 1; lo -= 1; }
  const x = (t) => pad + (W - pad - 4) * (t - t0) / WINDOW_S;
  const y = (v) => H - 14 - (H - 24) * (v - lo) / (hi - lo);
  g.strokeStyle = "#ccd"; g.fillStyle = "#667"; g.font = "10px sans-serif"; g.lineWidth = 1;
  g.beginPath(); g.moveTo(pad, 6); g.lineTo(pad, H - 14); g.lineTo(W - 4, H - 14); g.stroke();
  g.fillText(hi.toFixed(1), 2, 12); g.fillText(lo.toFixed(1), 2, H - 16); g.fillText(`-${WINDOW_S} s`, pad, H - 2);
  for (const [, color, f] of series) {
    g.strokeStyle = color; g.lineWidth = 1.5; g.beginPath();
    let started = false;
    for (const h of history) {
      const v = f(h);
      if (v === null || v === undefined || !isFinite(v)) { started = false; continue; }
      if (started) g.lineTo(x(h.t), y(v)); else { g.moveTo(x(h.t), y(v)); started = true; }
    }
    g.stroke();
  }
  if (legendId) $(legendId).innerHTML = series.map(([n, col]) => `<span><i style="background:${col}"></i>${n}</span>`).join("");
}

async function pollCamera() {
  try {
    const blob = await api("GET", `/v1/robots/${$("robot").value}/cameras/${$("camera").value}.png`);
    const img = $("camera-img"), old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old.startsWith("blob:")) URL.revokeObjectURL(old);
  } catch (e) { /* no frame yet: keep the last one */ }
}

$("login").onclick = login;
$("token").onkeydown = (e) => { if (e.key === "Enter") login(); };
$("start").onclick = start;
$("stop").onclick = stop;
if (token) login();
