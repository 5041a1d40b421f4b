"""The one sampler: a running mission as typed samples (app/samples.py), at bounded rates of
mission time, for every recording format. Its sinks: the MCAP recording (app/export/records.py
through app/export/mcap_sink.py), the live Foxglove server (app/web/foxglove_live.py), the
rosbag2 (app/export/rosbag.py) and the live ROS 2 topics (app/ros2/outputs.py).

:func:`read_mission` is the only code here that reads the Mission object: one look at it per
sampled step, as a typed :class:`Reading`. :class:`Sampler` turns readings into samples through one
rate limiter (:class:`Recorder`) and hands them to its sink.

Topics: /tf with map -> uav/base_link, map -> NAME/odom (each UGV's odometry frame as its
localization places it, REP-105: what the live ROS outputs publish), map -> NAME/base_link (each
UGV's own localization during exploration, which the replay draws), map -> NAME/ground_truth (the
simulator's truth, when the console's display gives it) and, when they change, the sensor mounts
uav/base_link -> the camera frames and NAME/base_link -> NAME/base_scan; /arena (the site's survey area, once); /NAME/initial_pose (the
UAV's estimate with its covariance, when it changes); /NAME/odom (wheel odometry); /obstacles;
/frontiers; /map (the merged grid); /uav/path and /NAME/plan (when they change); the camera
images and /NAME/scan at their rates; /events.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from app.config import RecordingConfig
from app.interfaces import ColorImage, DepthImage, LaserScan
from app.mission.mission import Mission
from app.mission.views import MissionSnapshot
from app.samples import (FRONTIERS_TOPIC, MAP_TOPIC, OBSTACLES_TOPIC, ArenaSample, CloudSample, GridSample,
                         ImageSample, LogSample, OdometrySample, PathSample, PoseSample, Sample, ScanSample,
                         TransformSample, UAV_POSE)
from pipeline.frames import GridMap, planar_covariance_6x6, pose2d
from pipeline.images import colorize_depth, fit_width

OBSTACLE_RGBA = (30, 200, 60, 255)  # the console's green obstacle cloud
COLOR_TOPIC = "/uav/camera/color/compressed"
DEPTH_TOPIC = "/uav/camera/depth/compressed"
ARENA_TOPIC = "/arena"


@dataclass(frozen=True)
class Sensors:
    """The newest raw readings the mission took in: its latest processed colour and depth frames
    and each UGV's latest LaserScan (None: none yet)."""
    color: ColorImage | None = None
    depth: DepthImage | None = None
    scans: dict[str, LaserScan | None] = field(default_factory=dict)


@dataclass(frozen=True)
class Reading:
    """One look at the mission at mission time `t` [s]: its view snapshot (`Mission.snapshot()`,
    with `ugv_truth` where the console's display has the simulator's truth), the events from the
    sampler's next one on, its sensors, each UGV's initial-pose estimate (pipeline/localization.py
    UgvPoseEstimate) and newest wheel odometry (app/interfaces.py Odometry or None), the capture
    time of the newest depth frame in the obstacle cloud, and the site's survey area."""
    t: float
    snapshot: dict
    events: list = field(default_factory=list)
    sensors: Sensors = Sensors()
    estimates: dict = field(default_factory=dict)
    odometry: dict = field(default_factory=dict)
    cloud_stamp: float | None = None
    area: tuple[float, float] | None = None


def read_mission(mission: Mission, view: MissionSnapshot, *, since: int = 0, snapshot: dict | None = None) -> Reading:
    """The mission as one Reading (called from its stepping thread): the one place the sampler
    reads it, through its view `view` (Mission.snapshot()) and its events. `snapshot` is the
    console's (the view with the simulator's truth), else the view's own fields."""
    color = None if view.latest_color is None else view.latest_color[0]
    return Reading(t=view.t, snapshot=view.as_dict() if snapshot is None else snapshot, events=mission.events(since),
                   sensors=Sensors(color, view.latest_depth_image, dict(view.scans)),
                   estimates=dict(view.ugv_estimate_details), odometry=dict(view.odometry),
                   cloud_stamp=view.raw_cloud_stamp, area=mission.site.area)


@dataclass(frozen=True)
class ImageOptions:
    """How camera images are recorded: at most `width` px wide, colour as JPEG of `quality`, depth as
    a TURBO-coloured JPEG over [0, `depth_range_m`] m."""
    width: int = 640
    quality: int = 75
    depth_range_m: float = 3.0


