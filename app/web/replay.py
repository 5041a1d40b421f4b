"""Replay of a recording in the console (issue 15, section 6): open one, scrub it, go back to live.

- GET /api/replay/recordings: the current mission's recording, the previous mission's, and every
  file in `recording.dir`, newest first (across restarts: the console never deletes one), each with
  a label, its size and whether it was closed; and the replay open now, if any.
- POST /api/replay/open {name}: "current", "previous" or a file name from that list (a bare
  name: no path, no traversal). Indexes it (app/replay/reader.py) and shows it in the 3D view.
- GET /api/replay/state?t=: status, report and events as recorded at `t` [s from the recording's
  start]; the 3D view follows the latest state asked for, and `view` says what it draws now.
- POST /api/replay/close: back to the live mission in the 3D view.
- GET /api/replay/recordings/{name}: download a past recording of that list by its file name (the
  current and the previous mission's are GET /api/record.mcap and /api/previous/record.mcap); a
  name that is not a file listed in `recording.dir` is 404.

A replay changes nothing of the mission: it keeps running, and every command (Stop, the
emergency stop) acts on it as before; like every route, these need the operator's token.
"""

from __future__ import annotations

import logging
import re
import threading
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path as PathParam, Query, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from app.replay.reader import RecordingError, RecordingIndex
from app.replay.view import ReplayView
from app.export.records import is_closed, recording_label, recordings_in
from pipeline.params import ParamError

log = logging.getLogger(__name__)

FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,200}\.mcap$")
SPECIAL = ("current", "previous")
EVENTS_SHOWN = 200  # the latest events up to t sent with a state (all of them are in the file)


class RecordingEntry(BaseModel):
    name: str = Field(description='what POST /api/replay/open takes: "current", "previous" or a file name')
    label: str
    size_bytes: int
    finished: bool = Field(description="closed (summary written); an open one (being written, or left open by a "
                                       "console that was killed) is read up to its last record")


class ReplayInfo(BaseModel):
    name: str
    file: str
    scenario: str | None = None
    duration_s: float = Field(description="the seek bar's range: [0, duration_s] s from the recording's start")
    messages: int
    truncated: bool = Field(description="the file has more messages than the index keeps")
    topics: dict[str, int]
    phases: list[tuple[float, str]] = Field(description="(t [s], phase) at each change of the console's phase")
    series: list[dict[str, Any]] = Field(description="the report's numbers over time, for plots")


class RecordingList(BaseModel):
    recordings: list[RecordingEntry]
    open: ReplayInfo | None = None


class OpenRequest(BaseModel):
    name: str = Field(examples=["current"], max_length=210)


class ReplayStateReply(BaseModel):
    t: float = Field(description="[s] from the recording's start (clamped into its range)")
    duration_s: float
    status: dict[str, Any] | None = Field(description="GET /api/status as recorded at t (null before the first)")
    report: dict[str, Any] | None = Field(description="GET /api/report as recorded at t (null before the first)")
    events: list[dict[str, Any]] = Field(description=f"the last {EVENTS_SHOWN} events at or before t")
    event_count: int
    view: dict[str, Any] | None = Field(description="what the 3D view draws now (null: no 3D view, or not drawn yet)")


class Replay:
    """The replay open in one console: its index and its 3D view."""

    def __init__(self, name: str, index: RecordingIndex, view: ReplayView):
        self.name, self.index, self.view = name, index, view

    def info(self) -> ReplayInfo:
        ix = self.index
        return ReplayInfo(name=self.name, file=ix.path.name, scenario=ix.metadata.get("scenario"),
                          duration_s=round(ix.duration_s, 3), messages=ix.messages, truncated=ix.truncated,
                          topics=ix.topics, phases=ix.phases, series=ix.series)


class Replays:
    """At most one replay per console; thread-safe."""

    def __init__(self):
        self._lock = threading.Lock()
        self.current: Replay | None = None

    def open(self, app, name: str, path: Path) -> Replay:
        index = RecordingIndex(path)  # outside the lock: a large file takes a while
        replay = Replay(name, index, ReplayView(name))
        with self._lock:
            old, self.current = self.current, replay
            if app.state.live is not None:
                app.state.live.replay = replay.view
        if old is not None:
            old.index.close()
        return replay

    def close(self, app) -> bool:
        with self._lock:
            old, self.current = self.current, None
            if app.state.live is not None:
                app.state.live.replay = None  # the live view redraws its scene from the mission
        if old is not None:
            old.index.close()
        return old is not None


def _replays(app) -> Replays:
    replays = getattr(app.state, "replays", None)
    if replays is None:
        replays = app.state.replays = Replays()
    return replays


