"""The operator console's web API (DESIGN section 6): FastAPI REST + a WebSocket, serving static/.

`create_app(config, provider)` builds the app on a backend provider (app/backends: the embedded
simulator's scenarios); its `lifespan` creates the long-lived things (the console service of
app/console.py around the mission runner, the viser view and GUI, the event broadcaster) and
hands them to routes through the `get_console` dependency, which tests may override.
`serve(config, provider)` runs it under uvicorn on `config.server.host:port`.

Every route and WebSocket needs the operator's token, loopback too (app/web/auth.py: the bearer
header or the session cookie the printed `/?token=` URL sets); every request passes
app/web/guard.py (Host, Origin, token, JSON-only bounded writes, frame protection) before any
body is read. The stop path (E-stop, release, Abort) runs on threads of its own, never in the
worker pool the slow reads share, and a client may hold only a few slow reads at a time.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import secrets
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from fastapi.security import HTTPBearer
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from app.interfaces import BackendProvider, UgvRefused
from app.config import SECTIONS, Config
from app.export import maps as export
from app.export.mcap_sink import McapStream
from app.mission.events import MissionEvent, MissionStatus, Phase
from app.mission.mission import MissionConflict
from app.mission.views import MapImage
from app.viz.panel import LiveView
from app.web import auth
from app.mavlink.transport import TransportError
from app.web.auth import Sessions, is_loopback, resolve_token, token_path
from app.console import Console
from app.web.guard import GuardMiddleware, OriginPolicy, view_ticket
from app.web.slow_clients import HeadersInTime
from app.web import camera, foxglove_live, guided, param_sets, replay, segmentation, ugv_map, view_proxy
from pipeline.params import ParamError, describe, short

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
BROADCAST_PERIOD_S = 0.25  # WebSocket status rate: 4 Hz is smooth for a status bar
STOP_THREADS = 8  # stop-path requests in flight at once; each waits at most for one mission step
SLOW_READS_PER_CLIENT = 4  # recordings, reports and event lists a client may have in flight at once
# uvicorn's settings for the console: a deadline on each request's headers, a short keep-alive
SERVER_OPTIONS = {"http": HeadersInTime, "timeout_keep_alive": 5}


def params_view(config: Config) -> dict[str, dict[str, Any]]:
    """The effective parameters by section, every secret masked."""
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


@dataclass(frozen=True)
class ConsoleStatus(MissionStatus):
    """GET /api/status and the WebSocket's `status`: the mission's status (app/mission/events.py)
    with the console's own figures."""

    speed: Annotated[float | None, Field(description="requested real-time factor")] = None
    behind_s: Annotated[float | None, Field(description="how far the mission lags the requested speed [s]")] = None
    achieved_speed: Annotated[float | None, Field(description="real-time factor achieved over the last 2 s of "
                                                              "wall time")] = None
    previous_mission: Annotated[str | None, Field(description="scenario of the replaced mission whose report and "
                                                              "recording are kept (GET /api/previous/...)")] = None


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    phase: Phase
    scenario: str
    viser_port: int | None = Field(description="port of the 3D view on loopback (null when it is off)")
    viser_path: str | None = Field(None, description="GET this for the 3D view's path on this server (null when it is off)")
    auth_required: bool = Field(True, description="every route needs the token or the session cookie")
    exposed: bool = Field(description="the console listens beyond loopback")
    tls: bool = Field(description="served over HTTPS (server.tls_cert)")
    warnings: list[str] = Field(default_factory=list, description="what makes this console unsafe as set up")
    instance_id: str = Field(description="random per server process: a new one means the console restarted")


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


class EstopPress(BaseModel):
    press: str | None = Field(None, max_length=64, description="one press of a page's stop, the same on each "
                              "of its tries: a try after that press was applied engages nothing again")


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
UNAUTHORIZED = {401: {"model": Detail, "description": "the token or a live session cookie is missing"}}
BUSY = {429: {"model": Detail, "description": "this client already has SLOW_READS_PER_CLIENT slow reads in flight"}}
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
# the OpenAPI security scheme (/docs' Authorize button); the guard middleware enforces it
_bearer = HTTPBearer(auto_error=False, description="every route; a browser uses the session cookie instead")


