"""The viser side of the console: the live 3D view fed from mission snapshots, and its panel.

:class:`LiveView` owns the viser server, the :class:`~app.viz.scene.SceneView` (scene drawing) and the
:class:`GuiPanel` (view options and the error plot; the controls are on the operator page only), and
a thread that pushes mission snapshots into them at `rate_hz`. It fits every client's camera to the
arena when a client connects and whenever the mission (scenario) changes, and holds it there until
the operator moves it.
Only app/viz touches viser.
"""

from __future__ import annotations

import contextlib
import secrets
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable

import cv2
import numpy as np
import viser
import viser.transforms as vtf
import viser.uplot
import websockets.asyncio.server

from app.viz.layers import add_layer_controls, segmentation_of
from app.viz.scene import STATE_ESTIMATE, STATE_LOCATED, SceneView, scene_area
from app.console import Console


log = logging.getLogger(__name__)

PLOT_POINTS = 600  # samples kept in the error plot
PLOT_SERIES = (("UGV mean [cm]", "#1f77b4"), ("UGV max [cm]", "#ff7f0e"), ("obstacle centre [cm]", "#2ca02c"))
REPORT_PERIOD_S = 1.0  # the errors come from the (partial) report, which costs more than a status
# the arena as the camera must show it: its floor corners, and its walls' tops [m]
ARENA_HEIGHTS_M = (0.0, 0.5)
VIEW_ELEVATION_DEG = 55.0  # the oblique default view, from the arena's -y side
VIEW_MARGIN = 0.9  # the arena fills at most this fraction of the view's width and height
ASSUMED_ASPECT = 1.3  # a client's canvas before it reports its own (then it is fitted again)
POSE_ATOL_M = 1e-3  # a reported camera pose within this of one the server set is that one
ASPECT_RTOL = 0.01  # a view whose width/height changed by more than this has changed shape
PUT_KEPT = 8  # poses remembered per client that a late report from it may still show
UNSEEN_PERIOD_S = 1.0  # [s of wall time] between updates of a view nobody is connected to


