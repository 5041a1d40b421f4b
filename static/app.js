// Operator page: live status over WS /api/events, actions over REST, results from /api/report.
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = { phase: null, lastSeq: -1, token: localStorage.getItem("uavexp-token") || "", authRequired: false };
const RUNNING = new Set(["survey", "exploration"]);
const fmt = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v)) ? "—"
  : (Math.abs(v) < 0.5 * 10 ** -d ? 0 : Number(v)).toFixed(d);  // no "-0.00"

// --- REST ----------------------------------------------------------------------------------

async function api(method, path, body) {
  const headers = { "Content-Type": "application/json" };
  if (state.token) headers.Authorization = `Bearer ${state.token}`;
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (_) { /* empty body */ }
  if (!res.ok) {
    if (res.status === 401) { $("#token-box").hidden = false; $("#token").focus(); }
    const err = new Error(describeError(res.status, data));
    err.status = res.status; err.data = data;
    throw err;
  }
  return data;
}

function describeError(status, data) {
  const d = data && data.detail;
  if (d && typeof d === "object" && !Array.isArray(d) && d.key !== undefined) return `${d.key} = ${JSON.stringify(d.value)}: ${d.allowed}`;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ");
  return `${status}: ${typeof d === "string" ? d : JSON.stringify(d)}`;
}

// What cannot be undone asks first (as QGroundControl does); a stop never waits for a dialog.
function confirmed(question) {
  return window.confirm(question);
}

function say(text, isError = false) {
  const m = $("#message");
  m.textContent = text;
  m.classList.toggle("error", isError);
}

async function act(method, path, body, done) {
  try {
    const r = await api(method, path, body);
    say(done || (r && r.message) || "ok");
    return r;
  } catch (e) {
    say(e.message, true);
    return null;
  }
}

// --- status bar and controls ------------------------------------------------------------------

function renderStatus(s) {
  const phase = s.phase;
  const pill = $("#phase");
  pill.textContent = phase.replace("_", " ");
  pill.className = `pill ${phase}`;
  const u = s.uav || {};
  $("#uav-mode").textContent = u.mode || "—";
  $("#armed").textContent = u.armed ? "ARMED" : "disarmed";
  $("#armed").className = u.armed ? "warn" : "";
  $("#landed").textContent = u.landed_state ? String(u.landed_state).replace("MAV_LANDED_STATE_", "") : "—";
  const bat = u.battery_pct;
  $("#battery").textContent = bat === null || bat === undefined ? "—" : `${fmt(bat, 0)}%`;
  $("#battery").className = bat !== null && bat !== undefined && bat < 20 ? "bad" : "";
  $("#altitude").textContent = u.altitude_m === null || u.altitude_m === undefined ? "—" : `${fmt(u.altitude_m, 2)} m`;
  const link = $("#link");
  link.textContent = u.link_up ? "up" : "down";
  link.className = `dot ${u.link_up ? "up" : "down"}`;
  $("#sim-time").textContent = `${fmt(s.sim_time_s, 1)} s`;
  const achieved = s.achieved_speed, slow = RUNNING.has(s.phase) && achieved > 0 && achieved < 0.8 * s.speed;
  $("#speed-achieved").textContent = `${fmt(s.speed, 0)}x` + (RUNNING.has(s.phase) ? ` (achieved ${fmt(achieved, 1)}x)` : "");
  $("#speed-achieved").className = slow ? "warn" : "";
  $("#obstacle-count").textContent = s.obstacle_count ?? "—";
  $("#last-error").textContent = s.last_error || "";
  const p = Math.max(0, Math.min(1, s.progress || 0));
  $("#progress-bar").style.width = `${(100 * p).toFixed(1)}%`;
  $("#progress-text").textContent = `${phase.replace("_", " ")} ${(100 * p).toFixed(0)}%`;

  const running = RUNNING.has(phase);
  $("#btn-survey").disabled = phase !== "idle";
  $("#btn-resume").hidden = !(s.uav && s.uav.survey_interrupted);  // only when PX4 or a pilot took over
  $("#btn-explore").disabled = phase !== "map_initialised";
  $("#btn-abort").disabled = !running;
  $("#btn-estop").hidden = !!s.estop;
  $("#btn-release").hidden = !s.estop;
  document.body.classList.toggle("estopped", !!s.estop);
  $("#previous-downloads").hidden = !s.previous_mission;
  $("#previous-name").textContent = s.previous_mission || "";
  $("#scenario").disabled = running;
  document.querySelectorAll("#speed button").forEach((b) => b.classList.toggle("active", Number(b.dataset.speed) === Number(s.speed)));
  if (phase !== state.phase) {
    state.phase = phase;
    refreshReport();
  }
  if (!state.estimates) renderUgvRows(s.ugvs || [], null);
}

