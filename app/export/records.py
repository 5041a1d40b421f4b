"""The console's records of its missions: the current mission's recording, written to disk while
the mission flies and drives, and the last mission's report and recording, kept after a Reset or a
scenario change until the next mission ends.

An idle mission, or one that ended, records nothing: a console left alone does not grow. The
recording is sampled on mission time (a 20x mission is recorded as densely as a 1x one) at the
`[recording]` rates by the one sampler (app/export/sampler.py), and capped in size and duration
(app/export/mcap_sink.py McapStream). Its time base is the wall clock: mission time 0 is put at
the wall-clock time of the launch minus the mission time then (McapStream's `time_base` metadata
keeps the offset).

Recordings are the operator's (issue 22): each mission's file has a name of its own (UTC time of
its start, scenario, a short random id: `2026-12-24T013512Z_full_two_ugvs_3f9a.mcap`), is created
exclusively (never over another file, across restarts too), and is never deleted by the console;
letting the previous mission go only forgets it. Instead of deleting, a disk budget
(`recording.max_total_mb` over the directory's recordings, `recording.min_free_mb` of its disk) is
checked as the recording grows: when it is reached the recording is closed and the mission raises
the warning alarm `recording_stopped` saying why and where. The directory is `recording.dir`, or
the user's data directory ($XDG_DATA_HOME/uavexp/recordings): kept across runs either way.
"""

from __future__ import annotations

import logging
import math
import os
import re
import secrets
import shutil
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.config import RecordingConfig, user_data_dir
from app.export.mcap_sink import McapStream
from app.export.sampler import Sampler
from app.mission.events import RECORDED
from app.mission.health import Advisories
from app.mission.mission import Mission
from app.mission.views import MissionSnapshot

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"  # an MCAP file starts with it and, once closed (footer written), ends with it
NAME = re.compile(r"^(\d{4}-\d{2}-\d{2})T(\d{2})(\d{2})(\d{2})Z_(.+)_([0-9a-f]{4})\.mcap$")
CHECK_PERIOD_S = 1.0  # the directory and the disk are looked at at most this often while recording [s wall]
IDLE_CHECK_PERIOD_S = 5.0  # ... and while idle, to warn before a launch that nothing would be recorded
NAME_TRIES = 16


def recording_name(scenario: str, *, wall_s: float | None = None) -> str:
    """A new recording's file name: UTC time, scenario, a short random id (unique with O_EXCL)."""
    stamp = time.strftime("%Y-%m-%dT%H%M%SZ", time.gmtime(wall_s))
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", scenario).strip("-._")[:100] or "mission"
    return f"{stamp}_{safe}_{secrets.token_hex(2)}.mcap"


def recording_label(name: str) -> str:
    """How the replay bar names a file: its start and scenario for the console's names, else the name."""
    m = NAME.match(name)
    if m is None:
        return name
    day, hh, mm, ss, scenario, short = m.groups()
    return f"{day} {hh}:{mm}:{ss} UTC · {scenario} · {short}"


def is_closed(path: Path) -> bool:
    """The MCAP file was finished (it ends with the magic after its footer); False for one still
    written, or left open by a console that was killed."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MCAP_MAGIC):
                return False
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            return f.read() == MCAP_MAGIC
    except OSError:
        return False


def recordings_in(directory: Path) -> list[os.DirEntry]:
    """The *.mcap files of `directory` (not following links out of it)."""
    try:
        with os.scandir(directory) as it:
            return [e for e in it if e.name.endswith(".mcap") and e.is_file(follow_symlinks=False)]
    except OSError:
        return []


def _size(entry: os.DirEntry) -> int:
    try:
        return entry.stat(follow_symlinks=False).st_size
    except OSError:  # removed meanwhile
        return 0


class DiskBudget:
    """`recording.max_total_mb` over the recordings in the directory and `recording.min_free_mb` of
    its disk. The directory and the disk are read at most every `period_s` of wall time; in between
    the recording's own growth is added (the file's size is a cheap tell())."""

    def __init__(self, config: RecordingConfig, directory: Path, *, period_s: float = CHECK_PERIOD_S):
        self.config, self.dir, self.period_s = config, directory, period_s
        self._next = -math.inf
        self._others = 0  # bytes of the other recordings at the last look
        self._free = 0  # free bytes at the last look
        self._own = 0  # the current recording's size then

    def refusal(self, current: Path | None = None, size: int = 0, *, fresh: bool = False) -> str:
        """Why recording must stop (or not start), or "": the budget or the floor reached. `current`
        is the recording being written (`size` bytes so far); `fresh` looks at the directory now."""
        now = time.monotonic()
        if fresh or now >= self._next:
            self._next = now + self.period_s
            own = None if current is None else current.name
            self._others = sum(_size(e) for e in recordings_in(self.dir) if e.name != own)
            try:
                self._free = shutil.disk_usage(self.dir).free
            except OSError:
                self._free = 0
            self._own = size
        c = self.config
        total = self._others + size
        if total >= c.max_total_mb * 1e6:
            return (f"the recordings in {self.dir} hold {total / 1e6:.1f} MB, at the disk budget "
                    f"recording.max_total_mb = {c.max_total_mb:g} MB")
        free = self._free - max(0, size - self._own)
        if free < c.min_free_mb * 1e6:
            return (f"the disk of {self.dir} has {max(free, 0) / 1e6:.0f} MB free, under "
                    f"recording.min_free_mb = {c.min_free_mb:g} MB")
        return ""


ADVICE = "nothing was deleted: move or remove recordings there, or raise the limit"


def wall_epoch_ns(t: float) -> int:
    """The time base that puts mission time `t` [s] at the wall clock now [ns since the Unix epoch]."""
    return time.time_ns() - int(round(t * 1e9))


@dataclass(frozen=True)
class Kept:
    """A replaced mission's results, downloadable until the next mission ends."""

    scenario: str
    report: dict
    recording: McapStream | None


