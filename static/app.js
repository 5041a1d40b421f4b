// Operator page: live status over WS /api/events, actions over REST, results from /api/report.
// Every field the server may not send yet shows "—": the page works against any console version.
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = {
  phase: null, lastSeq: -1,
  lastMessageAt: 0, ws: null, disconnected: false, probing: false, alarmIds: new Set(), audio: null,
  inForce: {}, schema: [], loaded: null, status: null,
};
const RUNNING = new Set(["survey", "exploration"]);
const FINISHED = new Set(["done", "aborted", "failed"]);
const HEARTBEAT_MS = 1000;  // the status arrives at 4 Hz: 1 s without one is a missed heartbeat
const PROBE_TIMEOUT_MS = 800;  // then GET /api/status must answer within this, or the console is lost
const PARAMS_PERIOD_MS = 5000;
const MAIN_PARAMS = ["mode", "plane_threshold_m", "voxel_m", "dbscan_eps_m", "dbscan_min_points", "min_cluster_points"];
const RECENT_EVENTS = 6;
const TABS = ["mission", "tuning", "results", "camera", "log"];
const missing = (v) => v === null || v === undefined || Number.isNaN(v);
const fmt = (v, d = 1) => missing(v) ? "—"
  : (Math.abs(v) < 0.5 * 10 ** -d ? 0 : Number(v)).toFixed(d);  // no "-0.00"
const seconds = (v) => (missing(v) ? "—" : `${fmt(v, 1)} s`);

// --- REST ----------------------------------------------------------------------------------

