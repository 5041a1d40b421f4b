"""The live segmentation layers of the 3D view: what the latest depth frame's segmentation made of
its points, previewed with the parameters in force, and the viser GUI folder "Layers" that
toggles each drawn layer and gives its colour (issue 15, section 2).

`SegmentationPreview` keeps the segmentation to show: the mission's own result for its latest
frame while the parameters are those it ran with, else that frame segmented again with the new
ones (pipeline/segmentation.py), once per (frame, parameters), in the caller's thread (the
live view's or an API request's), never in the mission's step. `add_layer_controls` adds the
GUI; `SceneView.update_segmentation` (app/viz/scene.py) draws what the preview gives.
"""

from __future__ import annotations

import logging
import threading
import time
import weakref
from dataclasses import dataclass

import numpy as np
import viser

from app.mission.mission import OPEN3D_RANDOM, Mission
from app.mission.views import MissionSnapshot
from pipeline.obstacles import LAYERS, ObstacleParams, SegmentationLayers
from pipeline.segmentation import SEGMENTATION_KEYS, LatestDepth, preview

log = logging.getLogger(__name__)

# (key, label, RGB): the segmentation layers, then the other toggleable nodes of app/viz/scene.py
LAYER_STYLE = {
    "ground": ("ground (plane inliers; paler: higher above it)", (95, 150, 235)),
    "kept": ("kept clusters (to fusion)", (250, 200, 0)),
    "too_small": ("dropped: too small / noise", (230, 40, 40)),
    "on_ugv": ("dropped: on a UGV", (160, 70, 230)),
    "above_cap": ("dropped: above the height cap", (150, 95, 45)),
}
OTHER_LAYERS = {
    "fused": ("fused obstacle cloud", (30, 200, 60)),  # scene.OBSTACLE_CLOUD_RGB
    "truth": ("ground truth ghosts (sim)", (50, 60, 70)),  # scene.UGV_RGB
    "estimates": ("UGV estimates", (220, 220, 220)),
}
assert tuple(LAYER_STYLE) == LAYERS
GROUND_LOW_RGB = (25, 60, 190)  # a ground cell on the ground ...
GROUND_HIGH_RGB = (150, 215, 255)  # ... one at half the threshold ...
GROUND_BAND_RGB = (255, 255, 255)  # ... and one beyond, within it (not free floor for the default pipeline's fusion)
SHORT_LABELS = {"ground": "Ground", "kept": "Kept", "too_small": "Too small", "on_ugv": "On a UGV",
                "above_cap": "Above the cap", "fused": "Fused cloud", "truth": "Truth ghosts", "estimates": "UGV estimates"}
BAND_LEGEND = ("ground beyond half the threshold (not free floor)", (255, 255, 255))
DEFAULT_VISIBLE = {"ground": True, "kept": True, "too_small": True, "on_ugv": True, "above_cap": False,
                   "fused": True, "truth": True, "estimates": True}


@dataclass(frozen=True)
class PreviewFrame:
    """The segmentation to draw. version: changes whenever the layers do (new frame or new
    parameters); seq: the mission's frame counter; preview: re-segmented with parameters the
    frame was not processed with; compute_s: wall time of that re-segmentation (0: none)."""
    layers: SegmentationLayers
    version: int
    seq: int
    stamp_s: float
    params: ObstacleParams
    preview: bool
    compute_s: float

    def as_dict(self) -> dict:
        return {"version": self.version, "frame_seq": self.seq, "stamp_s": round(self.stamp_s, 3),
                "preview": self.preview, "compute_ms": round(1000 * self.compute_s, 1),
                "layers": self.layers.sizes(),
                "params": {k: getattr(self.params, k) for k in SEGMENTATION_KEYS}}


