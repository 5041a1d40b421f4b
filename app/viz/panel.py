"""The viser side of the console: the live 3D view fed from mission snapshots, and the GUI panel.

:class:`LiveView` owns the viser server, the :class:`~app.viz.scene.SceneView` (scene drawing) and the
:class:`GuiPanel` (sliders, buttons, progress, error plot), and a thread that pushes mission
snapshots into them at `rate_hz`. Every action goes through the same :class:`~app.web.console.Console`
methods as the REST API, so a value the API would reject is rejected here too, shown, not applied.
Only this module and app/view.py touch viser.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import threading
import time
from typing import Any

import cv2
import numpy as np
import viser
import viser.uplot
import websockets.asyncio.server

from app.viz.layers import add_layer_controls, segmentation_of
from app.viz.scene import SceneView
from app.web.console import Console
from app.web.guard import OriginPolicy
from pipeline.obstacles import ObstacleParams
from pipeline.params import ParamError


log = logging.getLogger(__name__)

SPEED_LABELS = {"1x": 1.0, "5x": 5.0, "20x": 20.0}
# (key, slider min, slider max, step): the operator's useful span, inside each parameter's valid range
SEGMENTATION_SLIDERS = (
    ("plane_threshold_m", 0.002, 0.06, 0.001),
    ("voxel_m", 0.002, 0.05, 0.001),
    ("dbscan_eps_m", 0.005, 0.15, 0.001),
    ("dbscan_min_points", 1, 100, 1),
    ("min_cluster_points", 1, 500, 1),
)
FUSION_PREFIX = "fusion_"
MAX_SLIDER_SPAN = 1000  # wider integer ranges get a number box instead of a slider
PLOT_POINTS = 600  # samples kept in the error plot
PLOT_SERIES = (("UGV mean [cm]", "#1f77b4"), ("UGV max [cm]", "#ff7f0e"), ("obstacle centre [cm]", "#2ca02c"))
REPORT_PERIOD_S = 1.0  # the errors come from the (partial) report, which costs more than a status


def marker_textures(site, dictionary: str) -> dict[int, np.ndarray]:
    """RGB images (H, W, 3) of each UGV's ArUco marker, for the scene's ghosts."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    out = {}
    for u in site.ugvs:
        img = cv2.aruco.generateImageMarker(d, u.marker_id, 140, borderBits=1)
        out[u.marker_id] = np.repeat(np.pad(img, 10, constant_values=255)[..., None], 3, axis=2)
    return out