def _files(console) -> dict[str, tuple[Path, str, bool]]:
    """name -> (path, label, finished) of every recording the console may replay: the current
    mission's, the previous mission's, then every file in `recording.dir`, newest first (those of
    earlier missions and earlier runs of the console: nothing there is ever deleted)."""
    out: dict[str, tuple[Path, str, bool]] = {}
    current = console.recording()
    previous = console.records.previous
    special = set()
    if current is not None:
        special.add(current.path.resolve())
        out["current"] = (current.path, f"current mission ({console.mission.site.name})", current.finished)
    if previous is not None and previous.recording is not None:
        special.add(previous.recording.path.resolve())
        out["previous"] = (previous.recording.path, f"previous mission ({previous.scenario})",
                           previous.recording.finished)
    past = []
    for entry in recordings_in(Path(console.records.dir)):
        path = Path(entry.path)
        if FILE_NAME.match(entry.name) and path.resolve() not in special:
            try:
                past.append((entry.stat(follow_symlinks=False).st_mtime, entry.name, path))
            except OSError:  # gone meanwhile
                continue
    for _, name, path in sorted(past, reverse=True):  # the newest written first
        out[name] = (path, recording_label(name), is_closed(path))
    return out


def _resolve(console, name: str) -> tuple[Path, str]:
    files = _files(console)
    if name in files:
        path = files[name][0]
        directory = Path(console.records.dir).resolve()
        if name in SPECIAL or path.resolve().parent == directory:  # a listed file, inside recording.dir
            return path, name
    allowed = ", ".join(files) if files else "nothing recorded yet"
    raise ParamError("name", name, f"one of {allowed}")


def make_router(*, open_responses: dict, state_responses: dict) -> APIRouter:
    """The replay routes; the error replies of open and of state, as the server documents them."""
    router = APIRouter(prefix="/api/replay", tags=["replay"])

    def _open(request: Request) -> Replay:
        replay = _replays(request.app).current
        if replay is None:
            raise HTTPException(404, "no replay open: POST /api/replay/open first")
        return replay

    @router.get("/recordings", response_model=RecordingList, summary="Recordings this console can replay")
    def get_recordings(request: Request) -> RecordingList:
        console = request.app.state.console
        entries = []
        for name, (path, label, finished) in _files(console).items():
            try:
                size = path.stat().st_size
            except FileNotFoundError:  # removed (by the operator) between the listing and now
                continue
            entries.append(RecordingEntry(name=name, label=label, size_bytes=size, finished=finished))
        replay = _replays(request.app).current
        return RecordingList(recordings=entries, open=None if replay is None else replay.info())

    @router.get("/recordings/{name}", response_class=FileResponse,
                responses={404: {"description": "no such past recording in recording.dir"},
                           200: {"content": {"application/octet-stream": {}}}},
                summary="Download a past recording (a file name from GET /api/replay/recordings)")
    def get_recording_file(request: Request,
                           name: Annotated[str, PathParam(max_length=210, description="a file name from the list")]
                           ) -> FileResponse:
        console = request.app.state.console
        if name in SPECIAL or not FILE_NAME.match(name):
            raise HTTPException(404, f"{name!r} is not a past recording's file name: the current and previous "
                                     "missions' are GET /api/record.mcap and /api/previous/record.mcap")
        try:
            path, _ = _resolve(console, name)  # listed, and inside recording.dir (no traversal, no symlink out)
        except ParamError:
            raise HTTPException(404, f"no past recording {name!r} in the recordings directory") from None
        if not path.is_file():
            raise HTTPException(404, f"recording {name!r} is gone")
        return FileResponse(path, media_type="application/octet-stream", filename=name)

    @router.post("/open", response_model=ReplayInfo, responses=open_responses,
                 summary="Open a recording for replay (the 3D view shows it; the mission runs on)")
    def post_open(body: OpenRequest, request: Request) -> ReplayInfo:
        console = request.app.state.console
        path, name = _resolve(console, body.name)
        try:
            replay = _replays(request.app).open(request.app, name, path)
        except (RecordingError, OSError) as exc:
            raise HTTPException(409, f"cannot replay {body.name}: {exc}") from exc
        log.info("replay of %s opened (%s, %.1f s)", name, path.name, replay.index.duration_s)
        return replay.info()

    @router.get("/state", response_model=ReplayStateReply, responses=state_responses,
                summary="The recording at time t")
    def get_state(request: Request,
                  t: Annotated[float, Query(ge=0.0, le=1e7, description="[s] from the recording's start")] = 0.0
                  ) -> ReplayStateReply:
        replay = _open(request)
        try:
            state = replay.index.state(t)
        except RecordingError as exc:  # closed or replaced by another request meanwhile
            raise HTTPException(404, str(exc)) from exc
        replay.view.show(state)
        return ReplayStateReply(t=round(state.t, 3), duration_s=round(replay.index.duration_s, 3),
                                status=state.status, report=state.report, events=state.events[-EVENTS_SHOWN:],
                                event_count=len(state.events), view=replay.view.drawn)

    @router.post("/close", response_model=dict[str, str],
                 summary="Close the replay: the 3D view shows the live mission again")
    def post_close(request: Request) -> dict:
        closed = _replays(request.app).close(request.app)
        return {"detail": "replay closed" if closed else "no replay was open"}

    return router
