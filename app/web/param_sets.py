"""Named segmentation parameter sets, saved and loaded as QGroundControl's tuning pages do.

A set is the whole `[obstacles]` section in force when it was saved, one JSON file per set under
`server.param_sets_dir`. Loading a set applies it through the same checked, all-or-nothing path as
PATCH /api/params (a set edited by hand into a bad value is refused with the key, the value and
the allowed range, and nothing changes). Set names are a strict pattern, so a name can never
reach outside the directory. The store also remembers the values last *loaded* (the console's
startup configuration, or the last set loaded): the page's "Reset to loaded values" returns there.

Built by :func:`router` with the server's token check and console dependency, so that this module
does not import app/web/server.py (which registers it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tempfile
import threading
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException
from pydantic import BaseModel, Field

from app.config import Config, user_data_dir
from app.console import Console
from pipeline.params import ParamError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
NAME_RULE = "1 to 64 letters, digits, '_' or '-', starting with a letter or digit"
MAX_SETS = 200  # a bound on what a client can make the console write to disk
SECTION = "obstacles"  # what a set holds: the segmentation and fusion thresholds
STARTUP = "startup configuration"  # the name of the values the console started with


def default_dir() -> Path:
    """Where sets live when `server.param_sets_dir` is empty: the user's data directory (kept across runs)."""
    return user_data_dir() / "param_sets"


def check_name(name: str) -> str:
    """The set name if it matches NAME_PATTERN, else ParamError (answered as 422 naming it)."""
    if not NAME_PATTERN.fullmatch(name):
        raise ParamError("name", name, NAME_RULE)
    return name


class ParamSet(BaseModel):
    name: str
    saved_at: str = Field(description="when it was saved (ISO 8601, UTC)")
    scenario: str | None = Field(None, description="the scenario that was loaded when it was saved")
    obstacles: dict[str, Any] = Field(description="the [obstacles] values, as GET /api/params shows them")


class LoadedValues(BaseModel):
    source: str = Field(description=f"'{STARTUP}' or the name of the set loaded last")
    obstacles: dict[str, Any]


class ParamSetList(BaseModel):
    sets: list[ParamSet]
    loaded: LoadedValues = Field(description="the values 'Reset to loaded values' returns to")


class ParamSetStore:
    """The sets on disk (one `NAME.json` each, written atomically) and the values last loaded."""

    def __init__(self, directory: Path, startup: dict[str, Any]):
        self.directory = directory
        self._lock = threading.Lock()
        self._loaded = LoadedValues(source=STARTUP, obstacles=dict(startup))

    @property
    def loaded(self) -> LoadedValues:
        return self._loaded

    def _path(self, name: str) -> Path:
        return self.directory / f"{check_name(name)}.json"

    def all(self) -> list[ParamSet]:
        if not self.directory.is_dir():
            return []
        out = []
        for path in sorted(self.directory.glob("*.json")):
            if NAME_PATTERN.fullmatch(path.stem):
                try:
                    out.append(self.read(path.stem))
                except ParamError:  # a damaged file is listed by nobody; loading it by name says why
                    continue
        return out

    def read(self, name: str) -> ParamSet:
        path = self._path(name)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise HTTPException(404, f"no parameter set {name!r}: GET /api/params/sets lists them") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ParamError(f"sets.{name}", str(path), f"cannot be read as JSON: {exc}") from None
        if not isinstance(data, dict) or not isinstance(data.get(SECTION), dict):
            raise ParamError(f"sets.{name}", str(path), f"must be a JSON object with an {SECTION!r} object")
        return ParamSet(name=name, saved_at=str(data.get("saved_at", "")), scenario=data.get("scenario"),
                        obstacles=data[SECTION])

    def save(self, name: str, values: dict[str, Any], scenario: str) -> ParamSet:
        path = self._path(name)
        entry = ParamSet(name=name, saved_at=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                         scenario=scenario, obstacles=values)
        with self._lock:
            self.directory.mkdir(parents=True, exist_ok=True)
            if not path.exists() and len(list(self.directory.glob("*.json"))) >= MAX_SETS:
                raise HTTPException(409, f"{MAX_SETS} parameter sets saved already: delete one first")
            # write then rename: a reader never sees half a file, a crash leaves the old set whole
            fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f".{name}.", suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                json.dump(entry.model_dump(mode="json"), f, indent=2)
                f.write("\n")
            os.replace(tmp, path)
        return entry

    def delete(self, name: str) -> None:
        path = self._path(name)
        with self._lock:
            try:
                path.unlink()
            except FileNotFoundError:
                raise HTTPException(404, f"no parameter set {name!r}") from None

    def mark_loaded(self, name: str, values: dict[str, Any]) -> None:
        self._loaded = LoadedValues(source=name, obstacles=dict(values))


def router(config: Config, *, get_console: Callable[..., Any]) -> APIRouter:
    """The /api/params/sets routes; `get_console` is the server's console dependency."""
    directory = Path(config.server.param_sets_dir) if config.server.param_sets_dir else default_dir()
    store = ParamSetStore(directory, dataclasses.asdict(getattr(config, SECTION)))
    r = APIRouter(prefix="/api/params/sets", tags=["params"])
    refused = {404: {"description": "no set of that name"},
               409: {"description": f"{MAX_SETS} sets saved already (PUT of a new name)"},
               422: {"description": "a bad name, or a set whose values are refused: names the key, the value "
                                    "and the allowed range"}}

    @r.get("", response_model=ParamSetList, summary="Saved parameter sets, and the values last loaded")
    def list_sets() -> ParamSetList:
        return ParamSetList(sets=store.all(), loaded=store.loaded)

    @r.put("/{name}", response_model=ParamSet, responses=refused,
           summary="Save the [obstacles] values in force as set NAME (replacing one of that name)")
    def put_set(name: str, console: Console = Depends(get_console)) -> ParamSet:
        mission = console.mission
        return store.save(check_name(name), dataclasses.asdict(getattr(mission.config, SECTION)), mission.site.name)

    @r.post("/{name}/load", response_model=dict[str, dict[str, Any]], responses=refused,
            summary="Apply set NAME to the running mission, as PATCH /api/params does (all or nothing)")
    def load_set(name: str, console: Console = Depends(get_console)) -> dict:
        entry = store.read(check_name(name))
        new = console.set_params({SECTION: entry.obstacles})
        store.mark_loaded(name, dataclasses.asdict(getattr(new, SECTION)))
        return new.shown()

    @r.delete("/{name}", response_model=dict[str, str], responses=refused,
              summary="Delete set NAME")
    def delete_set(name: str) -> dict:
        store.delete(check_name(name))
        return {"detail": f"parameter set {name!r} deleted"}

    return r
