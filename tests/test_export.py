"""Exports load in the tools they are for: map_server's rules, Open3D's PLY reader, the mcap reader
with protobuf decoding (mcap-protobuf-support), as Foxglove reads them."""

import base64
import io
import math

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from app.interfaces import ColorImage, DepthImage, LaserScan, Odometry
from app.export.maps import cloud_ply, combined_map, costmap_occupancy, map_pgm, map_yaml
from app.export.mcap_sink import McapStream, encode, mcap_bytes
from app.export.sampler import Reading, Recorder, Sampler, Sensors
from app.ros2.cdr import TYPESTORE, ros_message
from app.samples import (ArenaSample, CloudSample, GridSample, ImageSample, LogSample, OdometrySample, PathSample,
                         PoseSample, ScanSample, TransformSample, quaternion, topic_of)
from app.mission.events import MissionEvent
from pipeline.costmap import INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION
from pipeline.frames import GridMap, pose2d
from pipeline.localization import UgvPoseEstimate
from tests.foxglove_decode import as_dict
from tests.map_server import map_server_load, read_pgm


def _grid() -> tuple[GridMap, np.ndarray]:
    """An asymmetric 3 m x 2 m map: an L-shaped wall, an unknown corner, intermediate values."""
    grid = GridMap((-0.5, 0.25), 0.05, 60, 40)
    data = np.zeros(grid.shape, np.int8)
    data[:, :5] = -1  # unknown strip along the low-x edge
    data[30:, 40:] = -1  # unknown top-right corner (high y, high x)
    data[10, 10:50] = 100  # wall along x at row 10
    data[10:35, 50] = 100  # wall along y at col 50
    data[2, 20] = 25  # free by map_saver's threshold
    data[2, 21] = 26  # neither: unknown
    data[2, 22] = 64  # neither: unknown
    data[2, 23] = 65  # occupied
    return grid, data


def test_map_loads_back_by_map_server_rules():
    grid, data = _grid()
    meta, loaded = map_server_load(map_pgm(data), map_yaml(grid, image="merged.pgm"))
    assert meta["image"] == "merged.pgm" and meta["mode"] == "trinary"
    assert meta["resolution"] == pytest.approx(0.05) and meta["origin"] == pytest.approx([-0.5, 0.25, 0.0])
    expected = np.where(data >= 65, 100, np.where((data >= 0) & (data <= 25), 0, -1))
    assert loaded.shape == data.shape
    np.testing.assert_array_equal(loaded, expected)
    # the same world point lands on the same cell through the loaded metadata
    x, y = 1.98, 1.83
    col = math.floor((x - meta["origin"][0]) / meta["resolution"])
    row = math.floor((y - meta["origin"][1]) / meta["resolution"])
    assert tuple(grid.world_to_cell([[x, y]])[0]) == (row, col)


def test_map_pgm_uses_map_saver_values_and_rejects_bad_shape():
    _, data = _grid()
    img = read_pgm(map_pgm(data))
    assert set(np.unique(img)) == {0, 205, 254}
    assert img[-1 - 10, 30] == 0 and img[-1 - 0, 30] == 254 and img[0, 55] == 205
    with pytest.raises(ValueError, match="2-D"):
        map_pgm(np.zeros(5, np.int8))


@pytest.mark.parametrize("rgb", [None, (30, 200, 60)])
def test_ply_reads_back_in_open3d(tmp_path, rgb):
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0, -0.1], [4, 3, 0.2], (500, 3))
    path = tmp_path / "obstacles.ply"
    path.write_bytes(cloud_ply(pts, rgb=rgb))
    cloud = o3d.io.read_point_cloud(str(path))
    np.testing.assert_allclose(np.asarray(cloud.points), pts, atol=1e-6)
    assert cloud.has_colors() == (rgb is not None)
    if rgb is not None:
        np.testing.assert_allclose(np.asarray(cloud.colors)[0], np.array(rgb) / 255.0, atol=1e-6)


