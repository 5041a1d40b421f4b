"""A real console on the `holes` scenario, flown and explored to the end, watched by a Foxglove
WebSocket client speaking foxglove.websocket.v1 (a plain `websockets` client, so the test checks the
wire protocol, not the SDK against itself). Checks the live topics, the thresholds as parameters,
the recording it wrote (read back with `mcap`) and the map the UGVs used (read back by
map_server's rules)."""

from __future__ import annotations

import base64
import io
import json
import struct
import threading
import zipfile
import time
from collections import defaultdict
from datetime import datetime, timezone

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Schema
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from websockets.sync.client import connect

from app.sim.scenario import load_scenario
from tests.console_server import FAST, ConsoleServer, free_port, wait_for
from tests.foxglove_decode import decode
from tests.map_server import map_server_load

# foxglove-sdk 0.30 speaks the v1 protocol under the subprotocol name "foxglove.sdk.v1" (and refuses the
# older "foxglove.websocket.v1" name): the test offers both, as a client for either server would
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: uint32 subscription id, uint64 log time [ns], payload


class FoxgloveClient:
    """Subscribes to every advertised channel and keeps each topic's messages (decoded with the
    channel's schema, as Foxglove does: protobuf for the foxglove messages)."""

    def __init__(self, port: int):
        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=30)
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list[tuple[int, dict]]] = defaultdict(list)
        self.replies: list[dict] = []
        self._channel_of: dict[int, int] = {}  # subscription id -> channel id
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes):
                    if frame[0] == MESSAGE_DATA:
                        sub, log_time = struct.unpack_from("<IQ", frame, 1)
                        with self._lock:
                            ch = self.channels[self._channel_of[sub]]
                            schema = Schema(id=ch["id"], name=ch["schemaName"], encoding=ch["schemaEncoding"],
                                            data=base64.b64decode(ch["schema"]))  # the protocol sends it so
                            self.messages[ch["topic"]].append((log_time, decode(ch["encoding"], schema, frame[13:])))
                    continue
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    subs = []
                    with self._lock:
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                            sub_id = len(self._channel_of) + 1
                            self._channel_of[sub_id] = ch["id"]
                            subs.append({"id": sub_id, "channelId": ch["id"]})
                    self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    with self._lock:
                        self.replies.append(msg)
        except Exception:  # the connection closed: the test reads what arrived
            pass

    def topic(self, name: str) -> list[tuple[int, dict]]:
        with self._lock:
            return list(self.messages.get(name, []))

    def request(self, msg: dict, *, op: str, timeout_s: float = 30) -> dict:
        self.ws.send(json.dumps(msg))

        def reply():
            with self._lock:
                return next((r for r in self.replies if r["op"] == op and r.get("id") == msg.get("id")), None)
        return wait_for(reply, timeout_s=timeout_s, what=f"the server's {op} for {msg.get('id')}")

    def statuses(self) -> list[dict]:
        with self._lock:
            return [r for r in self.replies if r["op"] == "status"]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=10)


@pytest.fixture(scope="module")
def explored():
    """The `holes` mission flown and explored to its end, with a Foxglove client listening throughout."""
    port = free_port()
    with ConsoleServer(scenario="holes", overrides=(*FAST, f"foxglove.port={port}", "foxglove.writable=true")) as c:
        info = c.http.get("/api/foxglove").json()
        assert info == {"port": port, "url": f"ws://127.0.0.1:{port}", "parameters_writable": True}
        fox = FoxgloveClient(port)
        wait_for(lambda: fox.server_info and any(ch["topic"] == "/obstacles" for ch in fox.channels.values()),
                 timeout_s=60, what="the server's channels")
        assert c.http.post("/api/survey", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] != "survey", timeout_s=600, what="the survey to end")
        assert c.status()["phase"] == "map_initialised"
        assert c.http.post("/api/explore", json={}).status_code == 200
        wait_for(lambda: c.status()["phase"] not in ("exploration",), timeout_s=900, what="the exploration to end")
        wait_for(lambda: c.console.recording() is not None and c.console.recording().finished, timeout_s=60,
                 what="the recording to close")
        try:
            yield c, fox
        finally:
            fox.close()


