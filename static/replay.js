// Replay panel (issue 15, section 6): open a recording, scrub it with a seek bar; the result tables,
// the plot and the 3D view follow the recorded state. Rendered inside <div id="replay-slot">.
// The status bar, the controls and the emergency stop stay the live mission's: a replay never hides them.
// The tables are drawn by the page's own functions (static/app.js renderUgvRows, renderObstacles,
// renderExploration); while a replay is open their live calls are held back, so live data never
// mixes into replayed tables.
"use strict";

(() => {
  const slot = document.getElementById("replay-slot");
  if (!slot) return;
  const PLAY_TICK_MS = 250;
  const PLOT_H = 90;  // px: the plot and the event list beside it
  const TABLES = ["renderUgvRows", "renderObstacles", "renderExploration"];
  const rp = { info: null, t: 0, playing: false, speed: 5, busy: false, wanted: null, timer: null, live: {} };
  const el = (tag, props = {}, ...kids) => {
    const e = Object.assign(document.createElement(tag), props);
    e.append(...kids);
    return e;
  };
  const num = (v, d = 1) => (v === null || v === undefined || Number.isNaN(v)) ? "—" : Number(v).toFixed(d);

  // --- REST: the page's api() (bearer token, error text) when it is there ------------------------
  async function call(method, path, body) {
    if (typeof window.api === "function") return window.api(method, path, body);
    const res = await fetch(path, { method, headers: { "Content-Type": "application/json" },
      body: body === undefined ? undefined : JSON.stringify(body) });
    const data = await res.json().catch(() => null);
    if (!res.ok) throw new Error(`${res.status}: ${data && JSON.stringify(data.detail)}`);
    return data;
  }

  // --- the panel -------------------------------------------------------------------------------
  // closed, the panel is one row under the 3D view; open, two more (controls, then the plot beside
  // the events), so that the view keeps most of the screen
  const style = el("style", { textContent: `
    #replay-panel .row { display: flex; gap: 6px; align-items: center; justify-content: flex-start; flex-wrap: wrap; margin: 2px 0; }
    #replay-panel h2 { margin: 0 4px 0 0; font-size: 11.5px; text-transform: uppercase; letter-spacing: .06em; color: #5b6670; }
    #replay-message:empty { display: none; }
    #replay-seek { flex: 1; min-width: 160px; }
    #replay-banner { background: #d35400; color: #fff; font-weight: 600; padding: 4px 8px; border-radius: 4px; }
    #replay-banner button { margin-left: 8px; }
    #replay-lower { display: flex; gap: 8px; }
    #replay-plot { flex: 2; min-width: 0; height: ${PLOT_H}px; display: block; background: #fafafa; }
    #replay-events { flex: 1; min-width: 0; height: ${PLOT_H}px; overflow-y: auto; font-size: 12px; margin: 0; padding-left: 18px; }
    body.replaying #ugv-table, body.replaying #obstacle-table, body.replaying #exploration,
    body.replaying #success { outline: 3px solid #d35400; outline-offset: 2px; }
  ` });
  const banner = el("div", { id: "replay-banner", hidden: true, role: "status" });
  const pick = el("select", { id: "replay-pick", title: "recordings of this console (recording.dir)" });
  const openBtn = el("button", { id: "replay-open", textContent: "Open", type: "button" });
  const playBtn = el("button", { id: "replay-play", textContent: "Play", type: "button", disabled: true });
  const speedSel = el("select", { id: "replay-speed", title: "replay speed (mission time)" });
  for (const s of [1, 5, 20]) speedSel.append(el("option", { value: String(s), textContent: `${s}x`, selected: s === rp.speed }));
  const liveBtn = el("button", { id: "replay-live", textContent: "Back to live", type: "button", hidden: true });
  const seek = el("input", { id: "replay-seek", type: "range", min: "0", max: "0", step: "any", value: "0", disabled: true });
  const time = el("span", { id: "replay-time", textContent: "—" });
  const phase = el("span", { id: "replay-phase", className: "pill", textContent: "—" });
  const canvas = el("canvas", { id: "replay-plot", width: 600, height: PLOT_H });
  const events = el("ol", { id: "replay-events" });
  const msg = el("span", { id: "replay-message", className: "message" });
  const body = el("div", { id: "replay-body", hidden: true },
    el("div", { className: "row" }, playBtn, speedSel, seek, el("span", { textContent: "t" }), time, phase),
    el("div", { id: "replay-lower" }, canvas, events));
  slot.append(style, el("section", { id: "replay-panel" }, banner,
    el("div", { className: "row" }, el("h2", { textContent: "Replay" }), pick, openBtn, liveBtn, msg), body));

  // --- holding the live tables back while replaying ----------------------------------------------
  for (const name of TABLES) {
    const fn = window[name];
    if (typeof fn !== "function") continue;
    rp.live[name] = fn;
    window[name] = function (...args) { if (!rp.info) return fn.apply(this, args); return undefined; };
  }
  const draw = (name, ...args) => { if (rp.live[name]) rp.live[name](...args); };

  // --- recordings ------------------------------------------------------------------------------
  async function loadList() {
    try {
      const r = await call("GET", "/api/replay/recordings");
      const chosen = pick.value;
      pick.innerHTML = "";
      for (const e of r.recordings) {
        pick.append(el("option", { value: e.name, textContent: `${e.label}${e.finished ? "" : " (recording)"} · ${(e.size_bytes / 1e6).toFixed(1)} MB` }));
      }
      if (!r.recordings.length) pick.append(el("option", { value: "", textContent: "nothing recorded yet" }));
      if ([...pick.options].some((o) => o.value === chosen)) pick.value = chosen;
      openBtn.disabled = !r.recordings.length;
      if (r.open && !rp.info) enter(r.open);  // opened elsewhere (another tab): show it here too
      if (!r.open && rp.info) leave(false);
    } catch (e) { msg.textContent = `replay: ${e.message}`; }
  }

  function enter(info) {
    rp.info = info;
    document.body.classList.add("replaying");
    body.hidden = false; liveBtn.hidden = false; banner.hidden = false; playBtn.disabled = false; seek.disabled = false;
    seek.max = String(info.duration_s);
    const t = Math.min(rp.t, info.duration_s);
    seek.value = String(t);
    showState(t);
  }

  function leave(tellServer = true) {
    pause();
    const was = rp.info;
    rp.info = null;
    document.body.classList.remove("replaying");
    delete document.body.dataset.replayT;
    body.hidden = true; liveBtn.hidden = true; banner.hidden = true; playBtn.disabled = true; seek.disabled = true;
    if (tellServer && was) call("POST", "/api/replay/close", {}).catch((e) => { msg.textContent = e.message; });
    if (typeof window.refreshReport === "function") window.refreshReport();  // the live tables again
  }

  async function open() {
    if (!pick.value) return;
    try {
      msg.textContent = "indexing…";
      const info = await call("POST", "/api/replay/open", { name: pick.value });
      msg.textContent = `${info.file}: ${num(info.duration_s, 1)} s, ${info.messages} messages${info.truncated ? " (indexed in part)" : ""}`;
      rp.t = 0;
      enter(info);
    } catch (e) { msg.textContent = `replay: ${e.message}`; }
  }

  // --- the state at t --------------------------------------------------------------------------
  async function showState(t) {
    rp.wanted = t;
    if (rp.busy) return;  // the newest wanted time is fetched when the one in flight is back
    rp.busy = true;
    try {
      while (rp.wanted !== null && rp.info) {
        const want = rp.wanted;
        rp.wanted = null;
        const s = await call("GET", `/api/replay/state?t=${encodeURIComponent(want.toFixed(3))}`);
        if (rp.info) render(s);
      }
    } catch (e) {
      msg.textContent = `replay: ${e.message}`;
      if (e.status === 404) leave(false);  // closed elsewhere
    } finally { rp.busy = false; }
  }

  function render(s) {
    rp.t = s.t;
    const st = s.status || {}, r = s.report || {};
    const p = st.phase || "—";
    phase.textContent = p.replaceAll("_", " ");
    phase.className = `pill ${p}`;
    time.textContent = `${num(s.t, 1)} / ${num(s.duration_s, 1)} s` + (st.mission_time_s !== undefined && st.mission_time_s !== null
      ? ` (mission ${num(st.mission_time_s, 1)} s)` : "");
    const arena = s.view && rp.info.scenario && s.view.site !== rp.info.scenario
      ? ` (3D arena: live scenario ${s.view.site})` : "";
    banner.textContent = `REPLAY of ${rp.info.name} (${rp.info.scenario || rp.info.file}) at t = ${num(s.t, 1)} s${arena}:`
      + " the 3D view and the tables show the recording; the live mission runs on, and Stop and the emergency stop act on it.";
    banner.append(el("button", { type: "button", textContent: "Back to live", onclick: () => leave() }));
    const ugvs = r.localization && r.localization.ugvs;
    if (ugvs) draw("renderUgvRows", ugvs, true);
    else draw("renderUgvRows", st.ugvs || [], null);
    draw("renderObstacles", r.obstacles || null);
    draw("renderExploration", r.exploration || null, r.success || null);
    events.innerHTML = "";
    for (const e of s.events.slice(-30)) {
      // the seek bar starts at the launch (app/replay/reader.py): its time is mission time, T+ as on
      // the live page, and what was logged before the launch is T−
      const at = `T${e.t < 0 ? "−" : "+"}${num(Math.abs(e.t), 1)} s`;
      events.append(el("li", { className: e.level, textContent: `${at} ${e.source}: ${e.message}` }));
    }
    events.scrollTop = events.scrollHeight;
    plot(s.t);
    if (document.activeElement !== seek) seek.value = String(s.t);
    document.body.dataset.replayT = String(s.t);  // what the page shows now (tests, screenshots)
  }

  // --- the plot: the report's numbers over the recording, drawn up to t ----------------------------
  const SERIES = [
    { key: "coverage", label: "coverage [%]", scale: 100, color: "#2c7fb8" },
    { key: "pose_error_mean_m", label: "UGV pose error [cm]", scale: 100, color: "#d95f0e" },
    { key: "obstacle_error_m", label: "obstacle error [cm]", scale: 100, color: "#31a354" },
  ];

  function plot(t) {
    if (canvas.clientWidth && canvas.width !== canvas.clientWidth) canvas.width = canvas.clientWidth;  // drawn 1:1, text unstretched
    const ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, pad = 18;
    ctx.clearRect(0, 0, W, H);
    const info = rp.info, rows = (info && info.series) || [];
    const T = Math.max(info ? info.duration_s : 1, 1e-6);
    const x = (tt) => pad + (W - 2 * pad) * tt / T;
    for (const [pt, ph] of (info && info.phases) || []) {  // phase changes as ticks
      ctx.fillStyle = "#999"; ctx.fillRect(x(pt), 0, 1, H);
      ctx.fillText(String(ph).replaceAll("_", " "), x(pt) + 2, H - 3);
    }
    let legend = pad;
    for (const s of SERIES) {
      const pts = rows.filter((r) => r[s.key] !== null && r[s.key] !== undefined).map((r) => [r.t, s.scale * r[s.key]]);
      const top = Math.max(...pts.map((p) => p[1]), 1e-6);  // each series on its own scale, its top in the legend
      const text = pts.length ? `${s.label} (top ${num(top, 1)})` : `${s.label} (none)`;
      ctx.fillStyle = s.color; ctx.fillText(text, legend, 10); legend += ctx.measureText(text).width + 12;
      if (!pts.length) continue;
      const y = (v) => H - pad - (H - 2 * pad) * v / top;
      for (const [alpha, upto] of [[0.25, Infinity], [1, t]]) {  // the whole series faint, up to t strong
        ctx.globalAlpha = alpha; ctx.strokeStyle = s.color; ctx.lineWidth = 2; ctx.beginPath();
        let first = true;
        for (const [pt, v] of pts) {
          if (pt > upto) break;
          if (first) ctx.moveTo(x(pt), y(v)); else ctx.lineTo(x(pt), y(v));
          first = false;
        }
        ctx.stroke();
      }
      ctx.globalAlpha = 1;
    }
    ctx.fillStyle = "#d35400"; ctx.fillRect(x(t) - 1, 0, 2, H);  // the cursor
  }

  // --- play / pause ----------------------------------------------------------------------------
  function pause() {
    rp.playing = false; playBtn.textContent = "Play";
    if (rp.timer) clearInterval(rp.timer);
    rp.timer = null;
  }

  function play() {
    if (!rp.info) return;
    if (rp.t >= rp.info.duration_s) rp.t = 0;
    rp.playing = true; playBtn.textContent = "Pause";
    rp.timer = setInterval(() => {
      if (!rp.info) return pause();
      const t = Math.min(rp.t + rp.speed * PLAY_TICK_MS / 1000, rp.info.duration_s);
      rp.t = t;
      seek.value = String(t);
      showState(t);
      if (t >= rp.info.duration_s) pause();
    }, PLAY_TICK_MS);
  }

  openBtn.addEventListener("click", open);
  liveBtn.addEventListener("click", () => leave());
  playBtn.addEventListener("click", () => (rp.playing ? pause() : play()));
  speedSel.addEventListener("change", () => { rp.speed = Number(speedSel.value); });
  seek.addEventListener("input", () => { rp.t = Number(seek.value); showState(rp.t); });
  pick.addEventListener("focus", loadList);
  loadList();
  setInterval(loadList, 10000);
})();