class SlowReads:
    """At most `per_client` slow reads in flight for each client address; the next is told 429 at
    once rather than queued, so no client can fill the worker pool the other routes share."""

    def __init__(self, per_client: int = SLOW_READS_PER_CLIENT):
        self.per_client = per_client
        self._in_flight: dict[tuple[str, str], int] = {}  # only clients with a read in flight: bounded by the pool

    async def __call__(self, request: Request):
        # one operator's browser and scripts share an address (loopback), not a session
        client = (request.client.host if request.client else "?", request.cookies.get(auth.COOKIE, ""))
        if self._in_flight.get(client, 0) >= self.per_client:
            raise HTTPException(429, f"at most {self.per_client} recordings, reports or event lists at a time "
                                     "per client: wait for the ones in flight")
        self._in_flight[client] = self._in_flight.get(client, 0) + 1
        try:
            yield
        finally:
            left = self._in_flight[client] - 1
            if left:
                self._in_flight[client] = left
            else:
                del self._in_flight[client]


async def slow_read(request: Request):
    async for _ in request.app.state.slow_reads(request):
        yield


Slow = [Depends(slow_read)]


T = TypeVar("T")


async def on_stop_path(request: Request, action: Callable[[], T]) -> T:
    """Run a stop-path action on the stop path's own threads, never in the shared worker pool."""
    return await asyncio.get_running_loop().run_in_executor(request.app.state.stop_pool, action)


# --- routes --------------------------------------------------------------------------------

pages = APIRouter(tags=["page"])
health = APIRouter(prefix="/api", tags=["status"])
scenarios = APIRouter(prefix="/api", tags=["scenario"])
mission_routes = APIRouter(prefix="/api", tags=["mission"])
params = APIRouter(prefix="/api", tags=["params"])
results = APIRouter(prefix="/api", tags=["results"], dependencies=Slow, responses=BUSY)
events = APIRouter(prefix="/api", tags=["events"])


@pages.get("/", response_class=FileResponse, summary="The operator page (from the printed /?token= URL: logs in)")
async def index(request: Request, token: str | None = None) -> Response:
    sessions: Sessions = request.app.state.sessions
    if token is not None:
        if not sessions.token_ok(token):
            return RedirectResponse("/login?failed=1", status_code=303)
        # the token leaves the address bar (and the history) at once; the cookie carries the session
        reply = RedirectResponse("/", status_code=303)
        sessions.set_cookie(reply)
        return reply
    if not sessions.allows(request.headers):
        return RedirectResponse("/login", status_code=303)
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")


@pages.get("/login", response_class=FileResponse, summary="The login form (the token, once per browser session)")
async def login_page() -> FileResponse:
    return FileResponse(STATIC_DIR / "login.html", media_type="text/html")


@health.get("/health", response_model=Health)
def get_health(request: Request, console: ConsoleDep) -> Health:
    live = request.app.state.live
    server = request.app.state.server
    return Health(phase=_phase(console), scenario=console.mission.site.name,
                  viser_port=live.port if live is not None else None,
                  viser_path="/api/view" if live is not None else None, exposed=not is_loopback(server.host),
                  tls=bool(server.tls_cert), warnings=list(request.app.state.warnings),
                  instance_id=request.app.state.instance_id)


class Login(BaseModel):
    token: str | None = Field(None, description="the console's token (or send it as the bearer header)",
                              max_length=512)


@health.post("/session", response_model=Detail, responses=UNAUTHORIZED,
             summary="Log this browser in: the token (in the body or the bearer header) for a session cookie")
async def post_session(request: Request, body: Login) -> JSONResponse:
    sessions: Sessions = request.app.state.sessions
    if not (sessions.token_ok(body.token) or sessions.allows(request.headers)):
        raise HTTPException(401, "wrong token", headers={"WWW-Authenticate": "Bearer"})
    reply = JSONResponse({"detail": f"logged in for {sessions.max_age_s / 3600:g} h"})
    sessions.set_cookie(reply)
    return reply


@health.post("/session/logout", response_model=Detail, responses=UNAUTHORIZED,
             summary="End this browser's session (its cookie no longer opens the console)")
async def post_logout(request: Request) -> JSONResponse:
    sessions: Sessions = request.app.state.sessions
    sessions.revoke(request.cookies.get(auth.COOKIE))
    reply = JSONResponse({"detail": "logged out"})
    reply.delete_cookie(auth.COOKIE, path="/")
    return reply


class StatusBody:
    """GET /api/status's JSON, encoded once per published status (app/console.py) however many
    clients ask for it: at 100 requests/s, validating and encoding each answer anew cost the event
    loop, and the GIL it takes from the stepping thread, more than anything else it did."""

    _schema = TypeAdapter(ConsoleStatus)

    def __init__(self):
        self._last: tuple[dict | None, bytes] = (None, b"")  # (the status encoded, its body): swapped whole

    def __call__(self, status: dict) -> bytes:
        encoded, body = self._last
        if encoded is not status:
            body = self._schema.dump_json(self._schema.validate_python(plain(status)))
            self._last = (status, body)
        return body