class GuiPanel:
    """The control panel in viser's sidebar; `refresh(status)` keeps it in step with the mission."""

    def __init__(self, server: viser.ViserServer, console: Console):
        self.server = server
        self.console = console
        # Set while this thread assigns values itself (viser runs the callbacks of a Python-side
        # assignment synchronously in the assigning thread), so they are not applied back;
        # thread-local, so an operator's change arriving meanwhile on viser's thread still counts.
        self._local = threading.local()
        self._plot_t: list[float] = []
        self._plot_rows: list[tuple[float, float, float]] = []
        self._last_report = 0.0
        self._mission = None
        gui = server.gui
        gui.configure_theme(control_width="medium", show_share_button=False)
        gui.main_panel.dock_right()  # beside the scene, not over it
        gui.main_panel.set_width(280)

        with gui.add_folder("Mission"):
            self.phase = gui.add_markdown("**Phase:** idle")
            self.progress = gui.add_progress_bar(0.0, animated=False)
            names = console.scenarios()
            current = console.mission.site.name
            self.scenario = gui.add_dropdown("Scenario", names or [current],
                                             initial_value=current if current in names else None)
            self.survey = gui.add_button("Launch survey", color="green", icon=viser.Icon.DRONE)
            self.resume = gui.add_button("Resume survey", color="green", icon=viser.Icon.PLAYER_PLAY, visible=False)
            self.explore = gui.add_button("Start exploration", color="blue", icon=viser.Icon.ROUTE)
            self.abort = gui.add_button("Abort", color="red", icon=viser.Icon.PLAYER_STOP)
            self.estop = gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.HAND_STOP)
            self.release = gui.add_button("Release emergency stop", color="orange", icon=viser.Icon.LOCK_OPEN,
                                          visible=False)
            self.reset = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.speed = gui.add_button_group("Speed", tuple(SPEED_LABELS))
            self.message = gui.add_markdown("")

        with gui.add_folder("Segmentation"):
            self.params: dict[tuple[str, str], Any] = {}
            self.mode = gui.add_dropdown("Mode", ("default", "thesis"), initial_value=console.mission.config.obstacles.mode)
            self._bind(self.mode, "obstacles", "mode")
            for key, lo, hi, step in SEGMENTATION_SLIDERS:
                self._add_number("obstacles", key, lo, hi, step)
        with gui.add_folder("Fusion", expand_by_default=False):
            for f in dataclasses.fields(ObstacleParams):
                if f.name.startswith(FUSION_PREFIX) and f.metadata.get("lo") is not None:
                    lo, hi = f.metadata["lo"], f.metadata["hi"]
                    step = 1 if f.type in (int, "int") else 0.01
                    self._add_number("obstacles", f.name, lo, hi, step)
        with gui.add_folder("Errors") as self.errors_folder:
            self.plot = None  # added with the first finite sample: viser's uPlot draws nothing after empty or NaN data
            self._plot_cols: list[int] = []
            self.errors = gui.add_markdown("no estimates yet")

        self.survey.on_click(lambda _: self._act(self.console.launch_survey, "survey launched"))
        self.resume.on_click(lambda _: self._act(self.console.resume_survey, "survey resumed"))
        self.explore.on_click(lambda _: self._act(self.console.start_exploration, "exploration started"))
        self.abort.on_click(lambda _: self._act(self.console.abort, "abort requested"))
        self.estop.on_click(lambda _: self._act(self.console.emergency_stop, "EMERGENCY STOP engaged"))
        self.release.on_click(lambda _: self._act(self.console.release_stop, "emergency stop released"))
        self.reset.on_click(lambda _: self._act(self.console.reset, "new mission"))
        self.speed.on_click(lambda e: self._act(lambda: self.console.set_speed(SPEED_LABELS[e.target.value]),
                                                f"speed {e.target.value}"))
        self.scenario.on_update(self._on_scenario)

    # --- inputs ------------------------------------------------------------------------------

    def _add_number(self, section: str, key: str, lo: float, hi: float, step: float) -> None:
        value = getattr(getattr(self.console.mission.config, section), key)
        label = key.replace("_", " ")
        if step == 1 and hi - lo > MAX_SLIDER_SPAN:
            handle = self.server.gui.add_number(label, int(value), min=int(lo), max=int(hi), step=1)
        else:
            handle = self.server.gui.add_slider(label, lo, hi, step, min(max(value, lo), hi))
        self._bind(handle, section, key)

    def _bind(self, handle, section: str, key: str) -> None:
        self.params[(section, key)] = handle

        def apply(_event) -> None:
            if self._syncing:
                return
            value = handle.value
            if isinstance(getattr(getattr(self.console.mission.config, section), key), int) and not isinstance(value, str):
                value = int(round(value))
            try:
                self.console.set_params({section: {key: value}})
                self._say(f"{section}.{key} = {value}")
            except ParamError as exc:
                self._say(f"**Rejected:** {exc}", error=True)
                self._sync_params(force=True)  # the slider goes back to the value in force

        handle.on_update(apply)

    @property
    def _syncing(self) -> bool:
        return getattr(self._local, "syncing", False)

    def _on_scenario(self, _event) -> None:
        if self._syncing or self.scenario.value == self.console.mission.site.name:
            return
        self._act(lambda: self.console.load_scenario(self.scenario.value), f"scenario {self.scenario.value} loaded")

    def _act(self, action, done: str) -> None:
        try:
            action()
            self._say(done)
        except (RuntimeError, ValueError) as exc:  # MissionConflict; ParamError and ScenarioError
            self._say(f"**Refused:** {exc}", error=True)
            self._sync_params(force=True)

    def _say(self, text: str, *, error: bool = False) -> None:
        self.message.content = f"<span style='color:{'#c0392b' if error else '#2c3e50'}'>{text}</span>"

    # --- outputs -----------------------------------------------------------------------------

    def _sync_params(self, *, force: bool = False) -> None:
        """Show the parameters in force (a PATCH from the web page changes them too)."""
        config = self.console.mission.config
        self._local.syncing = True
        try:
            for (section, key), handle in self.params.items():
                value = getattr(getattr(config, section), key)
                if force or handle.value != value:
                    handle.value = value
            if self.scenario.value != self.console.mission.site.name and \
                    self.console.mission.site.name in self.scenario.options:
                self.scenario.value = self.console.mission.site.name
        finally:
            self._local.syncing = False

    def refresh(self, status: dict) -> None:
        mission = self.console.mission
        if mission is not self._mission:  # a new mission starts a new plot
            self._mission = mission
            self._plot_t, self._plot_rows = [], []
            if self.plot is not None:
                self.plot.remove()
                self.plot, self._plot_cols = None, []
            self.errors.content = "no estimates yet"
        phase = status["phase"]
        self.phase.content = (f"**Phase:** {phase.replace('_', ' ')} &nbsp; **t** = {status.get('sim_time_s', 0.0):.1f} s"
                              f" &nbsp; **speed** {status.get('speed', 1.0):g}x")
        self.progress.value = float(min(max(status.get("progress") or 0.0, 0.0), 1.0)) * 100.0
        running = phase in ("survey", "exploration")
        self.survey.disabled = phase != "idle"
        self.resume.visible = bool(status.get("uav", {}).get("survey_interrupted"))  # PX4 or a pilot took over
        self.explore.disabled = phase != "map_initialised"
        self.abort.disabled = not running
        held = bool(status.get("estop"))
        self.estop.visible, self.release.visible = not held, held
        self.scenario.disabled = running
        self._sync_params()
        self._plot(status)

    def _plot(self, status: dict) -> None:
        """Every REPORT_PERIOD_S, the (partial) report's errors: UGV initial poses and obstacle centres."""
        now = time.monotonic()
        if now - self._last_report < REPORT_PERIOD_S:
            return
        self._last_report = now
        report = self.console.report()
        rows = [u for u in (report.get("localization") or {}).get("ugvs", []) if u.get("position_error_m") is not None]
        pos = [u["position_error_m"] for u in rows]
        yaw = [u["yaw_error_deg"] for u in rows]
        err = (report.get("obstacles") or {}).get("mean_center_error_m")
        obstacle = math.nan if err is None else float(err)
        t = float(status.get("sim_time_s") or 0.0)
        if (not pos and math.isnan(obstacle)) or (self._plot_t and t <= self._plot_t[-1]):
            return
        self._plot_t.append(t)
        self._plot_rows.append((100 * float(np.mean(pos)) if pos else math.nan,
                                100 * float(np.max(pos)) if pos else math.nan, 100 * obstacle))
        del self._plot_t[:-PLOT_POINTS], self._plot_rows[:-PLOT_POINTS]
        self._draw_plot()
        text = []
        if pos:
            text.append(f"UGV position error mean **{100 * np.mean(pos):.1f} cm**, max {100 * max(pos):.1f} cm; "
                        f"yaw mean **{np.mean(yaw):.2f} deg**")
        if not math.isnan(obstacle):
            text.append(f"obstacle centre error mean **{100 * obstacle:.1f} cm**")
        self.errors.content = "  \n".join(text)

    def _draw_plot(self) -> None:
        """Plot the series that have values, over the samples where all of them do (no NaN reaches uPlot)."""
        t = np.array(self._plot_t)
        rows = np.array(self._plot_rows, dtype=float).T  # (3, N)
        cols = [i for i in range(len(PLOT_SERIES)) if np.isfinite(rows[i]).any()]
        keep = np.isfinite(rows[cols]).all(axis=0)
        if not keep.any():
            return
        data = (t[keep], *rows[cols][:, keep])
        if cols == self._plot_cols:
            self.plot.data = data
            return
        if self.plot is not None:
            self.plot.remove()
        series = [viser.uplot.Series(label="sim time [s]")]
        series += [viser.uplot.Series(label=label, stroke=color, width=2) for label, color in
                   (PLOT_SERIES[i] for i in cols)]
        with self.errors_folder:
            self.plot = self.server.gui.add_uplot(data, tuple(series), scales={"x": {"time": False}},
                                                  title="Localization and obstacle errors", aspect=1.6,
                                                  order=self.errors.order - 0.5)
        self._plot_cols = cols


