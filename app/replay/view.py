"""The 3D view of a replay: a recorded state drawn through the live view's SceneView (app/viz/scene.py).

While a replay is open the live view (app/viz/panel.py `LiveView.replay`) redraws its scene and
calls :meth:`ReplayView.draw` instead of drawing the mission: the UAV, its path, the UGVs' true
poses, their estimates and own localization, the obstacle cloud and the merged map, all as
recorded at the replay's time, under a "REPLAY" label. The estimates and the UGVs' own poses are
this module's frames (under /replay), not SceneView's: scrubbed back to before they existed, they
are hidden, where SceneView's would stay at their last place. The mission goes on underneath, and
viser's panel (with its emergency stop) stays the live mission's. Closing the replay redraws
the live scene from scratch, so nothing replayed stays behind.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial.transform import Rotation

from app.replay.reader import ReplayState, pose2d_of
from app.site import UGV_HEIGHT_M

LABEL_HEIGHT_M = 0.9  # the REPLAY label floats above the arena's far edge
# versions passed to SceneView for replayed clouds and maps: negative, so never a live one's
_UNKNOWN_MAP = -1


class ReplayView:
    """Thread-safe: web threads `show()` a state, the live view's thread `draw()`s it."""

    def __init__(self, name: str):
        self.name = name
        self._lock = threading.Lock()
        self._pending: ReplayState | None = None
        self._drawn_key = None
        self._scene_id = None
        self._map_shown = False
        self._plans_cleared = False
        self._frames: dict = {}  # node name -> viser frame handle (estimates, UGVs' own poses)
        self.drawn: dict | None = None  # what the scene shows now (GET /api/replay/state reports it)

    def _frame(self, scene, node: str, label: str | None, position, yaw: float, size: float) -> str:
        """A pose frame (with a label) of this module's, added once and then moved; returns its node name."""
        handle = self._frames.get(node)
        if handle is None:
            handle = scene.server.scene.add_frame(node, axes_length=size, axes_radius=size / 20)
            if label:
                scene.server.scene.add_label(node + "/label", label, position=(0.0, 0.0, 0.35))
            self._frames[node] = handle
        handle.position = position
        handle.wxyz = Rotation.from_euler("z", yaw).as_quat(scalar_first=True)  # viser: wxyz
        return node

    def show(self, state: ReplayState) -> None:
        with self._lock:
            self._pending = state

    def draw(self, scene) -> None:
        """Draw the newest state shown into `scene` (a SceneView), if it is not drawn yet."""
        with self._lock:
            state = self._pending
        if state is None:
            return
        key = (id(scene), state.t, tuple(sorted(state.versions.items())))
        if key == self._drawn_key:
            return
        if id(scene) != self._scene_id:  # a new scene (the live view redrew it): nothing of ours in it yet
            self._scene_id, self._map_shown, self._plans_cleared, self._frames = id(scene), False, False, {}
        known = {u.name for u in scene.site.ugvs}  # a UGV the scene's site does not have is not drawn
        T_uav = state.transforms.get("uav/base_link")
        if T_uav is not None:
            scene.update_uav(T_uav)
        path = np.asarray(state.uav_path, float).reshape(-1, 3)
        if len(path) < 2:  # SceneView keeps its last path for fewer than 2 points: a point instead
            start = path[-1] if len(path) else (*scene.site.uav_start, 0.05) if T_uav is None else T_uav[:3, 3]
            path = np.array([start, start], float)
        scene.update_uav_path(path)
        ugvs, shown = {}, set()
        for frame, T in state.transforms.items():
            name, _, kind = frame.partition("/")
            if name not in known:
                continue
            x, y, yaw = pose2d_of(T)
            if kind == "ground_truth":
                scene.update_ugv_truth(name, x, y, yaw)
            elif kind == "base_link":  # its own localization during the exploration
                shown.add(self._frame(scene, f"/replay/ugv_live/{name}", None, (x, y, 0.02), yaw, 0.12))
            ugvs.setdefault(name, {})[kind] = [round(x, 3), round(y, 3)]
        for topic, T in state.poses.items():
            name = topic.strip("/").split("/")[0]
            if name in known:  # the UAV's estimate of its initial pose
                x, y, yaw = pose2d_of(T)
                shown.add(self._frame(scene, f"/replay/ugv_estimate/{name}", f"{name} estimate",
                                      (x, y, UGV_HEIGHT_M + 0.01), yaw, 0.2))
                ugvs.setdefault(name, {})["estimate"] = [round(x, 3), round(y, 3)]
        for node, handle in self._frames.items():
            handle.visible = node in shown  # not recorded yet at this time: not shown
        scene.update_obstacle_cloud(np.asarray(state.obstacles, np.float32).reshape(-1, 3),
                                    -2 - state.versions.get("/obstacles", -1))
        if state.grid is not None:
            grid, data = state.grid
            scene.update_map(grid, data, -2 - state.versions["/map"])
            self._map_shown = True
        elif self._map_shown:  # scrubbed back to before the map existed: all of it unknown again
            grid, data = self._last_grid
            scene.update_map(grid, np.full(data.shape, -1, np.int8), _UNKNOWN_MAP)
        if state.grid is not None:
            self._last_grid = state.grid
        if not self._plans_cleared:  # the plans are not recorded: none shown rather than live ones
            scene.update_plans(np.zeros((0, 2)), {}, _UNKNOWN_MAP)
            self._plans_cleared = True
        sx, sy = scene.site.area
        # a label node re-added under the same name replaces the previous one (viser)
        scene.server.scene.add_label("/replay_label", f"REPLAY {self.name}  t = {state.t:.1f} s",
                                     position=(sx / 2, sy, LABEL_HEIGHT_M))
        self._drawn_key = key
        self.drawn = {"t": round(state.t, 3), "uav": None if T_uav is None else [round(float(v), 3) for v in T_uav[:3, 3]],
                      "uav_path_points": int(len(state.uav_path)), "obstacle_points": int(len(state.obstacles)),
                      "map": None if state.grid is None else {
                          "known_cells": int((state.grid[1] >= 0).sum()), "cells": int(state.grid[1].size)},
                      "ugvs": ugvs, "frames_shown": sorted(shown), "site": scene.site.name}