class MissionRecords:
    """Thread-safe: the mission thread observes, web threads download and replace."""

    def __init__(self, config: RecordingConfig, advisories: Advisories | None = None):
        """`advisories`: where a recording that stopped, or will not start, is said (the console's
        missions raise it as the warning alarm recording_stopped)."""
        self.config = config
        self._advisories = advisories or Advisories()
        self.dir = Path(config.dir) if config.dir else user_data_dir() / "recordings"
        self.dir.mkdir(parents=True, exist_ok=True)
        log.info("recordings go to %s (recording.dir), and stay there", self.dir)
        self.budget = DiskBudget(config, self.dir)
        self._idle_budget = DiskBudget(config, self.dir, period_s=IDLE_CHECK_PERIOD_S)
        self._idle: weakref.ref | None = None  # the idle mission last observed
        self._lock = threading.RLock()
        self._mission: Mission | None = None
        self._recorder: Sampler | None = None
        self._stream: McapStream | None = None
        self._writing = False  # the current mission's recording takes samples
        self._stopped = ""  # why the current mission's recording was stopped early (or never started)
        self._told_full = False  # the cap warning was given for the current recording
        self._retired: weakref.WeakSet[Mission] = weakref.WeakSet()
        self.previous: Kept | None = None
        # more sources of samples, called at each recorded step with (mission, final), e.g. the
        # console's status and report (app/export/console_topics.py)
        self.extra: list[Callable[[Mission, float, bool], list]] = []

    def observe(self, mission: Mission, snapshot: Callable[[MissionSnapshot], dict]) -> None:
        """After a step of the console's mission: record it while it runs, close its recording when it
        ends. `snapshot(view)`: the console's snapshot of the step's `view` (taken once, here)."""
        with self._lock:
            if mission in self._retired:
                return
            view = mission.snapshot()
            if view.phase in RECORDED:
                if self._mission is not mission:
                    self._start(mission, view.t)
                if self._writing and self._recorder.due(view.t):
                    self._record(mission, view, snapshot, final=False)
            elif view.phase != "idle":  # it ended
                if self._mission is not mission and view.plan is not None:
                    self._start(mission, view.t)  # launched and ended between two steps: its record all the same
                if self._mission is mission and self._writing:
                    self._record(mission, view, snapshot, final=True)  # the final state and the last events
                    self._finish(mission, view.phase)
                self.previous = None  # this mission ended: the one before it is let go (its file stays)
            else:  # idle: say before a launch that it would not be recorded (and clear it once it would)
                first = self._idle is None or self._idle() is not mission
                if first:
                    self._idle = weakref.ref(mission)
                reason = self._idle_budget.refusal(fresh=first)
                self._say(f"the next mission will not be recorded: {reason}; {ADVICE}" if reason else "")

    def current(self, mission: Mission) -> McapStream | None:
        """The recording of `mission` (None before its survey, or when the disk budget refused it)."""
        with self._lock:
            return self._stream if self._mission is mission else None

    def retire(self, mission: Mission, report: dict) -> None:
        """`mission` was replaced: keep its report and recording as the previous mission's. A
        mission that never left idle leaves the earlier one kept. Nothing is deleted."""
        with self._lock:
            self._retired.add(mission)
            recording = self._stream if self._mission is mission else None
            phase = mission.snapshot().phase
            if recording is None and phase == "idle":
                return
            if self._mission is mission:
                self._finish(mission, phase)
            self.previous = Kept(mission.site.name, report, recording)
            self._mission = self._recorder = self._stream = None
            self._writing, self._stopped = False, ""

    def close(self) -> None:
        """The console stops: the recording in progress is closed (a valid MCAP file, kept)."""
        with self._lock:
            if self._mission is not None:
                self._finish(self._mission, self._mission.snapshot().phase)

    def _say(self, text: str) -> None:
        """Raise (or with "" clear) the warning alarm recording_stopped on the console's missions."""
        if text:
            self._advisories.raise_("recording_stopped", "warning", text)
        else:
            self._advisories.clear("recording_stopped")

    def _start(self, mission: Mission, t: float) -> None:
        c = self.config
        if self._mission is not None and self._mission not in self._retired:
            # a mission replaced without retire (not through the console): kept
            self._finish(self._mission, self._mission.snapshot().phase)
        self._mission, self._stream, self._recorder = mission, None, None
        self._told_full, self._writing, self._stopped = False, False, ""
        self._say("")  # what the idle mission said is checked again now
        reason = self.budget.refusal(fresh=True)
        if reason:
            self._stop(mission, f"not recording this mission: {reason}")
            return
        for _ in range(NAME_TRIES):
            path = self.dir / recording_name(mission.site.name)
            try:
                self._stream = McapStream(path, max_bytes=int(c.max_mb * 1e6), max_duration_s=c.max_duration_s,
                                          epoch_ns=wall_epoch_ns(t))
                break
            except FileExistsError:  # the same second, scenario and id: draw another id
                continue
            except OSError as exc:
                self._stop(mission, f"not recording this mission: cannot write in {self.dir}: {exc.strerror or exc}")
                return
        else:
            self._stop(mission, f"not recording this mission: no free name in {self.dir}")
            return
        self._recorder = Sampler.from_config(c, self._sink)
        self._writing = True
        log.info("recording mission on %s to %s", mission.site.name, self._stream.path)

    def _record(self, mission: Mission, view: MissionSnapshot, snapshot: Callable[[MissionSnapshot], dict], *,
                final: bool) -> None:
        """One recorded step (the mission's `view` of it), then the disk budget with what it added."""
        try:
            self._recorder.observe(mission, lambda: snapshot(view), final=final, view=view)
            self._add_extra(mission, view.t, final=final)
        except OSError as exc:  # the disk is full, the directory went away
            self._stop(mission, f"writing {self._stream.path} failed: {exc.strerror or exc}")
            return
        if self._writing:
            reason = self.budget.refusal(self._stream.path, self._stream.size())
            if reason:
                self._stop(mission, reason)

    def _stop(self, mission: Mission, reason: str) -> None:
        """Stop recording `mission`, closing its file, and say so (the alarm recording_stopped)."""
        self._stopped = reason
        if self._stream is not None:
            text = f"recording {self._stream.path.name} stopped: {reason}; {ADVICE}"
        else:
            text = f"{reason}; {ADVICE}"
        self._say(text)
        log.warning("%s", text)
        self._finish(mission, mission.snapshot().phase)

    def _finish(self, mission: Mission, phase: str) -> None:
        self._writing = False
        if self._stream is not None and not self._stream.finished:
            try:
                self._stream.finish(self._metadata(mission, phase))
            except OSError as exc:  # no room for the summary: the file stays, readable up to its last chunk
                log.warning("recording %s could not be closed: %s", self._stream.path, exc)

    def _sink(self, sample) -> None:
        stream = self._stream
        if not stream.add(sample) and stream.full and not self._told_full:
            self._told_full = True
            c = self.config
            text = (f"recording {stream.path.name} reached its cap (recording.max_mb = {c.max_mb:g} MB or "
                    f"recording.max_duration_s = {c.max_duration_s:g} s): nothing more is recorded")
            self._stopped = text
            self._say(text)
            log.warning("%s", text)

    def _add_extra(self, mission: Mission, t: float, *, final: bool) -> None:
        for source in self.extra:
            for sample in source(mission, t, final):
                self._sink(sample)

    def _metadata(self, mission: Mission, phase: str) -> dict[str, str]:
        meta = {"scenario": mission.site.name, "seed": str(mission.seed), "phase": phase}
        if self._stopped:
            meta["stopped"] = self._stopped
        return meta