async function api(method, path, body, { timeoutMs } = {}) {
  // the session cookie (HttpOnly, from the printed /?token= URL or the login form) goes with every
  // request: no token is ever in this page
  const headers = { "Content-Type": "application/json" };
  const opts = { method, headers, body: body === undefined ? undefined : JSON.stringify(body) };
  if (timeoutMs) opts.signal = AbortSignal.timeout(timeoutMs);
  const res = await fetch(path, opts);
  let data = null;
  try { data = await res.json(); } catch (_) { /* empty body */ }
  if (!res.ok) {
    if (res.status === 401) location.assign("/login?expired=1");  // the session ended: log in again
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

function setText(sel, text, cls) {
  const el = $(sel);
  el.textContent = text;
  if (cls !== undefined) el.className = cls;
}

function renderStatus(s) {
  state.status = s;
  const phase = s.phase;
  const pill = $("#phase");
  pill.textContent = phase.replace("_", " ");
  pill.className = `pill ${phase}`;
  const u = s.uav || {};
  setText("#uav-mode", u.mode || "—");
  setText("#armed", u.armed ? "ARMED" : "disarmed", u.armed ? "live warn" : "live");
  setText("#landed", u.landed_state ? String(u.landed_state).replace("MAV_LANDED_STATE_", "") : "—");
  const bat = u.battery_pct;
  setText("#battery", missing(bat) ? "—" : `${fmt(bat, 0)}%`, !missing(bat) && bat < 20 ? "live bad" : "live");
  setText("#altitude", missing(u.altitude_m) ? "—" : `${fmt(u.altitude_m, 2)} m`);
  const pos = Array.isArray(u.position) ? u.position : null;
  setText("#position", pos && !missing(pos[0]) && !missing(pos[1]) ? `${fmt(pos[0], 2)}, ${fmt(pos[1], 2)}` : "—");
  // rounded before the wrap: 359.7° reads 0°, not 360°
  setText("#heading", missing(u.heading_deg) ? "—" : `${((Math.round(u.heading_deg) % 360) + 360) % 360}°`);
  setText("#ground-speed", missing(u.ground_speed_mps) ? "—" : `${fmt(u.ground_speed_mps, 2)} m/s`);
  setText("#link", u.link_up ? "up" : "down", `dot live ${u.link_up ? "up" : "down"}`);
  setText("#mission-time", seconds(s.mission_time_s));
  // the speed asked for, and beside it the one this machine achieves (a loaded CI runs 20x at ~3x)
  const achieved = s.achieved_speed, running = RUNNING.has(phase);
  const slow = running && achieved > 0 && achieved < 0.8 * s.speed;
  setText("#speed-achieved", `${fmt(s.speed, 0)}x` + (running && !missing(achieved) ? ` · ${fmt(achieved, 1)}x` : ""),
    slow ? "live warn" : "live");
  $("#obstacle-count").textContent = s.obstacle_count ?? "—";
  $("#wall-count").textContent = missing(s.wall_cluster_count) ? "" : `+ ${s.wall_cluster_count} wall`;
  $("#last-error").textContent = s.last_error || "";
  const p = Math.max(0, Math.min(1, s.progress || 0));
  $("#progress-bar").style.width = `${(100 * p).toFixed(1)}%`;
  $("#progress-text").textContent = `${phase.replace("_", " ")} ${(100 * p).toFixed(0)}%`;
  const timers = s.timers || {};
  $("#timer-survey").textContent = seconds(timers.survey_s);
  $("#timer-exploration").textContent = seconds(timers.exploration_s);

  $("#btn-survey").disabled = phase !== "idle";
  // Resume only when it can succeed (resume_available); an older console says survey_interrupted
  const resumable = s.resume_available ?? u.survey_interrupted;
  $("#btn-resume").hidden = !resumable;
  $("#btn-explore").disabled = phase !== "map_initialised";
  $("#btn-abort").disabled = !running;
  const flying = !!u.armed && String(u.landed_state || "").indexOf("ON_GROUND") < 0;
  for (const b of ["#btn-hold", "#btn-return", "#btn-land"]) $(b).disabled = !flying;
  $("#btn-estop").hidden = !!s.estop;
  $("#btn-release").hidden = !s.estop;
  document.body.classList.toggle("estopped", !!s.estop);
  $("#previous-downloads").hidden = !s.previous_mission;
  $("#previous-name").textContent = s.previous_mission || "";
  const sel = $("#scenario");
  sel.disabled = running;
  // a scenario loaded anywhere (another page, the API) shows here too, unless this one is mid-choice
  if (s.scenario && sel.value !== s.scenario && document.activeElement !== sel
      && [...sel.options].some((o) => o.value === s.scenario)) sel.value = s.scenario;
  document.querySelectorAll("#speed button").forEach((b) => b.classList.toggle("active", Number(b.dataset.speed) === Number(s.speed)));
  renderPreflight(s.preflight, phase === "idle" || !!resumable);
  renderAlarms(s.alarms);
  if (phase !== state.phase) {
    state.phase = phase;
    refreshReport();
  }
  if (!state.estimates) renderUgvRows(s.ugvs || [], null);
}

function renderPreflight(checks, due) {
  const ul = $("#preflight");
  ul.innerHTML = "";
  // no launch possible in this phase: the checks are shown, greyed, not as failures to act on
  // (after a survey the simulator renders no frame the mission does not process: "camera" fails)
  ul.classList.toggle("not-due", !due);
  ul.title = due ? "" : "checked before a launch: none is possible in this phase";
  if (!Array.isArray(checks)) {
    ul.innerHTML = `<li class="pending">— not reported by this console</li>`;
    return;
  }
  for (const c of checks) {
    const li = document.createElement("li");
    li.className = c.ok ? "ok" : "fail";
    li.dataset.check = c.name;
    li.innerHTML = `<span class="name"></span><span class="detail"></span>`;
    li.querySelector(".name").textContent = c.name;
    li.querySelector(".detail").textContent = c.detail || "";
    ul.appendChild(li);
  }
  if (!checks.length) ul.innerHTML = `<li class="pending">— no checks</li>`;
}

// --- alarms (QGroundControl's banners, with a sound on a new critical one) ---------------------

function beep() {
  // WebAudio, no audio file: two short 880 Hz tones. The context exists once the operator has
  // touched the page (browsers refuse sound before a gesture); until then the banner alone warns.
  const ctx = state.audio;
  if (!ctx) return;
  const t0 = ctx.currentTime;
  for (const dt of [0, 0.25]) {
    const osc = ctx.createOscillator(), gain = ctx.createGain();
    osc.type = "square"; osc.frequency.value = 880;
    gain.gain.setValueAtTime(0.12, t0 + dt);
    gain.gain.exponentialRampToValueAtTime(0.0001, t0 + dt + 0.18);
    osc.connect(gain).connect(ctx.destination);
    osc.start(t0 + dt); osc.stop(t0 + dt + 0.2);
  }
}

function unlockAudio() {
  if (!state.audio && window.AudioContext) state.audio = new AudioContext();
  if (state.audio && state.audio.state === "suspended") state.audio.resume();
}

function renderAlarms(alarms) {
  const list = Array.isArray(alarms) ? alarms : [];
  const ids = new Set(list.map((a) => a.id));
  if (list.some((a) => a.severity === "critical" && !state.alarmIds.has(a.id))) beep();
  state.alarmIds = ids;
  const ul = $("#alarms");
  ul.innerHTML = "";
  for (const a of list) {
    const li = document.createElement("li");
    li.className = a.severity === "critical" ? "critical" : "warning";
    li.dataset.alarm = a.id;
    li.innerHTML = `<span class="sev"></span><span class="text"></span><span class="since"></span>`;
    li.querySelector(".sev").textContent = a.severity || "warning";
    li.querySelector(".text").textContent = a.text || a.id;
    li.querySelector(".since").textContent = missing(a.since_s) ? "" : `since ${fmt(a.since_s, 1)} s`;
    ul.appendChild(li);
  }
}

// --- connection: "console disconnected" within 2 s of losing the server --------------------------

function setDisconnected(lost) {
  if (lost === state.disconnected) return;
  state.disconnected = lost;
  document.body.classList.toggle("disconnected", lost);
  const banner = $("#conn-banner");
  banner.hidden = !lost;
  if (lost) {
    banner.dataset.since = String(Date.now());
    $("#conn-since").textContent = new Date(state.lastMessageAt || Date.now()).toLocaleTimeString();
    setText("#link", "console lost", "dot live lost");
  }
}

async function probe() {
  // the WebSocket is closed or silent: is the server still there? (a REST status keeps the page live)
  if (state.probing) return;
  state.probing = true;
  try {
    const s = await api("GET", "/api/status", undefined, { timeoutMs: PROBE_TIMEOUT_MS });
    state.lastMessageAt = Date.now();
    setDisconnected(false);
    renderStatus(s);
  } catch (_) {
    setDisconnected(true);
  } finally {
    state.probing = false;
  }
}

function watchLink() {
  const open = state.ws && state.ws.readyState === WebSocket.OPEN;
  if (!open || Date.now() - state.lastMessageAt > HEARTBEAT_MS) probe();
}

function addEvents(events) {
  const log = $("#event-log");
  const pane = $("#tab-log");
  const atBottom = pane.scrollTop + pane.clientHeight >= pane.scrollHeight - 4;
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
  if (atBottom) pane.scrollTop = pane.scrollHeight;
  // the Mission tab shows the newest few, so the log need not be open while flying
  const recent = $("#recent-events");
  recent.replaceChildren(...[...log.children].slice(-RECENT_EVENTS).map((li) => li.cloneNode(true)));
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/events?since=${state.lastSeq + 1}`);
  state.ws = ws;
  ws.onmessage = (m) => {
    state.lastMessageAt = Date.now();
    setDisconnected(false);
    const msg = JSON.parse(m.data);
    if (msg.type === "reset") {
      state.lastSeq = -1; state.estimates = null;
      $("#event-log").innerHTML = "";
      $("#recent-events").innerHTML = "";
      refreshReport();
      loadParams();
      return;
    }
    if (msg.status) renderStatus(msg.status);
    if (msg.events) addEvents(msg.events);
  };
  ws.onclose = () => {
    probe();  // at once: a killed server shows as disconnected now, not at the next heartbeat
    setTimeout(connect, 1000);
  };
}

// --- results (thesis Tables 4.1 and 6.1) ------------------------------------------------------

function stats(values) {
  const v = values.filter((x) => !missing(x));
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
      + `<td class="pos-err">${missing(pe) ? "—" : fmt(100 * pe, 2)}</td>`
      + `<td class="yaw-err">${fmt(ye, 2)}</td><td>${u.readings ?? "—"}</td>`;
    tr.firstChild.textContent = u.name;
    body.appendChild(tr);
    if (!missing(pe)) { pos.push(100 * pe); yaw.push(ye); }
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
  // "no" only once the survey has had its chance: before that a row is pending, not a failure
  const decided = !(state.phase === "idle" || state.phase === "survey" || state.phase === null);
  for (const o of truth) {
    const tr = document.createElement("tr");
    const err = o.center_error_m;
    const cls = o.detected ? "yes" : decided ? "no" : "pending";
    const word = o.detected ? "yes" : decided ? "no" : (state.phase === "survey" ? "not yet" : "—");
    tr.innerHTML = `<td>${o.index}</td><td>${o.kind}</td><td>${fmt(100 * o.height_m, 1)}</td>`
      + `<td class="${cls}">${word}</td><td>${missing(err) ? "—" : fmt(100 * err, 2)}</td>`;
    body.appendChild(tr);
    if (!missing(err)) errs.push(100 * err);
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
  const walls = ob && !missing(ob.wall_cluster_count) ? `; ${ob.wall_cluster_count} wall-base clusters apart` : "";
  $("#obstacle-summary").textContent = ob && decided
    ? `${ob.detected_count ?? 0} of ${truth.length} detected, ${ob.false_detections ?? 0} false detections${walls}`
    : (truth.length ? `${truth.length} obstacles to find` : "");
}

function successState(key, value, states) {
  // the report's verdict (pending until decidable, fail the moment it fails); a console without
  // success_state gives only booleans, which mean something once the mission has ended
  if (states && states[key]) return states[key];
  if (FINISHED.has(state.phase)) return value ? "pass" : "fail";
  return "pending";
}

function renderExploration(ex, success, states) {
  const dl = $("#exploration");
  dl.innerHTML = "";
  const rows = ex ? [
    ["coverage", missing(ex.coverage) ? "—" : `${fmt(100 * ex.coverage, 1)}%`],
    ["map IoU", fmt(ex.map_iou, 3)], ["t90", seconds(ex.t90_s)], ["time", seconds(ex.time_s)],
    ["path length", missing(ex.path_length_m) ? "—" : `${fmt(ex.path_length_m, 2)} m`], ["overlap", fmt(ex.overlap, 2)],
    ["collisions", ex.collisions ?? "—"], ["hole falls", ex.hole_falls ?? "—"],
    ["map wall error", missing(ex.map_wall_error_m) ? "—" : `${fmt(100 * ex.map_wall_error_m, 1)} cm`],
  ] : [["exploration", "not started"]];
  for (const [k, v] of rows) {
    const dt = document.createElement("dt"); dt.textContent = k;
    const dd = document.createElement("dd"); dd.textContent = v;
    dl.append(dt, dd);
  }
  const ul = $("#success");
  ul.innerHTML = "";
  const keys = Object.keys(states || success || {});
  for (const k of keys) {
    const st = successState(k, (success || {})[k], states);
    const li = document.createElement("li");
    li.className = st;
    li.dataset.criterion = k;
    li.textContent = `${k.replaceAll("_", " ")} ${st === "pass" ? "✓" : st === "fail" ? "✗" : "…"}`;
    li.title = st;
    ul.appendChild(li);
  }
  if (!keys.length) ul.innerHTML = `<li class="pending">— no report yet</li>`;
  const all = keys.includes("all") ? successState("all", (success || {}).all, states) : "";
  const badge = $("#results-badge");
  badge.className = `badge ${all}`;
  badge.textContent = all && all !== "pending" ? " " : "";
  badge.title = all ? `all criteria: ${all}` : "";
}

let reportBusy = false;
async function refreshReport() {
  if (reportBusy) return;
  reportBusy = true;
  const shown = $("#report-error");
  try {
    const r = await api("GET", "/api/report");
    shown.hidden = true;
    const ugvs = (r.localization && r.localization.ugvs) || null;
    state.estimates = ugvs;
    if (ugvs) renderUgvRows(ugvs, true);
    renderObstacles(r.obstacles || null);
    renderExploration(r.exploration || null, r.success || null, r.success_state || null);
  } catch (e) {
    // never swallowed: a 500 or a 409 is said, and what was shown before stays
    shown.hidden = false;
    shown.textContent = `report unavailable: ${e.message}`;
  } finally {
    reportBusy = false;
  }
}

// --- parameters: typed values stay until Apply or Cancel ----------------------------------------

function paramInput(d) {
  const label = document.createElement("label");
  label.title = [d.doc, d.choices ? `one of ${d.choices.join(", ")}` : (d.min !== null && d.max !== null ? `[${d.min}, ${d.max}] ${d.unit}` : "")]
    .filter(Boolean).join("; ");
  const text = document.createElement("span");
  text.innerHTML = `<span class="key"></span> <span class="unit"></span>`;
  text.querySelector(".key").textContent = d.key.replace(/_m$/, "").replaceAll("_", " ");
  text.querySelector(".unit").textContent = d.unit ? `[${d.unit}]` : "";
  let input;
  if (d.choices) {
    input = document.createElement("select");
    for (const c of d.choices) {
      const o = document.createElement("option");
      o.value = o.textContent = c;
      input.appendChild(o);
    }
  } else {
    input = document.createElement("input");
    input.type = d.type === "str" ? "text" : "number";
    if (d.type === "int") input.step = "1";
    else if (d.type === "float") input.step = "any";
    if (d.min !== null && d.type !== "str") input.min = d.min;
    if (d.max !== null && d.type !== "str") input.max = d.max;
  }
  input.name = d.key;
  input.dataset.type = d.type;
  input.addEventListener("input", () => markDirty(input));
  input.addEventListener("change", () => markDirty(input));
  label.append(text, input);
  return label;
}

function buildParamsForm(schema) {
  state.schema = schema;
  const main = $("#params-main"), rest = $("#params-rest");
  main.innerHTML = ""; rest.innerHTML = "";
  const byKey = Object.fromEntries(schema.map((d) => [d.key, d]));
  for (const k of MAIN_PARAMS) if (byKey[k]) main.appendChild(paramInput(byKey[k]));
  for (const d of schema) if (!MAIN_PARAMS.includes(d.key) && (d.type !== "bool")) rest.appendChild(paramInput(d));
  $("#params-more summary").textContent = `More thresholds (${rest.children.length})`;
}

const paramInputs = () => [...$("#params-form").querySelectorAll("input, select")];

function parseInput(input) {
  const t = input.dataset.type;
  if (t === "int") { const v = Number(input.value); return Number.isInteger(v) && input.value.trim() !== "" ? v : input.value; }
  if (t === "float") { const v = parseFloat(input.value); return Number.isNaN(v) ? input.value : v; }
  return input.value;
}

function markDirty(input) {
  const dirty = String(parseInput(input)) !== String(state.inForce[input.name]);
  input.classList.toggle("dirty", dirty);
  input.classList.remove("invalid");
  updateParamButtons();
}

function updateParamButtons() {
  const n = paramInputs().filter((i) => i.classList.contains("dirty")).length;
  $("#btn-apply").disabled = n === 0;
  $("#btn-cancel").disabled = n === 0;
  $("#params-state").textContent = n ? `(${n} typed, not applied)` : "(in force)";
}

function showInForce(values, { all = false } = {}) {
  // the values in force, except where the operator has typed one: that stays until Apply or Cancel
  state.inForce = values;
  for (const input of paramInputs()) {
    if (all || !input.classList.contains("dirty")) {
      if (values[input.name] !== undefined) input.value = values[input.name];
      input.classList.remove("dirty", "invalid");
    } else {
      markDirty(input);  // still different from the value in force?
    }
  }
  updateParamButtons();
}

async function loadParams() {
  try {
    const p = await api("GET", "/api/params");
    showInForce(p.obstacles);
  } catch (e) { say(`parameters: ${e.message}`, true); }
}

async function submitParams(ev) {
  ev.preventDefault();
  const changes = {};
  for (const input of paramInputs()) if (input.classList.contains("dirty")) changes[input.name] = parseInput(input);
  if (!Object.keys(changes).length) return;
  try {
    const p = await api("PATCH", "/api/params", { obstacles: changes });
    say(`applied: ${Object.entries(changes).map(([k, v]) => `${k} = ${v}`).join(", ")}`);
    showInForce(p.obstacles, { all: true });
  } catch (e) {
    say(`rejected: ${e.message}`, true);  // the server changed nothing; the typed values stay
    const key = e.data && e.data.detail && e.data.detail.key;
    if (key) {
      const name = String(key).split(".").pop();
      const input = $("#params-form").querySelector(`[name="${name}"]`);
      if (input) input.classList.add("invalid");
    }
  }
}

function cancelParams() {
  showInForce(state.inForce, { all: true });
  say("typed values dropped: the form shows the values in force");
}

function fillLoaded() {
  if (!state.loaded) return;
  for (const input of paramInputs()) {
    const v = state.loaded.obstacles[input.name];
    if (v !== undefined) { input.value = v; markDirty(input); }
  }
  say(`the values of "${state.loaded.source}" are filled in: Apply to apply them`);
}

// --- parameter sets (QGroundControl's save/load of tuning values) --------------------------------

async function loadSets() {
  let data;
  try { data = await api("GET", "/api/params/sets"); } catch (e) { say(`parameter sets: ${e.message}`, true); return; }
  state.loaded = data.loaded;
  $("#loaded-source").textContent = `(loaded: ${data.loaded.source})`;
  const ul = $("#param-sets");
  ul.innerHTML = "";
  for (const s of data.sets) {
    const li = document.createElement("li");
    li.dataset.set = s.name;
    li.innerHTML = `<span class="name"></span><span class="when"></span><button class="load">Load</button><button class="delete">Delete</button>`;
    li.querySelector(".name").textContent = s.name;
    li.querySelector(".when").textContent = `${s.saved_at.replace("T", " ").replace("+00:00", " UTC")}${s.scenario ? ` · ${s.scenario}` : ""}`;
    li.querySelector(".load").addEventListener("click", async () => {
      const typed = paramInputs().some((i) => i.classList.contains("dirty"));
      if (typed && !confirmed(`Load "${s.name}"? The values typed and not applied are dropped.`)) return;
      const p = await act("POST", `/api/params/sets/${encodeURIComponent(s.name)}/load`, {}, `parameter set "${s.name}" loaded and applied`);
      if (p) { showInForce(p.obstacles, { all: true }); loadSets(); }
    });
    li.querySelector(".delete").addEventListener("click", async () => {
      if (!confirmed(`Delete the parameter set "${s.name}"?`)) return;
      if (await act("DELETE", `/api/params/sets/${encodeURIComponent(s.name)}`, {})) loadSets();
    });
    ul.appendChild(li);
  }
  if (!data.sets.length) ul.innerHTML = `<li class="empty">no saved sets</li>`;
}

async function saveSet() {
  const name = $("#set-name").value.trim();
  if (!name) { say("name the parameter set first", true); $("#set-name").focus(); return; }
  if (paramInputs().some((i) => i.classList.contains("dirty"))) say("note: the set holds the values in force, not those typed", false);
  if (await act("PUT", `/api/params/sets/${encodeURIComponent(name)}`, {}, `parameter set "${name}" saved`)) {
    $("#set-name").value = "";
    loadSets();
  }
}

// --- 3D view ---------------------------------------------------------------------------------

// On loopback the 3D view is loaded from the other name of this machine (127.0.0.1 <-> localhost):
// another site, so Site Isolation gives it a renderer process of its own. Same-site, its WebGL ran
// on this page's thread: software-rendered it held that thread ~90 % of the time, and the stop
// button, the link watch and the "console disconnected" banner waited behind it (up to 17 s).
function siblingHost(hostname) {
  if (hostname === "127.0.0.1") return "localhost";
  if (hostname === "localhost") return "127.0.0.1";
  return hostname;
}

// viser itself answers only this server's proxy; the proxy's path carries this session's view
// ticket, since no cookie of this site goes to the other name
async function openView(ticketPath) {
  try {
    const { path } = await api("GET", ticketPath);
    $("#viser").src = `${location.protocol}//${siblingHost(location.hostname)}${location.port ? ":" + location.port : ""}${path}`;
  } catch (e) { say(`3D view: ${e.message}`, true); }
}

// --- layout: tabs, the collapsible panel, keyboard shortcuts -----------------------------------

function showTab(name) {
  for (const t of TABS) {
    $(`#tab-${t}`).hidden = t !== name;
    $(`.tabs [data-tab="${t}"]`).setAttribute("aria-selected", String(t === name));
  }
  localStorage.setItem("uavexp-tab", name);
  if (name === "tuning") loadSets();
}

function setPanel(shown) {
  document.body.classList.toggle("panel-hidden", !shown);
  $("#btn-panel").textContent = shown ? "Panel ⟩" : "⟨ Panel";
  $("#btn-panel").setAttribute("aria-expanded", String(shown));
  localStorage.setItem("uavexp-panel", shown ? "shown" : "hidden");
}

function typing(target) {
  return target instanceof HTMLElement && (target.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(target.tagName));
}

function onKey(ev) {
  if (ev.ctrlKey || ev.metaKey || ev.altKey || typing(ev.target)) return;
  const help = $("#help");
  if (ev.key === " " || ev.code === "Space") {
    ev.preventDefault();  // no page scroll, no click on a focused button: the stop alone
    act("POST", "/api/estop", {}, "EMERGENCY STOP engaged (Space)");
  } else if (ev.key === "h" || ev.key === "H") {
    act("POST", "/api/uav/hold", {});  // the vehicle's answer is said
  } else if (ev.key === "p" || ev.key === "P") {
    setPanel(document.body.classList.contains("panel-hidden"));
  } else if (ev.key >= "1" && ev.key <= String(TABS.length)) {
    setPanel(true);
    showTab(TABS[Number(ev.key) - 1]);
  } else if (ev.key === "?") {
    if (!help.open) help.showModal();
  } else {
    return;
  }
  ev.preventDefault();
}

// --- start -----------------------------------------------------------------------------------

async function init() {
  // controls first, so a click never lands on a button without its action
  const sel = $("#scenario");
  sel.addEventListener("change", async () => {
    const wanted = sel.value;  // the status may set the selector back meanwhile
    const r = confirmed(`Load scenario ${wanted}? This mission ends; its report and recording stay downloadable under "previous mission".`)
      ? await act("POST", "/api/scenario", { name: wanted }) : null;
    if (!r) sel.value = (await api("GET", "/api/scenarios")).current;
    loadParams();
  });
  $("#btn-survey").addEventListener("click", async () => {
    if (!confirmed("Launch the survey flight? The UAV arms and takes off.")) return;
    try {
      const r = await api("POST", "/api/survey", {});
      say(r.message || "survey launched");
    } catch (e) {
      say(e.status === 409 ? `launch refused: ${e.message.replace(/^409: /, "")}` : e.message, true);
      $("#preflight").classList.toggle("refused", e.status === 409);
    }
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
  $("#btn-hold").addEventListener("click", () => act("POST", "/api/uav/hold", {}));
  $("#btn-return").addEventListener("click", () => {
    if (confirmed("Return the UAV to its take-off point and land?")) act("POST", "/api/uav/return", {});
  });
  $("#btn-land").addEventListener("click", () => {
    if (confirmed("Land the UAV where it is?")) act("POST", "/api/uav/land", {});
  });
  document.querySelectorAll("#speed button").forEach((b) =>
    b.addEventListener("click", () => act("PUT", "/api/speed", { speed: Number(b.dataset.speed) }, `speed ${b.textContent}`)));
  $("#params-form").addEventListener("submit", submitParams);
  $("#btn-cancel").addEventListener("click", cancelParams);
  $("#btn-loaded").addEventListener("click", fillLoaded);
  $("#btn-set-save").addEventListener("click", saveSet);
  $("#set-name").addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); saveSet(); } });
  document.querySelectorAll(".tabs button").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab)));
  $("#btn-panel").addEventListener("click", () => setPanel(document.body.classList.contains("panel-hidden")));
  $("#btn-help").addEventListener("click", () => $("#help").showModal());
  document.addEventListener("keydown", onKey);
  // a focused button is clicked by Space on keyup: that key is the stop's alone
  document.addEventListener("keyup", (ev) => { if (ev.code === "Space" && !typing(ev.target)) ev.preventDefault(); });
  for (const ev of ["pointerdown", "keydown"]) document.addEventListener(ev, unlockAudio, { capture: true });
  showTab(TABS.includes(localStorage.getItem("uavexp-tab")) ? localStorage.getItem("uavexp-tab") : "mission");
  setPanel(localStorage.getItem("uavexp-panel") !== "hidden");

  const health = await api("GET", "/api/health");
  for (const w of health.warnings || []) {
    const b = document.createElement("div");
    b.className = "banner warning"; b.setAttribute("role", "alert"); b.textContent = w;
    $("#banners").prepend(b);
  }
  if (health.viser_path) openView(health.viser_path);
  const sc = await api("GET", "/api/scenarios");
  for (const name of sc.available) {
    const o = document.createElement("option");
    o.value = o.textContent = name;
    sel.appendChild(o);
  }
  sel.value = sc.current;
  buildParamsForm((await api("GET", "/api/params/schema")).obstacles || []);
  await loadParams();
  await loadSets();
  await refreshReport();
  state.lastMessageAt = Date.now();
  connect();
  setInterval(watchLink, 250);
  setInterval(() => { if (RUNNING.has(state.phase)) refreshReport(); }, 2000);
  setInterval(() => { if (!state.disconnected) loadParams(); }, PARAMS_PERIOD_MS);
  document.body.dataset.ready = "1";
}

init().catch((e) => say(`console failed to start: ${e.message}`, true));
