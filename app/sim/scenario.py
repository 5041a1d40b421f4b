"""Scenario files (DESIGN section 6): arena, UGVs with their markers, obstacles and holes, UAV start.

Loading checks everything an operator can get wrong and names the place: missing or unknown
keys, values out of range, a UGV outside the arena or on an obstacle, overlapping objects and
duplicate marker ids.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.config import SimWorldConfig
from app.site import UGV_RADIUS_M, Site, SiteUgv
from pipeline.params import short

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
# Bounds of correctness (the counts and sizes are [sim.world] scenario_max_* in config.toml, with their reasons):
MAX_SEED = 2**31 - 1  # Open3D seeds its generator with a signed 32-bit integer
MAX_YAW_DEG = 720.0  # any heading is within one turn; more is a typo
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".gltf", ".glb")  # what Open3D reads as a triangle mesh


class ScenarioError(ValueError):
    """A scenario file that cannot be loaded; the message names the key and what is allowed."""


@dataclass(frozen=True)
class Arena:
    size: tuple[float, float]
    wall_height: float = 0.30
    walls: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = ()
    terrain: str = "flat"
    amplitude_m: float = 0.0
    wavelength_m: float = 1.0


@dataclass(frozen=True)
class UgvSpec:
    name: str
    marker_id: int
    pose: tuple[float, float, float]  # x [m], y [m], yaw [deg] in map


@dataclass(frozen=True)
class ObstacleSpec:
    kind: str  # box | cylinder | hole | mesh
    center: tuple[float, float]
    size: tuple[float, float, float]  # x, y, height (hole: depth) [m]
    yaw_deg: float = 0.0
    mesh: str = ""  # mesh file (kind = mesh), relative to the scenario file
    scale: float = 1.0

    @property
    def height(self) -> float:
        return -self.size[2] if self.kind == "hole" else self.size[2]

    def _local(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        dx, dy = xy[:, 0] - self.center[0], xy[:, 1] - self.center[1]
        return c * dx + s * dy, -s * dx + c * dy

    def contains(self, xy: np.ndarray, grow: float = 0.0) -> np.ndarray:
        """(N,) whether points (N, 2) lie inside the footprint (rectangle, or disc for a
        cylinder) grown by `grow` [m]."""
        lx, ly = self._local(xy)
        if self.kind == "cylinder":
            return np.hypot(lx, ly) <= self.size[0] / 2 + grow
        return (np.abs(lx) <= self.size[0] / 2 + grow) & (np.abs(ly) <= self.size[1] / 2 + grow)

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) planar distance [m] from points (N, 2) to the footprint (0 inside)."""
        lx, ly = self._local(xy)
        if self.kind == "cylinder":
            return np.maximum(np.hypot(lx, ly) - self.size[0] / 2, 0.0)
        return np.hypot(np.maximum(np.abs(lx) - self.size[0] / 2, 0), np.maximum(np.abs(ly) - self.size[1] / 2, 0))

    def footprint(self, grow: float = 0.0) -> "list[tuple[float, float]]":
        """Corners of the (rotated) bounding rectangle in map, grown by `grow` metres."""
        hx, hy = self.size[0] / 2 + grow, self.size[1] / 2 + grow
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return [(self.center[0] + c * x - s * y, self.center[1] + s * x + c * y)
                for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]


@dataclass(frozen=True)
class UavStart:
    start: tuple[float, float] = (0.2, 0.2)
    height: float = 1.25
    speed: float = 0.10


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    arena: Arena
    ugvs: tuple[UgvSpec, ...]
    obstacles: tuple[ObstacleSpec, ...] = ()
    uav: UavStart = field(default_factory=UavStart)
    path: str = ""

    def site(self) -> Site:
        """What the mission may know of this scenario: the survey area, the UAV's start and survey,
        the UGVs' names and marker ids (no pose, obstacle or wall)."""
        return Site(self.name, self.arena.size, tuple(SiteUgv(u.name, u.marker_id) for u in self.ugvs),
                    uav_start=self.uav.start, survey_height_m=self.uav.height, survey_speed_mps=self.uav.speed)

    def ugv(self, name: str) -> UgvSpec:
        for u in self.ugvs:
            if u.name == name:
                return u
        raise KeyError(name)


# --- reading -------------------------------------------------------------------------------

