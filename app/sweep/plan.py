"""What a sweep runs: the scenario specs, seeds, grid and overrides turned into runs with stable ids.

Everything here is checked before anything is written, so a bad argument changes nothing: a
`SweepError` names the flag, the value and what is allowed.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.config import load_config
from app.backends.sim import SCENARIO_DIR, ScenarioError, builtin_scenarios, check_seed, load_scenario, random_arena
from pipeline.params import ParamError

CONTROL_KEY = "mission.uav_obstacles"  # the control arm: the same seeds without the UAV obstacle layer
RANDOM = "random"


def _pair(sep: str) -> Callable[[str], tuple[float, float]]:
    """`A<sep>B` as two numbers; a range (sep "-") may be one number, min = max."""
    def parse(raw: str) -> tuple[float, float]:
        parts = [float(v) for v in raw.lower().split(sep)]
        if len(parts) == 1 and sep == "-":
            parts *= 2
        if len(parts) != 2:
            raise ValueError(raw)
        return parts[0], parts[1]
    return parse


def _bool(raw: str) -> bool:
    if raw.lower() not in ("true", "false"):
        raise ValueError(raw)
    return raw.lower() == "true"


def _terrain(raw: str) -> str:
    if raw.lower() not in ("flat", "uneven"):
        raise ValueError(raw)
    return raw.lower()


_RANGE = "MIN-MAX in metres, or one number"
# random_arena's keyword arguments as `random:key=value,...` gives them: what the text must be, its parser
# (the generator checks the values themselves: sizes, counts, ranges)
RANDOM_PARAMS = {"size": ("WxH in metres, e.g. 20x20", _pair("x")), "n_ugvs": ("an integer >= 1", int),
                 "n_obstacles": ("an integer >= 0", int), "holes": ("true or false", _bool),
                 "doorway_obstacles": ("true or false", _bool), "room_m": ("a number of metres, e.g. 4", float),
                 "door_m": (f"{_RANGE}, e.g. 0.9-1.2", _pair("-")), "extra_doors": ("an integer >= 0", int),
                 "obstacle_size_m": (f"{_RANGE}, e.g. 0.1-0.3", _pair("-")),
                 "obstacle_height_m": (f"{_RANGE}, e.g. 0.03-0.10", _pair("-")),
                 "hole_depth_m": (f"{_RANGE}, e.g. 0.05-0.20", _pair("-")),
                 "terrain": ("flat or uneven", _terrain),
                 "terrain_amplitude_m": (f"{_RANGE}, e.g. 0.01-0.03", _pair("-")),
                 "terrain_wavelength_m": (f"{_RANGE}, e.g. 0.8-2", _pair("-"))}


class SweepError(ValueError):
    def __init__(self, flag: str, value: object, allowed: str):
        super().__init__(f"{flag} {value!r}: {allowed}")


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario of a sweep: a TOML file (built-in or not), or the random arena generator."""
    label: str  # what the table's `scenario` column says
    path: str = ""  # a TOML file
    random: tuple[tuple[str, object], ...] = ()  # random_arena's keyword arguments
    digest: str = ""  # of the file's text: an edited scenario is a new experiment

    @property
    def is_random(self) -> bool:
        return not self.path

    def as_task(self) -> dict:
        return {"label": self.label, "path": self.path, "random": dict(self.random)}


