"""The UGV fleet in the simulator: exploration that ends, safe with the UAV layer, unsafe without
it (the control), the boxed-in UGV, and the random arena generator."""

import math

import numpy as np
import pytest

from app.interfaces import RobotEvent
from app.backends.sim import SimBackend
from app.config import Config
from app.evaluation.exploration import explore_from_truth
from app.mission.fleet import Fleet
from app.sim.arenas import random_arena, truth_obstacle_cloud
from app.sim.scenario import load_scenario, parse_scenario
from app.site import UGV_RADIUS_M
from pipeline.frames import pose2d, yaw_of
from pipeline.planning import NoPath
from pipeline.pose_fusion import PoseFix

CONFIG = Config()


def doorway_arena():
    """Two 3 x 3 m rooms joined by a 1 m doorway with an 8 cm box in its middle (40 cm passages
    on both sides), a hole in the far room: the robots start in the near room."""
    return parse_scenario({
        "scenario": {"name": "doorway", "seed": 3},
        "arena": {"size": [6.0, 3.0], "walls": [[[3.0, 0.0], [3.0, 1.0]], [[3.0, 2.0], [3.0, 3.0]]]},
        "ugv": [{"name": "robot_1", "marker_id": 41, "pose": [1.0, 1.5, 0.0]},
                {"name": "robot_2", "marker_id": 5, "pose": [0.8, 0.6, 178.0]}],
        "obstacle": [{"kind": "box", "center": [3.0, 1.5], "size": [0.16, 0.2, 0.08]},
                     {"kind": "hole", "center": [4.6, 1.4], "size": [0.3, 0.3, 0.1]}]})


class Clearance:
    """on_step hook: the smallest distance of each true footprint centre to every obstacle and
    hole footprint, and the largest true x reached, over the whole run."""

    def __init__(self, scenario):
        self.scenario = scenario
        self.min = {u.name: math.inf for u in scenario.ugvs}
        self.max_x = -math.inf

    def __call__(self, backend, fleet):
        for name, (x, y, _) in backend.sim.world.ugv_poses.items():
            self.max_x = max(self.max_x, x)
            for o in self.scenario.obstacles:
                self.min[name] = min(self.min[name], float(o.distance(np.array([[x, y]]))[0]))


def test_random_arena_is_seeded_valid_and_makes_robots_travel():
    a, b = random_arena(11), random_arena(11)
    assert a == b and random_arena(12) != a
    for seed in range(6):
        s = random_arena(seed)
        assert 2 <= len(s.ugvs) <= 3
        assert len({u.marker_id for u in s.ugvs}) == len(s.ugvs)
        assert any(abs(abs(u.pose[2]) - 180.0) <= 10.0 for u in s.ugvs)  # a yaw near +-180 deg
        assert len(s.arena.walls) >= 4 and max(s.arena.size) > 2 * 3.5  # rooms beyond LiDAR range
        assert s.obstacles
        for o in s.obstacles:
            assert (-0.20 <= o.height <= -0.05) if o.kind == "hole" else (0.03 <= o.height <= 0.15)
    s = random_arena(4, size=(6.0, 4.0), n_ugvs=1, holes=False)
    assert len(s.ugvs) == 1 and all(o.kind != "hole" for o in s.obstacles)
    with pytest.raises(ValueError, match="size"):
        random_arena(0, size=(1.0, 5.0))


def test_truth_obstacle_cloud_covers_footprints_at_their_height():
    s = doorway_arena()
    cloud = truth_obstacle_cloud(s)
    box, hole = s.obstacles
    on_box = np.array([box.distance(cloud[i:i + 1, :2])[0] < 1e-9 for i in range(len(cloud))])
    assert on_box.any() and np.allclose(cloud[on_box, 2], 0.08)
    assert np.allclose(cloud[~on_box, 2], -0.1)
    for o in s.obstacles:  # the samples reach the edges of each footprint
        mine = cloud[np.isclose(cloud[:, 2], o.height)]
        assert np.allclose(mine[:, :2].min(axis=0), np.array(o.center) - np.array(o.size[:2]) / 2)
        assert np.allclose(mine[:, :2].max(axis=0), np.array(o.center) + np.array(o.size[:2]) / 2)