def test_empty_ply_is_valid(tmp_path):
    path = tmp_path / "empty.ply"
    path.write_bytes(cloud_ply(np.zeros((0, 3))))
    assert b"element vertex 0" in path.read_bytes()


def _recording():
    grid, data = _grid()
    T_uav = pose2d(1.0, 2.0, math.radians(30.0), z=1.25)
    cloud = np.array([[1.5, 2.0, 0.04], [1.51, 2.01, 0.03], [0.7, 0.4, -0.05]])
    return [
        LogSample(0.0, "info", "mission", "survey launched"),
        TransformSample(0.5, "map", "uav/base_link", T_uav),
        TransformSample(1.0, "map", "uav/base_link", pose2d(1.1, 2.0, math.radians(30.0), z=1.25)),
        PoseSample(0.5, "/uav/pose", "map", T_uav),
        PoseSample(0.7, "/robot_1/pose_estimate", "map", pose2d(0.6, 0.5, math.radians(179.0))),
        CloudSample(0.8, "/obstacles", "map", cloud, rgba=(30, 200, 60, 255)),
        CloudSample(0.9, "/raw_cloud", "map", cloud[:1]),
        GridSample(2.0, "/map", "map", grid, data),
        LogSample(2.5, "warning", "exploration", "robot_2 has no frontier"),
    ], grid, data, T_uav, cloud


def _decoded(blob: bytes) -> list[tuple]:
    """(schema name, topic, log time, the protobuf message, it as a dict) of every message, decoded as
    a `mcap` reader with protobuf support decodes them (bytes in base64 in the dict)."""
    reader = make_reader(io.BytesIO(blob), decoder_factories=[DecoderFactory()])
    return [(schema.name, channel.topic, message.log_time, proto, as_dict(proto))
            for schema, channel, message, proto in reader.iter_decoded_messages()]