def marker_textures(site, dictionary: str) -> dict[int, np.ndarray]:
    """RGB images (H, W, 3) of each UGV's ArUco marker, for the scene's ghosts."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    out = {}
    for u in site.ugvs:
        img = cv2.aruco.generateImageMarker(d, u.marker_id, 140, borderBits=1)
        out[u.marker_id] = np.repeat(np.pad(img, 10, constant_values=255)[..., None], 3, axis=2)
    return out


def arena_view(area: tuple[float, float], *, fov_rad: float, aspect: float, top: bool = False,
               elevation_deg: float = VIEW_ELEVATION_DEG, margin: float = VIEW_MARGIN
               ) -> tuple[np.ndarray, np.ndarray]:
    """(position, look_at) [m] in map of a camera that shows the whole arena `area` = (sx, sy).

    The camera looks at the arena's centre from its -y side at `elevation_deg` (straight down
    with `top`), as close as it can while every corner of the arena's floor and wall tops stays
    inside `margin` of a pinhole view of vertical field of view `fov_rad` and width/height `aspect`.
    For a point q (relative to the centre) and the view direction u (centre to camera), the
    camera at distance d sees q at depth d - q.u, so q fits when d >= q.u + |q.r| / tan(hfov/2)
    (and likewise with the camera's up axis and the vertical fov): d is the largest such bound.
    """
    sx, sy = area
    centre = np.array([0.5 * sx, 0.5 * sy, 0.0])
    el = math.radians(89.0 if top else elevation_deg)  # not quite 90: the camera's up stays +y
    u = np.array([0.0, -math.cos(el), math.sin(el)])  # centre -> camera
    right = np.array([1.0, 0.0, 0.0])  # the camera looks along -u; its right is +x, its up v
    v = np.cross(right, -u)
    v /= np.linalg.norm(v)
    tan_v = margin * math.tan(fov_rad / 2.0)
    tan_h = margin * math.tan(fov_rad / 2.0) * aspect
    corners = np.array([(x, y, z) for x in (0.0, sx) for y in (0.0, sy) for z in ARENA_HEIGHTS_M]) - centre
    along = corners @ u
    d = float(np.max(np.maximum(along + np.abs(corners @ right) / tan_h, along + np.abs(corners @ v) / tan_v)))
    return centre + d * u, centre


class GuiPanel:
    """viser's sidebar: view options and the error plot only.

    The mission controls and the segmentation thresholds live on the operator page alone, so two
    sets of controls can never disagree (issue 15); this panel starts minimized to a rail so the
    3D view gets the whole frame. `refresh(status)` keeps the plot in step with the mission.
    """

    def __init__(self, server: viser.ViserServer, console: Console, *, fit_view: Callable[[bool], None]):
        self.server = server
        self.console = console
        self._plot_t: list[float] = []
        self._plot_rows: list[tuple[float, float, float]] = []
        self._last_report = 0.0
        self._mission = None
        gui = server.gui
        gui.configure_theme(control_width="medium", show_share_button=False)
        gui.main_panel.dock_right()  # beside the scene, not over it
        gui.main_panel.set_width(260)
        gui.main_panel.minimize()  # the 3D view first: one click opens the view options and the plot

        with gui.add_folder("View"):
            self.fit = gui.add_button("Fit the arena", icon=viser.Icon.FOCUS_2)
            self.top = gui.add_button("Top view", icon=viser.Icon.ARROWS_MAXIMIZE)
            gui.add_markdown("Mission controls and tuning: on the console page.")
        with gui.add_folder("Errors") as self.errors_folder:
            self.plot = None  # added with the first finite sample: viser's uPlot draws nothing after empty or NaN data
            self._plot_cols: list[int] = []
            self.errors = gui.add_markdown("no estimates yet")

        self.fit.on_click(lambda _: fit_view(False))
        self.top.on_click(lambda _: fit_view(True))

    # --- outputs -----------------------------------------------------------------------------

    def refresh(self, status: dict) -> None:
        mission = self.console.mission
        if mission is not self._mission:  # a new mission starts a new plot
            self._mission = mission
            self._plot_t, self._plot_rows = [], []
            if self.plot is not None:
                self.plot.remove()
                self.plot, self._plot_cols = None, []
            self.errors.content = "no estimates yet"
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
        t = status.get("mission_time_s")  # the page's one time base: from the launch
        if t is None or (not pos and math.isnan(obstacle)) or (self._plot_t and t <= self._plot_t[-1]):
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
        series = [viser.uplot.Series(label="mission time T+ [s]")]
        series += [viser.uplot.Series(label=label, stroke=color, width=2) for label, color in
                   (PLOT_SERIES[i] for i in cols)]
        with self.errors_folder:
            self.plot = self.server.gui.add_uplot(data, tuple(series), scales={"x": {"time": False}},
                                                  title="Localization and obstacle errors", aspect=1.6,
                                                  order=self.errors.order - 0.5)
        self._plot_cols = cols


_HANDSHAKE_PATCH = threading.Lock()
PROXY_HEADER = "x-uavexp-view"  # carries the per-process secret viser requires (never to a browser)


# the console's Host/Origin check (app/web/guard.py OriginPolicy.refusal): (why, status) or None
Refusal = Callable[[str | None, str | None], tuple[str, int] | None]


@contextlib.contextmanager
def guarded_handshake(refusal: Refusal, proxy_secret: str):
    """Put the console's Host and Origin check, and the proxy's secret, in front of the viser
    server built inside this block.

    viser (1.1) offers no hook on its WebSocket handshake: it builds its server with
    `websockets.asyncio.server.serve` in ViserServer(), which returns once it listens. For that
    call only, `serve` gets a `process_request` that answers 403 to a refused request (a page of
    another origin driving the panel, or anything but the console's own proxy, app/web/view_proxy.py:
    another local user) before viser's own HTTP handler sees it.
    """
    original = websockets.asyncio.server.serve

    def serve(handler, *args, process_request=None, **kwargs):
        def guarded(connection, request):
            refused = refusal(request.headers.get("Host"), request.headers.get("Origin"))
            if refused is None and not secrets.compare_digest(
                    (request.headers.get(PROXY_HEADER) or "").encode(), proxy_secret.encode()):
                refused = ("the 3D view opens through the console's page (its /viser/ path), with the token", 403)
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


def _aspect(client: viser.ClientHandle) -> float | None:
    """A client's canvas width / height, None until it has reported its camera (viser asserts)."""
    try:
        return client.camera.aspect
    except AssertionError:
        return None


def _settled(camera: viser.CameraHandle) -> bool:
    """The report's look_at lies ahead of its camera. The viser client reports the camera-controls'
    target as it will be but the camera as drawn, so a report made between a move's start and the
    next frame (a canvas resize then, or its connect timer: CameraControls.tsx sendCamera) shows a
    pose no one set or chose."""
    forward = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()[:, 2]  # OpenCV: +z forward
    ahead = np.asarray(camera.look_at) - np.asarray(camera.position)
    return float(forward @ ahead) > (1.0 - 1e-6) * float(np.linalg.norm(ahead))


def _same_pose(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    """Two (position, look_at) camera poses [m] the same within POSE_ATOL_M."""
    return all(np.allclose(u, v, rtol=0.0, atol=POSE_ATOL_M) for u, v in zip(a, b))


@dataclasses.dataclass
class _Hold:
    """A client's camera as fitted: (position, look_at) for its view's aspect."""

    position: np.ndarray
    look_at: np.ndarray
    aspect: float
    top: bool

    def shows(self, camera: viser.CameraHandle) -> bool:
        return _same_pose((camera.position, camera.look_at), (self.position, self.look_at))


class LiveView:
    """The viser server, its scene and panel, and the thread that feeds them from the mission."""

    def __init__(self, console: Console, *, host: str, port: int, refusal: Refusal, proxy_secret: str,
                 rate_hz: float = 10.0):
        self.console = console
        self.period_s = 1.0 / rate_hz
        with guarded_handshake(refusal, proxy_secret):
            self.server = viser.ViserServer(host=host, port=port, label="UAV exploration", verbose=False)
        self.port = self.server.get_port()  # viser moves to the next free port when `port` is taken
        self.panel = GuiPanel(self.server, console, fit_view=self.fit_cameras)
        self._mission = None
        self.scene: SceneView | None = None
        self._drawn: tuple[object, object] = (None, None)  # the scene and the published snapshot drawn last
        self._area: tuple[float, float] | None = None  # what the scene covers (a replay's arena, or the site's)
        # a recording open for replay (app/replay/view.py ReplayView): drawn instead of the mission
        self.replay = None
        self._replay = None
        self._step_lock = threading.Lock()
        # client id -> its camera's fit to the current arena (_Hold), or None once the operator moved
        # it (theirs from then on); a client not in it is fitted on its next report; a new arena empties it
        self._holds: dict[int, _Hold | None] = {}
        # client id -> the poses the server put its camera in, or found it in when fitting it (newest
        # last, PUT_KEPT of them): a late report may show any; with the initial camera's, old and new
        self._put: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._initial_poses: list[tuple[np.ndarray, np.ndarray]] = []
        self._top = False
        self._fit_lock = threading.RLock()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    # --- camera ------------------------------------------------------------------------------

    def fit_cameras(self, top: bool = False) -> None:
        """Fit the camera of every client (and of those yet to connect) to the current arena."""
        self._fit_initial(top)
        self._fit_clients(top)

    def _fit_initial(self, top: bool) -> None:
        """Fit viser's initial camera: a new client's first view, its "Reset View", and where the
        viser client puts every camera whenever the scene's up direction is set (its
        InitialCameraSetter), as SceneView does for every new scene. Set before such a scene, the
        reset lands on this arena; fitted to the narrowest connected view, it shows all of it in each."""
        aspects = [a for a in map(_aspect, self.server.get_clients().values()) if a is not None]
        initial = self.server.initial_camera
        position, look_at = arena_view(self._area or self.console.mission.site.area, fov_rad=initial.fov,
                                       aspect=min(aspects, default=ASSUMED_ASPECT), top=top)
        with self._fit_lock:
            self._top = top
            self._holds.clear()
            # a reset lands on the old or the new one (or, had their messages come apart, a mix)
            self._initial_poses = [(p, q) for p in (np.array(initial.position, float), position)
                                   for q in (np.array(initial.look_at, float), look_at)]
        with self.server.atomic():  # one message window: a client's reset never sees half of it
            initial.up = (0.0, 0.0, 1.0)
            initial.look_at = tuple(look_at)
            initial.position = tuple(position)

    def _fit_clients(self, top: bool) -> None:
        for client in self.server.get_clients().values():
            self._fit_client(client, top=top)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.on_update(self._on_camera)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._fit_lock:
            self._holds.pop(client.client_id, None)
            self._put.pop(client.client_id, None)

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        """A client's camera report (its canvas size too). Not yet fitted to this arena: fit it
        (the aspect is known now). Fitted and still there: fitted again if its view changed shape
        (the side panel, a banner), so the whole arena stays in it. At a pose the server put it in
        before: the viser client's doing (a report made before it applied the fit, or its camera
        reset to the initial one when a scene sets the up direction; that reset and the fit come on
        two unordered message streams), so the fit is sent again. Any other pose is the operator's,
        and the camera is theirs until the next fit."""
        client = camera.client
        with self._fit_lock:
            if client.client_id not in self._holds:
                self._fit_client(client, top=self._top)
                return
            hold = self._holds[client.client_id]
            if hold is None or not _settled(camera):  # the operator's; or mid-move: the next report tells
                return
            if hold.shows(camera):
                if abs(camera.aspect - hold.aspect) > ASPECT_RTOL * hold.aspect:
                    self._fit_client(client, top=hold.top)
                return
            pose = (camera.position, camera.look_at)
            if any(_same_pose(pose, p) for p in self._put.get(client.client_id, []) + self._initial_poses):
                self._fit_client(client, top=hold.top)
            else:
                self._holds[client.client_id] = None

    def _fit_client(self, client: viser.ClientHandle, *, top: bool = False) -> None:
        camera = client.camera
        aspect = _aspect(client)
        if aspect is None:  # not reported yet: fitted on its first report
            return
        position, look_at = arena_view(self._area or self.console.mission.site.area, fov_rad=camera.fov, aspect=aspect,
                                       top=top)
        with self._fit_lock:
            before = (np.array(camera.position, float), np.array(camera.look_at, float))
            put = self._put.get(client.client_id, []) + [before, (position, look_at)]
            self._put[client.client_id] = put[-PUT_KEPT:]
            self._holds[client.client_id] = _Hold(position, look_at, aspect, top)
            with client.atomic():
                camera.up_direction = (0.0, 0.0, 1.0)
                camera.position = tuple(position)  # moves look_at along; set it after (viser's rule)
                camera.look_at = tuple(look_at)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.server.stop()

    def _run(self) -> None:
        unseen_next = 0.0
        while not self._stop.wait(self.period_s):
            if not self.server.get_clients():
                # nobody looks: drawn at UNSEEN_PERIOD_S only (its updates take CPU and the GIL from
                # the stepping thread), so the scene stays built and near current (the replay's
                # /api/replay/state reads it) for a client that connects; the next update brings
                # that client up to date
                now = time.monotonic()
                if now < unseen_next:
                    continue
                unseen_next = now + UNSEEN_PERIOD_S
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
        new_mission = mission is not self._mission
        # a new mission, scenario or replay, or the replay's arena known (from its first state)
        if new_mission or self.replay is not self._replay or (
                self._replay is not None and getattr(self._replay, "arena", None) is not self.scene.arena):
            self._mission, self._replay = mission, self.replay
            # a replay draws the arena it recorded (app/replay/view.py), the live one is back after it
            arena = None if self._replay is None else getattr(self._replay, "arena", None)
            area = scene_area(mission.site, arena)
            refit = new_mission or area != self._area
            self._area = area
            if refit:  # before the scene, whose up direction puts every camera at the initial one
                self._fit_initial(top=False)
            self.scene = SceneView(self.server, mission.site, ghosts=self.console.ghost_scene(), arena=arena,
                                   marker_textures=marker_textures(mission.site, mission.config.localization.dictionary))
            add_layer_controls(self.server, self.scene)  # the "Layers" folder, bound to this scene
            if refit:
                self._fit_clients(top=False)  # a new arena: every view shows all of it (an 8x6 m one too)
        if self._replay is not None:  # the panel stays the live mission's (its emergency stop too)
            self._replay.draw(self.scene)
            self.panel.refresh(self.console.status())
            return
        view = self.console.view()  # the published one: the 3D view never waits for a step
        if self.console.mission is not mission:
            return  # replaced since the scene was built: the next update draws the new one
        scene = self.scene
        if self._drawn[0] is scene and self._drawn[1] is view:  # drawn already: nothing was published since
            return
        self._drawn = (scene, view)
        snap = self.console.snapshot(mission, view)
        scene.update_uav(np.asarray(snap["T_map_uav"]))
        scene.update_uav_path(np.asarray(snap["uav_path"]).reshape(-1, 3))
        for name, (x, y, yaw) in snap["ugv_truth"].items():
            scene.update_ugv_truth(name, x, y, yaw)
        live = snap.get("ugv_pose_estimate_live") or {}
        for name, (x, y, yaw) in snap["ugv_estimate"].items():
            scene.update_ugv_estimate(name, x, y, yaw)  # the start estimate, where it stays
            if name not in live:  # its current pose: the UAV's fix until its own estimate runs
                scene.update_ugv_live(name, x, y, yaw, STATE_LOCATED)
        for name, (x, y, yaw) in live.items():
            scene.update_ugv_live(name, x, y, yaw, STATE_ESTIMATE)
        scene.update_watch(snap.get("beliefs") or {}, snap.get("watch_target"))
        scene.update_obstacle_cloud(np.asarray(snap["obstacle_cloud"]).reshape(-1, 3), snap["obstacle_version"])
        scene.update_segmentation(segmentation_of(mission, view))
        if snap.get("merged_map") is not None:
            grid, data = snap["merged_map"]
            scene.update_map(grid, data, snap["map_version"])
            scene.update_plans(np.asarray(snap["frontiers"]).reshape(-1, 2), snap["paths"], snap["map_version"])
        self.panel.refresh(self.console.status())