@pytest.mark.slow
def test_a_foxglove_client_receives_the_recordings_topics_live(explored):
    c, fox = explored
    assert fox.ws.subprotocol in SUBPROTOCOLS and "parameters" in fox.server_info["capabilities"]
    by_topic = {ch["topic"]: ch for ch in fox.channels.values()}
    assert by_topic["/obstacles"]["schemaName"] == "foxglove.PointCloud"
    assert by_topic["/map"]["schemaName"] == "foxglove.Grid"
    assert all(ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf" for ch in by_topic.values())

    clouds = fox.topic("/obstacles")
    assert clouds, "no obstacle cloud arrived"
    t_ns, last = clouds[-1]
    points = np.frombuffer(base64.b64decode(last["data"]), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    final = np.asarray(c.console.mission.snapshot().obstacle_cloud, np.float32).reshape(-1, 3)
    assert len(points) == len(final) > 0  # the cloud the mission holds, point for point
    np.testing.assert_allclose(points["xyz"], final, atol=1e-6)
    assert datetime.fromtimestamp(t_ns / 1e9, timezone.utc).year >= 2026  # the wall-clock time base

    grids = fox.topic("/map")
    assert grids, "no map arrived"
    g = grids[-1][1]
    grid, data = c.console.mission.snapshot().merged_map
    assert g["column_count"] == grid.width
    assert np.frombuffer(base64.b64decode(g["data"]), np.int8).size == data.size
    assert fox.topic("/tf") and fox.topic("/arena") and fox.topic("/robot_1/scan")
    assert len(fox.topic("/robot_1/initial_pose")) < 200  # sent when it changes, not at 10 Hz


@pytest.mark.slow
def test_thresholds_are_foxglove_parameters_set_like_patch_params(explored):
    c, fox = explored
    got = fox.request({"op": "getParameters", "parameterNames": [], "id": "all"}, op="parameterValues")
    values = {p["name"]: p["value"] for p in got["parameters"]}
    assert values["obstacles.plane_threshold_m"] == c.http.get("/api/params").json()["obstacles"]["plane_threshold_m"]

    new = 0.013 if values["obstacles.plane_threshold_m"] != 0.013 else 0.014
    set_ok = fox.request({"op": "setParameters", "id": "ok",
                          "parameters": [{"name": "obstacles.plane_threshold_m", "value": new}]}, op="parameterValues")
    assert {p["name"]: p["value"] for p in set_ok["parameters"]} == {"obstacles.plane_threshold_m": new}
    assert c.http.get("/api/params").json()["obstacles"]["plane_threshold_m"] == new

    # out of range, with a valid change beside it: refused as a whole, as PATCH /api/params would
    before = c.http.get("/api/params").json()["obstacles"]
    bad = fox.request({"op": "setParameters", "id": "bad",
                       "parameters": [{"name": "obstacles.dbscan_eps_m", "value": 0.05},
                                      {"name": "obstacles.plane_threshold_m", "value": 5.0}]}, op="parameterValues")
    assert {p["name"]: p["value"] for p in bad["parameters"]} == {
        "obstacles.dbscan_eps_m": before["dbscan_eps_m"], "obstacles.plane_threshold_m": new}
    assert c.http.get("/api/params").json()["obstacles"] == before
    wait_for(lambda: any("plane_threshold_m" in s["message"] and "0.1" in s["message"] for s in fox.statuses()),
             timeout_s=30, what="a status naming the key and its range")
    patch = c.http.patch("/api/params", json={"obstacles": {"plane_threshold_m": 5.0}})
    assert patch.status_code == 422  # the same rule refused the same value


def test_an_exposed_console_serves_foxglove_parameters_read_only():
    port = free_port()
    with ConsoleServer(overrides=(*FAST, f"foxglove.port={port}"), config_host="0.0.0.0", token="t0ken") as c:
        assert c.http.get("/api/foxglove").json()["parameters_writable"] is False
        fox = FoxgloveClient(port)
        try:
            before = c.http.get("/api/params").json()["obstacles"]["plane_threshold_m"]
            reply = fox.request({"op": "setParameters", "id": "w",
                                 "parameters": [{"name": "obstacles.plane_threshold_m", "value": 0.011}]},
                                op="parameterValues")
            assert [(p["name"], p["value"]) for p in reply["parameters"]] == [("obstacles.plane_threshold_m", before)]
            assert c.http.get("/api/params").json()["obstacles"]["plane_threshold_m"] == before
            wait_for(lambda: any("read-only" in s["message"] for s in fox.statuses()), timeout_s=30,
                     what="a status saying the parameters are read-only")
        finally:
            fox.close()


@pytest.mark.slow
def test_the_recording_has_wall_clock_time_arena_images_scans_and_plans(explored):
    c, _ = explored
    blob = c.http.get("/api/record.mcap").content
    reader = make_reader(io.BytesIO(blob))
    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    epoch_ns = int(meta["time_base"]["epoch_ns"])
    topics: dict[str, list] = defaultdict(list)
    for schema, channel, message in reader.iter_messages():
        topics[channel.topic].append((schema.name, message.log_time, decode(channel.message_encoding, schema,
                                                                            message.data)))
    first = min(t for msgs in topics.values() for _, t, _ in msgs)
    assert datetime.fromtimestamp(first / 1e9, timezone.utc).year >= 2026
    assert abs(first / 1e9 - time.time()) < 3600  # flown within the hour, not in 1970
    # mission time comes back through the metadata: each recorded event at its mission time
    recorded = topics["/events"]
    events = c.console.mission.events()[:len(recorded)]  # later ones came after the recording closed
    assert [m[2]["message"] for m in recorded] == [e.message for e in events]
    assert [(t - epoch_ns) / 1e9 for _, t, _ in recorded] == pytest.approx([e.t for e in events], abs=1e-6)

    (name, _, scene), = topics["/arena"]
    assert name == "foxglove.SceneUpdate"
    floor = scene["entities"][0]["cubes"][0]["size"]
    assert (floor["x"], floor["y"]) == pytest.approx(load_scenario("holes").site().area)

    for topic in ("/uav/camera/color/compressed", "/uav/camera/depth/compressed"):
        images = topics[topic]
        assert images and images[0][0] == "foxglove.CompressedImage"
        img = cv2.imdecode(np.frombuffer(base64.b64decode(images[-1][2]["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape[1] <= c.config.recording.image_width
        # bounded rate: at most image_hz over the recorded mission time
        span_s = (images[-1][1] - images[0][1]) / 1e9
        assert len(images) <= span_s * c.config.recording.image_hz + 2

    scans = topics["/robot_1/scan"]
    assert scans and scans[0][0] == "foxglove.LaserScan" and len(scans[-1][2]["ranges"]) > 100
    ranges = np.asarray(scans[-1][2]["ranges"], float)  # no return: inf ("Infinity" as a dict)
    assert (np.isfinite(ranges) & (ranges > 0)).any()
    assert topics["/uav/path"] and len(topics["/uav/path"][-1][2]["poses"]) > 10
    assert topics["/robot_1/plan"], "no plan recorded"
    poses = topics["/robot_1/initial_pose"]
    assert 0 < len(poses) < 100  # when the estimate changes, not 10 per second
    assert len({json.dumps(p[2]["pose"]) for p in poses}) == len(poses)  # never the same pose twice in a row
    children = {tf[2]["child_frame_id"] for tf in topics["/tf"]}
    assert {"uav/base_link", "robot_1/base_link", "robot_1/base_scan", "uav/camera_color_optical"} <= children


@pytest.mark.slow
def test_the_ugv_map_holds_the_uav_holes_as_occupied(explored):
    c, _ = explored
    for name in ("costmap", "combined_map"):
        pgm, yaml = c.http.get(f"/api/{name}.pgm"), c.http.get(f"/api/{name}.yaml")
        assert pgm.status_code == yaml.status_code == 200, (pgm.text[:200], yaml.text[:200])
        meta, grid = map_server_load(pgm.content, yaml.text)
        assert meta["image"] == f"{name}.pgm" and meta["mode"] == "trinary"
        res, (ox, oy, _) = meta["resolution"], meta["origin"]

        def cell(x: float, y: float) -> int:
            return int(grid[int((y - oy) / res), int((x - ox) / res)])

        holes = [o for o in load_scenario("holes").obstacles if o.kind == "hole"]
        assert len(holes) == 3
        for hole in holes:  # ground truth: each hole's centre cell is occupied in the map the UGVs used
            assert cell(*hole.center) == 100, (name, hole)
        if name == "combined_map":
            plain = map_server_load(c.http.get("/api/map.pgm").content, c.http.get("/api/map.yaml").text)[1]
            assert plain.shape == grid.shape
            assert any(plain[int((h.center[1] - oy) / res), int((h.center[0] - ox) / res)] != 100 for h in holes), \
                "the plain merged map already had the holes: nothing to show"
            assert (grid == 0).sum() > 0.3 * (plain == 0).sum()  # the free space stays free


def test_a_busy_foxglove_port_leaves_the_console_serving_and_port_zero_turns_it_off():
    import socket
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = taken.getsockname()[1]
        for port in (busy, 0):
            with ConsoleServer(overrides=(*FAST, f"foxglove.port={port}")) as c:
                assert c.http.get("/api/foxglove").json() == {"port": None, "url": None, "parameters_writable": False}
                assert c.status()["phase"] == "idle"


@pytest.mark.slow
def test_the_rosbag_has_the_scans_and_plans_too(explored, tmp_path):
    c, _ = explored
    bag = c.http.get("/api/record.bag.zip")
    assert bag.status_code == 200
    zipfile.ZipFile(io.BytesIO(bag.content)).extractall(tmp_path)
    (bag_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    with AnyReader([bag_dir], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
        types = {con.topic: con.msgtype for con in reader.connections}
        assert types["/robot_1/scan"] == "sensor_msgs/msg/LaserScan" and types["/robot_1/plan"] == "nav_msgs/msg/Path"
        scans = [reader.deserialize(raw, con.msgtype) for con, _, raw in
                 reader.messages(connections=[x for x in reader.connections if x.topic == "/robot_1/scan"])]
        plans = [reader.deserialize(raw, con.msgtype) for con, _, raw in
                 reader.messages(connections=[x for x in reader.connections if x.topic == "/robot_1/plan"])]
        tf_children = {tf.child_frame_id for con, _, raw in
                       reader.messages(connections=[x for x in reader.connections if x.topic == "/tf"])
                       for tf in reader.deserialize(raw, con.msgtype).transforms}
    assert scans and scans[-1].header.frame_id == "robot_1/base_scan" and len(scans[-1].ranges) > 100
    assert np.isfinite(scans[-1].ranges).any() and scans[-1].range_max > scans[-1].range_min > 0
    assert any(len(p.poses) > 1 for p in plans)
    assert "robot_1/base_scan" in tf_children