_KEYS = {
    "scenario": ({"name"}, {"seed"}),
    "arena": ({"size"}, {"wall_height", "walls", "terrain", "amplitude_m", "wavelength_m"}),
    "ugv": ({"name", "marker_id", "pose"}, set()),
    "obstacle": ({"kind", "center", "size"}, {"yaw_deg", "mesh", "scale"}),
    "uav": (set(), {"start", "height", "speed"}),
}


def _keys(where: str, table: Any, kind: str) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: must be a table")
    required, optional = _KEYS[kind]
    for k in required - table.keys():
        raise ScenarioError(f"{where}.{k}: missing (required keys: {', '.join(sorted(required))})")
    for k in table.keys() - required - optional:
        raise ScenarioError(f"{where}.{k}: unknown key (allowed: {', '.join(sorted(required | optional))})")
    return table


def _num(where: str, v: Any, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{where} = {v!r}: must be a finite number"
                            + (f" in [{lo}, {hi}]" if lo is not None or hi is not None else ""))
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ScenarioError(f"{where} = {v!r}: must be in [{lo}, {hi}]")
    return float(v)


def _vec(where: str, v: Any, n: int, lo: float | None = None, hi: float | None = None) -> tuple:
    if not isinstance(v, list) or len(v) != n:
        raise ScenarioError(f"{where} = {short(v)!r}: must be a list of {n} numbers")
    return tuple(_num(f"{where}[{i}]", x, lo, hi) for i, x in enumerate(v))