def thinned(points: np.ndarray, max_points: int) -> np.ndarray:
    """`points` (N, k) with at most `max_points` + 1 of them: every 2**j-th, and the last one. A power
    of two, so that the points kept stay the same from one call to the next while the path grows
    (a recorded path does not flicker), until the path doubles."""
    n = len(points)
    if n <= max_points:
        return points
    step = 1 << math.ceil(math.log2(n / max_points))
    kept = points[::step]
    return kept if (n - 1) % step == 0 else np.concatenate([kept, points[-1:]])


class Recorder:
    """The rate limiter: samples handed to `sink` at bounded rates of mission time.

    Poses, transforms and odometry at most every `1/pose_hz` s per topic (or child frame); clouds,
    grids, images, scans and paths when their `version` changed and at most every `1/cloud_hz`,
    `1/grid_hz`, `1/image_hz`, `1/scan_hz`, `1/path_hz` s; a pose or transform given a `version`
    (a constant one: an initial pose, a sensor mount) only when that changed; every log line. An
    image is made (`make()`) only when it is due. Without a sink the samples are kept in memory
    (`samples()`).
    """

    def __init__(self, *, pose_hz: float = 10.0, cloud_hz: float = 1.0, grid_hz: float = 1.0,
                 image_hz: float = 0.2, scan_hz: float = 1.0, path_hz: float = 0.5,
                 sink: Callable[[Sample], object] | None = None):
        self._period = {"pose": 1.0 / pose_hz, "cloud": 1.0 / cloud_hz, "grid": 1.0 / grid_hz,
                        "image": 1.0 / image_hz, "scan": 1.0 / scan_hz, "path": 1.0 / path_hz}
        self._last: dict[tuple[str, str], tuple[float, object]] = {}
        self._samples: list[Sample] = []
        self._sink: Callable[[Sample], object] = self._samples.append if sink is None else sink

    def _due(self, kind: str, key: str, t: float, version: object = None) -> bool:
        last = self._last.get((kind, key))
        # the 1e-9 s slack keeps a rate exact when ticks add up to the period in floating point
        if last is not None and (t - last[0] < self._period[kind] - 1e-9 or (version is not None and version == last[1])):
            return False
        self._last[(kind, key)] = (t, version)
        return True

    def transform(self, t: float, parent: str, child: str, T: np.ndarray, *, version: object = None) -> None:
        if self._due("pose", "tf:" + child, t, version):
            self._sink(TransformSample(t, parent, child, np.array(T, dtype=float)))

    def pose(self, t: float, topic: str, frame_id: str, T: np.ndarray, *, version: object = None,
             covariance: np.ndarray | None = None, stamp: float | None = None) -> None:
        if self._due("pose", topic, t, version):
            self._sink(PoseSample(t, topic, frame_id, np.array(T, dtype=float), covariance, stamp))

    def odometry(self, t: float, topic: str, frame_id: str, child_frame_id: str, T: np.ndarray, v: float, w: float,
                 *, stamp: float) -> None:
        if self._due("pose", topic, t, stamp):
            self._sink(OdometrySample(t, topic, frame_id, child_frame_id, np.array(T, dtype=float), float(v), float(w),
                                      float(stamp)))

    def cloud(self, t: float, topic: str, frame_id: str, points: np.ndarray, *, version: object,
              rgba: tuple[int, int, int, int] | None = None, stamp: float | None = None) -> None:
        if self._due("cloud", topic, t, version):
            self._sink(CloudSample(t, topic, frame_id, np.array(points, dtype=np.float32).reshape(-1, 3), rgba, stamp))

    def grid(self, t: float, topic: str, frame_id: str, grid: GridMap, data: np.ndarray, *, version: int) -> None:
        if self._due("grid", topic, t, version):
            self._sink(GridSample(t, topic, frame_id, grid, np.array(data, dtype=np.int8)))

    def image(self, t: float, topic: str, frame_id: str, make: Callable[[], np.ndarray], *, version: object,
              format: str = "jpeg", quality: int = 80) -> None:
        """`make()` returns the uint8 image to record; it is called only when one is due."""
        if self._due("image", topic, t, version):
            self._sink(ImageSample(t, topic, frame_id, make(), format, quality))

    def scan(self, t: float, topic: str, frame_id: str, scan: LaserScan, *, version: object) -> None:
        if self._due("scan", topic, t, version):
            self._sink(ScanSample(t, topic, frame_id, np.array(scan.ranges, dtype=np.float32), float(scan.angle_min),
                                  float(scan.angle_increment), float(scan.range_min), float(scan.range_max),
                                  float(scan.stamp_s)))

    def path(self, t: float, topic: str, frame_id: str, points: np.ndarray, *, version: object) -> None:
        if self._due("path", topic, t, version):
            self._sink(PathSample(t, topic, frame_id, np.array(points, dtype=float)))

    def arena(self, t: float, topic: str, frame_id: str, area: tuple[float, float]) -> None:
        if self._due("path", topic, t, tuple(area)):
            self._sink(ArenaSample(t, topic, frame_id, (float(area[0]), float(area[1]))))

    def log(self, t: float, level: str, source: str, message: str) -> None:
        self._sink(LogSample(t, level, source, message))

    def samples(self) -> list[Sample]:
        """A copy of everything recorded so far in memory (the recording goes on; empty with a sink)."""
        return list(self._samples)


