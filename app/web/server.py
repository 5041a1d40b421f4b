"""The operator console's web API (DESIGN section 6): FastAPI REST + a WebSocket, serving static/.

`create_app(config, provider)` builds the app on a backend provider (app/backends: the embedded
simulator's scenarios); its `lifespan` creates the long-lived things (the console service of
app/web/console.py around the mission runner, the viser view and GUI, the event broadcaster) and
hands them to routes through the `get_console` dependency, which tests may override.
`serve(config, provider)` runs it under uvicorn on `config.server.host:port`.

Mutating routes need `Authorization: Bearer <token>` whenever the server listens beyond
loopback; the token comes from `server.token` or the `UAVEXP_TOKEN` environment variable. Every
request, both WebSockets and viser's pass app/web/guard.py (Host, Origin, JSON-only writes).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import math
import os
import secrets
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from pydantic import BaseModel, ConfigDict, Field

from app.backends.interfaces import BackendProvider
from app.config import SECTIONS, Config
from app.export import recording as export
from app.mission.events import Level, Phase
from app.mission.mission import MissionConflict
from app.viz.panel import LiveView
from app.web.console import Console
from app.web.guard import GuardMiddleware, OriginPolicy
from app.web import camera, foxglove_live, guided, param_sets, replay, segmentation, ugv_map, view_proxy
from pipeline.params import ParamError, describe, short

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
BROADCAST_PERIOD_S = 0.25  # WebSocket status rate: 4 Hz is smooth for a status bar


def params_view(config: Config) -> dict[str, dict[str, Any]]:
    """The effective parameters by section, the server token masked."""
    return config.shown()


def plain(obj: Any) -> Any:
    """JSON-safe copy of mission output: numpy to Python, tuples to lists, NaN/inf to None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, np.generic):
        return plain(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# --- schemas -------------------------------------------------------------------------------

class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class UavStatus(_Open):
    mode: str | None = Field(None, description="PX4 flight mode (e.g. OFFBOARD, AUTO_LAND)")
    armed: bool = False
    landed_state: str | None = Field(None, description="MAV_LANDED_STATE name (ON_GROUND, IN_AIR, ...)")
    battery_pct: float | None = Field(None, description="remaining charge [%]")
    altitude_m: float | None = Field(None, description="height above the floor [m]")
    position: list[float | None] | None = Field(None, description="[x, y, z] in map [m] (null parts: no estimate yet)")
    link_up: bool = False
    survey_interrupted: bool = Field(False, description="PX4, the operator or a pilot took the survey over "
                                                        "(resume_available says whether it can fly on)")
    heading_deg: float | None = Field(None, description="ENU yaw [deg] from ATTITUDE (0 = +x, counter-clockwise)")
    ground_speed_mps: float | None = Field(None, description="horizontal speed [m/s] from LOCAL_POSITION_NED")


class UgvStatus(_Open):
    name: str
    marker_id: int
    true_pose: list[float] | None = Field(None, description="[x m, y m, yaw deg] in map (simulated truth)")
    estimated_pose: list[float] | None = Field(None, description="[x m, y m, yaw deg] from the UAV, or null")
    readings: int = Field(0, description="marker readings used by the estimate")


class Alarm(BaseModel):
    id: str = Field(description="battery_low, px4_failsafe, link_lost, ugv_lost:NAME, ugv_retired:NAME, "
                                "contact:NAME, estop")
    severity: Literal["warning", "critical"]
    text: str
    since_s: float = Field(description="mission time [s] it was raised")


class PreflightCheck(BaseModel):
    name: Literal["battery", "link", "estimate", "camera"]
    ok: bool
    detail: str


class Timers(BaseModel):
    survey_s: float | None = Field(None, description="simulated seconds of the survey, frozen when it ended")
    exploration_s: float | None = Field(None, description="simulated seconds of the exploration, frozen when it ended")


class Status(_Open):
    phase: Phase
    progress: float = Field(description="0..1 of the current phase")
    uav: UavStatus
    ugvs: list[UgvStatus]
    obstacle_count: int = Field(description="obstacle and hole clusters the UAV found, arena wall bases excluded")
    wall_cluster_count: int = Field(0, description="clusters on the surveyed area's boundary: the arena's wall bases")
    mission_time_s: float | None = Field(None, description="simulated seconds since the launch (null when idle), "
                                                           "frozen when the mission ended")
    timers: Timers = Field(default_factory=Timers)
    alarms: list[Alarm] = Field(default_factory=list, description="active alarms only; one disappears when its "
                                                                  "cause clears")
    preflight: list[PreflightCheck] = Field(default_factory=list, description="the checks POST /api/survey needs")
    resume_available: bool = Field(False, description="POST /api/survey/resume would succeed now")
    last_error: str | None = None
    sim_time_s: float = Field(description="simulated time [s]")
    speed: float | None = Field(None, description="requested real-time factor")
    behind_s: float | None = Field(None, description="how far the mission lags the requested speed [s]")
    achieved_speed: float | None = Field(None, description="real-time factor achieved over the last 2 s of wall time")
    previous_mission: str | None = Field(None, description="scenario of the replaced mission whose report and "
                                                           "recording are kept (GET /api/previous/...)")
    lost_ugvs: list[str] = Field(default_factory=list, description="UGVs out of service (stopped, not commanded)")
    estop: bool = Field(False, description="the emergency stop is engaged: every vehicle held at rest")


class Event(_Open):
    seq: int
    t: float = Field(description="simulated time [s]")
    level: Level
    source: str
    message: str


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    phase: Phase
    scenario: str
    viser_port: int | None = Field(description="port of the 3D view on loopback (null when it is off)")
    viser_path: str | None = Field(None, description="the 3D view through this server (exposed console: "
                                                     "POST /api/session first), null when reached on viser_port")
    auth_required: bool = Field(description="mutating routes need a bearer token")


class ScenarioList(BaseModel):
    current: str
    available: list[str]


class ScenarioRequest(BaseModel):
    name: str = Field(description="a built-in scenario (GET /api/scenarios)", examples=["full_two_ugvs"])


class SpeedRequest(BaseModel):
    # strict: `true` or `"5"` is a client's mistake, not a speed
    speed: float = Field(strict=True, description="real-time factor; the console offers 1, 5 and 20", examples=[5.0])


class SpeedReply(BaseModel):
    speed: float


class Accepted(BaseModel):
    phase: Phase
    message: str


class ParamProblem(BaseModel):
    key: str
    value: Any = None
    allowed: str
    message: str


class ParamErrorReply(BaseModel):
    detail: ParamProblem


class Detail(BaseModel):
    """Why a request was refused (409 conflict, 401 token, 404 not yet available)."""
    detail: str


class ParamDescription(BaseModel):
    key: str
    type: str
    default: Any = None
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: list[Any] | None = None
    doc: str = ""


ParamValues = dict[str, dict[str, Any]]


class Report(_Open):
    """DESIGN section 6 report (partial while a mission runs)."""
    scenario: Any = None
    seed: int | None = None
    config: dict[str, Any] | None = None
    localization: dict[str, Any] | None = None
    obstacles: dict[str, Any] | None = None
    exploration: dict[str, Any] | None = None
    timing: dict[str, Any] | None = None
    success: dict[str, Any] | None = None
    success_state: dict[str, Literal["pending", "pass", "fail"]] | None = Field(
        None, description="each success criterion: pending until decidable, fail the moment it fails")


CONFLICT = {409: {"model": Detail, "description": "conflicts with the running mission"}}
INVALID = {422: {"model": ParamErrorReply, "description": "names the key, the value and the allowed range"}}
UNAUTHORIZED = {401: {"model": Detail, "description": "bearer token missing or wrong (off loopback)"}}
NOT_YET = {404: {"model": Detail, "description": "not available yet in this mission"}}
GUARDED = {400: {"model": Detail, "description": "Host header not accepted (DNS rebinding guard)"},
           403: {"model": Detail, "description": "Origin not allowed (another site's page)"},
           411: {"model": Detail, "description": "a write without Content-Length"},
           413: {"model": Detail, "description": "a write larger than 64 kB"},
           415: {"model": Detail, "description": "a write that is not application/json"}}


# --- dependencies --------------------------------------------------------------------------

async def get_console(request: Request) -> Console:
    # async: resolved on the event loop, so the status route needs no worker thread at all
    return request.app.state.console


ConsoleDep = Annotated[Console, Depends(get_console)]
_bearer = HTTPBearer(auto_error=False, description="needed on mutating routes when the server is not on loopback")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def require_token(request: Request,
                  credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """Open on loopback; elsewhere `Authorization: Bearer <token>` must match the configured token."""
    token = request.app.state.token
    if token is None:
        return
    if not token or credentials is None or not secrets.compare_digest(credentials.credentials.encode(), token.encode()):
        raise HTTPException(401, "this console listens beyond loopback: send Authorization: Bearer <token>",
                            headers={"WWW-Authenticate": "Bearer"})


Mutating = [Depends(require_token)]


# --- routes --------------------------------------------------------------------------------

pages = APIRouter(tags=["page"])
health = APIRouter(prefix="/api", tags=["status"])
scenarios = APIRouter(prefix="/api", tags=["scenario"])
mission_routes = APIRouter(prefix="/api", tags=["mission"])
params = APIRouter(prefix="/api", tags=["params"])
results = APIRouter(prefix="/api", tags=["results"])
events = APIRouter(prefix="/api", tags=["events"])


@pages.get("/", response_class=FileResponse, summary="The operator page")
def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


@health.get("/health", response_model=Health)
def get_health(request: Request, console: ConsoleDep) -> Health:
    live = request.app.state.live
    exposed = request.app.state.token is not None
    return Health(phase=console.mission.phase, scenario=console.mission.site.name,
                  viser_port=live.port if live is not None else None,
                  viser_path="/viser/" if live is not None and exposed else None, auth_required=exposed)


@health.post("/session", response_model=Detail, dependencies=Mutating, responses=UNAUTHORIZED,
             summary="Open the 3D view for this browser (a cookie derived from the token; exposed console)")
def post_session(request: Request) -> JSONResponse:
    reply = JSONResponse({"detail": "3D view opened for this browser"})
    token = request.app.state.token
    if token:
        reply.set_cookie(view_proxy.COOKIE, view_proxy.view_cookie(token), httponly=True, samesite="strict",
                         path="/viser")
    return reply


@health.get("/status", response_model=Status, summary="Mission phase, UAV telemetry, UGV poses, obstacles")
async def get_status(console: ConsoleDep) -> dict:
    # a cached sample: answered on the event loop, no worker thread, never waits for the mission
    return plain(console.status())


@scenarios.get("/scenarios", response_model=ScenarioList)
def get_scenarios(console: ConsoleDep) -> ScenarioList:
    return ScenarioList(current=console.mission.site.name, available=console.scenarios())


@scenarios.post("/scenario", response_model=Accepted, dependencies=Mutating,
                responses={**CONFLICT, **INVALID, **UNAUTHORIZED}, summary="Load a built-in scenario (new mission)")
def post_scenario(body: ScenarioRequest, console: ConsoleDep) -> Accepted:
    mission = console.load_scenario(body.name)
    return Accepted(phase=mission.phase, message=f"scenario {mission.site.name} loaded")


@mission_routes.post("/survey", response_model=Accepted, dependencies=Mutating,
                     responses={**CONFLICT, **UNAUTHORIZED},
                     summary="Launch the survey flight (409 naming every failed preflight check)")
def post_survey(console: ConsoleDep) -> Accepted:
    console.launch_survey()
    return Accepted(phase=console.mission.phase, message="survey launched")


@mission_routes.post("/survey/resume", response_model=Accepted, dependencies=Mutating,
                     responses={**CONFLICT, **UNAUTHORIZED},
                     summary="Fly an interrupted survey on from where it stopped (PX4 returned the UAV, a pilot took it)")
def post_survey_resume(console: ConsoleDep) -> Accepted:
    console.resume_survey()
    return Accepted(phase=console.mission.phase, message="survey resumed")


@mission_routes.post("/explore", response_model=Accepted, dependencies=Mutating,
                     responses={**CONFLICT, **UNAUTHORIZED}, summary="Start the UGV exploration (map initialised)")
def post_explore(console: ConsoleDep) -> Accepted:
    console.start_exploration()
    return Accepted(phase=console.mission.phase, message="exploration started")


@mission_routes.post("/abort", response_model=Accepted, dependencies=Mutating, responses=UNAUTHORIZED)
def post_abort(console: ConsoleDep) -> Accepted:
    console.abort()
    return Accepted(phase=console.mission.phase, message="abort requested")


@mission_routes.post("/estop", response_model=Accepted, dependencies=Mutating, responses=UNAUTHORIZED,
                     summary="Emergency stop: every vehicle stopped now and held until released")
def post_estop(console: ConsoleDep) -> Accepted:
    console.emergency_stop()
    return Accepted(phase=console.mission.phase, message="emergency stop engaged")


@mission_routes.post("/estop/release", response_model=Accepted, dependencies=Mutating, responses=UNAUTHORIZED,
                     summary="Release the emergency stop (the vehicles stay at rest)")
def post_estop_release(console: ConsoleDep) -> Accepted:
    console.release_stop()
    return Accepted(phase=console.mission.phase, message="emergency stop released")


@mission_routes.post("/reset", response_model=Accepted, dependencies=Mutating, responses=UNAUTHORIZED,
                     summary="A new mission on the same scenario (aborts a running one)")
def post_reset(console: ConsoleDep) -> Accepted:
    console.reset()
    return Accepted(phase=console.mission.phase, message="new mission")


@mission_routes.put("/speed", response_model=SpeedReply, dependencies=Mutating, responses={**INVALID, **UNAUTHORIZED},
                    summary="Simulation speed (real-time factor)")
def put_speed(body: SpeedRequest, console: ConsoleDep) -> SpeedReply:
    return SpeedReply(speed=console.set_speed(body.speed))


@params.get("/params", response_model=ParamValues, summary="Effective parameters by config.toml section")
def get_params(console: ConsoleDep) -> dict:
    return plain(params_view(console.mission.config))


@params.get("/params/schema", response_model=dict[str, list[ParamDescription]],
            summary="Every parameter's type, default, unit and allowed range")
def get_params_schema() -> dict:
    return plain({name: describe(cls) for name, cls in SECTIONS.items()})


@params.patch("/params", response_model=ParamValues, dependencies=Mutating, responses={**INVALID, **UNAUTHORIZED},
              summary="Change parameters of the running mission; all or nothing")
def patch_params(console: ConsoleDep,
                 changes: Annotated[ParamValues, Body(examples=[{"obstacles": {"plane_threshold_m": 0.01}}])]) -> dict:
    return plain(params_view(console.set_params(changes)))


@results.get("/report", response_model=Report, summary="The mission report (DESIGN section 6)")
def get_report(console: ConsoleDep) -> dict:
    return plain(console.report())


def _attachment(content: bytes, media_type: str, filename: str) -> Response:
    return Response(content, media_type=media_type, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


def _merged_map(console: Console):
    merged = console.mission.merged_map()
    if merged is None:
        raise HTTPException(404, "no merged map yet: it exists once the UGV poses initialise it")
    return merged


@results.get("/map.pgm", response_class=Response, responses={**NOT_YET, 200: {"content": {"image/x-portable-graymap": {}}}},
             summary="Merged map as a map_server PGM")
def get_map_pgm(console: ConsoleDep) -> Response:
    _, data = _merged_map(console)
    return _attachment(export.map_pgm(data), "image/x-portable-graymap", "map.pgm")


@results.get("/map.yaml", response_class=Response, responses={**NOT_YET, 200: {"content": {"application/x-yaml": {}}}},
             summary="map_server YAML for map.pgm")
def get_map_yaml(console: ConsoleDep) -> Response:
    grid, _ = _merged_map(console)
    return _attachment(export.map_yaml(grid, image="map.pgm").encode(), "application/x-yaml", "map.yaml")


@results.get("/obstacles.ply", response_class=Response, responses={200: {"content": {"application/octet-stream": {}}}},
             summary="Obstacle cloud (map frame) as binary PLY, the arena's wall bases left out unless walls=true")
def get_obstacles_ply(console: ConsoleDep, walls: bool = False) -> Response:
    mission = console.mission
    cloud = mission.obstacle_cloud() if walls else mission.obstacle_cloud_without_walls()
    return _attachment(export.cloud_ply(cloud), "application/octet-stream", "obstacles.ply")


def _streamed(recording: export.McapStream | None, filename: str) -> StreamingResponse:
    if recording is None:
        raise HTTPException(404, "nothing recorded yet: the recording starts with the survey")
    return StreamingResponse(recording.chunks(), media_type="application/octet-stream",
                             headers={"Content-Disposition": f'attachment; filename="{filename}"'})


@results.get("/record.mcap", response_class=StreamingResponse,
             responses={**NOT_YET, 200: {"content": {"application/octet-stream": {}}}},
             summary="Mission recording as MCAP (Foxglove schemas), streamed as it is on disk")
def get_record_mcap(console: ConsoleDep) -> StreamingResponse:
    return _streamed(console.recording(), f"{console.mission.site.name}.mcap")


def _previous(console: Console):
    kept = console.records.previous
    if kept is None:
        raise HTTPException(404, "no previous mission: it is kept after a Reset or a scenario change "
                                 "until the next mission ends")
    return kept


@results.get("/previous/report", response_model=Report, responses=NOT_YET,
             summary="The report of the mission before the current one (kept until the current one ends)")
def get_previous_report(console: ConsoleDep) -> dict:
    return plain(_previous(console).report)


@results.get("/previous/record.mcap", response_class=StreamingResponse,
             responses={**NOT_YET, 200: {"content": {"application/octet-stream": {}}}},
             summary="The recording of the mission before the current one")
def get_previous_record_mcap(console: ConsoleDep) -> StreamingResponse:
    kept = _previous(console)
    return _streamed(kept.recording, f"{kept.scenario}-previous.mcap")


@results.get("/record.bag.zip", response_class=Response, responses={200: {"content": {"application/zip": {}}}},
             summary="Mission recording as a rosbag2 (MCAP storage, CDR, standard ROS 2 types), zipped")
def get_record_rosbag(console: ConsoleDep) -> Response:
    session = console.runner.session
    name = f"{session.mission.site.name}_bag"
    return _attachment(session.rosbag.zip_bytes(name), "application/zip", f"{name}.zip")


@events.get("/events", response_model=list[Event], summary="Mission events after `since` (WebSocket: WS /api/events)")
def get_events(console: ConsoleDep, since: Annotated[int, Query(ge=0, le=2**62)] = 0) -> list:
    return plain([e.as_dict() for e in console.mission.events(since) if e.seq >= since])


@events.websocket("/events")
async def ws_events(ws: WebSocket, since: int = 0) -> None:
    """Live status and events: first `{"type": "hello", status, events}`, then `{"type": "update", status, events}`
    at 4 Hz with the events since the previous message; `{"type": "reset"}` when a new mission replaces the old."""
    await ws.accept()
    hub: Broadcaster = ws.app.state.broadcaster
    queue = hub.subscribe()
    try:
        await ws.send_text(await hub.hello(since))
        while True:
            await ws.send_text(await queue.get())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(queue)


# --- live fan-out --------------------------------------------------------------------------

def _json(msg: dict) -> str:
    """A WebSocket message's text, as Starlette's send_json writes it."""
    return json.dumps(plain(msg), separators=(",", ":"), ensure_ascii=False)


class Broadcaster:
    """Polls the mission once per period and fans the same message out to every WebSocket client.

    One poll for all clients, off the event loop (the mission's lock may be held by its stepping
    thread), and one JSON encoding of each message for all of them, off the loop too (50 clients
    at 4 Hz encoded the same status 200 times a second on it); a slow client's queue drops its
    oldest message rather than grow or stall the others.
    """

    def __init__(self, console: Console, *, period_s: float = BROADCAST_PERIOD_S, queue_size: int = 16):
        self.console = console
        self.period_s = period_s
        self.queue_size = queue_size
        self._queues: set[asyncio.Queue] = set()
        self._mission = None
        self._last_seq = -1

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self.queue_size)
        self._queues.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self._queues.discard(q)

    async def hello(self, since: int) -> str:
        m = self.console.mission
        return await asyncio.to_thread(lambda: _json({"type": "hello", "status": self.console.status(),
                                                      "events": [e.as_dict() for e in m.events(since) if e.seq >= since]}))

    def _poll(self) -> list[str]:
        m = self.console.mission
        out = []
        if m is not self._mission:
            if self._mission is not None:
                out.append(_json({"type": "reset"}))
            self._mission, self._last_seq = m, -1
        status = self.console.status()
        new = [e for e in m.events(max(self._last_seq, 0)) if e.seq > self._last_seq]
        if new:
            self._last_seq = new[-1].seq
        out.append(_json({"type": "update", "status": status, "events": [e.as_dict() for e in new]}))
        return out

    def _publish(self, msg: str) -> None:
        for q in list(self._queues):
            if q.full():
                q.get_nowait()
            q.put_nowait(msg)

    async def run(self) -> None:
        while True:
            try:
                for msg in await asyncio.to_thread(self._poll):
                    self._publish(msg)
            except Exception:  # a failing poll must not end the live feed
                log.exception("status broadcast failed")
            await asyncio.sleep(self.period_s)


# --- the app -------------------------------------------------------------------------------

def configured_token(config: Config) -> str | None:
    """The bearer token mutating routes need, or None on loopback (open)."""
    if is_loopback(config.server.host):
        return None
    return config.server.token or os.environ.get("UAVEXP_TOKEN") or ""


def create_app(config: Config, provider: BackendProvider, *, view: bool = True, seed: int | None = None) -> FastAPI:
    """The console's FastAPI app; `view=False` leaves out the viser server (API-only tests)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        console = Console(config, provider, seed=seed)
        app.state.console = console
        app.state.live = None
        if view:
            # loopback only, whatever server.host says: the 3D view's panel has no token check
            app.state.live = LiveView(console, host="127.0.0.1", port=config.server.viser_port,
                                      policy=app.state.policy)
        console.start()
        app.state.broadcaster = Broadcaster(console)
        task = asyncio.create_task(app.state.broadcaster.run())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if app.state.live is not None:
                app.state.live.stop()
            console.stop()

    # FastAPIOffline: /docs and /redoc with their assets served from the package, never from a CDN
    app = FastAPIOffline(title="UAV-assisted multi-UGV exploration console", version="0.1.0", lifespan=lifespan,
                  responses=GUARDED,
                  description="REST API of the operator console (DESIGN section 6). Live status and events: "
                              "WebSocket `/api/events`. Mutating routes need a bearer token off loopback.")
    app.state.token = configured_token(config)
    app.state.policy = OriginPolicy.from_config(config.server)
    app.state.live = None
    app.add_middleware(GuardMiddleware, policy=app.state.policy)
    for router in (pages, health, scenarios, mission_routes, params, results, events, view_proxy.router,
                   foxglove_live.router, ugv_map.router,
                   guided.router(console_dep=ConsoleDep, mutating=Mutating, accepted=Accepted,
                                 responses={**CONFLICT, **UNAUTHORIZED})):
        app.include_router(router)
    for router in (camera.router, segmentation.router, replay.make_router(
            Mutating, open_responses={**INVALID, **CONFLICT, **UNAUTHORIZED}, state_responses={**INVALID, **NOT_YET})):
        app.include_router(router)
    app.include_router(param_sets.router(config, mutating=Mutating, get_console=get_console))
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.exception_handler(MissionConflict)
    async def _conflict(request: Request, exc: MissionConflict) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(ParamError)
    async def _param_error(request: Request, exc: ParamError) -> JSONResponse:
        detail = ParamProblem(key=exc.key, value=plain(short(exc.value)), allowed=exc.allowed, message=str(exc))
        return JSONResponse({"detail": detail.model_dump(mode="json")}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # the documented 422 body (ParamProblem) for a malformed request too, with the value cut short
        first = exc.errors()[0] if exc.errors() else {"loc": ("body",), "msg": "invalid request"}
        key = ".".join(str(p) for p in first.get("loc", ()) if p != "body") or "body"
        value = first.get("input")
        detail = ParamProblem(key=key, value=plain(short(value)), allowed=first.get("msg", ""),
                              message=f"{key} = {short(value)!r}: {first.get('msg', '')}")
        return JSONResponse({"detail": detail.model_dump(mode="json")}, status_code=422)

    return app


def write_token(token: str) -> Path:
    """Keep a generated token where only this user can read it (never in a log line)."""
    base = Path(os.environ.get("XDG_RUNTIME_DIR") or Path.home() / ".cache")
    path = base / "uavexp" / "token"
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(path, 0o600)
    return path


def serve(config: Config, provider: BackendProvider) -> int:
    """Run the console under uvicorn on config.server.host:port until interrupted (`python -m app serve`)."""
    import uvicorn

    if configured_token(config) == "":
        token = secrets.token_urlsafe(18)
        os.environ["UAVEXP_TOKEN"] = token
        path = write_token(token)
        log.warning("server.host = %s is not loopback and no token is set: a generated token is in %s "
                    "(readable by this user only)", config.server.host, path)
    app = create_app(config, provider)
    log.info("operator page on http://%s:%d/  (3D view on port %d)", config.server.host, config.server.port,
             config.server.viser_port)
    uvicorn.run(app, host=config.server.host, port=config.server.port, log_level="info")
    return 0