def parse_scenario(data: dict, path: str = "", *, limits: SimWorldConfig = SimWorldConfig()) -> Scenario:
    """Build and check a Scenario from parsed TOML, within `limits` (the scenario_max_* counts)."""
    allowed = set(_KEYS)
    for k in data.keys() - allowed:
        raise ScenarioError(f"[{k}]: unknown section (allowed: {', '.join(sorted(allowed))})")
    for k in ("scenario", "arena", "ugv"):
        if k not in data:
            raise ScenarioError(f"[{k}]: missing section")
    sc = _keys("scenario", data["scenario"], "scenario")
    if not isinstance(sc["name"], str) or not 0 < len(sc["name"]) <= 100:
        raise ScenarioError(f"scenario.name = {short(sc['name'])!r}: must be a string of 1 to 100 characters")
    seed = check_seed("scenario.seed", sc.get("seed", 0))

    a = _keys("arena", data["arena"], "arena")
    size = _vec("arena.size", a["size"], 2, 0.5, 100.0)
    terrain = a.get("terrain", "flat")
    if terrain not in ("flat", "uneven"):
        raise ScenarioError(f"arena.terrain = {terrain!r}: must be 'flat' or 'uneven'")
    walls_raw = a.get("walls", [])
    if not isinstance(walls_raw, list):
        raise ScenarioError("arena.walls: must be a list of [[x1, y1], [x2, y2]]")
    _count("arena.walls", walls_raw, limits.scenario_max_walls)
    walls = []
    for i, w in enumerate(walls_raw):
        if not isinstance(w, list) or len(w) != 2:
            raise ScenarioError(f"arena.walls[{i}] = {short(w)!r}: must be [[x1, y1], [x2, y2]]")
        p = _vec(f"arena.walls[{i}][0]", w[0], 2)
        q = _vec(f"arena.walls[{i}][1]", w[1], 2)
        for j, pt in enumerate((p, q)):
            if not (0 <= pt[0] <= size[0] and 0 <= pt[1] <= size[1]):
                raise ScenarioError(f"arena.walls[{i}][{j}] = {list(pt)}: outside the arena {list(size)}")
        if math.dist(p, q) < 0.05:
            raise ScenarioError(f"arena.walls[{i}]: shorter than 0.05 m")
        walls.append((p, q))
    arena = Arena(size=size, wall_height=_num("arena.wall_height", a.get("wall_height", 0.30), 0.05, 5.0),
                  walls=tuple(walls), terrain=terrain,
                  amplitude_m=_num("arena.amplitude_m", a.get("amplitude_m", 0.0), 0.0, 0.2),
                  wavelength_m=_num("arena.wavelength_m", a.get("wavelength_m", 1.0), 0.1, 50.0))
    if terrain == "uneven" and arena.amplitude_m <= 0:
        raise ScenarioError("arena.amplitude_m: must be > 0 when arena.terrain = 'uneven'")

    if not isinstance(data["ugv"], list) or not data["ugv"]:
        raise ScenarioError("[[ugv]]: at least one UGV is required")
    _count("[[ugv]]", data["ugv"], limits.scenario_max_ugvs)
    ugvs = []
    for i, u in enumerate(data["ugv"]):
        u = _keys(f"ugv[{i}]", u, "ugv")
        if not isinstance(u["name"], str) or not u["name"].isidentifier():
            raise ScenarioError(f"ugv[{i}].name = {short(u['name'])!r}: must be an identifier like robot_1")
        mid = u["marker_id"]
        if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid < 1000:
            raise ScenarioError(f"ugv[{i}].marker_id = {short(mid)!r}: must be an integer in [0, 999]")
        pose = _vec(f"ugv[{i}].pose", u["pose"], 3)
        _num(f"ugv[{i}].pose[2]", pose[2], -MAX_YAW_DEG, MAX_YAW_DEG)
        ugvs.append(UgvSpec(u["name"], mid, pose))

    obstacles = []
    if not isinstance(data.get("obstacle", []), list):
        raise ScenarioError("[[obstacle]]: must be an array of tables")
    _count("[[obstacle]]", data.get("obstacle", []), limits.scenario_max_obstacles)
    for i, o in enumerate(data.get("obstacle", [])):
        o = _keys(f"obstacle[{i}]", o, "obstacle")
        if o["kind"] not in ("box", "cylinder", "hole", "mesh"):
            raise ScenarioError(f"obstacle[{i}].kind = {short(o['kind'])!r}: must be box, cylinder, hole or mesh")
        osize = _vec(f"obstacle[{i}].size", o["size"], 3, 0.005, 5.0)
        mesh = o.get("mesh", "")
        if o["kind"] == "mesh":
            if not isinstance(mesh, str) or not mesh:
                raise ScenarioError(f"obstacle[{i}].mesh: required for kind = 'mesh'")
            mesh = str(_mesh_path(f"obstacle[{i}].mesh", mesh, path))
        obstacles.append(ObstacleSpec(kind=o["kind"], center=_vec(f"obstacle[{i}].center", o["center"], 2),
                                      size=osize, yaw_deg=_num(f"obstacle[{i}].yaw_deg", o.get("yaw_deg", 0.0),
                                                                   -MAX_YAW_DEG, MAX_YAW_DEG),
                                      mesh=mesh, scale=_num(f"obstacle[{i}].scale", o.get("scale", 1.0), 0.001, 100.0)))

    uv = _keys("uav", data.get("uav", {}), "uav")
    uav = UavStart(start=_vec("uav.start", uv.get("start", [0.2, 0.2]), 2),
                   height=_num("uav.height", uv.get("height", 1.25), 0.3, 10.0),
                   speed=_num("uav.speed", uv.get("speed", 0.10), 0.01, 5.0))
    scenario = Scenario(name=sc["name"], seed=seed, arena=arena, ugvs=tuple(ugvs),
                        obstacles=tuple(obstacles), uav=uav, path=path)
    _check_layout(scenario)
    return scenario


def check_seed(where: str, seed: Any) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ScenarioError(f"{where} = {short(seed)!r}: must be an integer in [0, {MAX_SEED}]")
    return seed


def _count(where: str, items: list, limit: int) -> None:
    if len(items) > limit:
        raise ScenarioError(f"{where}: {len(items)} entries, at most {limit} allowed (config.toml [sim.world])")


def _mesh_path(where: str, mesh: str, scenario_path: str) -> Path:
    """A mesh file next to the scenario file or below its directory, nowhere else (a scenario
    loaded from the console must not make the simulator open any file on the machine)."""
    base = (Path(scenario_path).parent if scenario_path else Path.cwd()).resolve()
    p = (base / mesh).resolve()
    if not p.is_relative_to(base):
        raise ScenarioError(f"{where} = {short(mesh)!r}: must be a file in or below {base}")
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise ScenarioError(f"{where} = {short(mesh)!r}: must be a mesh file ({', '.join(MESH_SUFFIXES)})")
    if not p.is_file():
        raise ScenarioError(f"{where} = {short(mesh)!r}: file not found")
    return p


def _inside(pt: tuple[float, float], size: tuple[float, float], margin: float) -> bool:
    return margin <= pt[0] <= size[0] - margin and margin <= pt[1] <= size[1] - margin


