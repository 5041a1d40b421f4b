"""What the mission may know before it starts: the site, not the world.

A `Site` is what an operator writes down for a real deployment: the area the UAV surveys, where
it takes off, how high and fast it flies, and each UGV's name (its ROS namespace) and marker id.
It holds no true pose, obstacle or wall: those are for the simulator and the evaluation.

The UGV body constants describe the robot model (a TurtleBot3 Burger with the thesis's marker
board); the mission uses them to remove the UGVs from the obstacle cloud, the simulator to build
them, the 3D view to draw them.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import CameraConfig
from pipeline.frames import R_BODY_DOWNCAM, transform
from pipeline.params import ParamError

UGV_RADIUS_M = 0.105  # TurtleBot3 Burger footprint radius
UGV_HEIGHT_M = 0.192  # top plate, where the marker lies
MARKER_SIZE_M = 0.10  # ArUco marker side
BOARD_SIZE_M = MARKER_SIZE_M + 0.04  # the marker's white board (quiet zone)
MARKER_OFFSET_M = 0.10  # the robot centre lies this far ahead of the marker centre (thesis eq. 3.2)
# the robot's footprint seen from above: the body and the marker board that overhangs it
UGV_TOP_RADIUS_M = max(UGV_RADIUS_M, math.hypot(MARKER_OFFSET_M + BOARD_SIZE_M / 2, BOARD_SIZE_M / 2))


@dataclass(frozen=True)
class SiteUgv:
    name: str  # also its ROS namespace and frame prefix (NAME/odom, NAME/base_link)
    marker_id: int
    # [m] x0, y0, x1, y1 in map: where the operator expects it to stand (a hint, not a pose): a
    # re-look for a marker the survey never saw flies over it (app/mission/relook.py)
    expected_area: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class Site:
    """The survey area (map origin at its lower-left corner, x along `area[0]`), the UAV's take-off
    point and survey height/speed, and the UGVs to localize."""

    name: str
    area: tuple[float, float]  # [m] along x and y
    ugvs: tuple[SiteUgv, ...]
    uav_start: tuple[float, float] = (0.2, 0.2)  # [m] in map
    survey_height_m: float = 1.25
    survey_speed_mps: float = 0.10

    @property
    def marker_ids(self) -> dict[int, str]:
        """Marker id -> UGV name."""
        return {u.marker_id: u.name for u in self.ugvs}

    def config_overrides(self) -> list[str]:
        """The site's survey height and speed as config overrides (`--set` comes after)."""
        return [f"uav.height_m={self.survey_height_m}", f"uav.speed_mps={self.survey_speed_mps}"]


def camera_mounts(camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """(T_uav_color, T_uav_depth): the cameras' optical frames in uav/base_link as calibrated
    (`camera.mount_xyz_m`, `camera.color_offset_m`), looking straight down."""
    T_uav_depth = transform(R_BODY_DOWNCAM, camera.mount_xyz_m)
    T_uav_color = T_uav_depth @ transform(np.eye(3), (camera.color_offset_m, 0.0, 0.0))
    return T_uav_color, T_uav_depth


def load_site(path: str | Path) -> Site:
    """A site file for real robots: `[site] name, area = [x, y], uav_start = [x, y], survey_height_m,
    survey_speed_mps` and `[[ugv]] name, marker_id`, optionally `expected_area = [x0, y0, x1, y1]`
    (where it should stand, inside the area). ParamError names what is wrong."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ParamError("ros2.site", str(path), f"a readable site file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamError("ros2.site", str(path), f"valid TOML ({exc})") from None
    site, ugvs = data.get("site", {}), data.get("ugv", [])
    try:
        area = tuple(float(v) for v in site["area"])
        names = [str(u["name"]) for u in ugvs]
        out = Site(str(site.get("name", p.stem)), (area[0], area[1]),
                   tuple(SiteUgv(n, int(u["marker_id"]), _expected_area(u, area)) for n, u in zip(names, ugvs)),
                   uav_start=tuple(float(v) for v in site.get("uav_start", (0.2, 0.2)))[:2],
                   survey_height_m=float(site.get("survey_height_m", 1.25)),
                   survey_speed_mps=float(site.get("survey_speed_mps", 0.10)))
    except ParamError:
        raise  # already names its key (an expected_area)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ParamError("ros2.site", str(path), f"[site] area = [x, y] and [[ugv]] name, marker_id ({exc!r})") from None
    if not (len(area) == 2 and all(0.5 <= a <= 500.0 for a in area)):
        raise ParamError("site.area", list(area), "two sides in [0.5 .. 500] m")
    if not out.ugvs or len(set(names)) != len(names) or len({u.marker_id for u in out.ugvs}) != len(names):
        raise ParamError("ugv", names, "one or more UGVs with distinct names and marker ids")
    return out


def _expected_area(ugv: dict, area: tuple[float, ...]) -> tuple[float, float, float, float] | None:
    """A `[[ugv]]`'s `expected_area = [x0, y0, x1, y1]`, checked against the site's area."""
    box = ugv.get("expected_area")
    if box is None:
        return None
    key = f"ugv.{ugv.get('name', '?')}.expected_area"
    try:
        x0, y0, x1, y1 = (float(v) for v in box)
    except (TypeError, ValueError):
        raise ParamError(key, box, "[x0, y0, x1, y1] in metres") from None
    if not (0.0 <= x0 < x1 <= area[0] and 0.0 <= y0 < y1 <= area[1]):
        raise ParamError(key, box, f"x0 < x1 and y0 < y1 inside the area [0 .. {area[0]}] x [0 .. {area[1]}] m")
    return (x0, y0, x1, y1)