_HANDSHAKE_PATCH = threading.Lock()


@contextlib.contextmanager
def guarded_handshake(policy: OriginPolicy):
    """Put the console's Host and Origin check in front of the viser server built inside this block.

    viser (1.1) offers no hook on its WebSocket handshake: it builds its server with
    `websockets.asyncio.server.serve` in ViserServer(), which returns once it listens. For that
    call only, `serve` gets a `process_request` that answers 403 to a refused handshake (a page
    of another origin driving the panel) before viser's own HTTP handler sees it.
    """
    original = websockets.asyncio.server.serve

    def serve(handler, *args, process_request=None, **kwargs):
        def guarded(connection, request):
            refused = policy.refusal(request.headers.get("Host"), request.headers.get("Origin"))
            if refused is not None:
                log.warning("refused a 3D view connection: %s", refused[0])
                return connection.respond(403, refused[0] + "\n")
            return None if process_request is None else process_request(connection, request)

        return original(handler, *args, process_request=guarded, **kwargs)

    with _HANDSHAKE_PATCH:
        websockets.asyncio.server.serve = serve
        try:
            yield
        finally:
            websockets.asyncio.server.serve = original


class LiveView:
    """The viser server, its scene and panel, and the thread that feeds them from the mission."""

    def __init__(self, console: Console, *, host: str, port: int, policy: OriginPolicy, rate_hz: float = 10.0):
        self.console = console
        self.period_s = 1.0 / rate_hz
        with guarded_handshake(policy):
            self.server = viser.ViserServer(host=host, port=port, label="UAV exploration", verbose=False)
        self.port = self.server.get_port()  # viser moves to the next free port when `port` is taken
        self.panel = GuiPanel(self.server, console)
        self._mission = None
        self.scene: SceneView | None = None
        # a recording open for replay (app/replay/view.py ReplayView): drawn instead of the mission
        self.replay = None
        self._replay = None
        self._step_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.step()
            except Exception:  # the view must outlive a bad frame
                log.exception("live view update failed")

    def step(self) -> None:
        """Push one snapshot into the scene and one status into the panel."""
        with self._step_lock:
            self._step()

    def _step(self) -> None:
        mission = self.console.mission
        if mission is not self._mission or self.replay is not self._replay:  # new mission, scenario or replay
            self._mission, self._replay = mission, self.replay
            self.scene = SceneView(self.server, mission.site, ghosts=self.console.ghost_scene(),
                                   marker_textures=marker_textures(mission.site, mission.config.localization.dictionary))
            add_layer_controls(self.server, self.scene)  # see helper: the page helper owns where this goes
            sx, sy = mission.site.area
            # an oblique view of the whole arena from its -y side, aimed a little right of its centre
            # so that the arena sits in the part of the view the docked panel leaves free
            cam = self.server.initial_camera
            cam.look_at = (0.58 * sx, 0.45 * sy, 0.0)
            cam.position = (0.58 * sx, -0.9 * sy, 1.15 * max(sx, sy))
            cam.up = (0.0, 0.0, 1.0)
        if self._replay is not None:  # the panel stays the live mission's (its emergency stop too)
            self._replay.draw(self.scene)
            self.panel.refresh(self.console.status())
            return
        snap = self.console.snapshot(mission)
        scene = self.scene
        scene.update_uav(np.asarray(snap["T_map_uav"]))
        scene.update_uav_path(np.asarray(snap["uav_path"]).reshape(-1, 3))
        for name, (x, y, yaw) in snap["ugv_truth"].items():
            scene.update_ugv_truth(name, x, y, yaw)
        for name, (x, y, yaw) in snap["ugv_estimate"].items():
            scene.update_ugv_estimate(name, x, y, yaw)
        scene.update_obstacle_cloud(np.asarray(snap["obstacle_cloud"]).reshape(-1, 3), snap["obstacle_version"])
        scene.update_segmentation(segmentation_of(mission))
        if snap.get("merged_map") is not None:
            grid, data = snap["merged_map"]
            scene.update_map(grid, data, snap["map_version"])
            for name, (x, y, yaw) in snap["ugv_pose_estimate_live"].items():
                scene.update_ugv_live(name, x, y, yaw)
            scene.update_plans(np.asarray(snap["frontiers"]).reshape(-1, 2), snap["paths"], snap["map_version"])
        self.panel.refresh(self.console.status())