@pytest.mark.slow
def test_exploration_with_the_uav_layer_is_complete_and_safe():
    s = doorway_arena()
    clearance = Clearance(s)
    report, fleet = explore_from_truth(CONFIG, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=300,
                                       on_step=clearance)
    assert report["done"] and report["coverage"] >= 0.95 and report["map_iou"] >= 0.90
    assert report["collisions"] == 0 and report["hole_falls"] == 0
    assert min(clearance.min.values()) >= UGV_RADIUS_M  # no footprint ever touched the box or the hole
    assert clearance.max_x > 3.0  # someone went through the doorway


@pytest.mark.slow
def test_without_the_uav_layer_a_robot_hits_what_its_lidar_cannot_see():
    report, _ = explore_from_truth(CONFIG, doorway_arena(), uav_obstacles=None, max_time_s=300)
    assert report["collisions"] + report["hole_falls"] > 0


@pytest.mark.slow
def test_random_arena_exploration_terminates_safely():
    s = random_arena(1, size=(7.0, 5.0), n_ugvs=2)
    report, fleet = explore_from_truth(CONFIG, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=400)
    assert report["done"] and report["time_s"] < 400
    assert report["coverage"] >= 0.95
    assert report["collisions"] == 0 and report["hole_falls"] == 0


def _trapped_fleet(uav: bool):
    s = load_scenario("full_three_ugvs_trapped")
    backend = SimBackend(CONFIG, s)
    T = {u.name: pose2d(u.pose[0], u.pose[1], math.radians(u.pose[2])) for u in s.ugvs}
    fleet = Fleet(CONFIG, backend.ugvs, T, uav_obstacles=truth_obstacle_cloud(s) if uav else None,
                  area=s.arena.size, t0=0.0)
    return s, backend, fleet


def _run(backend, fleet, seconds, hook=None):
    end = backend.clock.now() + seconds
    while backend.clock.now() < end and not fleet.done:
        backend.step()
        fleet.on_readings()
        fleet.step(backend.clock.now())
        if hook:
            hook(backend, fleet)


def test_the_boxed_in_ugv_never_enters_the_obstacles():
    s, backend, fleet = _trapped_fleet(uav=True)
    clearance = Clearance(s)
    _run(backend, fleet, 60.0, clearance)
    assert fleet.done and backend.sim.truth()["robot_3"]["collisions"] == 0
    assert clearance.min["robot_3"] >= UGV_RADIUS_M
    # Even sent out of its pocket on purpose, it finds no path: the UAV's low walls close it.
    with pytest.raises(NoPath):
        fleet.send("robot_3", (2.0, 1.0))
    # The control: without the UAV layer the same order drives it into the low wall.
    s, backend, fleet = _trapped_fleet(uav=False)
    _run(backend, fleet, 1.0)
    fleet.send("robot_3", (2.0, 1.0))
    assert not fleet.done
    _run(backend, fleet, 30.0)
    assert backend.sim.truth()["robot_3"]["collisions"] > 0


def test_robots_that_cannot_take_part_leave_the_assignment_and_exploration_ends():
    s, backend, fleet = _trapped_fleet(uav=True)
    _run(backend, fleet, 0.5)
    t = backend.clock.now()
    backend.ugvs["robot_2"]._readings.events.append(RobotEvent(t, "cliff"))  # what its cliff sensor reports
    fleet.on_readings()
    fleet.done = False
    fleet.agents["robot_1"].failed_goals = 3  # gave up three goals without progress
    fleet.step(t + 0.01)
    assert not fleet.agents["robot_2"].active and not fleet.agents["robot_1"].active
    assert any("robot_2: out of the exploration: its cliff sensor" in m for _, m in fleet.events)
    assert fleet.summary()["out_of_service"] == ["robot_1", "robot_2"]
    assert backend.sim.ugvs["robot_2"]._cmd == (0.0, 0.0)  # stopped when taken out
    fleet.agents["robot_3"].active = False
    fleet.step(t + 0.02)
    assert fleet.done and "no robot left" in fleet.events[-1][1]