def segment_distance(xy: np.ndarray, a, b) -> np.ndarray:
    """(N,) distance [m] from points (N, 2) to the segment a-b."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    t = np.clip(((xy - a) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(xy - (a + t[:, None] * d), axis=1)


def _obstacle_radius(o: ObstacleSpec) -> float:
    return 0.5 * math.hypot(o.size[0], o.size[1])


def _check_layout(s: Scenario) -> None:
    size = s.arena.size
    if not _inside(s.uav.start, size, 0.0):
        raise ScenarioError(f"uav.start = {list(s.uav.start)}: outside the arena {list(size)}")
    ids: dict[int, str] = {}
    names: set[str] = set()
    for i, u in enumerate(s.ugvs):
        if u.name in names:
            raise ScenarioError(f"ugv[{i}].name = {u.name!r}: duplicate UGV name")
        names.add(u.name)
        if u.marker_id in ids:
            raise ScenarioError(f"ugv[{i}].marker_id = {u.marker_id}: duplicate marker id (also {ids[u.marker_id]})")
        ids[u.marker_id] = u.name
        xy = u.pose[:2]
        if not _inside(xy, size, UGV_RADIUS_M):
            raise ScenarioError(f"ugv[{i}].pose = {list(u.pose)}: {u.name} is outside the arena {list(size)} "
                                f"(its {UGV_RADIUS_M} m footprint must fit inside)")
        for j, w in enumerate(s.arena.walls):
            if segment_distance(xy, *w)[0] < UGV_RADIUS_M:
                raise ScenarioError(f"ugv[{i}].pose = {list(u.pose)}: {u.name} overlaps arena.walls[{j}]")
        for j, o in enumerate(s.obstacles):
            if o.distance(xy)[0] < UGV_RADIUS_M:
                raise ScenarioError(f"ugv[{i}].pose = {list(u.pose)}: {u.name} is inside or on obstacle[{j}] ({o.kind})")
        for j, v in enumerate(s.ugvs[:i]):
            if math.dist(xy, v.pose[:2]) < 2 * UGV_RADIUS_M:
                raise ScenarioError(f"ugv[{i}].pose = {list(u.pose)}: {u.name} overlaps ugv[{j}] ({v.name})")
    # overlaps: each obstacle is tested against those in the grid buckets its bounding circle
    # touches (buckets as large as the largest circle), so n obstacles cost O(n), not O(n^2)
    cell = 2 * max((_obstacle_radius(o) for o in s.obstacles), default=1.0)
    buckets: dict[tuple[int, int], list[int]] = {}
    for i, o in enumerate(s.obstacles):
        if not _inside(o.center, size, 0.0) or any(not _inside(c, size, 0.0) for c in o.footprint()):
            raise ScenarioError(f"obstacle[{i}].center = {list(o.center)}: footprint leaves the arena {list(size)}")
        bx, by = int(o.center[0] // cell), int(o.center[1] // cell)
        near = sorted(j for dx in (-1, 0, 1) for dy in (-1, 0, 1) for j in buckets.get((bx + dx, by + dy), ()))
        for j in near:
            p = s.obstacles[j]
            # conservative overlap test on the bounding circles, refined by the rectangles' corners
            if math.dist(o.center, p.center) < _obstacle_radius(o) + _obstacle_radius(p) and (
                    p.contains(o.footprint()).any() or o.contains(p.footprint()).any()
                    or p.contains(o.center)[0]):
                raise ScenarioError(f"obstacle[{i}] overlaps obstacle[{j}]")
        buckets.setdefault((bx, by), []).append(i)


def load_scenario(name_or_path: str | Path, *, limits: SimWorldConfig = SimWorldConfig()) -> Scenario:
    """A built-in scenario by name (app/sim/scenarios/NAME.toml) or a file path, within `limits`."""
    p = Path(name_or_path)
    if not p.suffix:
        p = SCENARIO_DIR / f"{name_or_path}.toml"
    if not p.is_file():
        raise ScenarioError(f"scenario {short(str(name_or_path))!r}: no such file or built-in "
                            f"(built-in: {', '.join(builtin_scenarios())})")
    if p.stat().st_size > limits.scenario_max_bytes:
        raise ScenarioError(f"{p}: {p.stat().st_size} bytes, at most sim.world.scenario_max_bytes = "
                            f"{limits.scenario_max_bytes} allowed")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    return parse_scenario(data, str(p), limits=limits)


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
