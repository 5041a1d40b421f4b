"""The console's own view of a mission in its recording, so that a replay shows what the operator saw.

Two topics, JSON under their own JSON schemas (Foxglove's Raw Messages panel opens them):

- `/console/status`: the JSON of GET /api/status, at most every `status_period_s` (1 s) of
  mission time and only when it changed;
- `/console/report`: the JSON of GET /api/report, when it changed, at most every
  `report_period_s` (5 s) of mission time, and once more when the mission ends.

:class:`ConsoleTopics` is one of the recording's extra sources (app/export/records.py
`MissionRecords.extra`): called after each recorded step, it returns the samples due. It is called
only while the recording runs, so an idle or ended mission adds nothing, and what it returns
goes through the recording's size and duration caps like every other sample.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np

from app.samples import JsonSample

STATUS_TOPIC = "/console/status"
REPORT_TOPIC = "/console/report"
# open schemas: the status and report models live in app/web/server.py and grow; these name them
STATUS_SCHEMA = {"title": "uavexplore.ConsoleStatus", "type": "object",
                 "description": "GET /api/status of the operator console", "properties": {
                     "phase": {"type": "string"}, "progress": {"type": "number"},
                     "sim_time_s": {"type": "number"}, "obstacle_count": {"type": "integer"}}}
REPORT_SCHEMA = {"title": "uavexplore.ConsoleReport", "type": "object",
                 "description": "GET /api/report of the operator console (partial while the mission runs)",
                 "properties": {"localization": {"type": "object"}, "obstacles": {"type": "object"},
                                "exploration": {"type": "object"}, "success": {"type": "object"}}}


def _item(obj):
    """json.dumps' fallback: numpy scalars and arrays as Python values."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (tuple, set)):
        return list(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def json_text(obj) -> str:
    """`obj` as strict JSON text: numpy as Python values, NaN and infinities as null (as the API sends them)."""
    text = json.dumps(obj, default=_item, separators=(",", ":"))
    if "NaN" in text or "Infinity" in text:  # only parse back when json.dumps wrote a non-finite number
        text = json.dumps(json.loads(text, parse_constant=lambda _: None), separators=(",", ":"))
    return text


class ConsoleTopics:
    """`status()` and `report()` give the console's JSON dicts; each call `(mission, final)` returns
    the samples due at mission time `t`. A new mission starts the rate limits and the change check anew."""

    def __init__(self, status: Callable[[], dict], report: Callable[[], dict], *,
                 status_period_s: float = 1.0, report_period_s: float = 5.0):
        if not (status_period_s > 0 and report_period_s > 0 and math.isfinite(status_period_s + report_period_s)):
            raise ValueError(f"periods must be > 0 s, got status {status_period_s}, report {report_period_s}")
        self._sources = {STATUS_TOPIC: (status, STATUS_SCHEMA, status_period_s),
                         REPORT_TOPIC: (report, REPORT_SCHEMA, report_period_s)}
        self._mission = None
        self._last: dict[str, tuple[float, str]] = {}  # topic -> (mission time, JSON text) last written

    def __call__(self, mission, t: float, final: bool = False) -> list[JsonSample]:
        if mission is not self._mission:
            self._mission, self._last = mission, {}
        t = float(t)
        out = []
        for topic, (source, schema, period) in self._sources.items():
            last = self._last.get(topic)
            # the 1e-9 s slack keeps the rate exact when steps add up to the period in floating point
            if last is not None and not final and t - last[0] < period - 1e-9:  # the final state always goes in
                continue
            text = json_text(source())
            if last is not None and text == last[1]:
                continue  # unchanged: not written again (its time is not taken either, so a change shows at once)
            self._last[topic] = (t, text)
            out.append(JsonSample(t, topic, schema, json.loads(text)))
        return out