@pytest.mark.parametrize("followed_first", [True, False])
def test_commands_the_odometry_does_not_follow_are_stalled_wheels_after_motion_and_not_following_before(
        followed_first):
    s, backend, fleet = _trapped_fleet(uav=True)
    _run(backend, fleet, 0.5)
    a = fleet.agents["robot_1"]

    def commanded(until) -> None:
        t = backend.clock.now()
        while a.active and not until() and backend.clock.now() < t + 15.0:
            a.nav._send(0.1, 0.0)  # what its controller keeps asking for
            backend.step()
            fleet.on_readings()
            fleet._check_health(backend.clock.now())

    if followed_first:
        commanded(lambda: a.followed)  # it drove: its odometry moved under the commands
        assert a.active and a.followed
    backend.sim.ugvs["robot_1"].stuck = True  # wheels blocked: commands move nothing, odometry stands still
    t = backend.clock.now()
    commanded(lambda: False)
    assert not a.active and backend.clock.now() - t >= 10.0
    said = next(m for _, m in fleet.events if m.startswith("robot_1: out of the exploration"))
    assert backend.sim.ugvs["robot_1"]._cmd == (0.0, 0.0)
    assert "sent up to 0.10 m/s, 0.00 rad/s for 10 s; odometry moved 0.000 m, 0.0 deg, twist 0.00 m/s" in said
    if followed_first:
        assert "wheels stalled" in said and fleet.summary()["not_following_commands"] == []
    else:
        assert "not following commands: its odometry never moved" in said
        assert fleet.summary()["not_following_commands"] == ["robot_1"]


def test_a_scan_is_placed_on_the_odometry_of_its_own_stamp_held_until_the_reading_after_it_comes():
    from app.interfaces import LaserScan, Odometry, Ugv, UgvReadings
    from app.mission import fleet as fleet_module

    class Scripted(Ugv):
        name = "robot_1"

        def __init__(self):
            self.next: list[UgvReadings] = []

        def start(self):
            pass

        def poll(self):
            return self.next.pop(0) if self.next else UgvReadings()

        def cmd_vel(self, v, w):
            pass

    def odom(t, x, yaw):
        return Odometry(t, pose2d(x, 0.0, yaw), 0.0, 0.0)

    def scan(t):
        return LaserScan(t, np.full(360, np.inf, np.float32), 0.0, 2 * math.pi / 360, 0.12, 3.5, np.eye(4))

    ugv = Scripted()
    fleet = Fleet(CONFIG, {"robot_1": ugv}, {"robot_1": np.eye(4)}, uav_obstacles=None, area=(3.0, 3.0), t0=0.0)
    placed = []
    fleet._on_scan = lambda a, s, T: placed.append((s.stamp_s, T[0, 3], yaw_of(T)))
    ugv.next = [UgvReadings(scans=[scan(0.05)], odometry=[odom(0.0, 0.0, 0.0)]),  # the reading after: not yet
                UgvReadings(scans=[scan(0.10)], odometry=[odom(0.10, 0.10, 0.2)]),
                UgvReadings(scans=[scan(0.20)]),  # no odometry after it yet ...
                UgvReadings(scans=[scan(0.20 + fleet_module.SCAN_HOLD_S)])]  # ... and none comes
    fleet.on_readings()
    assert placed == []  # held, not placed on the reading before it
    fleet.on_readings()
    assert [p[0] for p in placed] == [0.05, 0.10]
    assert placed[0][1:] == pytest.approx((0.05, 0.1))  # halfway, as its stamp is
    assert placed[1][1:] == pytest.approx((0.10, 0.2))  # a reading of its own instant
    fleet.on_readings()
    assert len(placed) == 2
    fleet.on_readings()  # a scan SCAN_HOLD_S newer came: the held one is placed on the newest reading
    assert placed[2] == pytest.approx((0.20, 0.10, 0.2))
    assert fleet.agents["robot_1"].odom.stamp_s == 0.10