class SegmentationPreview:
    """The latest frame's segmentation under the parameters in force, computed at most once per
    (frame, parameters). Thread-safe: the live view and the API ask concurrently."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: LatestDepth | None = None
        self._params: tuple | None = None
        self._frame: PreviewFrame | None = None
        self._version = 0

    def current(self, latest: LatestDepth | None, params: ObstacleParams) -> PreviewFrame | None:
        """None before the first processed depth frame."""
        if latest is None:
            return None
        key = tuple(getattr(params, k) for k in SEGMENTATION_KEYS)
        with self._lock:  # held while re-segmenting: a second caller waits for it instead of repeating it
            if self._frame is not None and latest is self._latest and key == self._params:
                return self._frame
            t0 = time.perf_counter()
            with OPEN3D_RANDOM:  # the same frame, the same draws, whatever the mission does meanwhile
                result = preview(latest, params, seed=latest.seq)
            dt = 0.0 if result is latest.result else time.perf_counter() - t0
            if dt:
                log.info("frame %d re-segmented with the new parameters in %.0f ms", latest.seq, 1000 * dt)
            self._version += 1
            self._latest, self._params = latest, key
            self._frame = PreviewFrame(result.layers, self._version, latest.seq, latest.frame.stamp_s, params,
                                       result is not latest.result, dt)
            return self._frame


_previews: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_previews_lock = threading.Lock()


def segmentation_of(mission: Mission, snapshot: MissionSnapshot) -> PreviewFrame | None:
    """The segmentation to show for `mission` (its `snapshot`'s `latest_depth` and the obstacle
    parameters in force); one SegmentationPreview per mission, dropped with it."""
    with _previews_lock:
        p = _previews.get(mission)
        if p is None:
            p = _previews[mission] = SegmentationPreview()
    return p.current(snapshot.latest_depth, snapshot.obstacle_params)


class LayerControls:
    """The "Layers" folder of one viser server: a checkbox per layer with its colour; the scene
    it drives can be replaced (a new mission draws a new SceneView)."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self.scene = None
        self.visible = dict(DEFAULT_VISIBLE)
        self.boxes: dict[str, viser.GuiCheckboxHandle] = {}
        gui = server.gui
        with gui.add_folder("Layers"):
            gui.add_html(_legend_html())
            for key in (*LAYER_STYLE, *OTHER_LAYERS):
                box = gui.add_checkbox(SHORT_LABELS[key], initial_value=self.visible[key])
                box.on_update(lambda _e, key=key, box=box: self._toggle(key, box.value))
                self.boxes[key] = box
            self.focus = gui.add_button("Look at the depth frame", icon=viser.Icon.FOCUS_2)
            self.focus.on_click(self._look_at_frame)
            self.counts = gui.add_markdown("no depth frame yet")

    def _toggle(self, key: str, value: bool) -> None:
        self.visible[key] = bool(value)
        if self.scene is not None:
            self.scene.set_layer_visible(key, bool(value))

    def _look_at_frame(self, event) -> None:
        """Move the clicking operator's camera over the latest segmented frame, close enough to see
        its cells (from the whole arena they are a few pixels each)."""
        box = None if self.scene is None else self.scene.segmentation_bounds()
        if box is None or event.client is None:
            return
        (x0, y0, x1, y1) = box
        cx, cy, extent = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0, 0.5)
        cam = event.client.camera
        with event.client.atomic():
            cam.look_at = (cx, cy, 0.0)
            cam.position = (cx, cy - 0.45 * extent, 0.95 * extent)
            cam.up_direction = (0.0, 0.0, 1.0)

    def bind(self, scene) -> None:
        self.scene = scene
        if scene is not None:
            scene.layer_controls = self
            for key, value in self.visible.items():
                scene.set_layer_visible(key, value)

    def show_counts(self, frame: PreviewFrame | None) -> None:
        if frame is None:
            return
        sizes = frame.layers.sizes()
        text = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in sizes.items())
        tag = f"preview ({1000 * frame.compute_s:.0f} ms)" if frame.preview else "live"
        self.counts.content = f"frame {frame.seq}, {tag}: {text}"


_controls: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def add_layer_controls(server: viser.ViserServer, scene) -> LayerControls:
    """The "Layers" GUI folder (toggles and legend) on `server`, driving `scene` (a SceneView).
    Called again with a new scene (a new mission), it rebinds the same folder to it."""
    controls = _controls.get(server)
    if controls is None:
        controls = _controls[server] = LayerControls(server)
    controls.bind(scene)
    return controls


def ground_colors(height_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """(N, 3) uint8 colours of ground points from their heights above the ground [m]: GROUND_LOW_RGB on
    it, shading to GROUND_HIGH_RGB at half the threshold, GROUND_BAND_RGB beyond (the default
    pipeline's band that is neither free floor nor obstacle). A threshold change thus shows on every
    ground point, not only on the few cells that cross it: at 1.25 m the cells' noise is ~1.3 mm
    (median), so 0.02 -> 0.012 m moves few cells off the ground but lights up the band."""
    r = np.abs(height_m) / (threshold_m / 2)
    t = np.sqrt(np.clip(r, 0.0, 1.0))[:, None]
    lo, hi = np.array(GROUND_LOW_RGB, np.float32), np.array(GROUND_HIGH_RGB, np.float32)
    out = (lo + t * (hi - lo)).astype(np.uint8)
    out[r > 1] = GROUND_BAND_RGB
    return out


def _ramp(key: str) -> str | None:
    """The ground layer's swatch: its shading from on the ground to at the threshold (ground_colors)."""
    if key == "band":
        return f"rgb{GROUND_BAND_RGB};border:1px solid #999"
    if key != "ground":
        return None
    return f"linear-gradient(90deg, rgb{GROUND_LOW_RGB}, rgb{GROUND_HIGH_RGB})"


def _legend_html() -> str:
    rows = "".join(
        f'<div style="display:flex;align-items:center;gap:6px;margin:1px 0">'
        f'<span style="display:inline-block;width:12px;height:12px;border-radius:2px;'
        f'background:{swatch}"></span><span>{label}</span></div>'
        for label, swatch in ((label, _ramp(key) or f"rgb{rgb}") for key, (label, rgb)
                              in (*LAYER_STYLE.items(), ("band", BAND_LEGEND), ("fused", OTHER_LAYERS["fused"]))))
    return f'<div style="font-size:0.8em;padding:2px 0">{rows}</div>'
