"""The 3D view of a replay: a recorded state drawn through the live view's SceneView (app/viz/scene.py).

While a replay is open the live view (app/viz/panel.py `LiveView.replay`) redraws its scene and
calls :meth:`ReplayView.draw` instead of drawing the mission: the UAV, its path, the UGVs' true
poses, their estimates and own localization, the obstacle cloud and the merged map, all as
recorded at the replay's time, under a "REPLAY" label. The mission goes on underneath, and
viser's panel (with its emergency stop) stays the live mission's. Closing the replay redraws
the live scene from scratch, so nothing replayed stays behind.
"""

from __future__ import annotations

import threading

import numpy as np

from app.replay.reader import ReplayState, pose2d_of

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
        self.drawn: dict | None = None  # what the scene shows now (GET /api/replay/state reports it)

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
            self._scene_id, self._map_shown, self._plans_cleared = id(scene), False, False
        known = {u.name for u in scene.site.ugvs}  # a UGV the scene's site does not have is not drawn
        T_uav = state.transforms.get("uav/base_link")
        if T_uav is not None:
            scene.update_uav(T_uav)
        scene.update_uav_path(state.uav_path)
        ugvs = {}
        for frame, T in state.transforms.items():
            name, _, kind = frame.partition("/")
            if name not in known:
                continue
            x, y, yaw = pose2d_of(T)
            if kind == "ground_truth":
                scene.update_ugv_truth(name, x, y, yaw)
            elif kind == "base_link":
                scene.update_ugv_live(name, x, y, yaw)
            ugvs.setdefault(name, {})[kind] = [round(x, 3), round(y, 3)]
        for topic, T in state.poses.items():
            name = topic.strip("/").split("/")[0]
            if name in known:
                x, y, yaw = pose2d_of(T)
                scene.update_ugv_estimate(name, x, y, yaw)
                ugvs.setdefault(name, {})["estimate"] = [round(x, 3), round(y, 3)]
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
                      "ugvs": ugvs, "site": scene.site.name}