class Sampler:
    """Readings of one mission as samples (the topics are in the module's docstring), rate-limited
    by one Recorder, handed to `sink`. `images` None: no camera images (the ROS sinks take none)."""

    def __init__(self, *, sink: Callable[[Sample], object] | None = None, images: ImageOptions | None = ImageOptions(),
                 path_max_points: int = 1000, **rates: float):
        self.recorder = Recorder(sink=sink, **rates)
        self.path_max_points = path_max_points
        self.images = images
        self._last_seq = -1
        # the mission is read at most at the fastest rate (poses'): nothing is due in between
        self._period = 1.0 / rates.get("pose_hz", 10.0)
        self._next_t = -math.inf

    @classmethod
    def from_config(cls, config: RecordingConfig, sink: Callable[[Sample], object], *, images: bool = True) -> Sampler:
        """At the `[recording]` rates, the one sampler of every recording format."""
        c = config
        return cls(sink=sink, images=ImageOptions(c.image_width, c.jpeg_quality, c.depth_range_m) if images else None,
                   path_max_points=c.path_max_points, image_hz=c.image_hz, **c.rates())

    def due(self, t: float) -> bool:
        """Something may be due at mission time `t` [s]: the mission is worth reading."""
        return t >= self._next_t - 1e-9  # the Recorder's slack: steps that add up to the period

    def observe(self, mission: Mission, snapshot: Callable[[], dict] | None = None, *, final: bool = False,
                view: MissionSnapshot | None = None) -> bool:
        """Sample `mission` when it is due (always when `final`: its last state); `snapshot()` is the
        console's snapshot (read_mission). True when it was read."""
        view = mission.snapshot() if view is None else view  # a caller's view of this step: not taken twice
        if not (final or self.due(view.t)):
            return False
        self._next_t = view.t + self._period
        self.add(read_mission(mission, view, since=self.next_event, snapshot=None if snapshot is None else snapshot()))
        return True

    def add(self, r: Reading) -> None:
        """One reading; the events in it already sampled are skipped."""
        rec, t, snapshot = self.recorder, r.t, r.snapshot
        if r.area is not None:
            rec.arena(t, ARENA_TOPIC, "map", r.area)
        rec.transform(t, "map", "uav/base_link", snapshot["T_map_uav"])
        for name, (x, y, yaw) in (snapshot.get("ugv_truth") or {}).items():
            rec.transform(t, "map", f"{name}/ground_truth", pose2d(x, y, yaw))
        for name, (x, y, yaw) in (snapshot.get("ugv_pose_estimate_live") or {}).items():
            rec.transform(t, "map", f"{name}/base_link", pose2d(x, y, yaw))
        for name, T in self._map_odom(r).items():
            rec.transform(t, "map", f"{name}/odom", T)
        for name, est in r.estimates.items():
            rec.pose(t, f"/{name}/initial_pose", "map", pose2d(est.x, est.y, est.yaw),
                     version=(est.x, est.y, est.yaw, est.readings), covariance=planar_covariance_6x6(est.covariance),
                     stamp=est.last_stamp_s)
        for name, (version, fix) in (snapshot.get("uav_fixes") or {}).items():  # the watch's accepted fixes
            rec.pose(t, f"/{name}{UAV_POSE}", "map", pose2d(fix.x, fix.y, fix.yaw), version=version,
                     covariance=planar_covariance_6x6(fix.covariance), stamp=fix.stamp_s)
        for name, odom in r.odometry.items():
            if odom is not None:
                rec.odometry(t, f"/{name}/odom", f"{name}/odom", f"{name}/base_footprint", odom.T_odom_base, odom.v,
                             odom.w, stamp=odom.stamp_s)
        rec.cloud(t, OBSTACLES_TOPIC, "map", snapshot["obstacle_cloud"], version=snapshot["obstacle_version"],
                  rgba=OBSTACLE_RGBA, stamp=r.cloud_stamp)
        frontiers = np.asarray(snapshot.get("frontiers", np.zeros((0, 2))), float).reshape(-1, 2)
        rec.cloud(t, FRONTIERS_TOPIC, "map", np.column_stack([frontiers, np.zeros(len(frontiers))]),
                  version=frontiers.tobytes())
        if snapshot.get("merged_map") is not None:
            grid, data = snapshot["merged_map"]
            rec.grid(t, MAP_TOPIC, "map", grid, data, version=snapshot["map_version"])
        path = snapshot.get("uav_path")
        if path is not None and len(path):
            # it only grows: its length is its version; each message carries it whole (a PosesInFrame
            # is drawn alone), so at a bounded size, or the recording grows with the square of time
            rec.path(t, "/uav/path", "map", thinned(path, self.path_max_points), version=len(path))
        for name, plan in (snapshot.get("paths") or {}).items():
            plan = np.asarray(plan, dtype=float).reshape(-1, 2)
            rec.path(t, f"/{name}/plan", "map", plan, version=plan.tobytes())
        self._sensors(t, r.sensors)
        for e in r.events:
            if e.seq > self._last_seq:
                rec.log(e.t, e.level, e.source, e.message)
                self._last_seq = e.seq

    @staticmethod
    def _map_odom(r: Reading) -> dict[str, np.ndarray]:
        """Each UGV's odometry frame in map, as a localization publishes map -> odom (REP-105): its
        estimated pose now composed with the inverse of the wheel odometry that pose corrects; before
        the exploration (no odometry in the mission yet) its estimated initial pose, where its
        odometry started (the mission's own T_map_odom)."""
        out = {name: pose2d(e.x, e.y, e.yaw) for name, e in r.estimates.items()}
        for name, (x, y, yaw) in (r.snapshot.get("ugv_pose_estimate_live") or {}).items():
            odom = r.odometry.get(name)
            if odom is not None:
                out[name] = pose2d(x, y, yaw) @ np.linalg.inv(odom.T_odom_base)
        return out

    def _sensors(self, t: float, sensors: Sensors) -> None:
        rec, opt = self.recorder, self.images
        for camera in (sensors.color, sensors.depth):  # the mounts also for the sinks without images (ROS's TF)
            if camera is not None:
                rec.transform(t, "uav/base_link", camera.frame_id, camera.T_uav_camera,
                              version=np.asarray(camera.T_uav_camera, np.float64).tobytes())
        if opt is not None:
            if sensors.color is not None:
                color = sensors.color
                self._camera(t, COLOR_TOPIC, color, lambda: fit_width(color.image, opt.width)[0], opt.quality)
            if sensors.depth is not None:
                depth = sensors.depth
                self._camera(t, DEPTH_TOPIC, depth, lambda: colorize_depth(depth.depth, min_m=0.0,
                                                                           max_m=opt.depth_range_m, width_px=opt.width),
                             opt.quality)
        for name, scan in (sensors.scans or {}).items():
            if scan is None:
                continue
            frame = f"{name}/base_scan"
            rec.transform(t, f"{name}/base_link", frame, scan.T_base_scan,
                          version=np.asarray(scan.T_base_scan, np.float64).tobytes())
            rec.scan(t, f"/{name}/scan", frame, scan, version=scan.stamp_s)

    def _camera(self, t: float, topic: str, frame: ColorImage | DepthImage, make: Callable[[], np.ndarray],
                quality: int) -> None:
        """A camera's image (`make()`, only when one is due)."""
        self.recorder.image(t, topic, frame.frame_id, make, version=(frame.stamp_s, frame.seq), quality=quality)

    @staticmethod
    def topics(ugvs: Iterable[str]) -> dict[str, str]:
        """Every topic this samples for UGVs named `ugvs`, with its foxglove message's name."""
        out = {"/tf": "FrameTransform", ARENA_TOPIC: "SceneUpdate", OBSTACLES_TOPIC: "PointCloud",
               FRONTIERS_TOPIC: "PointCloud", MAP_TOPIC: "Grid", "/uav/path": "PosesInFrame",
               COLOR_TOPIC: "CompressedImage", DEPTH_TOPIC: "CompressedImage", "/events": "Log"}
        for name in ugvs:
            out.update({f"/{name}/initial_pose": "PoseInFrame", f"/{name}/plan": "PosesInFrame",
                        f"/{name}/scan": "LaserScan", f"/{name}/odom": "Odometry"})
        return out

    @property
    def next_event(self) -> int:
        """The first event sequence number not sampled yet (for `Mission.events(since)`)."""
        return self._last_seq + 1

    @next_event.setter
    def next_event(self, seq: int) -> None:
        self._last_seq = seq - 1

    def samples(self) -> list[Sample]:
        return self.recorder.samples()
