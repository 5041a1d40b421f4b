"""Foxglove live: the console as a Foxglove WebSocket server (foxglove-sdk), so Foxglove or Lichtblick
connect to ws://127.0.0.1:PORT and see the mission as it runs.

- The same topics and messages as the recording: the one sampler (app/export/sampler.py) and the
  one encoding (app/export/mcap_sink.py `encode`: foxglove-sdk's protobuf messages) feed both, at
  the `[recording]` rates. Channels are advertised when a mission is loaded; nothing is sampled while
  no client subscribes, and a sample is encoded only for a channel a client listens to. A new
  subscription makes the next sample resend everything sent only on change (the arena, the map,
  the initial poses), so a client that joins late sees them too.
- The obstacle segmentation parameters (`[obstacles]`, as `obstacles.<key>`) as Foxglove
  parameters. A client's change goes through the console exactly as PATCH /api/params does: all
  or nothing, an invalid value refused with the key, value and allowed range in a status message,
  nothing applied. This socket has no token check, so the parameters are read-only unless
  `foxglove.writable` says otherwise, and always when the console listens beyond loopback.

The server listens on 127.0.0.1 only, on `[foxglove] port` (0: off); it starts and stops with the
console (this router's lifespan, nested in the app's). GET /api/foxglove says where it is.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from contextlib import asynccontextmanager

import foxglove
import foxglove.messages as fm
from fastapi import APIRouter, FastAPI, Request
from foxglove.websocket import Capability, ChannelView, Client
from pydantic import BaseModel, Field

from app.export.mcap_sink import encode
from app.export.sampler import Sampler
from app.mission.mission import Mission, MissionConflict
from app.web.auth import is_loopback
from app.console import Console
from app.export.records import wall_epoch_ns
from app.samples import topic_of
from pipeline.params import ParamError

log = logging.getLogger(__name__)

HOST = "127.0.0.1"  # loopback only, whatever server.host says: the protocol has no authentication
SECTION = "obstacles"  # the parameters served: the segmentation thresholds


def _parameter(name: str, value) -> foxglove.Parameter:
    # a whole float (1.0) would go out as an integer without the hint
    kind = foxglove.ParameterType.Float64 if isinstance(value, float) else None
    return foxglove.Parameter(name, value=value, type=kind)


class FoxgloveLive:
    """The live server of one console. Thread-safe: the mission's stepping thread samples, the SDK's
    threads call the listener methods (`on_*`)."""

    def __init__(self, console: Console, *, port: int, read_only: bool):
        self.console = console
        self.read_only = read_only
        self._lock = threading.Lock()
        self._context = foxglove.Context()  # its own: two consoles in one process never share channels
        self._channels: dict[str, foxglove.Channel] = {}
        self._mission: Mission | None = None
        self._recorder: Sampler | None = None
        self._epoch_ns = 0
        self._subscriptions = 0
        self._resend = False
        self._params_seen = None
        self.server = foxglove.start_server(name="uavexplore console", host=HOST, port=port,
                                            capabilities=[Capability.Parameters], server_listener=self,
                                            context=self._context)
        self.port = self.server.port
        console.runner.observers.append(self.observe)
        log.info("Foxglove live on ws://%s:%d (parameters %s)", HOST, self.port,
                 "read-only: the console is exposed" if read_only else "writable")

    def stop(self) -> None:
        try:
            self.console.runner.observers.remove(self.observe)
        except ValueError:
            pass
        self.server.stop()
        with self._lock:
            for ch in self._channels.values():
                ch.close()
            self._channels.clear()

    # --- streaming ----------------------------------------------------------------------------

    def observe(self, mission: Mission) -> None:
        """After each mission step (the runner's thread): sample it when clients listen."""
        if mission is not self.console.mission:
            return
        try:
            with self._lock:
                if mission is not self._mission:
                    self._load(mission)
                self._publish_params(mission)
                if self._subscriptions <= 0:
                    return
                if self._resend:
                    self._fresh(mission, keep_events=True)
                recorder = self._recorder
            recorder.observe(mission, lambda: self.console.snapshot(mission))
        except Exception:  # a failed live sample must not stop the mission nor its recording
            log.exception("Foxglove live sample failed")

    def _load(self, mission: Mission) -> None:
        """A new mission: its channels advertised (a new scenario may name other UGVs), its sampler fresh."""
        topics = Sampler.topics(u.name for u in mission.site.ugvs)
        for topic in [t for t in self._channels if t not in topics]:
            self._channels.pop(topic).close()
        for topic, message in topics.items():
            if topic not in self._channels:
                self._channels[topic] = foxglove.Channel(topic, message_encoding="protobuf", context=self._context,
                                                         schema=getattr(fm, message).get_schema())
        if self._mission is not None:
            self.server.clear_session()  # a new mission on a new time base: clients drop what they hold
        self._mission, self._epoch_ns = mission, wall_epoch_ns(mission.snapshot().t)
        self._fresh(mission, keep_events=False)

    def _fresh(self, mission: Mission, *, keep_events: bool) -> None:
        seq = self._recorder.next_event if keep_events and self._recorder is not None else 0
        self._recorder = Sampler.from_config(self.console.records.config, self._send)
        self._recorder.next_event = seq
        self._resend = False

    def _send(self, sample) -> None:
        channel = self._channels.get(topic_of(sample))
        if channel is None or not channel.has_sinks():
            return  # nobody listens to this one: not encoded at all
        e = encode(sample, epoch_ns=self._epoch_ns)
        channel.log(e.data, log_time=e.log_time_ns)

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._subscriptions += 1
            self._resend = True

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._subscriptions = max(self._subscriptions - 1, 0)

    # --- parameters ---------------------------------------------------------------------------

    def _values(self) -> dict[str, object]:
        params = getattr(self.console.mission.config, SECTION)
        return {f"{SECTION}.{k}": v for k, v in dataclasses.asdict(params).items()}

    def _publish_params(self, mission: Mission) -> None:
        """Changes made elsewhere (PATCH /api/params, the page, viser) reach Foxglove's parameter panel."""
        params = getattr(mission.config, SECTION)
        if params is not self._params_seen:
            if self._params_seen is not None:
                self.server.publish_parameter_values([_parameter(k, v) for k, v in self._values().items()])
            self._params_seen = params

    def on_get_parameters(self, client: Client, param_names: list[str], request_id: str | None = None):
        values = self._values()
        names = param_names or list(values)
        return [_parameter(n, values[n]) for n in names if n in values]

    def on_set_parameters(self, client: Client, parameters: list[foxglove.Parameter], request_id: str | None = None):
        names = [p.name for p in parameters]
        try:
            if self.read_only:
                raise PermissionError("this console listens beyond loopback: its parameters are read-only "
                                      "over Foxglove (use PATCH /api/params with the token)")
            changes: dict[str, dict] = {}
            for p in parameters:
                section, _, key = p.name.partition(".")
                if section != SECTION or not key:
                    raise ParamError(p.name, p.get_value(), f"only {SECTION}.<key> parameters are served here")
                changes.setdefault(section, {})[key] = p.get_value()
            self.console.set_params(changes)  # the PATCH /api/params path: validated, all or nothing
        except (ParamError, PermissionError, MissionConflict) as exc:
            level = foxglove.StatusLevel.Warning if isinstance(exc, PermissionError) else foxglove.StatusLevel.Error
            log.info("Foxglove parameter change refused: %s", exc)
            self.server.publish_status(f"parameters not changed: {exc}", level)
        values = self._values()  # what holds now: the new values, or the old ones when refused
        return [_parameter(n, values[n]) for n in names if n in values]


# --- the console's side -------------------------------------------------------------------------

class FoxgloveInfo(BaseModel):
    port: int | None = Field(description="the Foxglove WebSocket port on 127.0.0.1 (null: off)")
    url: str | None = Field(None, description="what to open in Foxglove or Lichtblick (Open connection)")
    parameters_writable: bool = Field(False, description="false when the console is exposed beyond loopback")


@asynccontextmanager
async def lifespan(app: FastAPI):
    """Nested in the app's lifespan (FastAPI merges a router's): the console exists already."""
    console: Console = app.state.console
    port = console.mission.config.foxglove.port
    app.state.foxglove = None
    if port:
        try:
            config = console.mission.config
            read_only = not config.foxglove.writable or not is_loopback(config.server.host)
            app.state.foxglove = FoxgloveLive(console, port=port, read_only=read_only)
        except Exception as exc:  # a busy port must not keep the console from serving
            log.warning("Foxglove live not started on %s:%d: %s", HOST, port, exc)
    try:
        yield
    finally:
        if app.state.foxglove is not None:
            app.state.foxglove.stop()


router = APIRouter(prefix="/api", tags=["status"], lifespan=lifespan)


@router.get("/foxglove", response_model=FoxgloveInfo, summary="Where the live Foxglove WebSocket server listens")
def get_foxglove(request: Request) -> FoxgloveInfo:
    live: FoxgloveLive | None = getattr(request.app.state, "foxglove", None)
    if live is None:
        return FoxgloveInfo(port=None)
    return FoxgloveInfo(port=live.port, url=f"ws://{HOST}:{live.port}", parameters_writable=not live.read_only)
