// The UAV camera panel (issue 15, section 5): the latest colour frame with the detected markers
// drawn on it and the latest depth frame, colourised, streamed by app/web/camera.py. Renders
// inside <div id="camera-slot"> only. Each image has its own WebSocket; the page asks for the
// next frame only once the previous one is decoded and shown, so a slow browser gets fewer
// frames instead of a backlog (the server also caps the rate at [camera] preview_hz).
"use strict";

(() => {
  const slot = document.getElementById("camera-slot");
  if (!slot) return;
  const proto = location.protocol === "https:" ? "wss" : "ws";

  const panel = document.createElement("div");
  panel.className = "camera-panel";
  panel.innerHTML = `
    <h2>UAV camera <small id="camera-caption">no frame yet</small></h2>
    <div style="display:flex;gap:6px;flex-wrap:wrap">
      <figure style="margin:0;flex:1 1 240px;min-width:0">
        <img id="camera-color" alt="colour image with detected markers" style="width:100%;display:block;background:#222;min-height:60px">
        <figcaption><small>colour, markers used (green) or rejected (red) with their ids</small></figcaption>
      </figure>
      <figure style="margin:0;flex:1 1 240px;min-width:0">
        <img id="camera-depth" alt="depth image, colourised" style="width:100%;display:block;background:#222;min-height:60px">
        <figcaption><small id="camera-depth-caption">depth</small></figcaption>
      </figure>
    </div>`;
  slot.appendChild(panel);
  const caption = panel.querySelector("#camera-caption");
  const depthCaption = panel.querySelector("#camera-depth-caption");

  function stream(kind, img) {
    let url = null;
    let ws = null;
    const connect = () => {
      ws = new WebSocket(`${proto}://${location.host}/api/camera/${kind}.ws`);
      ws.binaryType = "blob";
      ws.onopen = () => ws.send("next");
      ws.onmessage = (ev) => {
        const next = URL.createObjectURL(new Blob([ev.data], { type: "image/jpeg" }));
        img.onload = img.onerror = () => {
          if (url) URL.revokeObjectURL(url);
          url = next;
          img.dataset.frames = String(Number(img.dataset.frames || 0) + 1);
          if (ws.readyState === WebSocket.OPEN) ws.send("next");  // shown: ready for the next one
        };
        img.src = next;
      };
      ws.onclose = () => setTimeout(connect, 1000);  // server restarted or new mission: try again
    };
    connect();
  }

  async function info() {
    try {
      const r = await fetch("/api/camera", { cache: "no-store" });
      if (!r.ok) throw new Error(r.status);
      const c = await r.json();
      if (c.color) {
        const ids = c.color.markers.length ? `markers ${c.color.markers.join(", ")}` : "no marker";
        caption.textContent = `colour #${c.color.seq} at ${c.color.stamp_s.toFixed(1)} s: ${ids}`;
      }
      depthCaption.textContent = `depth, ${c.depth_range_m[0]}–${c.depth_range_m[1]} m (blue near, red far)`
        + (c.depth ? ` #${c.depth.seq}` : "");
    } catch (e) {
      caption.textContent = "—";
    }
  }

  stream("color", panel.querySelector("#camera-color"));
  stream("depth", panel.querySelector("#camera-depth"));
  info();
  setInterval(info, 1000);
})();