@dataclass(frozen=True)
class Run:
    """One headless mission: a scenario, a seed, a grid point, an arm."""
    scenario: ScenarioSpec
    seed: int
    grid: tuple[tuple[str, str], ...]  # (key, value as given)
    overrides: tuple[str, ...]  # --set, then the grid point, then the control's
    arm: str  # "treatment" or "control"

    @property
    def id(self) -> str:
        """A hash of what decides the run: the same run in a rerun has the same id."""
        key = {"scenario": [self.scenario.label, self.scenario.path, self.scenario.digest, list(self.scenario.random)],
               "seed": self.seed, "grid": list(self.grid), "overrides": list(self.overrides), "arm": self.arm}
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def parse_seeds(text: str) -> list[int]:
    """`0-99`, `3`, `0,5,7-9`: the seeds in the order given, each once."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if dash else a
        except ValueError:
            raise SweepError("--seeds", text, "a list of integers and ranges, e.g. 0-99 or 0,5,7-9") from None
        if b < a:
            raise SweepError("--seeds", text, f"the range {part.strip()} runs backwards")
        for s in (a, b):
            try:
                check_seed("--seeds", s)
            except ScenarioError as exc:
                raise SweepError("--seeds", text, str(exc)) from None
        seeds.extend(s for s in range(a, b + 1) if s not in seeds)
    return seeds


def parse_grid(items: list[str]) -> list[tuple[str, list[str]]]:
    """`--grid key=v1,v2,...` (repeatable): the keys and their values, in order."""
    grid: list[tuple[str, list[str]]] = []
    for text in items:
        key, eq, values = text.partition("=")
        key = key.strip()
        vals = [v.strip() for v in values.split(",")] if eq else []
        if not key or "." not in key or not vals or "" in vals:
            raise SweepError("--grid", text, "must look like section.key=v1,v2,... (one value at least)")
        if key in (k for k, _ in grid):
            raise SweepError("--grid", text, f"{key} is already a grid key")
        grid.append((key, vals))
    return grid


def _random_spec(text: str) -> ScenarioSpec:
    _, _, params = text.partition(":")
    values: dict[str, object] = {}
    for item in filter(None, (p.strip() for p in params.split(","))):
        key, eq, raw = item.partition("=")
        if not eq or key not in RANDOM_PARAMS:
            raise SweepError("--scenarios", text, f"random parameters are key=value with key one of "
                             f"{', '.join(RANDOM_PARAMS)}")
        what, parse = RANDOM_PARAMS[key]
        try:
            values[key] = parse(raw)
        except ValueError:
            raise SweepError("--scenarios", text, f"{key} must be {what}") from None
    try:  # the generator's own checks (sizes, counts), once, before any run
        random_arena(0, **values)  # type: ignore[arg-type]
    except (ValueError, ScenarioError) as exc:
        raise SweepError("--scenarios", text, str(exc)) from None
    return ScenarioSpec(label=text, random=tuple(values.items()))


def _file_spec(flag_value: str, path: Path, label: str) -> ScenarioSpec:
    try:
        load_scenario(path)
    except ScenarioError as exc:
        raise SweepError("--scenarios", flag_value, str(exc)) from None
    return ScenarioSpec(label=label, path=str(path.resolve()), digest=hashlib.sha256(path.read_bytes()).hexdigest())


def parse_scenarios(specs: list[str]) -> list[ScenarioSpec]:
    """Each `--scenarios`: a built-in name, a TOML file, a folder of TOML files, or `random[:k=v,...]`."""
    out: list[ScenarioSpec] = []
    for text in specs:
        p = Path(text)
        if text == RANDOM or text.startswith(RANDOM + ":"):
            out.append(_random_spec(text))
        elif p.is_dir():
            files = sorted(p.glob("*.toml"))
            if not files:
                raise SweepError("--scenarios", text, "a folder with no .toml file")
            out.extend(_file_spec(text, f, str(f)) for f in files)
        elif p.suffix:
            if not p.is_file():
                raise SweepError("--scenarios", text, "no such file")
            out.append(_file_spec(text, p, text))
        elif text in builtin_scenarios():
            out.append(_file_spec(text, SCENARIO_DIR / f"{text}.toml", text))
        else:
            raise SweepError("--scenarios", text, f"a built-in scenario ({', '.join(builtin_scenarios())}), "
                             f"a TOML file, a folder of them, or random[:key=value,...]")
    labels = [s.label for s in out]
    if len(set(labels)) != len(labels):
        raise SweepError("--scenarios", specs, "a scenario is named twice")
    return out


def plan_runs(scenarios: list[ScenarioSpec], seeds: list[int], grid: list[tuple[str, list[str]]],
              overrides: list[str], *, control: bool, config_path: str | None) -> list[Run]:
    """Every (scenario, seed, grid point, arm), each override list checked against the config once."""
    if control and any(k == CONTROL_KEY for k, _ in grid):
        raise SweepError("--grid", CONTROL_KEY, "--control sets it (off) for the control arm; grid it or use "
                         "--control, not both")
    points = [tuple(zip([k for k, _ in grid], vals)) for vals in itertools.product(*(v for _, v in grid))]
    arms = [("treatment", ()), ("control", (f"{CONTROL_KEY}=false",))] if control else [("treatment", ())]
    _check_overrides("--set", list(overrides), config_path)
    runs = []
    for point in points:
        for arm, extra in arms:
            sets = tuple(overrides) + tuple(f"{k}={v}" for k, v in point) + extra
            _check_overrides("--grid", list(sets), config_path)
            runs.extend(Run(s, seed, point, sets, arm) for s in scenarios for seed in seeds)
    return runs


def _check_overrides(flag: str, sets: list[str], config_path: str | None) -> None:
    try:
        load_config(config_path, sets)
    except ParamError as exc:
        if exc.key == "--config":
            raise SweepError("--config", exc.value, exc.allowed) from None
        culprit = next((t for t in sets if (t.split("=", 1)[0].strip() + ".").startswith(f"{exc.key}.")), exc.key)
        raise SweepError(flag, culprit, str(exc)) from None
