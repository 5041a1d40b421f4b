"""The random arena generator's own parameters (app/sim/arenas.py): the defaults make the arenas
they always made, each parameter does what it says, bad values are refused naming the argument.

tests/test_fleet.py covers what every random arena must be (seeded, valid, reachable)."""

import hashlib
import json
from collections import defaultdict

import pytest

from app.sim.arenas import random_arena


def _digest(s) -> str:
    body = [s.arena.size, s.arena.walls, [(o.kind, o.center, o.size, o.yaw_deg) for o in s.obstacles],
            [(u.name, u.marker_id, u.pose) for u in s.ugvs]]
    return hashlib.sha256(json.dumps(body).encode()).hexdigest()[:16]


# Digests of the arenas before random_arena had these parameters: a sweep or bench table made
# earlier names the same arenas (random_0 is random_0).
@pytest.mark.parametrize("seed, kwargs, digest", [
    (0, {}, "7ba6537ea5372fbb"),
    (3, {}, "1e7846c2ed8afb61"),
    (11, {}, "a985364c90a04d7d"),
    (4, {"size": (6.0, 4.0), "n_ugvs": 1, "holes": False}, "95c1e345b2b39516"),
    (2, {"size": (12.0, 9.0), "doorway_obstacles": False}, "ecfafce039552a12"),
])
def test_the_defaults_make_the_same_arenas_as_before(seed, kwargs, digest):
    s = random_arena(seed, **kwargs)
    assert _digest(s) == digest and s.arena.terrain == "flat"


def _wall_lines(s) -> tuple[set, set]:
    """The x of every vertical interior wall, the y of every horizontal one."""
    xs = {p[0] for p, q in s.arena.walls if p[0] == q[0]}
    ys = {p[1] for p, q in s.arena.walls if p[1] == q[1]}
    return xs, ys


def _doorways(s) -> list[float]:
    """Doorway widths [m]: the gaps between wall pieces along each interior wall line."""
    lines = defaultdict(list)
    for p, q in s.arena.walls:
        vertical = p[0] == q[0]
        fixed, a, b = (p[0], p[1], q[1]) if vertical else (p[1], p[0], q[0])
        lines[(vertical, fixed)].append((min(a, b), max(a, b)))
    gaps = []
    for pieces in lines.values():
        pieces.sort()
        gaps += [round(n[0] - p[1], 3) for p, n in zip(pieces, pieces[1:]) if n[0] - p[1] > 0.01]
    return gaps


def test_bigger_rooms_make_fewer_of_them():
    small, big = random_arena(5, size=(8.0, 6.0), room_m=2.0), random_arena(5, size=(8.0, 6.0), room_m=4.0)
    assert [len(v) for v in _wall_lines(small)] == [3, 2]  # 4 x 3 rooms
    assert [len(v) for v in _wall_lines(big)] == [1, 1]  # 2 x 2 rooms


def test_doorways_are_as_wide_as_asked():
    assert all(0.9 - 1e-3 <= w <= 1.2 + 1e-3 for w in _doorways(random_arena(6)))
    narrow = _doorways(random_arena(6, door_m=(0.7, 0.75)))
    assert narrow and all(0.7 - 1e-3 <= w <= 0.75 + 1e-3 for w in narrow)


def test_extra_doors_is_the_number_of_loop_doorways():
    # 8 x 6 m: 3 x 2 rooms, 7 room boundaries, 5 of them on the spanning tree
    assert len(_doorways(random_arena(7, extra_doors=0))) == 5
    assert len(_doorways(random_arena(7, extra_doors=1))) == 6
    assert len(_doorways(random_arena(7, extra_doors=2))) == 7


def test_obstacle_sizes_heights_and_depths_are_drawn_from_their_ranges():
    s = random_arena(8, size=(10.0, 8.0), n_obstacles=12, obstacle_size_m=(0.2, 0.3),
                     obstacle_height_m=(0.05, 0.08), hole_depth_m=(0.10, 0.12))
    assert len(s.obstacles) >= 6 and {o.kind for o in s.obstacles} >= {"box", "hole"}
    for o in s.obstacles:
        assert 0.2 <= o.size[0] <= 0.3 and 0.2 <= o.size[1] <= 0.3
        assert (0.10 <= o.size[2] <= 0.12) if o.kind == "hole" else (0.05 <= o.size[2] <= 0.08)


def test_an_uneven_floor_is_drawn_from_the_seed_on_the_same_layout():
    flat = random_arena(9)
    a = random_arena(9, terrain="uneven", terrain_amplitude_m=(0.01, 0.02), terrain_wavelength_m=(1.0, 1.5))
    assert a == random_arena(9, terrain="uneven", terrain_amplitude_m=(0.01, 0.02), terrain_wavelength_m=(1.0, 1.5))
    assert a.arena.terrain == "uneven" and 0.01 <= a.arena.amplitude_m <= 0.02 and 1.0 <= a.arena.wavelength_m <= 1.5
    assert (a.arena.walls, a.obstacles, a.ugvs) == (flat.arena.walls, flat.obstacles, flat.ugvs)
    b = random_arena(10, terrain="uneven")  # the default ranges: bumps like the uneven_floor scenario's
    assert 0.01 <= b.arena.amplitude_m <= 0.03 and b.arena.amplitude_m != a.arena.amplitude_m


@pytest.mark.parametrize("kwargs, names", [
    ({"room_m": 1.0}, "room_m = 1.0"),
    ({"room_m": float("nan")}, "room_m = nan"),
    ({"door_m": (1.2, 0.9)}, "door_m = (1.2, 0.9)"),
    ({"door_m": (0.4, 0.8)}, "door_m = (0.4, 0.8)"),
    ({"room_m": 1.6}, "door_m = (0.9, 1.2)"),  # the default doorways do not fit a jittered 1.6 m room
    ({"door_m": (0.9,)}, "door_m = (0.9,)"),
    ({"extra_doors": 3}, "extra_doors = 3"),
    ({"extra_doors": -1}, "extra_doors = -1"),
    ({"obstacle_size_m": (0.3, 2.5)}, "obstacle_size_m = (0.3, 2.5)"),
    ({"obstacle_height_m": (0.0, 0.1)}, "obstacle_height_m = (0.0, 0.1)"),
    ({"hole_depth_m": (0.2, 0.1)}, "hole_depth_m = (0.2, 0.1)"),
    ({"terrain": "hilly"}, "terrain = 'hilly'"),
    ({"terrain_amplitude_m": (0.01, 0.02)}, "terrain_amplitude_m = (0.01, 0.02)"),
    ({"terrain": "uneven", "terrain_amplitude_m": (0.0, 0.02)}, "terrain_amplitude_m = (0.0, 0.02)"),
    ({"terrain": "uneven", "terrain_wavelength_m": (0.01, 1.0)}, "terrain_wavelength_m = (0.01, 1.0)"),
])
def test_a_bad_parameter_is_refused_naming_it_its_value_and_the_allowed_range(kwargs, names):
    with pytest.raises(ValueError, match="must be") as exc:
        random_arena(0, **kwargs)
    assert names in str(exc.value)
