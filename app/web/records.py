"""The console's records of its missions: the current mission's recording, written to disk while
the mission flies and drives, and the last mission's report and recording, kept after a Reset or a
scenario change until the next mission ends.

An idle mission, or one that ended, records nothing: a console left alone does not grow. The
recording is sampled on mission time (a 20x mission is recorded as densely as a 1x one) at the
`[recording]` rates, and capped in size and duration (app/export/recording.py McapStream). Its
time base is the wall clock: mission time 0 is put at the wall-clock time of the launch minus the
mission time then (McapStream's `time_base` metadata keeps the offset).
"""

from __future__ import annotations

import itertools
import logging
import math
import shutil
import tempfile
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.config import RecordingConfig
from app.export.recording import ImageOptions, McapStream, Sensors, SnapshotRecorder
from app.mission.events import RECORDED
from app.mission.mission import Mission

log = logging.getLogger(__name__)



def sensors_of(mission: Mission) -> Sensors:
    """The mission's newest camera frames and each UGV's newest scan (called from its stepping thread)."""
    fleet = mission.fleet
    scans = {} if fleet is None else {name: a.scan for name, a in fleet.agents.items()}
    color = None if mission.latest_color is None else mission.latest_color[0]
    return Sensors(color, mission.latest_depth_image, scans)


def snapshot_recorder(config: RecordingConfig, mission: Mission, sink: Callable) -> SnapshotRecorder:
    """The recording's sampler for `mission`, at the `[recording]` rates (the live Foxglove server uses it too)."""
    c = config
    return SnapshotRecorder(sink=sink, area=mission.site.area,
                            images=ImageOptions(c.image_width, c.jpeg_quality, c.depth_range_m),
                            path_max_points=c.path_max_points, image_hz=c.image_hz, **c.rates())


def wall_epoch_ns(mission: Mission) -> int:
    """The time base that puts mission time `mission.t` at the wall clock now [ns since the Unix epoch]."""
    return time.time_ns() - int(round(mission.t * 1e9))


@dataclass(frozen=True)
class Kept:
    """A replaced mission's results, downloadable until the next mission ends."""

    scenario: str
    report: dict
    recording: McapStream | None


class MissionRecords:
    """Thread-safe: the mission thread observes, web threads download and replace."""

    def __init__(self, config: RecordingConfig):
        self.config = config
        self._own_dir = not config.dir
        self.dir = Path(tempfile.mkdtemp(prefix="uavexp-rec-")) if self._own_dir else Path(config.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._names = itertools.count(1)
        self._mission: Mission | None = None
        self._recorder: SnapshotRecorder | None = None
        self._stream: McapStream | None = None
        self._next_t = -math.inf
        self._told_full = False  # the cap warning was logged for the current recording
        self._retired: weakref.WeakSet[Mission] = weakref.WeakSet()
        self.previous: Kept | None = None
        # more sources of samples, called at each recorded step with (mission, final), e.g. the
        # console's status and report (app/export/console_topics.py)
        self.extra: list[Callable[[Mission, bool], list]] = []

    def observe(self, mission: Mission, snapshot: Callable[[], dict]) -> None:
        """After a step of the console's mission: record it while it runs, close its recording when it ends."""
        with self._lock:
            if mission in self._retired:
                return
            if mission.phase in RECORDED:
                if self._mission is not mission:
                    self._start(mission)
                if mission.t >= self._next_t:
                    self._add(mission, snapshot())
                    self._add_extra(mission, final=False)
            elif mission.phase != "idle":  # it ended
                if self._mission is not mission and mission.plan is not None:
                    self._start(mission)  # launched and ended between two steps: its record all the same
                if self._mission is mission and not self._stream.finished:
                    self._add(mission, snapshot())  # the final state and the last events
                    self._add_extra(mission, final=True)
                    self._stream.finish(self._metadata(mission))
                self._drop_previous()  # this mission ended: the one before it need not be kept any more

    def current(self, mission: Mission) -> McapStream | None:
        """The recording of `mission` (None before its survey)."""
        with self._lock:
            return self._stream if self._mission is mission else None

    def retire(self, mission: Mission, report: dict) -> None:
        """`mission` was replaced: keep its report and recording as the previous mission's. A
        mission that never left idle leaves the earlier one kept."""
        with self._lock:
            self._retired.add(mission)
            recording = self._stream if self._mission is mission else None
            if recording is None and mission.phase == "idle":
                return
            self._drop_previous()
            if recording is not None:
                recording.finish(self._metadata(mission))
            self.previous = Kept(mission.site.name, report, recording)
            self._mission = self._recorder = self._stream = None

    def close(self) -> None:
        with self._lock:
            self._drop_previous()
            if self._stream is not None:
                self._stream.delete()
            if self._own_dir:
                shutil.rmtree(self.dir, ignore_errors=True)

    def _start(self, mission: Mission) -> None:
        c = self.config
        if self._stream is not None and self._mission is not None and self._mission not in self._retired:
            self._stream.delete()  # a mission replaced without retire (not through the console)
        path = self.dir / f"mission-{next(self._names)}-{mission.site.name}.mcap"
        self._stream = McapStream(path, max_bytes=int(c.max_mb * 1e6), max_duration_s=c.max_duration_s,
                                  epoch_ns=wall_epoch_ns(mission))
        self._recorder = snapshot_recorder(c, mission, self._sink)
        self._mission, self._next_t, self._told_full = mission, -math.inf, False

    def _sink(self, sample) -> None:
        stream = self._stream
        if not stream.add(sample) and stream.full and not self._told_full:
            self._told_full = True
            log.warning("recording %s reached its cap (%.0f MB or %.0f s): nothing more is recorded",
                        stream.path.name, self.config.max_mb, self.config.max_duration_s)

    def _add(self, mission: Mission, snapshot: dict) -> None:
        self._recorder.add(mission.t, snapshot, mission.events(self._recorder.next_event), sensors_of(mission))
        self._next_t = mission.t + 1.0 / self.config.pose_hz

    def _add_extra(self, mission: Mission, *, final: bool) -> None:
        for source in self.extra:
            for sample in source(mission, final):
                self._sink(sample)

    def _drop_previous(self) -> None:
        if self.previous is not None and self.previous.recording is not None:
            self.previous.recording.delete()
        self.previous = None

    @staticmethod
    def _metadata(mission: Mission) -> dict[str, str]:
        return {"scenario": mission.site.name, "seed": str(mission.seed), "phase": mission.phase}
