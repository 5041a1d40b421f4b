// The UAV camera panel (issue 15, section 5): the latest colour frame with the detected markers
// drawn on it and the latest depth frame, colourised, streamed by app/web/camera.py. Renders
// inside <div id="camera-slot"> only. Each image has its own WebSocket; the page asks for the
// next frame only once the previous one is decoded and shown, so a slow browser gets fewer
// frames instead of a backlog (the server also caps the rate at [camera] preview_hz).
// Clicking an image freezes it (and asks for no more frames) until clicked again.
"use strict";

(() => {
  const slot = document.getElementById("camera-slot");
  if (!slot) return;
  const proto = location.protocol === "https:" ? "wss" : "ws";

  const panel = document.createElement("div");
  panel.className = "camera-panel";
  const figure = (id, alt) => `
      <figure style="margin:0;flex:1 1 240px;min-width:0">
        <img id="camera-${id}" alt="${alt}" title="click to freeze / resume"
             style="width:100%;display:block;background:#222;min-height:60px;cursor:pointer">
        <figcaption><small id="camera-${id}-caption">no frame yet</small></figcaption>
      </figure>`;
  panel.innerHTML = `
    <h2>UAV camera <small>markers used green, rejected red, with their ids</small></h2>
    <div style="display:flex;gap:6px;flex-wrap:wrap">
      ${figure("color", "colour image with the detected markers")}
      ${figure("depth", "depth image, colourised")}
    </div>`;
  slot.appendChild(panel);
  let depthRange = "";

  function describe(kind, meta, paused) {
    const pause = paused ? " (frozen: click to resume)" : "";
    if (kind === "depth") return `depth #${meta.seq} at ${missionT(meta.stamp_s)}${depthRange}${pause}`;
    const ids = meta.markers.length ? `markers ${meta.markers.join(", ")}` : "no marker";
    const rej = meta.rejected.length ? `, rejected ${meta.rejected.join(", ")}` : "";
    return `colour #${meta.seq} at ${missionT(meta.stamp_s)}: ${ids}${rej}${pause}`;
  }

  function stream(kind) {
    const img = panel.querySelector(`#camera-${kind}`);
    const caption = panel.querySelector(`#camera-${kind}-caption`);
    let url = null, ws = null, meta = null, shown = null;
    const ask = () => {
      if (ws && ws.readyState === WebSocket.OPEN && !img.dataset.paused) ws.send("next");
    };
    img.addEventListener("click", () => {
      if (img.dataset.paused) { delete img.dataset.paused; ask(); } else { img.dataset.paused = "1"; }
      if (shown) caption.textContent = describe(kind, shown, !!img.dataset.paused);
    });
    const connect = () => {
      ws = new WebSocket(`${proto}://${location.host}/api/camera/${kind}.ws`);
      ws.binaryType = "blob";
      ws.onopen = ask;
      ws.onmessage = (ev) => {
        if (typeof ev.data === "string") { meta = JSON.parse(ev.data); return; }  // describes the next image
        const next = URL.createObjectURL(new Blob([ev.data], { type: "image/jpeg" }));
        const m = meta;
        img.onload = img.onerror = () => {
          if (url) URL.revokeObjectURL(url);
          url = next;
          shown = m;
          if (m) {
            img.dataset.seq = String(m.seq);
            if (m.markers) img.dataset.markers = m.markers.join(",");
            caption.textContent = describe(kind, m, !!img.dataset.paused);
          }
          img.dataset.frames = String(Number(img.dataset.frames || 0) + 1);
          ask();  // shown: ready for the next one
        };
        img.src = next;
      };
      ws.onclose = () => setTimeout(connect, 1000);  // server restarted: try again
    };
    connect();
  }

  fetch("/api/camera", { cache: "no-store" }).then((r) => r.ok ? r.json() : null).then((c) => {
    if (c) depthRange = `, ${c.depth_range_m[0]}–${c.depth_range_m[1]} m blue to red`;
  }).catch(() => {});
  stream("color");
  stream("depth");
})();