def test_mcap_reads_back_with_foxglove_protobuf_schemas():
    samples, grid, data, T_uav, cloud = _recording()
    blob = mcap_bytes(samples, metadata={"scenario": "full_two_ugvs", "seed": 1})
    reader = make_reader(io.BytesIO(blob))
    summary = reader.get_summary()
    assert {s.name for s in summary.schemas.values()} == {
        "foxglove.FrameTransform", "foxglove.PoseInFrame", "foxglove.PointCloud", "foxglove.Grid", "foxglove.Log"}
    assert all(s.encoding == "protobuf" for s in summary.schemas.values())
    assert all(c.message_encoding == "protobuf" for c in summary.channels.values())
    assert summary.statistics.message_count == len(samples)
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert metadata["mission"] == {"scenario": "full_two_ugvs", "seed": "1"}
    assert metadata["time_base"]["format"] == "foxglove-protobuf"

    by_topic: dict[str, list] = {}
    last = -1
    for name, topic, log_time, proto, msg in _decoded(blob):
        assert message_is_foxglove(proto, name)
        assert log_time >= last, "messages are written in time order"
        last = log_time
        by_topic.setdefault(topic, []).append((name, log_time, msg, proto))

    assert [m[2]["message"] for m in by_topic["/events"]] == ["survey launched", "robot_2 has no frontier"]
    assert [m[2]["level"] for m in by_topic["/events"]] == [2, 3]  # foxglove.LogLevel INFO, WARNING

    name, t_ns, tf, proto = by_topic["/tf"][0]
    assert name == "foxglove.FrameTransform" and t_ns == 500_000_000
    assert (proto.timestamp.seconds, proto.timestamp.nanos) == (0, 500_000_000)
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("map", "uav/base_link")
    assert [tf["translation"][k] for k in "xyz"] == pytest.approx([1.0, 2.0, 1.25])
    q = tf["rotation"]  # yaw 30 deg about +z
    assert [q["x"], q["y"], q["z"], q["w"]] == pytest.approx([0, 0, math.sin(math.radians(15)), math.cos(math.radians(15))])

    q = by_topic["/robot_1/pose_estimate"][0][2]["pose"]["orientation"]
    assert math.degrees(2 * math.atan2(q["z"], q["w"])) == pytest.approx(179.0)

    pc = by_topic["/obstacles"][0][2]
    raw = base64.b64decode(pc["data"])
    assert pc["point_stride"] == 16 and len(raw) == 16 * len(cloud)
    rec = np.frombuffer(raw, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    np.testing.assert_allclose(rec["xyz"], cloud, atol=1e-6)
    assert tuple(rec["rgba"][0]) == (30, 200, 60, 255)
    assert {f["name"] for f in pc["fields"]} == {"x", "y", "z", "red", "green", "blue", "alpha"}
    assert by_topic["/raw_cloud"][0][2]["point_stride"] == 12

    g = by_topic["/map"][0][2]
    assert g["column_count"] == grid.width and g["cell_size"] == {"x": 0.05, "y": 0.05}
    assert (g["pose"]["position"]["x"], g["pose"]["position"]["y"]) == (-0.5, 0.25)
    back = np.frombuffer(base64.b64decode(g["data"]), np.int8).reshape(-1, g["row_stride"])
    np.testing.assert_array_equal(back, data)  # row 0 = lowest y, as nav_msgs and Foxglove's Grid


def test_mcap_rejects_bad_samples():
    grid, data = _grid()
    with pytest.raises(ValueError, match="4x4"):
        mcap_bytes([TransformSample(0.0, "map", "uav/base_link", np.eye(3))])
    with pytest.raises(ValueError, match="does not match"):
        mcap_bytes([GridSample(0.0, "/map", "map", grid, data[:-1])])
    with pytest.raises(TypeError, match="not a recording sample"):
        mcap_bytes([("map", 1.0)])


def message_is_foxglove(proto, schema_name: str) -> bool:
    """The decoded message is the foxglove schema's own protobuf type."""
    return proto.DESCRIPTOR.full_name == schema_name


def test_recorder_limits_rates_and_skips_unchanged_versions():
    grid, data = _grid()
    rec = Recorder(pose_hz=10.0, cloud_hz=1.0, grid_hz=0.5)
    for k in range(1000):  # 5 s of a 200 Hz tick
        t = k * 0.005
        rec.transform(t, "map", "uav/base_link", pose2d(t, 0.0, 0.0, z=1.25))
        rec.transform(t, "map", "robot_1/base_link", pose2d(0.5, 0.5, 0.0))
        rec.pose(t, "/uav/pose", "map", pose2d(t, 0.0, 0.0, z=1.25))
        rec.cloud(t, "/obstacles", "map", np.zeros((5, 3)), version=k // 400)  # changes at 2 s and 4 s
        rec.grid(t, "/map", "map", grid, data, version=k // 100)
        if k % 250 == 0:
            rec.log(t, "info", "mission", f"tick {k}")
    samples = rec.samples()
    tf = [s for s in samples if isinstance(s, TransformSample)]
    assert len([s for s in tf if s.child == "uav/base_link"]) == 50  # 10 Hz per frame for 5 s
    assert len([s for s in tf if s.child == "robot_1/base_link"]) == 50
    assert len([s for s in samples if isinstance(s, PoseSample)]) == 50
    assert [s.t for s in samples if isinstance(s, CloudSample)] == [0.0, 2.0, 4.0]  # new versions only
    assert [s.t for s in samples if isinstance(s, GridSample)] == [0.0, 2.0, 4.0]  # 0.5 Hz though it changes at 2 Hz
    assert len([s for s in samples if isinstance(s, LogSample)]) == 4
    reader = make_reader(io.BytesIO(mcap_bytes(samples)))
    assert reader.get_summary().statistics.message_count == len(samples)


def _estimate(x: float, y: float, yaw: float, readings: int = 1) -> UgvPoseEstimate:
    return UgvPoseEstimate(1, x, y, yaw, np.diag([0.01, 0.01, 0.02]), readings, 0, 0.0, 1.0, "mean", (x, y, 0.0))


def test_the_sampler_places_each_ugv_odom_frame_in_map_as_a_localization_does():
    """map -> NAME/odom (REP-105, what the live /tf carries): the initial estimate before the exploration
    (where the odometry started), then the live estimate composed with the inverse of the wheel odometry
    it corrects, so that map -> odom -> base_footprint is the mission's estimate."""
    rec = Sampler()
    snap = {"T_map_uav": np.eye(4), "obstacle_cloud": np.zeros((0, 3)), "obstacle_version": 0}
    estimates = {"robot_1": _estimate(0.6, 0.5, 1.0)}
    rec.add(Reading(0.0, snap, estimates=estimates))
    odom = Odometry(1.0, pose2d(0.3, 0.1, 0.2), 0.0, 0.0, "robot_1/odom", "robot_1/base_footprint")
    rec.add(Reading(1.0, {**snap, "ugv_pose_estimate_live": {"robot_1": (0.9, 0.8, 1.3)}}, estimates=estimates,
                    odometry={"robot_1": odom}))
    tf = [s for s in rec.samples() if isinstance(s, TransformSample) and s.child == "robot_1/odom"]
    assert [(s.t, s.parent) for s in tf] == [(0.0, "map"), (1.0, "map")]
    np.testing.assert_allclose(tf[0].T, pose2d(0.6, 0.5, 1.0))
    np.testing.assert_allclose(tf[1].T @ odom.T_odom_base, pose2d(0.9, 0.8, 1.3), atol=1e-12)
    (recorded,) = [s for s in rec.samples() if isinstance(s, OdometrySample)]
    assert (recorded.frame_id, recorded.child_frame_id) == ("robot_1/odom", "robot_1/base_footprint")


def test_the_sampler_records_frames_clouds_maps_and_new_events_once():
    grid, data = _grid()
    rec = Sampler()
    events = [MissionEvent(0, 0.0, "info", "mission", "survey launched")]
    cloud = np.array([[1.5, 2.0, 0.04], [0.7, 0.4, -0.05]])
    for k in range(30):  # 3 s of snapshots at 10 Hz
        t = 0.1 * k
        if k == 12:
            events.append(MissionEvent(1, 1.2, "info", "localization", "robot_1 localized"))
        snap = {"T_map_uav": pose2d(t, 1.0, 0.0, z=1.25), "ugv_truth": {"robot_1": (0.6, 0.5, 1.0)},
                "ugv_pose_estimate_live": {}, "obstacle_cloud": cloud, "obstacle_version": k // 10,
                "merged_map": (grid, data) if k >= 20 else None, "map_version": 1}
        estimates = {"robot_1": _estimate(0.61, 0.5, 1.01)} if k >= 12 else {}
        rec.add(Reading(t, snap, events[rec.next_event:], estimates=estimates))
    samples = rec.samples()
    children = {s.child for s in samples if isinstance(s, TransformSample)}
    assert children == {"uav/base_link", "robot_1/ground_truth", "robot_1/odom"}  # odom: once it is localized
    assert [s.message for s in samples if isinstance(s, LogSample)] == ["survey launched", "robot_1 localized"]
    (pose,) = [s for s in samples if isinstance(s, PoseSample)]  # the estimate, once: it did not change
    assert pose.topic == "/robot_1/initial_pose" and pose.covariance[5, 5] == pytest.approx(0.02)
    assert len([s for s in samples if isinstance(s, CloudSample) and s.topic == "/obstacles"]) == 3  # versions 0, 1, 2
    grids = [s for s in samples if isinstance(s, GridSample)]
    assert len(grids) == 1 and np.array_equal(grids[0].data, data)
    reader = make_reader(io.BytesIO(mcap_bytes(samples)))
    assert reader.get_summary().statistics.message_count == len(samples)


# --- issue 15: time base, arena, images, scans, paths, constant messages on change ---------------

EPOCH_NS = 1_797_000_000_123_456_789  # December 2026, on the nanosecond: the sum must be exact


def _sensor_samples():
    yy, xx = np.mgrid[0:48, 0:64]  # smooth gradients: what JPEG keeps well, so "this image" is testable
    bgr = np.dstack([xx * 4, yy * 5, 255 - xx * 2]).astype(np.uint8)
    ranges = np.array([1.0, np.inf, 0.5, np.nan], np.float32)
    return [ImageSample(1.0, "/cam", "uav/camera_color_optical", bgr),
            ImageSample(1.5, "/cam_png", "uav/camera_color_optical", bgr[..., 0], format="png"),
            ScanSample(2.0, "/robot_1/scan", "robot_1/base_scan", ranges, -math.pi / 2, math.pi / 3),
            PathSample(2.5, "/uav/path", "map", np.array([[0.2, 0.2, 1.25], [0.3, 0.2, 1.25]])),
            PathSample(3.0, "/robot_1/plan", "map", np.array([[1.0, 1.0], [1.1, 1.05], [1.2, 1.1]])),
            ArenaSample(0.0, "/arena", "map", (3.0, 2.0))], bgr


def test_new_samples_are_valid_foxglove_messages_on_the_wall_clock():
    samples, bgr = _sensor_samples()
    blob = mcap_bytes(samples, epoch_ns=EPOCH_NS)
    reader = make_reader(io.BytesIO(blob))
    assert dict(next(m for m in reader.iter_metadata() if m.name == "time_base").metadata)["epoch_ns"] == str(EPOCH_NS)
    got = {}
    protos = {}
    for name, topic, log_time, proto, msg in _decoded(blob):
        assert message_is_foxglove(proto, name)
        got[topic], protos[topic] = (name, log_time, msg), proto
    assert {k: v[0] for k, v in got.items()} == {
        "/cam": "foxglove.CompressedImage", "/cam_png": "foxglove.CompressedImage", "/robot_1/scan": "foxglove.LaserScan",
        "/uav/path": "foxglove.PosesInFrame", "/robot_1/plan": "foxglove.PosesInFrame", "/arena": "foxglove.SceneUpdate"}
    # log time and stamp: epoch + mission time, integer exact
    _, t_ns, scan = got["/robot_1/scan"]
    assert t_ns == EPOCH_NS + 2_000_000_000
    stamp = protos["/robot_1/scan"].timestamp
    assert (stamp.seconds, stamp.nanos) == (t_ns // 10**9, t_ns % 10**9)
    ranges = list(protos["/robot_1/scan"].ranges)  # no return: inf or nan, as REP-117 (protobuf has them)
    assert ranges[0] == 1.0 and ranges[2] == 0.5 and math.isinf(ranges[1]) and math.isnan(ranges[3])
    assert scan["end_angle"] == pytest.approx(-math.pi / 2 + 3 * math.pi / 3)
    jpeg = cv2.imdecode(np.frombuffer(base64.b64decode(got["/cam"][2]["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert got["/cam"][2]["format"] == "jpeg" and jpeg.shape == bgr.shape
    assert np.abs(jpeg.astype(int) - bgr).mean() < 4  # lossy, but this image
    png = cv2.imdecode(np.frombuffer(base64.b64decode(got["/cam_png"][2]["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(png, bgr[..., 0])  # lossless
    assert [p["position"]["y"] for p in got["/robot_1/plan"][2]["poses"]] == [1.0, 1.05, 1.1]
    assert [p["position"]["z"] for p in got["/uav/path"][2]["poses"]] == [1.25, 1.25]
    (entity,) = got["/arena"][2]["entities"]
    assert entity["cubes"][0]["size"]["x"] == 3.0 and [(p["x"], p["y"]) for p in entity["lines"][0]["points"]] == [
        (0.0, 0.0), (3.0, 0.0), (3.0, 2.0), (0.0, 2.0)]
    assert all(topic_of(s) == encode(s).topic for s in samples)


def test_bad_new_samples_are_refused():
    with pytest.raises(ValueError, match="uint8"):
        encode(ImageSample(0.0, "/cam", "c", np.zeros((4, 4), np.float32)))
    with pytest.raises(ValueError, match="jpeg or png"):
        encode(ImageSample(0.0, "/cam", "c", np.zeros((4, 4), np.uint8), format="bmp"))
    with pytest.raises(ValueError, match=r"\(N, 2\) or \(N, 3\)"):
        encode(PathSample(0.0, "/p", "map", np.zeros((3, 4))))


def _frames(seq: int, t: float):
    color = ColorImage(t, np.full((480, 1280, 3), seq % 255, np.uint8), np.eye(3), np.zeros(5), np.eye(4), seq=seq)
    depth = DepthImage(t, np.full((480, 848), 1.25, np.float32), np.eye(3), np.eye(4), seq=seq)
    scan = LaserScan(t, np.full(360, 2.0, np.float32), 0.0, math.radians(1.0), 0.12, 3.5, np.eye(4))
    return Sensors(color, depth, {"robot_1": scan})


def test_the_sampler_sends_constants_on_change_and_sensors_at_their_rates():
    grid, data = _grid()
    made = []
    rec = Sampler(image_hz=0.5, scan_hz=1.0, path_hz=0.5)
    original = rec.recorder.image

    def counting_image(*args, **kwargs):  # count the images actually made (compressed later, once each)
        make = args[3]
        return original(*args[:3], lambda: made.append(1) or make(), **kwargs)
    rec.recorder.image = counting_image
    for k in range(200):  # 20 s of snapshots at 10 Hz, frames at 30 Hz
        t = 0.1 * k
        snap = {"T_map_uav": pose2d(t, 1.0, 0.0, z=1.25), "ugv_truth": {},
                "ugv_pose_estimate_live": {"robot_1": (0.6, 0.5, 1.0)}, "obstacle_cloud": np.zeros((0, 3)),
                "obstacle_version": 0, "merged_map": (grid, data), "map_version": 1,
                "uav_path": np.array([[0.1 * j, 0.2, 1.25] for j in range(k // 5 + 1)]),
                "paths": {"robot_1": np.array([[1.0, 1.0], [2.0, 1.0]])}}
        estimate = _estimate(0.61, 0.5, 1.01) if k < 100 else _estimate(0.62, 0.5, 1.0, readings=2)
        rec.add(Reading(t, snap, [], _frames(3 * k, t), estimates={"robot_1": estimate}, area=(3.0, 2.0)))
    samples = rec.samples()
    topics = {}
    for s in samples:
        topics.setdefault(topic_of(s), []).append(s)
    assert len(topics["/robot_1/initial_pose"]) == 2  # one per distinct estimate, not 10 Hz
    assert len(topics["/arena"]) == 1 and len(topics["/robot_1/plan"]) == 1
    assert len(topics["/uav/path"]) == 10  # it grows every 0.5 s, sent at most every 2 s
    assert len(topics["/uav/camera/color/compressed"]) == len(topics["/uav/camera/depth/compressed"]) == 10
    assert len(made) == 20  # images made only when due: 10 colour + 10 depth of 600 frames
    assert topics["/uav/camera/color/compressed"][0].image.shape == (240, 640, 3)  # scaled to image_width
    assert len(topics["/robot_1/scan"]) == 20
    mounts = [s.child for s in topics["/tf"] if s.parent in ("uav/base_link", "robot_1/base_link")]
    assert sorted(mounts) == ["robot_1/base_scan", "uav/camera_color_optical", "uav/camera_depth_optical"]  # once each
    assert set(topics) <= set(Sampler.topics(["robot_1"]))


def test_a_capped_stream_with_images_stays_under_its_cap_and_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    stream = McapStream(tmp_path / "r.mcap", max_bytes=200_000, max_duration_s=3600, chunk_bytes=16_384,
                        epoch_ns=EPOCH_NS)
    refused_at = None
    for k in range(200):  # noise JPEGs of ~10 kB each: the cap is reached
        if not stream.add(ImageSample(0.5 * k, "/cam", "c", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))):
            refused_at = k
            break
    assert refused_at is not None and stream.full
    assert not stream.add(LogSample(999.0, "info", "m", "after the cap"))
    blob = b"".join(stream.chunks())  # the recording in progress, closed for download
    assert len(blob) < 200_000 + 20_000
    messages = list(make_reader(io.BytesIO(blob)).iter_messages())
    assert len(messages) == refused_at and all(m.log_time >= EPOCH_NS for _, _, m in messages)
    stream.finish()
    assert stream.size() < 200_000 + 20_000


def test_costmap_layers_as_map_server_grids():
    costs = np.array([[0, 1, 128, 252], [INSCRIBED_INFLATED_OBSTACLE, LETHAL_OBSTACLE, NO_INFORMATION, 0]], np.uint8)
    np.testing.assert_array_equal(costmap_occupancy(costs), [[0, 1, 50, 98], [99, 100, -1, 0]])  # nav2's table
    merged = np.array([[0, 0, -1], [100, 30, 0]], np.int8)
    uav = np.array([[LETHAL_OBSTACLE, NO_INFORMATION, LETHAL_OBSTACLE], [NO_INFORMATION] * 3], np.uint8)
    np.testing.assert_array_equal(combined_map(merged, uav), [[100, 0, 100], [100, -1, 0]])
    with pytest.raises(ValueError, match="differ in shape"):
        combined_map(merged, uav[:1])


# --- issue 14: bounded recordings ----------------------------------------------------------------

def test_the_recorded_uav_path_stays_bounded_and_ends_at_the_vehicle():
    """The whole path went into every /uav/path message: a 100 x 100 m survey's 9000 positions
    made the recording grow with the square of mission time. Now each message holds at most about
    `path_max_points`, the first and the newest position always, the same ones while the path grows."""
    rec = Sampler(path_max_points=100, path_hz=0.5)
    flown = np.array([[0.01 * j, 0.5 * (j // 400), 2.0] for j in range(4000)])  # 2000 s at 2 positions/s
    for k in range(4000):  # one snapshot per new position (0.5 s), as the console's 10 Hz would see it
        t = 0.5 * k
        snap = {"T_map_uav": pose2d(*flown[k, :2], 0.0, z=2.0), "ugv_truth": {},
                "obstacle_cloud": np.zeros((0, 3)), "obstacle_version": 0, "uav_path": flown[:k + 1]}
        rec.add(Reading(t, snap))
    paths = [s for s in rec.samples() if isinstance(s, PathSample)]
    assert len(paths) == 1000  # every 2 s
    assert max(len(p.points) for p in paths) <= 101
    assert sum(len(p.points) for p in paths) < 1000 * 101  # was 2 million positions: 4000 * 1000 / 2
    for p in (paths[-1], paths[500]):
        newest = flown[round(p.t / 0.5)]
        assert np.array_equal(p.points[0], flown[0]) and np.array_equal(p.points[-1], newest)
    # while the path has not doubled, the positions kept are the same ones (the drawn path does not flicker)
    a, b = paths[-2].points[:-1], paths[-1].points[:-1]
    assert np.array_equal(a, b[:len(a)])


# --- the ROS 2 form (rosbag2 and the live outputs) ------------------------------------------------

def test_each_sample_has_one_ros_message_that_rosbags_reads_back():
    grid, data = _grid()
    cov = np.zeros((6, 6))
    cov[0, 0], cov[5, 5] = 0.01, 0.03
    samples = [
        PoseSample(1.0, "/robot_1/initial_pose", "map", pose2d(0.6, 0.5, 1.0), covariance=cov, stamp=0.8),
        OdometrySample(1.0, "/robot_1/odom", "robot_1/odom", "robot_1/base_link", pose2d(0.1, 0.0, 0.2), 0.15, -0.3, 0.95),
        CloudSample(2.0, "/obstacles", "map", np.array([[1.0, 2.0, 0.1]]), rgba=(30, 200, 60, 255), stamp=1.5),
        GridSample(2.0, "/map", "map", grid, data),
        TransformSample(2.0, "map", "uav/base_link", pose2d(1.0, 2.0, 0.5, z=1.25)),
        LogSample(2.5, "warning", "exploration", "robot_2 has no frontier"),
    ]
    got = {}
    for s in samples:
        m = ros_message(s)
        got[m.topic] = (m.msgtype, TYPESTORE.deserialize_cdr(m.cdr, m.msgtype))
    assert {k: v[0] for k, v in got.items()} == {
        "/robot_1/initialpose": "geometry_msgs/msg/PoseWithCovarianceStamped", "/robot_1/odom": "nav_msgs/msg/Odometry",
        "/uav/obstacles": "sensor_msgs/msg/PointCloud2", "/map": "nav_msgs/msg/OccupancyGrid",
        "/tf": "tf2_msgs/msg/TFMessage", "/rosout": "rcl_interfaces/msg/Log"}
    pose = got["/robot_1/initialpose"][1]
    assert pose.header.stamp.nanosec == 800_000_000 and pose.pose.covariance[35] == 0.03  # the estimate's capture
    assert pose.pose.pose.position.x == pytest.approx(0.6)
    odom = got["/robot_1/odom"][1]
    assert (odom.header.frame_id, odom.child_frame_id) == ("robot_1/odom", "robot_1/base_link")
    assert (odom.twist.twist.linear.x, odom.twist.twist.angular.z) == pytest.approx((0.15, -0.3))
    cloud = got["/uav/obstacles"][1]
    assert [f.name for f in cloud.fields] == ["x", "y", "z"] and cloud.point_step == 12 and cloud.width == 1
    assert cloud.header.stamp.sec == 1 and cloud.header.stamp.nanosec == 500_000_000
    occupancy = got["/map"][1]
    assert set(np.unique(occupancy.data)) <= {-1, 0, 100} and occupancy.info.width == grid.width
    assert got["/tf"][1].transforms[0].child_frame_id == "uav/base_link"
    assert got["/rosout"][1].level == 30 and got["/rosout"][1].msg == "robot_2 has no frontier"
    assert ros_message(ArenaSample(0.0, "/arena", "map", (3.0, 2.0))) is None  # no ROS form


def test_every_sink_gives_scipy_s_quaternion_of_each_rotation_remembered_or_not():
    rng = np.random.default_rng(7)
    mats = [pose2d(0.0, 0.0, yaw) for yaw in (0.0, 0.5, -2.0)] + [np.eye(4) for _ in range(3)]
    for M, R in zip(mats[3:], Rotation.random(3, random_state=rng).as_matrix()):
        M[:3, :3] = R + rng.normal(0.0, 1e-3, (3, 3))  # not orthonormal: scipy projects it first
    for _ in range(2):  # the second round comes from memory
        for M in mats:
            want = Rotation.from_matrix(M[:3, :3]).as_quat()
            assert quaternion(M) == tuple(want)
            tf = TYPESTORE.deserialize_cdr(ros_message(TransformSample(1.0, "map", "x", M)).cdr, "tf2_msgs/msg/TFMessage")
            q = tf.transforms[0].transform.rotation
            assert (q.x, q.y, q.z, q.w) == tuple(want)
            q = _decoded(mcap_bytes([TransformSample(1.0, "map", "x", M)]))[0][3].rotation
            assert (q.x, q.y, q.z, q.w) == tuple(want)
    path = TYPESTORE.deserialize_cdr(ros_message(PathSample(1.0, "/uav/path", "map", np.array([[1.0, 2.0, 1.5],
                                                                                               [3.0, 4.0, 1.5]]))).cdr,
                                     "nav_msgs/msg/Path")
    assert [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in path.poses] == [(1, 2, 1.5), (3, 4, 1.5)]
    assert {(p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w)
            for p in path.poses} == {(0.0, 0.0, 0.0, 1.0)}
