// Operator page: live status over WS /api/events, actions over REST, results from /api/report.
// Every field the server may not send yet shows "—": the page works against any console version.
"use strict";

const $ = (sel) => document.querySelector(sel);
const state = {
  phase: null, lastSeq: -1,
  lastMessageAt: 0, ws: null, disconnected: false, probing: false, alarmIds: new Set(), audio: null,
  inForce: {}, schema: [], loaded: null, status: null,
  instanceId: null,  // GET /api/health's: a new one in the events' hello means the server restarted
  viewPath: null, viewOrigin: null,  // the 3D view: where its ticket comes from, the origin it is framed from
};
const RUNNING = new Set(["survey", "exploration"]);
const FINISHED = new Set(["done", "aborted", "failed"]);
const HEARTBEAT_MS = 1000;  // the status arrives at 4 Hz: 1 s without one is a missed heartbeat
const PROBE_TIMEOUT_MS = 800;  // then GET /api/status must answer within this, or the console is lost
const PARAMS_PERIOD_MS = 5000;
const MAIN_PARAMS = ["mode", "plane_threshold_m", "voxel_m", "dbscan_eps_m", "dbscan_min_points", "min_cluster_points"];
const RECENT_EVENTS = 6;
const MESSAGE_MS = 8000, ERROR_MESSAGE_MS = 15000;  // what the page says expires, an error later
// the emergency stop: each try has this long to be answered, then it is tried again every
// ESTOP_RETRY_MS for ESTOP_RETRY_FOR_MS; the page says loudly, beside the button, while it is not sent
const ESTOP_TRY_MS = 1500, ESTOP_RETRY_MS = 500, ESTOP_RETRY_FOR_MS = 15000;
const TABS = ["mission", "tuning", "results", "camera", "log"];
const missing = (v) => v === null || v === undefined || Number.isNaN(v);
const fmt = (v, d = 1) => missing(v) ? "—"
  : (Math.abs(v) < 0.5 * 10 ** -d ? 0 : Number(v)).toFixed(d);  // no "-0.00"
const seconds = (v) => (missing(v) ? "—" : `${fmt(v, 1)} s`);

// One time base on the page: mission time, from the launch (T+), as the status bar's Mission
// counts. Events, captions and alarms carry the world's clock (from the scenario's load); before
// any launch they read "pre-launch", the clock said beside it.
function missionT(t) {
  if (missing(t)) return "—";
  const launch = (state.status || {}).launch_t_s;
  if (missing(launch)) return "pre-launch";
  const dt = t - launch;
  return `T${dt < 0 ? "−" : "+"}${fmt(Math.abs(dt), 1)} s`;
}
const utc = (wall) => (missing(wall) ? "" : `${new Date(wall * 1000).toISOString().slice(11, 19)} UTC`);

// --- REST ----------------------------------------------------------------------------------

