"""Random seeded arenas for exploration: rooms joined by doorways, short obstacles where robots drive.

`random_arena(seed)` lays a grid of rooms over the arena (room boundaries jittered), joins the
rooms by doorways along a random spanning tree (so every room is reachable) plus a few extra
doorways (loops), and closes the other room boundaries with walls. Short obstacles (boxes and
cylinders 3 to 15 cm tall, holes, by default) go where the robots will drive: in doorways, beside
a free passage, and on the straight lines between a room's doorways and its centre. Each one is kept
only if the free space stays connected for the robot's footprint (config space at 5 cm), so no
obstacle ever cuts a room off. UGVs get distinct random marker ids and random yaws, one of them
near +-180 deg. The result goes through `parse_scenario`, so it is checked like a file.

The 4 x 3 m built-in arenas are smaller than the LDS-01's 3.5 m range: their robots see the whole
arena from the start. These arenas are meant to make the robots travel.

`truth_obstacle_cloud(scenario)` samples each obstacle's true footprint at its height (holes at
their negative depth): a stand-in for the UAV's obstacle cloud when a run skips the survey.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from app.sim.scenario import ObstacleSpec, Scenario, parse_scenario, segment_distance
from app.site import UGV_RADIUS_M
from pipeline.frames import GridMap

ROOM_M = 3.0  # nominal room side [m]
ROOM_RANGE_M = (1.5, 100.0)  # room_m: an obstacle 0.40 m from both walls and a robot-wide gap fit in 1.5 m
DOOR_M = (0.9, 1.2)  # doorway width range [m]
DOOR_MIN_M = 0.6  # the robot (0.42 m across) passes with 9 cm each side
JAMB_M = 0.35  # a doorway keeps this much wall on each side of it (less in a room side too short for it)
JITTER = 0.15  # interior room boundaries move up to this fraction of a room side
LOOP_DOOR_P = 0.35  # extra_doors=None: each room boundary off the spanning tree gets a doorway this often
OBSTACLE_SIZE_M = {"box": (0.05, 0.35), "cylinder": (0.06, 0.30), "hole": (0.15, 0.40)}  # sides / diameter [m]
ROOM_EXTENT_M = 0.35  # obstacles placed in rooms (not doorways) are at most this wide by default
PASSAGE_M = 0.40  # a free gap beside an obstacle is at least this wide (robot 0.21 m + margin)
WALL_CLEARANCE_M = 0.40  # obstacles inside rooms keep this far from walls
START_CLEARANCE_M = 0.45  # UGV starts keep this far from walls and obstacles
HEIGHT_M = (0.03, 0.15)  # short obstacles: under the LiDAR plane (~0.17 m)
HOLE_DEPTH_M = (0.05, 0.20)
OBSTACLE_RANGE_M = (0.005, 5.0)  # heights and depths: what a scenario file allows
TERRAIN_AMPLITUDE_M = (0.01, 0.03)  # terrain="uneven": bumps of +-1 to 3 cm (uneven_floor has 2 cm)
TERRAIN_WAVELENGTH_M = (0.8, 2.0)  # and 0.8 to 2 m apart (uneven_floor: 1.2 m)
CHECK_RES_M = 0.05  # config-space connectivity check resolution


def random_arena(seed: int, *, size: tuple[float, float] = (8.0, 6.0), n_ugvs: int | None = None,
                 n_obstacles: int | None = None, holes: bool = True, doorway_obstacles: bool = True,
                 room_m: float = ROOM_M, door_m: tuple[float, float] = DOOR_M, extra_doors: int | None = None,
                 obstacle_size_m: tuple[float, float] | None = None,
                 obstacle_height_m: tuple[float, float] = HEIGHT_M, hole_depth_m: tuple[float, float] = HOLE_DEPTH_M,
                 terrain: str = "flat", terrain_amplitude_m: tuple[float, float] | None = None,
                 terrain_wavelength_m: tuple[float, float] | None = None, name: str | None = None) -> Scenario:
    """A random arena (see the module docstring), the same for the same arguments.

    size: (x, y) [m]; n_ugvs: 1.. (default 2 or 3 at random); n_obstacles: short obstacles and
    holes wanted (default about 1.5 per room; fewer when no safe place is found);
    holes: allow holes among them; doorway_obstacles: put one in every tree doorway first (a
    robot must drive past it, beside it, to reach the next room).
    room_m: nominal room side [m] (each side of the arena is cut into round(side / room_m) rooms);
    door_m: (min, max) doorway width [m]; extra_doors: doorways beyond the spanning tree's (loops),
    default: each other room boundary with probability LOOP_DOOR_P; obstacle_size_m: (min, max)
    footprint side or diameter [m] of every kind (default: per kind, OBSTACLE_SIZE_M);
    obstacle_height_m, hole_depth_m: (min, max) [m]; terrain: "flat" or "uneven" (the scenario
    format's sine floor, its phase drawn from the seed by the world), with terrain_amplitude_m
    and terrain_wavelength_m (min, max) [m] ranges its amplitude and wavelength are drawn from.
    A bad value raises ValueError naming the argument, the value and what is allowed.
    """
    if not (size[0] >= 2.0 and size[1] >= 2.0):
        raise ValueError(f"size = {list(size)}: both sides must be at least 2.0 m")
    if not ROOM_RANGE_M[0] <= room_m <= ROOM_RANGE_M[1]:
        raise ValueError(f"room_m = {room_m!r}: must be in [{ROOM_RANGE_M[0]:g}, {ROOM_RANGE_M[1]:g}] m")
    # The jitter can make a room side this short (less 2 mm: the cuts are rounded to mm); a doorway
    # must fit in it.
    shortest = min(length / n * (1 - 2 * JITTER) if n > 1 else length
                   for length, n in ((size[0], _n_rooms(size[0], room_m)), (size[1], _n_rooms(size[1], room_m))))
    door_m = _range("door_m", door_m, DOOR_MIN_M, math.floor(1000 * shortest - 2) / 1000,
                    f" (the shortest room side {list(size)} m cut into rooms of room_m = {room_m:g} m can have)")
    sizes, room_extent = dict(OBSTACLE_SIZE_M), ROOM_EXTENT_M
    if obstacle_size_m is not None:
        side = _range("obstacle_size_m", obstacle_size_m, OBSTACLE_RANGE_M[0], room_m - 2 * WALL_CLEARANCE_M,
                      f" (room_m - 2 x {WALL_CLEARANCE_M:g} m wall clearance)")
        sizes = dict.fromkeys(sizes, side)
        room_extent = max(ROOM_EXTENT_M, side[1])  # the whole range can be drawn in a room
    obstacle_height_m = _range("obstacle_height_m", obstacle_height_m, *OBSTACLE_RANGE_M)
    hole_depth_m = _range("hole_depth_m", hole_depth_m, *OBSTACLE_RANGE_M)
    if terrain not in ("flat", "uneven"):
        raise ValueError(f"terrain = {terrain!r}: must be 'flat' or 'uneven'")
    if terrain == "flat" and (terrain_amplitude_m is not None or terrain_wavelength_m is not None):
        given = terrain_amplitude_m if terrain_amplitude_m is not None else terrain_wavelength_m
        which = "terrain_amplitude_m" if terrain_amplitude_m is not None else "terrain_wavelength_m"
        raise ValueError(f"{which} = {given!r}: must be left out unless terrain = 'uneven'")
    # The scenario format's own limits (arena.amplitude_m > 0 up to 0.2, arena.wavelength_m 0.1 to 50).
    amplitude = _range("terrain_amplitude_m", TERRAIN_AMPLITUDE_M if terrain_amplitude_m is None
                       else terrain_amplitude_m, 0.001, 0.2)
    wavelength = _range("terrain_wavelength_m", TERRAIN_WAVELENGTH_M if terrain_wavelength_m is None
                        else terrain_wavelength_m, 0.1, 50.0)
    rng = np.random.default_rng(seed)
    n_ugvs = int(rng.integers(2, 4)) if n_ugvs is None else int(n_ugvs)
    if n_ugvs < 1:
        raise ValueError(f"n_ugvs = {n_ugvs}: must be at least 1")
    xs = _cuts(size[0], room_m, rng)
    ys = _cuts(size[1], room_m, rng)
    nx, ny = len(xs) - 1, len(ys) - 1
    n_loops = (nx - 1) * ny + nx * (ny - 1) - (nx * ny - 1)  # room boundaries off a spanning tree
    if extra_doors is not None and (isinstance(extra_doors, bool) or not isinstance(extra_doors, int)
                                    or not 0 <= extra_doors <= n_loops):
        raise ValueError(f"extra_doors = {extra_doors!r}: must be an integer in [0, {n_loops}] "
                         f"(the {nx} x {ny} rooms' boundaries off the spanning tree)")
    walls, doors = _rooms(xs, ys, door_m, extra_doors, rng)
    n_obstacles = int(round(1.5 * nx * ny)) if n_obstacles is None else int(n_obstacles)
    obstacles = _place_obstacles(size, xs, ys, walls, doors, n_obstacles, holes=holes,
                                 in_doorways=doorway_obstacles, sizes=sizes, room_extent=room_extent,
                                 heights=obstacle_height_m, depths=hole_depth_m, rng=rng)
    ugvs = _place_ugvs(size, xs, ys, walls, obstacles, n_ugvs, rng)
    arena: dict = {"size": [float(size[0]), float(size[1])], "wall_height": 0.30,
                   "walls": [[list(p), list(q)] for p, q in walls]}
    if terrain == "uneven":  # drawn last: the same seed's rooms, obstacles and starts as on the flat floor
        arena.update(terrain="uneven", amplitude_m=float(rng.uniform(*amplitude)),
                     wavelength_m=float(rng.uniform(*wavelength)))
    data = {"scenario": {"name": name or f"random_{seed}", "seed": int(seed)},
            "arena": arena, "ugv": ugvs, "obstacle": obstacles,
            "uav": {"start": [0.2, 0.2], "height": 1.25, "speed": 0.10}}
    return parse_scenario(data)


def _range(name: str, value: tuple[float, float], lo: float, hi: float, why: str = "") -> tuple[float, float]:
    """A (min, max) argument checked to lie within [lo, hi]."""
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):  # not two numbers
        a = b = math.nan
    if not lo <= a <= b <= hi:  # also refuses NaN
        raise ValueError(f"{name} = {value!r}: must be (min, max) with {lo:g} <= min <= max <= {hi:g} m{why}")
    return a, b


def truth_obstacle_cloud(scenario: Scenario, *, spacing_m: float = 0.02) -> np.ndarray:
    """(N, 3) points [m] in `map` over every obstacle's true footprint: at its top for boxes,
    cylinders and meshes (bounding rectangle), at -depth for holes."""
    pts = []
    for o in scenario.obstacles:
        hx, hy = o.size[0] / 2, o.size[1] / 2
        # linspace: the samples reach the footprint's edges
        X, Y = np.meshgrid(np.linspace(-hx, hx, int(math.ceil(2 * hx / spacing_m)) + 1),
                           np.linspace(-hy, hy, int(math.ceil(2 * hy / spacing_m)) + 1))
        X, Y = X.ravel(), Y.ravel()
        if o.kind == "cylinder":
            keep = np.hypot(X, Y) <= hx + 1e-9
            X, Y = X[keep], Y[keep]
        c, s = math.cos(math.radians(o.yaw_deg)), math.sin(math.radians(o.yaw_deg))
        pts.append(np.column_stack([o.center[0] + c * X - s * Y, o.center[1] + s * X + c * Y,
                                    np.full(len(X), o.height)]))
    return np.vstack(pts) if pts else np.zeros((0, 3))


# --- layout ---------------------------------------------------------------------------------------


def _n_rooms(length: float, room_m: float) -> int:
    return max(1, int(round(length / room_m)))


def _cuts(length: float, room_m: float, rng: np.random.Generator) -> np.ndarray:
    """Room boundaries along one side: 0, jittered interior cuts, length."""
    n = _n_rooms(length, room_m)
    cuts = np.linspace(0.0, length, n + 1)
    step = length / n
    cuts[1:-1] += rng.uniform(-JITTER, JITTER, n - 1) * step
    return np.round(cuts, 3)


def _rooms(xs: np.ndarray, ys: np.ndarray, door_m: tuple[float, float], extra_doors: int | None,
           rng: np.random.Generator):
    """Walls between rooms and their doorways: every spanning-tree boundary and `extra_doors`
    others (None: each with probability LOOP_DOOR_P). Returns (walls [((x, y), (x, y))], doors
    [(centre (2,), unit along the wall (2,), width, in_tree)])."""
    nx, ny = len(xs) - 1, len(ys) - 1
    edges = []  # (room a, room b, fixed coordinate, span lo, span hi, vertical wall?)
    for i in range(nx - 1):
        for j in range(ny):
            edges.append(((i, j), (i + 1, j), xs[i + 1], ys[j], ys[j + 1], True))
    for i in range(nx):
        for j in range(ny - 1):
            edges.append(((i, j), (i, j + 1), ys[j + 1], xs[i], xs[i + 1], False))
    # A random spanning tree (Kruskal on a shuffled edge list) keeps every room reachable.
    parent = {(i, j): (i, j) for i in range(nx) for j in range(ny)}

    def root(a):
        while parent[a] != a:
            a = parent[a]
        return a

    order = rng.permutation(len(edges))
    in_tree = {}
    for k in order:
        a, b = edges[k][:2]
        in_tree[k] = root(a) != root(b)
        if in_tree[k]:
            parent[root(a)] = root(b)
    loops = set() if extra_doors is None else \
        set(rng.choice([k for k in order if not in_tree[k]], size=extra_doors, replace=False).tolist())
    walls, doors = [], []
    for k in order:
        a, b, fixed, lo, hi, vertical = edges[k]
        # None: today's draw, one per boundary off the tree, in the same order (the same arenas)
        door = in_tree[k] or (rng.random() < LOOP_DOOR_P if extra_doors is None else k in loops)
        pieces = [(lo, hi)]
        if door:
            w = float(rng.uniform(*door_m))
            jamb = min(JAMB_M, (hi - lo - w) / 3)  # a short side: shorter jambs, the doorway's place still drawn
            c = float(rng.uniform(lo + jamb + w / 2, hi - jamb - w / 2))
            pieces = [(lo, c - w / 2), (c + w / 2, hi)]
            centre = np.array([fixed, c]) if vertical else np.array([c, fixed])
            doors.append((centre, np.array([0.0, 1.0]) if vertical else np.array([1.0, 0.0]), w, in_tree[k]))
        for s0, s1 in pieces:
            if s1 - s0 >= 0.05:
                p, q = ((fixed, s0), (fixed, s1)) if vertical else ((s0, fixed), (s1, fixed))
                walls.append((tuple(map(float, np.round(p, 3))), tuple(map(float, np.round(q, 3)))))
    return walls, doors


def _obstacle(kind: str, centre, rng: np.random.Generator, *, max_extent: float,
              sizes: dict[str, tuple[float, float]], heights: tuple[float, float],
              depths: tuple[float, float]) -> dict:
    """A random box, cylinder or hole, its sides drawn from `sizes[kind]` up to at most
    `max_extent` [m] (that cap never under the range's min + 1 cm, so a doorway's narrow slot
    still leaves a range to draw from)."""
    lo, hi = sizes[kind]
    top = min(hi, max(round(lo + 0.01, 6), max_extent))  # round: 0.05 + 0.01 is 0.06 exactly, as it was written

    def side() -> float:
        return float(rng.uniform(lo, top))

    if kind == "hole":
        a, b = side(), side()
        return {"kind": "hole", "center": list(map(float, centre)), "size": [a, b, float(rng.uniform(*depths))],
                "yaw_deg": float(rng.uniform(-90, 90))}
    h = float(rng.uniform(*heights))
    if kind == "cylinder":
        d = side()
        return {"kind": "cylinder", "center": list(map(float, centre)), "size": [d, d, h]}
    a, b = side(), side()
    return {"kind": "box", "center": list(map(float, centre)), "size": [a, b, h], "yaw_deg": float(rng.uniform(-90, 90))}


def _spec(d: dict) -> ObstacleSpec:
    return ObstacleSpec(kind=d["kind"], center=tuple(d["center"]), size=tuple(d["size"]), yaw_deg=d.get("yaw_deg", 0.0))


def _place_obstacles(size, xs, ys, walls, doors, n: int, *, holes: bool, in_doorways: bool,
                     sizes: dict[str, tuple[float, float]], room_extent: float, heights: tuple[float, float],
                     depths: tuple[float, float], rng: np.random.Generator) -> list[dict]:
    kinds = ["box", "box", "cylinder"] + (["hole"] if holes else [])
    candidates = []  # (centre, max extent across the passage)
    if in_doorways:
        for centre, along, w, in_tree in doors:
            if in_tree:
                # Off-centre in the doorway, a PASSAGE_M gap kept on its wider side.
                extent = w - 2 * PASSAGE_M
                shift = float(rng.uniform(-1, 1)) * max(0.0, (w - extent) / 2 - PASSAGE_M)
                candidates.append((centre + shift * along, extent))
    waypoints = {}  # per room: its centre and the doorways on its boundary
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            c = np.array([(xs[i] + xs[i + 1]) / 2, (ys[j] + ys[j + 1]) / 2])
            pts = [c] + [d[0] for d in doors if xs[i] - 1e-6 <= d[0][0] <= xs[i + 1] + 1e-6
                         and ys[j] - 1e-6 <= d[0][1] <= ys[j + 1] + 1e-6]
            waypoints[(i, j)] = pts
    rooms = list(waypoints)
    for _ in range(20 * max(n, 1)):
        pts = waypoints[rooms[int(rng.integers(len(rooms)))]]
        a, b = pts[int(rng.integers(len(pts)))], pts[0]
        candidates.append((a + float(rng.uniform(0.25, 0.9)) * (b - a), room_extent))
    placed: list[dict] = []
    space = _ConfigSpace(size, walls, xs, ys)
    for centre, extent in candidates:
        if len(placed) >= n:
            break
        d = _obstacle(kinds[int(rng.integers(len(kinds)))], centre, rng, max_extent=extent, sizes=sizes,
                      heights=heights, depths=depths)
        o = _spec(d)
        corners = np.array(o.footprint())
        if (corners.min(axis=0) < 0.3).any() or (corners[:, 0] > size[0] - 0.3).any() or (corners[:, 1] > size[1] - 0.3).any():
            continue
        clearance = PASSAGE_M if extent < ROOM_EXTENT_M else WALL_CLEARANCE_M
        if _min_wall_dist(o, walls, within=clearance) < clearance:
            continue
        if any(math.dist(o.center, p["center"]) < 0.5 * (math.hypot(*o.size[:2]) + math.hypot(*p["size"][:2])) + PASSAGE_M
               for p in placed):
            continue
        if not space.connected_with(o):
            continue
        space.add(o)
        placed.append(d)
    return placed


def _min_wall_dist(o: ObstacleSpec, walls, *, within: float) -> float:
    """Distance [m] from an obstacle's footprint to the nearest wall (walls sampled every 2 cm;
    only walls that can come within `within` of the footprint are sampled)."""
    reach = within + 0.5 * math.hypot(o.size[0], o.size[1])
    centre = np.array([o.center])
    best = math.inf
    for p, q in walls:
        if segment_distance(centre, p, q)[0] > reach:
            continue
        pts = np.linspace(p, q, max(2, int(math.dist(p, q) / 0.02) + 1))
        best = min(best, float(o.distance(pts).min()))
    return best


class _ConfigSpace:
    """Cells the robot's centre cannot occupy (walls and obstacles grown by the footprint plus
    3 cm) at CHECK_RES_M, and which room each cell lies in, for the connectivity check."""

    GROW_M = UGV_RADIUS_M + 0.03

    def __init__(self, size, walls, xs, ys):
        self.grid = GridMap.covering((0.0, 0.0), size, CHECK_RES_M)
        self.centres = self.grid.cell_centers()
        c = self.centres.reshape(-1, 2)
        occ = np.zeros(len(c), bool)
        perimeter = [((0, 0), (size[0], 0)), ((size[0], 0), size), (size, (0, size[1])), ((0, size[1]), (0, 0))]
        for p, q in perimeter + list(walls):
            occ |= segment_distance(c, p, q) <= self.GROW_M
        self.blocked = occ.reshape(self.grid.shape)
        col = np.clip(np.searchsorted(xs, self.centres[..., 0]) - 1, 0, len(xs) - 2)
        row = np.clip(np.searchsorted(ys, self.centres[..., 1]) - 1, 0, len(ys) - 2)
        self.room = row * (len(xs) - 1) + col
        self.n_rooms = (len(xs) - 1) * (len(ys) - 1)

    def _footprint(self, o: ObstacleSpec) -> tuple[slice, slice, np.ndarray]:
        """The window of cells around an obstacle and which of them its grown footprint covers."""
        r = 0.5 * math.hypot(o.size[0], o.size[1]) + self.GROW_M
        lo = self.grid.world_to_cell(np.array([o.center]) - r)[0]
        hi = self.grid.world_to_cell(np.array([o.center]) + r)[0]
        h, w = self.grid.shape
        rs, cs = slice(max(lo[0], 0), min(hi[0] + 1, h)), slice(max(lo[1], 0), min(hi[1] + 1, w))
        win = self.centres[rs, cs]
        return rs, cs, o.contains(win.reshape(-1, 2), self.GROW_M).reshape(win.shape[:2])

    def add(self, o: ObstacleSpec) -> None:
        rs, cs, inside = self._footprint(o)
        self.blocked[rs, cs] |= inside

    def with_obstacle(self, o: ObstacleSpec) -> np.ndarray:
        blocked = self.blocked.copy()
        rs, cs, inside = self._footprint(o)
        blocked[rs, cs] |= inside
        return blocked

    def connected_with(self, o: ObstacleSpec) -> bool:
        """With `o` added, at least 95% of every room's free cells stay in the largest component."""
        free = ~self.with_obstacle(o)
        labels, n = ndimage.label(free)
        if n == 0:
            return False
        big = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1
        total = np.bincount(self.room[free], minlength=self.n_rooms)
        kept = np.bincount(self.room[free & (labels == big)], minlength=self.n_rooms)
        return bool(np.all(kept >= 0.95 * total))