function addEvents(events) {
  const log = $("#event-log");
  const atBottom = log.scrollTop + log.clientHeight >= log.scrollHeight - 4;
  for (const e of events) {
    if (e.seq <= state.lastSeq) continue;
    state.lastSeq = e.seq;
    const li = document.createElement("li");
    li.className = e.level;
    li.innerHTML = `<span class="t"></span><span class="src"></span><span class="msg"></span>`;
    li.querySelector(".t").textContent = `${fmt(e.t, 1)}s`;
    li.querySelector(".src").textContent = e.source;
    li.querySelector(".msg").textContent = e.message;
    log.appendChild(li);
  }
  while (log.children.length > 500) log.removeChild(log.firstChild);
  if (atBottom) log.scrollTop = log.scrollHeight;
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/events?since=${state.lastSeq + 1}`);
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "reset") {
      state.lastSeq = -1; state.estimates = null;
      $("#event-log").innerHTML = "";
      refreshReport();
      return;
    }
    if (msg.status) renderStatus(msg.status);
    if (msg.events) addEvents(msg.events);
  };
  ws.onclose = () => setTimeout(connect, 1000);
}

// --- results (thesis Tables 4.1 and 6.1) ------------------------------------------------------

function stats(values) {
  const v = values.filter((x) => x !== null && x !== undefined && !Number.isNaN(x));
  if (!v.length) return null;
  const mean = v.reduce((a, b) => a + b, 0) / v.length;
  const sd = v.length > 1 ? Math.sqrt(v.reduce((a, b) => a + (b - mean) ** 2, 0) / (v.length - 1)) : 0;
  return { mean, max: Math.max(...v), min: Math.min(...v), sd, n: v.length };
}

const pose = (p) => (p ? `${fmt(p[0], 2)}, ${fmt(p[1], 2)}, ${fmt(p[2], 0)}°` : "—");

function renderUgvRows(ugvs, fromReport) {
  const body = $("#ugv-table tbody");
  body.innerHTML = "";
  const pos = [], yaw = [];
  for (const u of ugvs) {
    let pe = u.position_error_m, ye = u.yaw_error_deg;
    if (pe === undefined && u.estimated_pose && u.true_pose) {  // live status: compute as the report does
      pe = Math.hypot(u.estimated_pose[0] - u.true_pose[0], u.estimated_pose[1] - u.true_pose[1]);
      ye = Math.abs(((u.estimated_pose[2] - u.true_pose[2] + 540) % 360) - 180);
    }
    const tr = document.createElement("tr");
    tr.dataset.ugv = u.name;
    tr.innerHTML = `<td></td><td>${u.marker_id}</td><td>${pose(u.true_pose)}</td><td>${pose(u.estimated_pose)}</td>`
      + `<td class="pos-err">${pe === undefined || pe === null ? "—" : fmt(100 * pe, 2)}</td>`
      + `<td class="yaw-err">${fmt(ye, 2)}</td><td>${u.readings ?? "—"}</td>`;
    tr.firstChild.textContent = u.name;
    body.appendChild(tr);
    if (pe !== undefined && pe !== null) { pos.push(100 * pe); yaw.push(ye); }
  }
  if (!ugvs.length) body.innerHTML = `<tr><td colspan="7" class="empty">no UGVs</td></tr>`;
  const foot = $("#ugv-table tfoot");
  foot.innerHTML = "";
  const ps = stats(pos), ys = stats(yaw);
  for (const [label, key] of [["Average error", "mean"], ["Maximum error", "max"], ["Minimum error", "min"], ["Standard deviation", "sd"]]) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td colspan="4">${label}</td><td>${ps ? fmt(ps[key], 2) : "—"}</td><td>${ys ? fmt(ys[key], 2) : "—"}</td><td></td>`;
    foot.appendChild(tr);
  }
}