class Watch:
    """on_step hook, the UAV's part played from the simulator's truth: every `period_s` a sighting
    of each UGV captured `latency_s` ago (the image took that long to reach the fleet), with a
    sighting's noise and covariance (1 cm, 0.5 deg); the true pose error of every robot's pose
    after every tick, and the beliefs before the first fix."""

    SIGMA = np.array([0.01, 0.01, math.radians(0.5)])

    def __init__(self, period_s: float | None, latency_s: float = 0.4):
        self.period_s, self.latency_s = period_s, latency_s
        self.rng = np.random.default_rng(7)
        self.seen: list[tuple[float, dict]] = []  # (t, truth) of the last ticks, the captures' instants
        self.next_s = period_s
        self.errors: list[float] = []
        self.outcomes = []
        self.unfused_gap = 0.0  # largest |belief - pose| before any fix [m]
        self.traces: list[float] = []  # robot_1's position variance before any fix
        self.reanchored_gap = 0.0  # largest |belief - pose| right after a re-anchor [m]

    def __call__(self, backend, fleet):
        t = backend.clock.now()
        truth = {n: v["pose"] for n, v in backend.sim.truth().items()}
        self.seen = [(s, p) for s, p in self.seen if s >= t - 2 * self.latency_s] + [(t, truth)]
        self.errors.append(max(math.hypot(a.pose()[0] - truth[n][0], a.pose()[1] - truth[n][1])
                               for n, a in fleet.agents.items()))
        if not self.outcomes:
            for name, b in fleet.beliefs().items():
                x, y, yaw = fleet.agents[name].pose()
                self.unfused_gap = max(self.unfused_gap, math.hypot(b.x - x, b.y - y), abs(b.yaw - yaw))
            self.traces.append(float(np.trace(fleet.beliefs()["robot_1"].covariance[:2, :2])))
        if self.period_s is None or t - fleet.t0 < self.next_s:
            return
        self.next_s += self.period_s
        stamp, captured = next((s, p) for s, p in self.seen if s >= t - self.latency_s)
        for name in fleet.agents:
            x, y, yaw = np.array(captured[name]) + self.rng.normal(size=3) * self.SIGMA
            out = fleet.on_sighting(name, PoseFix(stamp, x, y, yaw, np.diag(self.SIGMA ** 2)))
            self.outcomes.append(out)
            if out.reanchored:  # the fused pose is the corrected trajectory's: the robot continues from it
                b, (px, py, _) = fleet.beliefs()[name], fleet.agents[name].pose()
                self.reanchored_gap = max(self.reanchored_gap, math.hypot(b.x - px, b.y - py))


def test_the_uav_s_sightings_hold_a_drifting_ugv_s_pose_and_re_anchor_its_map_without_harm():
    # heavy drift: the field's wheels and a gyro bias, with scan matching off (a corridor where it
    # degenerates): odometry alone
    config = CONFIG.with_changes({"sim.world": {"realism": "field"}, "mapping": {"scan_matching": False}})
    s = random_arena(3, size=(5.0, 4.0), n_ugvs=1)
    blind, watched = Watch(None), Watch(3.0)
    off, _ = explore_from_truth(config, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=40, on_step=blind)
    on, fleet = explore_from_truth(config, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=40, on_step=watched)
    # without a fix the EKF only runs beside the pose, its uncertainty growing with the motion
    assert blind.unfused_gap < 1e-9 and watched.unfused_gap < 1e-9
    assert blind.traces[-1] > 4 * blind.traces[0]
    assert off["fixes"] == {"robot_1": {"accepted": 0, "rejected": 0, "reanchors": 0}}
    assert max(blind.errors) > 0.2  # the drift the fixes are there for
    counts = on["fixes"]["robot_1"]
    assert counts["accepted"] == len(watched.outcomes) >= 4 and counts["rejected"] == 0
    assert counts["reanchors"] == sum(o.reanchored for o in watched.outcomes) >= 1
    assert watched.reanchored_gap < 1e-6
    assert max(watched.errors) < 0.5 * max(blind.errors) and np.mean(watched.errors) < 0.5 * np.mean(blind.errors)
    assert watched.errors[-1] < 0.1
    # the re-anchored map is no worse than the drifted one
    assert on["map_iou"] >= off["map_iou"] - 0.01 and on["map_wall_error_m"] <= off["map_wall_error_m"] + 0.005
    assert on["collisions"] == 0
    b = fleet.beliefs()["robot_1"]
    assert b.fixes == counts["accepted"] and np.trace(b.covariance[:2, :2]) < 0.05 ** 2
    # a sighting of the wrong robot (a metre off) is refused, said why and counted, the pose kept
    pose = fleet.agents["robot_1"].pose()
    t = fleet.agents["robot_1"].scan.stamp_s
    out = fleet.on_sighting("robot_1", PoseFix(t, pose[0] + 1.0, pose[1], pose[2], np.diag(Watch.SIGMA ** 2)))
    assert not out.accepted and out.reason.startswith("outlier") and not out.reanchored
    assert fleet.agents["robot_1"].pose() == pose and fleet.summary()["fixes"]["robot_1"]["rejected"] == 1
    out = fleet.on_sighting("robot_1", PoseFix(fleet.t0, pose[0], pose[1], pose[2], np.diag(Watch.SIGMA ** 2)))
    assert not out.accepted and "before the oldest scan kept" in out.reason
    with pytest.raises(KeyError):
        fleet.on_sighting("robot_9", PoseFix(t, 0.0, 0.0, 0.0, np.eye(3)))