@health.get("/status", response_model=ConsoleStatus, summary="Mission phase, UAV telemetry, UGV poses, obstacles")
async def get_status(request: Request, console: ConsoleDep) -> Response:
    # a published sample: answered on the event loop, no worker thread, never waits for the mission
    return Response(request.app.state.status_body(console.status()), media_type="application/json")


@scenarios.get("/scenarios", response_model=ScenarioList)
def get_scenarios(console: ConsoleDep) -> ScenarioList:
    return ScenarioList(current=console.mission.site.name, available=console.scenarios())


@scenarios.post("/scenario", response_model=Accepted,
                responses={**CONFLICT, **INVALID, **UNAUTHORIZED}, summary="Load a built-in scenario (new mission)")
def post_scenario(body: ScenarioRequest, console: ConsoleDep) -> Accepted:
    mission = console.load_scenario(body.name)
    return Accepted(phase=_phase(console), message=f"scenario {mission.site.name} loaded")


@mission_routes.post("/survey", response_model=Accepted,
                     responses={**CONFLICT, **UNAUTHORIZED},
                     summary="Launch the survey flight (409 naming every failed preflight check)")
def post_survey(console: ConsoleDep) -> Accepted:
    console.launch_survey()
    return Accepted(phase=_phase(console), message="survey launched")


@mission_routes.post("/survey/resume", response_model=Accepted,
                     responses={**CONFLICT, **UNAUTHORIZED},
                     summary="Fly an interrupted survey on from where it stopped (PX4 returned the UAV, a pilot took it)")
def post_survey_resume(console: ConsoleDep) -> Accepted:
    console.resume_survey()
    return Accepted(phase=_phase(console), message="survey resumed")


@mission_routes.post("/survey/swap", response_model=Accepted,
                     responses={**CONFLICT, **UNAUTHORIZED},
                     summary="The battery was swapped between two sorties: fly the next one (409 when no swap is "
                             "awaited or the vehicle reports too little charge)")
def post_survey_swap(console: ConsoleDep) -> Accepted:
    console.confirm_swap()
    return Accepted(phase=_phase(console), message="battery swap confirmed: the next sortie takes off")


@mission_routes.post("/explore", response_model=Accepted,
                     responses={**CONFLICT, **UNAUTHORIZED}, summary="Start the UGV exploration (map initialised)")
def post_explore(console: ConsoleDep) -> Accepted:
    console.start_exploration()
    return Accepted(phase=_phase(console), message="exploration started")


@mission_routes.post("/abort", response_model=Accepted, responses=UNAUTHORIZED)
async def post_abort(request: Request, console: ConsoleDep) -> Accepted:
    await on_stop_path(request, console.abort)
    return Accepted(phase=_phase(console), message="abort requested")


@mission_routes.post("/estop", response_model=Accepted, responses=UNAUTHORIZED,
                     summary="Emergency stop: every vehicle stopped now and held until released")
async def post_estop(request: Request, console: ConsoleDep, body: EstopPress | None = None) -> Accepted:
    press = None if body is None else body.press
    if not await on_stop_path(request, lambda: console.emergency_stop(press)):
        return Accepted(phase=_phase(console), message="emergency stop: this press was applied already")
    return Accepted(phase=_phase(console), message="emergency stop engaged")


@mission_routes.post("/estop/release", response_model=Accepted, responses=UNAUTHORIZED,
                     summary="Release the emergency stop (the vehicles stay at rest)")
async def post_estop_release(request: Request, console: ConsoleDep) -> Accepted:
    await on_stop_path(request, console.release_stop)
    return Accepted(phase=_phase(console), message="emergency stop released")


@mission_routes.post("/reset", response_model=Accepted, responses=UNAUTHORIZED,
                     summary="A new mission on the same scenario (aborts a running one)")
def post_reset(console: ConsoleDep) -> Accepted:
    console.reset()
    return Accepted(phase=_phase(console), message="new mission")