function renderObstacles(ob) {
  const body = $("#obstacle-table tbody");
  body.innerHTML = "";
  const truth = (ob && ob.truth) || [];
  const errs = [];
  for (const o of truth) {
    const tr = document.createElement("tr");
    const err = o.center_error_m;
    tr.innerHTML = `<td>${o.index}</td><td>${o.kind}</td><td>${fmt(100 * o.height_m, 1)}</td>`
      + `<td class="${o.detected ? "yes" : "no"}">${o.detected ? "yes" : "no"}</td><td>${err === null || err === undefined ? "—" : fmt(100 * err, 2)}</td>`;
    body.appendChild(tr);
    if (err !== null && err !== undefined) errs.push(100 * err);
  }
  if (!truth.length) body.innerHTML = `<tr><td colspan="5" class="empty">no obstacles in this scenario</td></tr>`;
  const foot = $("#obstacle-table tfoot");
  foot.innerHTML = "";
  const s = stats(errs);
  for (const [label, key] of [["Average", "mean"], ["Minimum", "min"], ["Maximum", "max"], ["Standard Deviation", "sd"]]) {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td colspan="4">${label}</td><td>${s ? fmt(s[key], 2) : "—"}</td>`;
    foot.appendChild(tr);
  }
  $("#obstacle-summary").textContent = ob
    ? `${ob.detected_count ?? 0} of ${truth.length} detected, ${ob.false_detections ?? 0} false detections`
    : "";
}

function renderExploration(ex, success) {
  const dl = $("#exploration");
  dl.innerHTML = "";
  const rows = ex ? [
    ["coverage", ex.coverage === undefined || ex.coverage === null ? "—" : `${fmt(100 * ex.coverage, 1)}%`],
    ["map IoU", fmt(ex.map_iou, 3)], ["t90", `${fmt(ex.t90_s, 1)} s`], ["time", `${fmt(ex.time_s, 1)} s`],
    ["path length", `${fmt(ex.path_length_m, 2)} m`], ["overlap", fmt(ex.overlap, 2)],
    ["collisions", ex.collisions ?? "—"], ["hole falls", ex.hole_falls ?? "—"],
    ["map wall error", ex.map_wall_error_m === undefined || ex.map_wall_error_m === null ? "—" : `${fmt(100 * ex.map_wall_error_m, 1)} cm`],
  ] : [];
  for (const [k, v] of rows) {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    dl.append(dt, dd);
  }
  const ul = $("#success");
  ul.innerHTML = "";
  for (const [k, v] of Object.entries(success || {})) {
    const li = document.createElement("li");
    li.className = v ? "yes" : "no";
    li.textContent = `${k.replaceAll("_", " ")} ${v ? "✓" : "✗"}`;
    ul.appendChild(li);
  }
}

let reportBusy = false;
async function refreshReport() {
  if (reportBusy) return;
  reportBusy = true;
  try {
    const r = await api("GET", "/api/report");
    const ugvs = (r.localization && r.localization.ugvs) || null;
    state.estimates = ugvs;
    if (ugvs) renderUgvRows(ugvs, true);
    renderObstacles(r.obstacles || null);
    renderExploration(r.exploration || null, r.success || null);
  } catch (e) {
    /* no report yet */
  } finally {
    reportBusy = false;
  }
}

// --- parameters ------------------------------------------------------------------------------

async function loadParams() {
  try {
    const p = await api("GET", "/api/params");
    for (const input of $("#params-form").querySelectorAll("input")) {
      if (document.activeElement !== input) input.value = p.obstacles[input.name];
      input.classList.remove("invalid");
    }
  } catch (e) { /* keep what is shown */ }
}

async function submitParams(ev) {
  ev.preventDefault();
  const changes = {};
  for (const input of $("#params-form").querySelectorAll("input")) {
    const v = input.step === "1" ? parseInt(input.value, 10) : parseFloat(input.value);
    changes[input.name] = Number.isNaN(v) ? input.value : v;
  }
  try {
    await api("PATCH", "/api/params", { obstacles: changes });
    say("segmentation parameters applied");
    loadParams();
  } catch (e) {
    say(`rejected: ${e.message}`, true);  // the server changed nothing
    const key = e.data && e.data.detail && e.data.detail.key;
    if (key) {
      const name = String(key).split(".").pop();
      const input = $("#params-form").querySelector(`input[name="${name}"]`);
      if (input) input.classList.add("invalid");
    }
  }
}

// --- 3D view through this server (exposed console) --------------------------------------------

async function openView() {
  if (!state.viserPath || !state.token) return;
  try {
    await api("POST", "/api/session", {});  // sets the view cookie; the token stays on this page
    $("#viser").src = state.viserPath;
  } catch (e) { say(`3D view: ${e.message}`, true); }
}

// --- start -----------------------------------------------------------------------------------

async function init() {
  // controls first, so a click never lands on a button without its action
  $("#token").value = state.token;
  $("#token").addEventListener("change", (e) => {
    state.token = e.target.value; localStorage.setItem("uavexp-token", state.token);
    openView();
  });
  const sel = $("#scenario");
  sel.addEventListener("change", async () => {
    const r = confirmed(`Load scenario ${sel.value}? This mission ends; its report and recording stay downloadable under "previous mission".`)
      ? await act("POST", "/api/scenario", { name: sel.value }) : null;
    if (!r) sel.value = (await api("GET", "/api/scenarios")).current;
    loadParams();
  });
  $("#btn-survey").addEventListener("click", () => {
    if (confirmed("Launch the survey flight? The UAV arms and takes off.")) act("POST", "/api/survey", {});
  });
  $("#btn-resume").addEventListener("click", () => {
    if (confirmed("Resume the survey? The UAV flies on from where it stopped.")) act("POST", "/api/survey/resume", {});
  });
  $("#btn-explore").addEventListener("click", () => {
    if (confirmed("Start the exploration? Every UGV starts driving.")) act("POST", "/api/explore", {});
  });
  $("#btn-abort").addEventListener("click", () => act("POST", "/api/abort", {}));
  $("#btn-estop").addEventListener("click", () => act("POST", "/api/estop", {}));
  $("#btn-release").addEventListener("click", () => {
    if (confirmed("Release the emergency stop? The vehicles stay at rest until you start anew.")) act("POST", "/api/estop/release", {});
  });
  $("#btn-reset").addEventListener("click", () => {
    if (confirmed("Reset? The mission ends and a new one starts; its report and recording stay downloadable under \"previous mission\".")) act("POST", "/api/reset", {});
  });
  document.querySelectorAll("#speed button").forEach((b) =>
    b.addEventListener("click", () => act("PUT", "/api/speed", { speed: Number(b.dataset.speed) }, `speed ${b.textContent}`)));
  $("#params-form").addEventListener("submit", submitParams);

  const health = await api("GET", "/api/health");
  state.authRequired = health.auth_required;
  $("#token-box").hidden = !health.auth_required;
  state.viserPath = health.viser_path;
  if (health.viser_path) openView();  // exposed: through this server, behind the token
  else if (health.viser_port) $("#viser").src = `${location.protocol}//${location.hostname}:${health.viser_port}/`;
  const sc = await api("GET", "/api/scenarios");
  for (const name of sc.available) {
    const o = document.createElement("option");
    o.value = o.textContent = name;
    sel.appendChild(o);
  }
  sel.value = sc.current;
  await loadParams();
  await refreshReport();
  connect();
  setInterval(() => { if (RUNNING.has(state.phase)) refreshReport(); }, 2000);
  setInterval(loadParams, 5000);
  document.body.dataset.ready = "1";
}

init().catch((e) => say(`console failed to start: ${e.message}`, true));