def _place_ugvs(size, xs, ys, walls, obstacles: list[dict], n: int, rng: np.random.Generator) -> list[dict]:
    space = _ConfigSpace(size, walls, xs, ys)
    for o in obstacles:
        space.add(_spec(o))
    grid, blocked = space.grid, space.blocked
    # Starts keep START_CLEARANCE_M from everything and lie in the connected free space.
    free = ~blocked
    labels, _ = ndimage.label(free)
    big = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1
    clear = ndimage.distance_transform_edt(free) * CHECK_RES_M >= START_CLEARANCE_M - UGV_RADIUS_M - 0.03
    ok = np.argwhere(clear & (labels == big))
    if len(ok) < n:
        raise ValueError(f"no room for {n} UGVs in a {list(size)} m arena")
    ids = rng.choice(1000, size=n, replace=False)
    near_180 = int(rng.integers(n))
    ugvs, starts = [], []
    cells = grid.cell_to_world(ok)
    for k in range(n):
        xy = None
        for spacing in (1.0, 2 * START_CLEARANCE_M):  # apart if possible, never overlapping
            for _ in range(1000):
                c = cells[int(rng.integers(len(cells)))]
                if all(math.dist(c, s) > spacing for s in starts):
                    xy = c
                    break
            if xy is not None:
                break
        if xy is None:
            raise ValueError(f"no room for {n} UGVs {2 * START_CLEARANCE_M} m apart in a {list(size)} m arena")
        yaw = float(rng.uniform(170.0, 190.0)) if k == near_180 else float(rng.uniform(-180.0, 180.0))
        yaw = (yaw + 180.0) % 360.0 - 180.0
        starts.append(xy)
        ugvs.append({"name": f"robot_{k + 1}", "marker_id": int(ids[k]),
                     "pose": [round(float(xy[0]), 3), round(float(xy[1]), 3), round(yaw, 2)]})
    return ugvs