def test_keyframes_stay_bounded_the_anchor_among_them():
    config = CONFIG.with_changes({"fusion": {"keyframes_max": 6, "keyframe_distance_m": 0.05, "history_length": 8}})
    s = doorway_arena()
    backend = SimBackend(config, s)
    T = {u.name: pose2d(u.pose[0], u.pose[1], math.radians(u.pose[2])) for u in s.ugvs}
    fleet = Fleet(config, backend.ugvs, T, uav_obstacles=None, area=s.arena.size, t0=0.0)
    sizes = []
    _run(backend, fleet, 20.0, lambda b, f: sizes.append(len(f.agents["robot_1"].fusion.keyframes)))
    loc = fleet.agents["robot_1"].fusion
    assert max(sizes) == 6 and len(loc.recent) == 8
    assert loc.anchor_s in [k.stamp_s for k in loc.keyframes]
    stamps = [k.stamp_s for k in loc.keyframes]
    assert stamps == sorted(stamps)


def test_a_ugv_explores_the_featureless_corridor_its_scan_matching_holding_it_across_and_its_belief_widening_along():
    # the field's drift; the corridor (x 3 to 14 m, y 1 to 2 m) is the room's only frontier
    config = CONFIG.with_changes({"sim.world": {"realism": "field"}})
    s = load_scenario("corridor_featureless")
    deepest: dict[str, float] = {}
    along: list[float] = []  # position error along the corridor, across it, in its blind stretch
    across: list[float] = []

    def on_step(backend, fleet):
        for name, v in backend.sim.truth().items():
            tx, ty = v["pose"][:2]
            deepest[name] = max(deepest.get(name, 0.0), tx)
            if 6.5 < tx < 10.5:  # neither the room nor the end wall within the LiDAR's 3.5 m
                x, y, _ = fleet.agents[name].pose()
                along.append(abs(x - tx))
                across.append(abs(y - ty))

    report, fleet = explore_from_truth(config, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=90, on_step=on_step)
    assert max(deepest.values()) > 12.0  # a UGV drove to the corridor's end
    assert along and max(across) < 0.08  # the walls hold it across the corridor
    assert max(along) < 0.6  # along it the odometry's drift, not ICP sliding back onto its map (metres)
    deep = max(deepest, key=deepest.get)
    b = fleet.beliefs()[deep]
    # the matcher's degenerate direction reached the EKF: along the corridor (map x) its belief
    # widens beyond what the alphas alone give
    assert b.covariance[0, 0] > 0.02
    same = CONFIG.with_changes({"sim.world": {"realism": "field"}, "mapping": {"icp_degenerate_var_per_m": 0.0}})
    _, plain = explore_from_truth(same, s, uav_obstacles=truth_obstacle_cloud(s), max_time_s=90)
    assert plain.beliefs()[deep].covariance[0, 0] < 0.5 * b.covariance[0, 0]  # the alphas alone: narrower
    assert report["map_iou"] > 0.9 and report["collisions"] == 0


def test_a_second_re_anchor_on_the_scan_of_the_first_bends_from_there():
    # the watch's closing round sights standing robots: two re-anchoring fixes may fall on one scan,
    # the second's keyframe then a copy of the anchor the first left
    config = CONFIG.with_changes({"fusion": {"reanchor_m": 0.005, "reanchor_chi2": 0.0}})
    s = doorway_arena()
    backend = SimBackend(config, s)
    T = {u.name: pose2d(u.pose[0], u.pose[1], math.radians(u.pose[2])) for u in s.ugvs}
    fleet = Fleet(config, backend.ugvs, T, uav_obstacles=None, area=s.arena.size, t0=0.0)
    _run(backend, fleet, 6.0)
    a = fleet.agents["robot_1"]
    t = a.scan.stamp_s
    for _ in range(2):
        b = fleet.beliefs()["robot_1"]
        out = fleet.on_sighting("robot_1", PoseFix(t, b.x + 0.02, b.y, b.yaw, np.diag([1e-4, 1e-4, 1e-4])))
        assert out.accepted and out.reanchored, out
        assert a.pose()[0] == pytest.approx(fleet.beliefs()["robot_1"].x, abs=1e-6) and a.pose()[0] > b.x + 0.005
    assert fleet.summary()["fixes"]["robot_1"]["reanchors"] == 2