async function api(method, path, body, { timeoutMs, loginOnExpiry = true } = {}) {
  // the session cookie (HttpOnly, from the printed /?token= URL or the login form) goes with every
  // request: no token is ever in this page
  const headers = { "Content-Type": "application/json" };
  const opts = { method, headers, body: body === undefined ? undefined : JSON.stringify(body) };
  if (timeoutMs) opts.signal = AbortSignal.timeout(timeoutMs);
  const res = await fetch(path, opts);
  let data = null;
  try { data = await res.json(); } catch (_) { /* empty body */ }
  if (!res.ok) {
    if (res.status === 401 && loginOnExpiry) location.assign("/login?expired=1");  // the session ended: log in again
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

const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

let sayTimer = null;
function say(text, isError = false) {
  // a message expires: an old refusal never stays beside a later success, and any new message replaces it
  const m = $("#message");
  m.textContent = text;
  m.classList.toggle("error", isError);
  clearTimeout(sayTimer);
  sayTimer = setTimeout(() => { m.textContent = ""; m.classList.remove("error"); $("#preflight").classList.remove("refused"); },
    isError ? ERROR_MESSAGE_MS : MESSAGE_MS);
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

// --- guided UAV commands: the vehicle's answer is said when it comes -----------------------------
// The server waits a little for it (PX4 answers in ms); an answer later than that (a slow simulated
// clock, retries) comes as a guided_answer event with the command's ticket, and is said then.
// The event may also reach the page before the request's own answer: the newest are kept for that.
const guidedPending = new Map(), guidedAnswers = new Map();  // ticket -> action; ticket -> event
const GUIDED_KEPT = 32;

async function guided(action) {
  const r = await act("POST", `/api/uav/${action}`, {});
  if (r && !missing(r.ticket) && r.answer === null) {
    guidedPending.set(r.ticket, action);
    if (guidedAnswers.has(r.ticket)) guidedSay(r.ticket, guidedAnswers.get(r.ticket));
  }
  return r;
}

function guidedAnswered(e) {
  const m = e.source === "uav_link" && e.message.match(/^guided_answer \(ticket=(\d+), answer=(.*)\)$/);
  if (!m) return;
  const ticket = Number(m[1]);
  guidedAnswers.set(ticket, { ...e, answer: m[2] });
  if (guidedAnswers.size > GUIDED_KEPT) guidedAnswers.delete(guidedAnswers.keys().next().value);
  if (guidedPending.has(ticket)) guidedSay(ticket, guidedAnswers.get(ticket));
}

function guidedSay(ticket, e) {
  const action = guidedPending.get(ticket);
  guidedPending.delete(ticket);
  if (e.answer === "ACCEPTED") say(`UAV ${action} accepted by the vehicle (${missionT(e.t)})`);
  else say(`the vehicle refused ${action}: ${e.answer} (${missionT(e.t)})`, true);
}

// --- buttons busy from the click until the server's answer ----------------------------------------
// A button's own rule (the phase, the e-stop) sets data-off through enable(); busy() holds it
// disabled while its request is out, so a double-click sends one request, whatever the status says.

function enable(button, on) {
  button.dataset.off = on ? "" : "1";
  button.disabled = !on || !!button.dataset.busy;
}

async function busy(button, run) {
  if (button.dataset.busy) return null;  // its request is out already
  button.dataset.busy = "1";
  button.disabled = true;
  try {
    return await run();
  } finally {
    button.dataset.busy = "";
    button.disabled = button.dataset.off === "1";
  }
}

// --- confirmations: in the page, never window.confirm ---------------------------------------------
// What cannot be undone asks first (as QGroundControl does); a stop never waits for a question. The
// question does not block the page: telemetry goes on behind it, Space is still the emergency stop
// and the stop button stays in reach. Confirmed, it stays up ("sending…") until the server answers.

const question = { id: 0, resolve: null, button: null };

function ask(text, { yes = "Confirm", tone = "go" } = {}, button = null) {
  if (question.resolve) question.resolve(false);  // one question at a time: a newer one replaces it
  const id = ++question.id;
  question.button = button;
  $("#confirm-text").textContent = text;
  $("#confirm-state").textContent = "";
  const y = $("#confirm-yes"), n = $("#confirm-no");
  y.textContent = yes; y.className = tone; y.disabled = false; n.disabled = false;
  $("#confirm").hidden = false;
  y.focus({ preventScroll: true });  // Enter confirms; Space stays the emergency stop
  return new Promise((resolve) => { question.resolve = (ok) => { question.resolve = null; resolve(ok ? id : 0); }; });
}

function answer(ok) {
  if (!question.resolve) return;
  question.button = null;
  if (ok) {
    $("#confirm-yes").disabled = true; $("#confirm-no").disabled = true;
    $("#confirm-state").textContent = "sending…";
  } else {
    closeQuestion(question.id);
  }
  question.resolve(ok);
}

function closeQuestion(id) {
  if (id !== question.id) return;  // a newer question is up: it stays
  $("#confirm").hidden = true;
  const box = $("#confirm");
  if (box.contains(document.activeElement)) document.activeElement.blur();  // the keys are the page's again
}

const asking = () => !$("#confirm").hidden;

function withdrawMoot(held) {
  // the emergency stop engaged while a question was open, and made its action one the console
  // refuses (a launch, Reset, a scenario change): taken back rather than left to earn a 409
  const b = question.button;
  if (held && b && question.resolve && b.dataset.off === "1") {
    answer(false);
    say("the question was withdrawn: the emergency stop is engaged", true);
  }
}

// `run` once the operator confirms; `button` disabled from the click until the answer
function confirmThen(button, text, run, opts) {
  return busy(button, async () => {
    const id = await ask(text, opts, button);
    if (!id) return null;
    try { return await run(); } finally { closeQuestion(id); }
  });
}

// --- the emergency stop: sent at once, retried while it is not answered, said loudly if not sent ---

// `press`: the press being sent (null: none). Each try of it carries its id, so a try the console
// answers after the press was applied engages nothing again; a release ends its tries, so a
// press after the release is always sent anew.
const estop = { press: null, tries: 0, shownTimer: null };

function estopState(text, kind) {
  const el = $("#estop-state");
  clearTimeout(estop.shownTimer);
  el.hidden = !text;
  el.textContent = text || "";
  el.className = `estop-state ${kind || ""}`;
  el.dataset.tries = String(estop.tries);
  if (kind === "sent") estop.shownTimer = setTimeout(() => { el.hidden = true; }, MESSAGE_MS);
}

function whyUnsent(e) {
  if (e.name === "TimeoutError" || e.name === "AbortError") return `no answer within ${ESTOP_TRY_MS / 1000} s`;
  if (!e.status) return "the console does not answer";
  return e.message;
}

async function engageEstop(how) {
  if (estop.press) return;  // it is being sent, and retried: another press adds nothing
  const press = `${Date.now().toString(36)}-${Math.random().toString(36).slice(2, 10)}`;
  estop.press = press;
  estop.tries = 0;
  const t0 = Date.now();
  try {
    for (;;) {
      if (estop.press !== press) return null;  // released meanwhile: this press is over
      estop.tries += 1;
      try {
        const r = await api("POST", "/api/estop", { press }, { timeoutMs: ESTOP_TRY_MS, loginOnExpiry: false });
        sessionStorage.removeItem("uavexp-estop-unsent");
        if (estop.press !== press) return r;  // released meanwhile: nothing to say of a press that is over
        if (estop.tries > 1) estopState(`EMERGENCY STOP ENGAGED (sent on try ${estop.tries})`, "sent");
        else estopState("", "");
        say(`EMERGENCY STOP engaged${how ? ` (${how})` : ""}`);
        return r;
      } catch (e) {
        if (estop.press !== press) return null;
        sessionStorage.setItem("uavexp-estop-unsent", String(t0));  // the login page says so too
        if (e.status === 401) {
          estopState("E-STOP NOT SENT: this browser's session ended (the console restarted?). Log in again and stop.", "unsent");
          return null;
        }
        if (e.status && e.status < 500) {  // the console answered, and refused: trying again changes nothing
          estopState(`E-STOP NOT SENT: ${e.message}`, "unsent");
          return null;
        }
        const waited = Date.now() - t0;
        if (waited >= ESTOP_RETRY_FOR_MS) {
          estopState(`E-STOP NOT SENT: ${whyUnsent(e)} after ${estop.tries} tries in ${Math.round(waited / 1000)} s. `
            + "Stop the vehicles another way; press again to retry.", "unsent");
          return null;
        }
        // not confirmed: perhaps never sent, perhaps its answer lost (the stop holds either way)
        estopState(`E-STOP NOT CONFIRMED: ${whyUnsent(e)}. Sending it again (try ${estop.tries + 1})…`, "unsent");
        await sleep(ESTOP_RETRY_MS);
      }
    }
  } finally {
    if (estop.press === press) estop.press = null;
  }
}

// --- status bar and controls ------------------------------------------------------------------

function setText(sel, text, cls) {
  const el = $(sel);
  el.textContent = text;
  if (cls !== undefined) el.className = cls;
}

function renderStatus(s) {
  const relaunched = (state.status || {}).launch_t_s !== s.launch_t_s;
  state.status = s;
  if (relaunched) { renderLog(); renderRecent(); }  // every time in them counts from the new launch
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
  setText("#mission-time", missing(s.mission_time_s) ? "—" : `T+${fmt(s.mission_time_s, 1)} s`);
  // the speed asked for, and beside it the one this machine achieves (a loaded CI runs 20x at ~3x)
  const achieved = s.achieved_speed, running = RUNNING.has(phase);
  const slow = running && achieved > 0 && achieved < 0.8 * s.speed;
  setText("#speed-achieved", `${fmt(s.speed, 0)}x` + (running && !missing(achieved) ? ` · ${fmt(achieved, 1)}x` : ""),
    slow ? "live warn" : "live");
  $("#obstacle-count").textContent = s.obstacle_count ?? "—";
  $("#wall-count").textContent = missing(s.wall_cluster_count) ? "" : `+ ${s.wall_cluster_count} wall`;
  $("#last-error").textContent = s.last_error || "";
  renderProgress(s);
  const timers = s.timers || {};
  $("#timer-survey").textContent = seconds(timers.survey_s);
  $("#timer-exploration").textContent = seconds(timers.exploration_s);

  // under the emergency stop the console refuses a launch, Reset and a scenario change until the
  // release: offered, they would only answer 409
  const held = !!s.estop;
  const heldWhy = held ? "refused under the emergency stop: release it first" : "";
  enable($("#btn-survey"), phase === "idle" && !held);
  // Resume only when it can succeed (resume_available); an older console says survey_interrupted
  const resumable = s.resume_available ?? u.survey_interrupted;
  $("#btn-resume").hidden = !resumable;
  enable($("#btn-resume"), !!resumable);
  const swap = !!(s.battery_plan && s.battery_plan.waiting_swap);
  $("#btn-swap").hidden = !swap;
  enable($("#btn-swap"), swap && !held);
  renderBatteryPlan(s.battery_plan);
  enable($("#btn-explore"), phase === "map_initialised" && !held);
  enable($("#btn-abort"), running);
  enable($("#btn-reset"), !held);
  for (const b of ["#btn-survey", "#btn-explore", "#btn-reset", "#scenario"]) $(b).title = heldWhy;
  const flying = !!u.armed && String(u.landed_state || "").indexOf("ON_GROUND") < 0;
  for (const b of ["#btn-hold", "#btn-return", "#btn-land"]) enable($(b), flying);
  $("#btn-estop").hidden = held;
  $("#btn-release").hidden = !held;
  enable($("#btn-release"), held);
  document.body.classList.toggle("estopped", held);
  $("#previous-downloads").hidden = !s.previous_mission;
  $("#previous-name").textContent = s.previous_mission || "";
  const sel = $("#scenario");
  enable(sel, !running && !held);
  // a scenario loaded anywhere (another page, the API) shows here too, unless this one is mid-choice
  if (s.scenario && sel.value !== s.scenario && document.activeElement !== sel && !sel.dataset.busy
      && [...sel.options].some((o) => o.value === s.scenario)) sel.value = s.scenario;
  document.querySelectorAll("#speed button").forEach((b) => b.classList.toggle("active", Number(b.dataset.speed) === Number(s.speed)));
  withdrawMoot(held);
  renderPreflight(s.preflight, phase === "idle" || !!resumable);
  renderAlarms(s.alarms);
  if (phase !== state.phase) {
    state.phase = phase;
    refreshReport();
    loadRecordings();
  }
  if (!state.estimates) renderUgvRows(s.ugvs || [], null);
}

function renderBatteryPlan(b) {
  // the sorties the survey takes (each flown one with its measured time) and what would make it fit
  $("#battery-plan").hidden = !b || (b.sorties || []).length < 2 && !(b.hints || []).length;
  if (!b) return;
  const need = missing(b.swap_needed_pct) ? "" : `: swap the battery (the next sortie needs ${fmt(b.swap_needed_pct, 0)} %)`;
  $("#battery-plan-head").textContent = (b.waiting_swap ? `landed after sortie ${b.sortie}${need}` : "")
    || (missing(b.drain_pct_s) ? "" : `drain ${fmt(b.drain_pct_s, 3)} %/s, ${b.drain_source}`);
  const ol = $("#sorties");
  ol.innerHTML = "";
  for (const x of b.sorties || []) {
    const li = document.createElement("li");
    const lanes = x.lanes.length === 1 ? `lane ${x.lanes[0]}` : `lanes ${x.lanes[0]}–${x.lanes[x.lanes.length - 1]}`;
    li.textContent = `${x.number}: ${lanes}, ${seconds(x.planned_s)} planned`
      + (missing(x.flown_s) ? (missing(x.started_s) ? "" : " (flying)") : `, ${seconds(x.flown_s)} flown`)
      + (missing(x.battery_end_pct) ? "" : `, landed at ${fmt(x.battery_end_pct, 0)} %`);
    if (b.sortie === x.number) li.className = "current";
    ol.appendChild(li);
  }
  const hints = b.hints || [];
  $("#fit-hints-head").hidden = !hints.length;
  const ul = $("#fit-hints");
  ul.innerHTML = "";
  for (const h of hints) {
    const li = document.createElement("li");
    li.textContent = h;
    ul.appendChild(li);
  }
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
    li.querySelector(".since").textContent = missing(a.since_s) ? "" : `since ${missionT(a.since_s)}`;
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

// --- the event log: every event kept (up to LOG_KEPT), shown filtered, readable ---------------------

const LOG_KEPT = 5000, LOG_SHOWN = 1000;
const LEVELS = { debug: 0, info: 1, warning: 2, error: 3 };
const logEvents = [];

function pyValue(text) {
  // a Python repr ({'obstacles': {'voxel_m': 0.01}}, True, None, tuples) as JSON, or undefined
  try {
    return JSON.parse(text.replace(/'/g, '"').replace(/\(/g, "[").replace(/\)/g, "]")
      .replace(/\bTrue\b/g, "true").replace(/\bFalse\b/g, "false").replace(/\bNone\b/g, "null"));
  } catch { return undefined; }
}

function readableValue(v) {
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : String(Number(v.toPrecision(4)));
  if (Array.isArray(v)) return v.map(readableValue).join(" → ");
  if (v === null) return "none";
  return String(v);
}

function flatten(obj, prefix = "") {
  // {'obstacles': {'voxel_m': 0.01}} -> ["obstacles.voxel_m = 0.01"]: the names the Tuning tab and the API use
  return Object.entries(obj).flatMap(([k, v]) => (v && typeof v === "object" && !Array.isArray(v))
    ? flatten(v, `${prefix}${k}.`) : [`${prefix}${k} = ${readableValue(v)}`]);
}

function readable(message) {
  // raw `key=value` lists and dict syntax as text a person reads; the raw text stays in the title
  let m = String(message);
  m = m.replace(/\{[^{}]*(\{[^{}]*\}[^{}]*)*\}/g, (dict) => {
    const v = pyValue(dict);
    return v && typeof v === "object" && !Array.isArray(v) ? flatten(v).join(", ") : dict;
  });
  // a link event: `survey_paused (lane=2, waypoint=5)` -> `survey paused: lane 2, waypoint 5`
  const ev = m.match(/^([a-z][a-z0-9]*(?:_[a-z0-9]+)+)$/) || m.match(/^([a-z][a-z0-9_]*) \(([a-z_]+=.*)\)$/);
  if (ev) {
    const detail = (ev[2] || "").split(/, (?=[a-z_]+=)/).filter(Boolean).map((kv) => {
      const i = kv.indexOf("=");
      if (i < 0) return kv;
      const raw = kv.slice(i + 1), num = Number(raw);
      const [, name, unit] = kv.slice(0, i).match(/^(.*?)(?:_(s|m|deg|pct))?$/);  // down_s=3.2 -> down 3.2 s
      const value = raw !== "" && Number.isFinite(num) ? readableValue(num) : raw.replaceAll("_", " ");
      return `${name.replaceAll("_", " ")} ${value}${unit ? ` ${unit === "pct" ? "%" : unit}` : ""}`;
    });
    const phase = ev[1] === "phase" && (ev[2] || "").match(/^phase=(\w+), previous=(\w+)$/);  // the link's phases
    m = phase ? `link phase ${phase[1]} (was ${phase[2]})`
      : ev[1].replaceAll("_", " ") + (detail.length ? `: ${detail.join(", ")}` : "");
  }
  return m.replace(/\b([a-z][a-z_]*)=(?=\S)/g, (_, k) => `${k.replaceAll("_", " ")} `);  // x=0.5 m -> x 0.5 m
}

function logFilter() {
  return { level: LEVELS[$("#log-level").value] ?? 0, source: $("#log-source").value,
    text: $("#log-search").value.trim().toLowerCase(), newest: $("#log-newest").checked };
}

function logShows(e, f) {
  if ((LEVELS[e.level] ?? 1) < f.level) return false;
  if (f.source && e.source !== f.source) return false;
  return !f.text || `${e.source} ${e.readable} ${e.message}`.toLowerCase().includes(f.text);
}

function logItem(e) {
  const li = document.createElement("li");
  li.className = e.level;
  li.dataset.seq = e.seq;
  li.innerHTML = `<span class="t"></span><span class="src"></span><span class="msg"></span>`;
  li.querySelector(".t").textContent = missionT(e.t);
  // the wall clock, to match other logs of the day, and the world's clock the time is counted on
  li.querySelector(".t").title = `${utc(e.wall_s)} · clock ${fmt(e.t, 1)} s`;
  li.querySelector(".src").textContent = e.source;
  li.querySelector(".msg").textContent = e.readable;
  if (e.readable !== e.message) li.querySelector(".msg").title = e.message;
  return li;
}

function renderLogCount(shown) {
  $("#log-count").textContent = shown === logEvents.length ? `${shown} events` : `${shown} of ${logEvents.length}`;
}

function renderLog() {
  // the whole list again: a filter, the search or the order changed
  const f = logFilter();
  const shown = logEvents.filter((e) => logShows(e, f));
  const items = shown.slice(-LOG_SHOWN).map(logItem);
  if (f.newest) items.reverse();
  $("#event-log").replaceChildren(...items);
  renderLogCount(shown.length);
  const pane = $("#tab-log");
  pane.scrollTop = f.newest ? 0 : pane.scrollHeight;
}

function clearLog() {
  guidedPending.clear();  // tickets of the server that is gone
  guidedAnswers.clear();
  logEvents.length = 0;
  $("#event-log").innerHTML = "";
  $("#recent-events").innerHTML = "";
  const src = $("#log-source");
  for (const o of [...src.options]) if (o.value && o.value !== src.value) o.remove();
  renderLogCount(0);
}

function addEvents(events) {
  const log = $("#event-log");
  const pane = $("#tab-log");
  const f = logFilter();
  const atEnd = f.newest ? pane.scrollTop <= 4 : pane.scrollTop + pane.clientHeight >= pane.scrollHeight - 4;
  const sources = new Set([...$("#log-source").options].map((o) => o.value));
  let added = 0;
  for (const e of events) {
    if (e.seq <= state.lastSeq) continue;
    state.lastSeq = e.seq;
    const item = { ...e, readable: readable(e.message) };
    logEvents.push(item);
    guidedAnswered(e);
    added++;
    if (!sources.has(e.source)) {
      sources.add(e.source);
      const o = document.createElement("option");
      o.value = o.textContent = e.source;
      $("#log-source").appendChild(o);
    }
    if (!logShows(item, f)) continue;
    if (f.newest) log.prepend(logItem(item)); else log.appendChild(logItem(item));
  }
  if (!added) return;
  if (logEvents.length > LOG_KEPT) logEvents.splice(0, logEvents.length - LOG_KEPT);
  while (log.children.length > LOG_SHOWN) log.removeChild(f.newest ? log.lastChild : log.firstChild);
  renderLogCount(logEvents.filter((e) => logShows(e, f)).length);
  if (atEnd) pane.scrollTop = f.newest ? 0 : pane.scrollHeight;
  renderRecent();
}

function renderRecent() {
  // the Mission tab shows the newest few, whatever the Log tab's filters, so it need not be open while flying
  $("#recent-events").replaceChildren(...logEvents.slice(-RECENT_EVENTS).map(logItem));
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/events?since=${state.lastSeq + 1}`);
  state.ws = ws;
  ws.onmessage = (m) => {
    state.lastMessageAt = Date.now();
    setDisconnected(false);
    const msg = JSON.parse(m.data);
    if (msg.type === "hello" && restarted(msg.instance_id)) {
      // another server: its events count from 0, and this hello gave only those after our old lastSeq
      ws.onclose = null;
      ws.close();
      connect();
      return;
    }
    if (msg.type === "reset") {
      state.lastSeq = -1; state.estimates = null;
      clearLog();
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

// --- a restarted server: another instance id ------------------------------------------------------

function restarted(instanceId) {
  // true when the server answering is not the one this page loaded from (its state is all new)
  if (!instanceId) return false;  // an older console: no instance id to go by
  if (!state.instanceId) { state.instanceId = instanceId; return false; }
  if (instanceId === state.instanceId) return false;
  state.instanceId = instanceId;
  state.lastSeq = -1; state.estimates = null; state.phase = null;
  clearLog();
  $("#preflight").classList.remove("refused");
  say("the console restarted: the log, the scenario and the parameters are the new server's; the 3D view reconnects");
  if (state.viewPath) {
    viewStale("the console restarted: the 3D view shows the old server's scene until it has reconnected…");
    openView(state.viewPath);  // the old server's view ticket is dead: a new one, and the view loaded anew
  }
  reloadConsoleState();
  return true;
}

async function reloadConsoleState() {
  try {
    await loadScenarios();
    buildParamsForm((await api("GET", "/api/params/schema")).obstacles || []);
  } catch (e) { say(`reloading after the restart: ${e.message}`, true); }
  await loadParams();
  await loadSets();
  await refreshReport();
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

// --- past recordings (GET /api/replay/recordings), each downloadable ---------------------------------

const bytes = (n) => (n >= 1e6 ? `${fmt(n / 1e6, 1)} MB` : `${fmt(n / 1e3, 0)} kB`);
async function loadRecordings() {
  let data;
  try { data = await api("GET", "/api/replay/recordings"); } catch (e) { return; }  // an older console: none listed
  const past = (data.recordings || []).filter((r) => r.name !== "current" && r.name !== "previous");
  const ul = $("#past-recordings");
  if (!past.length) { ul.innerHTML = '<li class="label">— none yet (each mission writes one when it ends)</li>'; return; }
  ul.replaceChildren(...past.map((r) => {
    const li = document.createElement("li"), a = document.createElement("a"), size = document.createElement("span");
    a.href = `/api/replay/recordings/${encodeURIComponent(r.name)}`;
    a.download = r.name;
    a.textContent = r.label || r.name;
    a.title = r.name;
    size.className = "size";
    size.textContent = `${bytes(r.size_bytes)}${r.finished ? "" : ", not closed"}`;
    li.append(a, size);
    return li;
  }));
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

// --- progress: each phase its own bar, never running back --------------------------------------

const barMax = { survey: 0, exploration: 0 };  // the page's own guard too: a bar never shrinks within a mission
function renderProgress(s) {
  // an older console sends only `progress` (of the current phase): it then fills the running phase's bar
  const phase = s.phase;
  let sv = s.survey_progress, ex = s.exploration_progress;
  if (sv === undefined && ex === undefined) {
    sv = phase === "survey" ? s.progress : null;
    ex = phase === "exploration" ? s.progress : null;
  }
  if (phase === "idle") { barMax.survey = 0; barMax.exploration = 0; }  // a new mission: new bars
  const bar = (key, value, text) => {
    const known = !missing(value);
    if (known) barMax[key] = Math.max(barMax[key], Math.max(0, Math.min(1, value)));
    const v = known ? barMax[key] : 0;
    $(`#${key}-bar`).style.width = `${(100 * v).toFixed(1)}%`;
    $(`#${key}-text`).textContent = known ? text(v) : `${key} — not started`;
    $(`#${key}-progress`).classList.toggle("idle", !known);
  };
  const lane = !missing(s.survey_lane) && s.survey_lanes ? ` · lane ${s.survey_lane} of ${s.survey_lanes}`
    : (!missing(s.survey_lanes) ? ` · ${s.survey_lanes} lanes` : "");
  bar("survey", sv, (v) => `survey ${(100 * v).toFixed(0)} % of the path flown${v < 1 ? lane : ""}`);
  bar("exploration", ex, (v) => `exploration: ${(100 * v).toFixed(0)} % of the area known`);
  renderRelook(s.relook);
  renderWatch(s.watch);
}

// the watch (uav.watch): its phase and target as the operator reads them, its last reason in the tooltip
const WATCH_PHASE = { off: ["off"], takeoff: ["taking off", "for"], flying: ["flying", "to"], looking: ["looking", "at"],
  waiting: ["waiting in the air"], home: ["flying home"], landed: ["landed"] };
function renderWatch(w) {
  const box = $("#watch");
  box.hidden = !w;
  if (!w) return;
  const [verb, to] = WATCH_PHASE[w.phase] || [w.phase];
  const what = w.target ? `${verb} ${to || "·"} ${w.target}` : verb;
  const anchors = w.reanchors ? ` · ${w.reanchors} re-anchored` : "";
  box.textContent = `watch: ${what} · leg ${w.legs} · fixes ${w.fixes_accepted} accepted, ${w.fixes_rejected} rejected${anchors}`;
  box.title = w.why || "the UAV's watch";
}

// a re-look: its own bar while it flies (never running back, as the console sends it), then what it gave
function renderRelook(r) {
  const box = $("#relook-progress");
  box.hidden = !r;
  if (!r) return;
  const of = `${r.flights} of ${r.max_flights}`;
  let text;
  if (r.active) {
    const lane = !missing(r.lane) && r.lanes ? ` · lane ${r.lane} of ${r.lanes}` : "";
    const who = r.ugvs.map((n, i) => (r.markers && r.markers[i] !== undefined ? `${n} (marker ${r.markers[i]})` : n));
    text = `re-look ${of} for ${who.join(", ")}: ${(100 * (r.progress || 0)).toFixed(0)} %${lane}`;
  } else {
    text = r.refused ? `re-looks ${of}: ${r.refused}` : `re-look ${of} done (${r.ugvs.join(", ")})`;
  }
  $("#relook-bar").style.width = `${(100 * (r.active ? (r.progress || 0) : (r.refused ? 0 : 1))).toFixed(1)}%`;
  $("#relook-text").textContent = text;
  box.title = [r.why, r.refused].filter(Boolean).join("\n") || "re-look";
  box.classList.toggle("idle", !r.active);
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
  input.addEventListener("input", () => markDirty(input, true));
  input.addEventListener("change", () => markDirty(input, true));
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

function markDirty(input, edited = false) {
  // a refused value stays marked (red) until the operator edits that field: the 5 s reload never clears it
  const dirty = String(parseInput(input)) !== String(state.inForce[input.name]);
  input.classList.toggle("dirty", dirty);
  if (edited) { input.classList.remove("invalid"); input.removeAttribute("aria-invalid"); }
  updateParamButtons();
}

function updateParamButtons() {
  const n = paramInputs().filter((i) => i.classList.contains("dirty")).length;
  enable($("#btn-apply"), n > 0);
  enable($("#btn-cancel"), n > 0);
  $("#params-state").textContent = n ? `(${n} typed, not applied)` : "(in force)";
}

function showInForce(values, { all = false } = {}) {
  // the values in force, except where the operator has typed one: that stays until Apply or Cancel
  state.inForce = values;
  for (const input of paramInputs()) {
    if (all || !input.classList.contains("dirty")) {
      if (values[input.name] !== undefined) input.value = values[input.name];
      input.classList.remove("dirty", "invalid");
      input.removeAttribute("aria-invalid");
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
    awaitPreview(p.obstacles);
  } catch (e) {
    say(`rejected: ${e.message}`, true);  // the server changed nothing; the typed values stay
    const key = e.data && e.data.detail && e.data.detail.key;
    if (key) {
      const name = String(key).split(".").pop();
      const input = $("#params-form").querySelector(`[name="${name}"]`);
      if (input) { input.classList.add("invalid"); input.setAttribute("aria-invalid", "true"); }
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

// --- the segmentation layers (GET /api/segmentation) and the preview's way to the 3D view ----------

const SEG_LAYERS = [["ground", "ground", "#5f96eb"], ["kept", "kept clusters", "#fac800"],
  ["too_small", "removed: too small", "#e62828"], ["on_ugv", "removed: on a UGV", "#a046e6"],
  ["above_cap", "removed: above the cap", "#965f2d"]];
const PREVIEW_POLL_MS = 500, PREVIEW_WAIT_MS = 20000;
const seg = { frame: null, wanted: null, since: 0, timer: null, sentAt: null, sentVersion: null };

const missionClock = () => missionT((state.status || {}).sim_time_s);  // now, on the page's one time base

function renderSegmentation(f) {
  const dl = $("#seg-layers");
  if (!f) {
    dl.innerHTML = "<dt>—</dt><dd>no depth frame segmented yet (frames count from half the survey height up)</dd>";
    $("#seg-frame").textContent = "(the depth frame that last fed fusion)";
    return;
  }
  const sizes = f.layers || {};
  dl.replaceChildren(...SEG_LAYERS.flatMap(([key, label, colour]) => {
    const dt = document.createElement("dt"), dd = document.createElement("dd");
    dt.innerHTML = `<span class="swatch"></span>`;
    dt.firstChild.style.background = colour;
    dt.append(label);
    dd.textContent = missing(sizes[key]) ? "—" : `${sizes[key]} pts`;
    dd.dataset.layer = key;
    return [dt, dd];
  }));
  const removed = ["too_small", "on_ugv", "above_cap"].reduce((a, k) => a + (sizes[k] || 0), 0);
  $("#seg-frame").textContent = `(frame ${f.frame_seq}, ${f.preview ? `preview, re-segmented in ${fmt(f.compute_ms, 0)} ms` : "as fused"}; `
    + `${removed} pts removed)`;
}

function samePreviewParams(f, values) {
  // the frame is segmented with the values just applied (those of them the segmentation uses)
  return f && f.params && Object.entries(f.params).every(([k, v]) => values[k] === undefined || String(values[k]) === String(v));
}

async function loadSegmentation() {
  let f = null;
  try { f = await api("GET", "/api/segmentation"); } catch (e) { if (e.status !== 404) return; }
  seg.frame = f;
  renderSegmentation(f);
  const line = $("#seg-preview");
  if (!seg.wanted) return;
  if (!f) { line.textContent = "applied; no depth frame to preview it on yet"; line.className = "summary"; seg.wanted = null; return; }
  if (!samePreviewParams(f, seg.wanted)) {
    if (Date.now() - seg.since > PREVIEW_WAIT_MS) {
      line.textContent = "applied; the preview has not been segmented yet"; line.className = "summary pending"; seg.wanted = null;
    }
    return;
  }
  if (f.view_version === null || f.view_version === undefined) {
    line.textContent = `preview of frame ${f.frame_seq} computed at ${missionClock()} (no 3D view to send it to)`;
    line.className = "summary"; seg.wanted = null; return;
  }
  if (f.view_version >= f.version) {
    // the view is another origin's frame: this page cannot see it drawn, only that the server sent it
    line.textContent = `preview of frame ${f.frame_seq} sent to the 3D view by ${missionClock()}`
      + ` (re-segmented in ${fmt(f.compute_ms, 0)} ms)`;
    line.title = "the 3D view is framed from another origin: the page knows the server sent the layers, not when the browser drew them";
    line.className = "summary"; seg.wanted = null;
  } else if (Date.now() - seg.since > PREVIEW_WAIT_MS) {
    line.textContent = "applied; the 3D view has not been sent the preview yet"; line.className = "summary pending"; seg.wanted = null;
  }
}

function awaitPreview(values) {
  // after an Apply: poll until the re-segmented frame has gone to the 3D view (or give up, saying so)
  seg.wanted = values; seg.since = Date.now();
  const line = $("#seg-preview");
  line.textContent = "applied: re-segmenting the last depth frame…"; line.className = "summary pending";
  clearInterval(seg.timer);
  seg.timer = setInterval(() => { if (!seg.wanted) { clearInterval(seg.timer); return; } loadSegmentation(); }, PREVIEW_POLL_MS);
  loadSegmentation();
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
    const load = async () => {
      const p = await act("POST", `/api/params/sets/${encodeURIComponent(s.name)}/load`, {}, `parameter set "${s.name}" loaded and applied`);
      if (p) { showInForce(p.obstacles, { all: true }); loadSets(); }
      return p;
    };
    li.querySelector(".load").addEventListener("click", (ev) => {
      const typed = paramInputs().some((i) => i.classList.contains("dirty"));
      if (!typed) return busy(ev.currentTarget, load);
      return confirmThen(ev.currentTarget, `Load "${s.name}"? The values typed and not applied are dropped.`, load, { yes: "Load" });
    });
    li.querySelector(".delete").addEventListener("click", (ev) => confirmThen(ev.currentTarget,
      `Delete the parameter set "${s.name}"?`, async () => {
        const r = await act("DELETE", `/api/params/sets/${encodeURIComponent(s.name)}`, {});
        if (r) loadSets();
        return r;
      }, { yes: "Delete", tone: "stop" }));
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
  state.viewPath = ticketPath;
  try {
    const { path } = await api("GET", ticketPath);
    state.viewOrigin = `${location.protocol}//${siblingHost(location.hostname)}${location.port ? ":" + location.port : ""}`;
    $("#viser").src = `${state.viewOrigin}${path}`;
  } catch (e) { say(`3D view: ${e.message}`, true); }
}

// The view's page (app/web/view_proxy.py KEYS_SCRIPT) says when its WebSocket to viser opens and
// closes: what it shows while closed is old, and the page says so over it.
function viewStale(text) {
  const el = $("#view-stale");
  el.textContent = text || "";
  el.hidden = !text;
  $(".view").classList.toggle("stale", !!text);
}

function fromView(ev) {
  // only the 3D view's frame, from the origin it is framed from, may speak to the page
  const frame = $("#viser");
  if (!state.viewOrigin || ev.origin !== state.viewOrigin || ev.source !== frame.contentWindow) return;
  const m = ev.data;
  if (!m || m.uavexp !== 1) return;
  if (m.type === "key" && typeof m.key === "string") {
    shortcut(m.key, m.code, !!m.repeat, "3D view");
  } else if (m.type === "view") {
    $(".view").dataset.link = m.state === "open" ? "open" : "closed";  // the view's link to viser (tests read it)
    if (m.state === "open") viewStale("");
    else viewStale("3D view disconnected: what it shows is old. Reconnecting…");
  }
}

async function loadScenarios() {
  const sel = $("#scenario");
  const sc = await api("GET", "/api/scenarios");
  sel.replaceChildren(...sc.available.map((name) => Object.assign(document.createElement("option"), { value: name, textContent: name })));
  sel.value = sc.current;
}

// --- layout: tabs, the collapsible panel, keyboard shortcuts -----------------------------------

function showTab(name) {
  for (const t of TABS) {
    $(`#tab-${t}`).hidden = t !== name;
    $(`.tabs [data-tab="${t}"]`).setAttribute("aria-selected", String(t === name));
  }
  localStorage.setItem("uavexp-tab", name);
  if (name === "tuning") { loadSets(); loadSegmentation(); }
  if (name === "results") loadRecordings();
}

function setPanel(shown) {
  document.body.classList.toggle("panel-hidden", !shown);
  $("#btn-panel").textContent = shown ? "Panel ⟩" : "⟨ Panel";
  $("#btn-panel").setAttribute("aria-expanded", String(shown));
  localStorage.setItem("uavexp-panel", shown ? "shown" : "hidden");
}

// Fields where a key types: text fields, not a select, a slider, a checkbox or a button. A select
// keeps its letters (they pick an option), but not Space: that is the stop's, wherever the focus is.
const NOT_TEXT = new Set(["button", "checkbox", "radio", "range", "color", "file", "submit", "reset", "image"]);
function typing(target, key) {
  if (!(target instanceof HTMLElement)) return false;
  if (target.isContentEditable || target.tagName === "TEXTAREA") return true;
  if (target.tagName === "INPUT") return !NOT_TEXT.has(target.type);
  if (target.tagName === "SELECT") return key !== " ";
  return false;
}

function onKey(ev) {
  if (ev.key === "Escape" && asking()) { answer(false); ev.preventDefault(); return; }
  if (ev.ctrlKey || ev.metaKey || ev.altKey || typing(ev.target, ev.key)) return;
  // Space: no page scroll, no click on a focused button (nor the confirmation's): the stop alone
  if (shortcut(ev.key, ev.code, ev.repeat, "")) ev.preventDefault();
}

// the page's keys, and those the 3D view forwards (fromView); true when the key was one
function shortcut(key, code, repeat, where) {
  const help = $("#help");
  if (key === " " || code === "Space") {
    if (!repeat) engageEstop(where ? `Space, in the ${where}` : "Space");  // held down: one stop
  } else if (key === "h" || key === "H") {
    if (!repeat) busy($("#btn-hold"), () => guided("hold"));  // the vehicle's answer is said
  } else if (key === "p" || key === "P") {
    setPanel(document.body.classList.contains("panel-hidden"));
  } else if (key >= "1" && key <= String(TABS.length) && key.length === 1) {
    setPanel(true);
    showTab(TABS[Number(key) - 1]);
  } else if (key === "?") {
    if (!help.open) help.showModal();
  } else {
    return false;
  }
  return true;
}

// --- start -----------------------------------------------------------------------------------

async function init() {
  // controls first, so a click never lands on a button without its action
  const sel = $("#scenario");
  sel.addEventListener("change", async () => {
    const wanted = sel.value;  // the status may set the selector back meanwhile
    sel.blur();  // chosen: the keys are the page's again (Space is the stop, not the select's)
    const r = await confirmThen(sel, `Load scenario ${wanted}? This mission ends; its report and recording stay `
      + "downloadable under \"previous mission\".", () => act("POST", "/api/scenario", { name: wanted }), { yes: "Load" });
    if (!r) sel.value = (await api("GET", "/api/scenarios")).current;
    loadParams();
  });
  const button = (sel, text, run, opts) => $(sel).addEventListener("click", (ev) =>
    (text ? confirmThen(ev.currentTarget, text, run, opts) : busy(ev.currentTarget, run)));
  button("#btn-survey", "Launch the survey flight? The UAV arms and takes off.", async () => {
    try {
      const r = await api("POST", "/api/survey", {});
      $("#preflight").classList.remove("refused");  // a success clears the last refusal's marks
      say(r.message || "survey launched");
      return r;
    } catch (e) {
      say(e.status === 409 ? `launch refused: ${e.message.replace(/^409: /, "")}` : e.message, true);
      $("#preflight").classList.toggle("refused", e.status === 409);
      return null;
    }
  }, { yes: "Launch" });
  button("#btn-resume", "Resume the survey? The UAV flies on from where it stopped.",
    () => act("POST", "/api/survey/resume", {}), { yes: "Resume" });
  button("#btn-swap", "Is the battery swapped? The UAV takes off for the next sortie.",
    () => act("POST", "/api/survey/swap", {}), { yes: "Take off" });
  button("#btn-explore", "Start the exploration? Every UGV starts driving.", () => act("POST", "/api/explore", {}),
    { yes: "Start", tone: "blue" });
  button("#btn-abort", null, () => act("POST", "/api/abort", {}));
  $("#btn-estop").addEventListener("click", () => engageEstop(""));
  button("#btn-release", "Release the emergency stop? The vehicles stay at rest until you start anew.",
    () => act("POST", "/api/estop/release", {}).then((r) => {
      if (r) { estop.press = null; estopState("", ""); }  // released: the press's late tries are over
      return r;
    }), { yes: "Release", tone: "warn" });
  button("#btn-reset", "Reset? The mission ends and a new one starts; its report and recording stay downloadable "
    + "under \"previous mission\".", () => act("POST", "/api/reset", {}), { yes: "Reset", tone: "stop" });
  button("#btn-hold", null, () => guided("hold"));
  button("#btn-return", "Return the UAV to its take-off point and land?", () => guided("return"),
    { yes: "Return" });
  button("#btn-land", "Land the UAV where it is?", () => guided("land"), { yes: "Land" });
  $("#confirm-yes").addEventListener("click", () => answer(true));
  $("#confirm-no").addEventListener("click", () => answer(false));
  document.querySelectorAll("#speed button").forEach((b) => b.addEventListener("click", () =>
    busy(b, () => act("PUT", "/api/speed", { speed: Number(b.dataset.speed) }, `speed ${b.textContent}`))));
  $("#params-form").addEventListener("submit", (ev) => { ev.preventDefault(); busy($("#btn-apply"), () => submitParams(ev)); });
  $("#btn-cancel").addEventListener("click", cancelParams);
  for (const id of ["#log-level", "#log-source", "#log-newest"]) $(id).addEventListener("change", renderLog);
  $("#log-search").addEventListener("input", renderLog);
  $("#log-newest").checked = localStorage.getItem("uavexp-log-newest") === "1";
  $("#log-newest").addEventListener("change", () => localStorage.setItem("uavexp-log-newest", $("#log-newest").checked ? "1" : "0"));
  $("#btn-loaded").addEventListener("click", fillLoaded);
  $("#btn-set-save").addEventListener("click", () => busy($("#btn-set-save"), saveSet));
  $("#set-name").addEventListener("keydown", (e) => { if (e.key === "Enter") { e.preventDefault(); busy($("#btn-set-save"), saveSet); } });
  document.querySelectorAll(".tabs button").forEach((b) => b.addEventListener("click", () => showTab(b.dataset.tab)));
  $("#btn-panel").addEventListener("click", () => setPanel(document.body.classList.contains("panel-hidden")));
  $("#btn-help").addEventListener("click", () => $("#help").showModal());
  document.addEventListener("keydown", onKey);
  // a focused button is clicked by Space on keyup: that key is the stop's alone
  document.addEventListener("keyup", (ev) => { if (ev.code === "Space" && !typing(ev.target, " ")) ev.preventDefault(); });
  window.addEventListener("message", fromView);  // the keys pressed in the 3D view, and its link
  $("#estop-state").addEventListener("click", () => { if (!estop.press) estopState("", ""); });  // read: dismissed
  const unsent = Number(sessionStorage.getItem("uavexp-estop-unsent"));
  if (unsent) {  // pressed before this page loaded (the session ended meanwhile), and never sent
    sessionStorage.removeItem("uavexp-estop-unsent");
    estopState(`The E-STOP pressed at ${new Date(unsent).toLocaleTimeString()} was NOT sent: press it again if the `
      + "vehicles must stop. (Click to dismiss.)", "unsent");
  }
  for (const ev of ["pointerdown", "keydown"]) document.addEventListener(ev, unlockAudio, { capture: true });
  showTab(TABS.includes(localStorage.getItem("uavexp-tab")) ? localStorage.getItem("uavexp-tab") : "mission");
  setPanel(localStorage.getItem("uavexp-panel") !== "hidden");

  const health = await api("GET", "/api/health");
  state.instanceId = health.instance_id || null;
  for (const w of health.warnings || []) {
    const b = document.createElement("div");
    b.className = "banner warning"; b.setAttribute("role", "alert"); b.textContent = w;
    $("#banners").prepend(b);
  }
  if (health.viser_path) openView(health.viser_path);
  await loadScenarios();
  buildParamsForm((await api("GET", "/api/params/schema")).obstacles || []);
  await loadParams();
  await loadSets();
  await refreshReport();
  loadRecordings();
  state.lastMessageAt = Date.now();
  connect();
  setInterval(watchLink, 250);
  setInterval(() => { if (RUNNING.has(state.phase)) refreshReport(); }, 2000);
  setInterval(() => { if (!state.disconnected) loadParams(); }, PARAMS_PERIOD_MS);
  setInterval(() => { if (!state.disconnected && !$("#tab-tuning").hidden && !seg.wanted) loadSegmentation(); }, PARAMS_PERIOD_MS);
  document.body.dataset.ready = "1";
}

init().catch((e) => say(`console failed to start: ${e.message}`, true));