@mission_routes.put("/speed", response_model=SpeedReply, responses={**INVALID, **UNAUTHORIZED},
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


@params.patch("/params", response_model=ParamValues, responses={**INVALID, **UNAUTHORIZED},
              summary="Change parameters of the running mission; all or nothing")
def patch_params(console: ConsoleDep,
                 changes: Annotated[ParamValues, Body(examples=[{"obstacles": {"plane_threshold_m": 0.01}}])]) -> dict:
    return plain(params_view(console.set_params(changes)))


@results.get("/report", response_model=Report, summary="The mission report (DESIGN section 6)")
def get_report(console: ConsoleDep) -> dict:
    return plain(console.report())


def _phase(console: Console) -> Phase:
    """The mission's phase in the newest status sample (a command refreshes it before it returns)."""
    return console.status()["phase"]


def _attachment(content: bytes, media_type: str, filename: str) -> Response:
    return Response(content, media_type=media_type, headers={"Content-Disposition": f'attachment; filename="{filename}"'})


def _merged_map(console: Console) -> MapImage:
    merged = console.view().merged_map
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
    snapshot = console.view()
    cloud = snapshot.obstacle_cloud if walls else snapshot.obstacle_cloud_without_walls
    return _attachment(export.cloud_ply(cloud), "application/octet-stream", "obstacles.ply")


def _streamed(recording: McapStream | None, filename: str) -> StreamingResponse:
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


@events.get("/events", response_model=list[MissionEvent], dependencies=Slow, responses=BUSY, summary="Mission events after `since` (WebSocket: WS /api/events)")
def get_events(console: ConsoleDep, since: Annotated[int, Query(ge=0, le=2**62)] = 0) -> list:
    return plain([e.as_dict() for e in console.mission.events(since) if e.seq >= since])


@events.websocket("/events")
async def ws_events(ws: WebSocket, since: int = 0) -> None:
    """Live status and events: first `{"type": "hello", instance_id, status, events}` (instance_id as in
    GET /api/health), then `{"type": "update", status, events}` at 4 Hz with the events since the previous
    message; `{"type": "reset"}` when a new mission replaces the old."""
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

    def __init__(self, console: Console, *, period_s: float = BROADCAST_PERIOD_S, queue_size: int = 16,
                 instance_id: str = ""):
        self.console = console
        self.instance_id = instance_id  # GET /api/health's: the page tells a restarted server by it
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
        return await asyncio.to_thread(lambda: _json({"type": "hello", "instance_id": self.instance_id,
                                                      "status": self.console.status(),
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
            if not self._queues:
                # nobody listens: no poll; a client's hello brings it up to date, and no reset
                # of a mission replaced meanwhile follows it (the page skips events it has by seq)
                self._mission = None
                await asyncio.sleep(self.period_s)
                continue
            try:
                for msg in await asyncio.to_thread(self._poll):
                    self._publish(msg)
            except Exception:  # a failing poll must not end the live feed
                log.exception("status broadcast failed")
            await asyncio.sleep(self.period_s)


# --- the app -------------------------------------------------------------------------------

class InFlight:
    """The HTTP requests being answered (a pure ASGI middleware, counted on the event loop):
    while there are none, the stepping thread does not hand the GIL over for nothing
    (app/mission/runner.py `MissionRunner.contended`). WebSockets are not counted: one is open
    for as long as its page is, and its messages are few and small."""

    def __init__(self, app, *, count: list[int]):
        self.app = app
        self._count = count  # one cell, shared with `busy`: the event loop writes it, the stepping thread reads it

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        self._count[0] += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self._count[0] -= 1


def safety_warnings(server) -> list[str]:
    """What an operator must hear about this console's exposure (log and page)."""
    if is_loopback(server.host) or server.tls_cert:
        return []
    return [f"server.host = {server.host} without TLS: the token and every reading cross the network in clear "
            "(set server.tls_cert and server.tls_key; `python -m app cert` makes a self-signed pair)"]


def create_app(config: Config, provider: BackendProvider, *, view: bool = True, seed: int | None = None,
               console: Console | None = None) -> FastAPI:
    """The console's FastAPI app; `view=False` leaves out the viser server (API-only tests);
    `console`: one made already (serve() makes it first, to say plainly what keeps it from
    starting), else the lifespan makes it. The token is `server.token`, `UAVEXP_TOKEN` or the token
    file's (app/web/auth.py)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        nonlocal console
        console = console or Console(config, provider, seed=seed)
        app.state.console = console
        app.state.live = None
        if view:
            # loopback only, whatever server.host says, and open only to this server's proxy
            # (app/web/view_proxy.py), which the guard puts behind the token
            app.state.live = LiveView(console, host="127.0.0.1", port=config.server.viser_port,
                                      refusal=app.state.policy.refusal, proxy_secret=app.state.view_secret)
        console.runner.contended = lambda: app.state.in_flight[0] > 0
        console.start()
        app.state.broadcaster = Broadcaster(console, instance_id=app.state.instance_id)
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
            app.state.stop_pool.shutdown(wait=False)

    # FastAPIOffline: /docs and /redoc with their assets served from the package, never from a CDN
    app = FastAPIOffline(title="UAV-assisted multi-UGV exploration console", version="0.1.0", lifespan=lifespan,
                  responses=GUARDED,
                  description="REST API of the operator console (DESIGN section 6). Live status and events: "
                              "WebSocket `/api/events`. Every route needs the token (bearer) or the session cookie.",
                  dependencies=[Depends(_bearer)])
    token, _ = resolve_token(config.server)
    app.state.sessions = Sessions(token, hours=config.server.session_hours, secure=bool(config.server.tls_cert),
                                  keep=token_path().parent)
    app.state.view_secret = secrets.token_urlsafe(24)
    app.state.instance_id = secrets.token_hex(8)
    app.state.server = config.server
    app.state.warnings = safety_warnings(config.server)
    app.state.slow_reads = SlowReads()
    app.state.status_body = StatusBody()
    # the stop path's own threads: an E-stop never queues behind the worker pool's slow reads
    app.state.stop_pool = ThreadPoolExecutor(STOP_THREADS, thread_name_prefix="stop-path")
    app.state.policy = OriginPolicy.from_config(config.server)
    app.state.live = None
    app.add_middleware(GuardMiddleware, policy=app.state.policy, sessions=app.state.sessions)
    app.state.in_flight = [0]
    app.add_middleware(InFlight, count=app.state.in_flight)  # outermost: a request counts before the guard reads it
    for router in (pages, health, scenarios, mission_routes, params, results, events, view_proxy.router, view_proxy.api,
                   foxglove_live.router, ugv_map.router,
                   guided.router(console_dep=ConsoleDep, accepted=Accepted, responses={**CONFLICT, **UNAUTHORIZED})):
        app.include_router(router)
    for router in (camera.router, segmentation.router, replay.make_router(
            open_responses={**INVALID, **CONFLICT, **UNAUTHORIZED}, state_responses={**INVALID, **NOT_YET})):
        app.include_router(router)
    app.include_router(param_sets.router(config, get_console=get_console))
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.exception_handler(MissionConflict)
    @app.exception_handler(UgvRefused)  # a robot that cannot be commanded: the operator is told which and why
    async def _conflict(request: Request, exc: MissionConflict | UgvRefused) -> JSONResponse:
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


def _redacted(text: str) -> str:
    """A request path as a log may show it: the login URL's token and the 3D view's ticket cut out."""
    if "token=" in text:
        text = text.partition("?")[0] + "?token=***"
    if view_ticket(text) is not None:
        text = "/view/***/" + text[len("/view/"):].partition("/")[2]
    return text


class _NoTokenInLog(logging.Filter):
    """uvicorn logs each request's path and query (access log, WebSocket lines)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(_redacted(a) if isinstance(a, str) else a for a in record.args)
        return True


def serve(config: Config, provider: BackendProvider) -> int:
    """Run the console under uvicorn on config.server.host:port until interrupted (`python -m app serve`)."""
    import uvicorn

    server = config.server
    for key in ("tls_cert", "tls_key"):
        name = getattr(server, key)
        if name and not Path(name).is_file():
            log.error("server.%s = %r: no such file (`python -m app cert` makes a pair)", key, name)
            return 2
    token, source = resolve_token(server)
    for warning in safety_warnings(server):
        log.warning("%s", warning)
    try:  # the ground link's port taken, a serial device missing: one line, no traceback
        console = Console(config, provider)
    except TransportError as exc:
        log.error("the console cannot start: %s", exc)
        return 2
    app = create_app(config, provider, console=console)
    scheme = "https" if server.tls_cert else "http"
    host = "127.0.0.1" if server.host in ("0.0.0.0", "::") else server.host
    # the one line that carries the token: printed to this terminal, never logged
    print(f"\n  Operator page (logs this browser in):\n    {scheme}://{host}:{server.port}/?token={token}\n"
          f"  The token is in {source}.\n", flush=True)
    for name in ("uvicorn.access", "uvicorn.error"):
        logging.getLogger(name).addFilter(_NoTokenInLog())
    tls = {"ssl_certfile": server.tls_cert, "ssl_keyfile": server.tls_key or None} if server.tls_cert else {}
    uvicorn.run(app, host=server.host, port=server.port, log_level="info", **SERVER_OPTIONS, **tls)
    return 0
