"""The console's rosbag2 (held in memory until downloaded) records what the MCAP recording records:
nothing while idle, the mission while it runs, its final state once, then nothing. Before, its
/tf at 10 Hz grew an idle console by about 0.15 MB a minute without end (bench/console_idle_trace.py)."""

from __future__ import annotations

import gc
import io
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from app.backends.compose import SimProvider
from app.config import load_config
from app.export.rosbag import RosbagRecorder
from app.mission.runner import safe_step
from app.samples import OBSTACLES_TOPIC, CloudSample
from app.session import open_session
from app.sim.scenario import load_scenario


def _messages(session, where: Path) -> int:
    """Messages in the session's rosbag2 as a ROS tool reads it (its zip, through rosbags)."""
    where.mkdir()
    zipfile.ZipFile(io.BytesIO(session.rosbag.zip_bytes("bag"))).extractall(where)
    with AnyReader([where / "bag"], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
        return reader.message_count


def test_the_rosbag_records_nothing_idle_nor_after_the_end(tmp_path):
    scenario = load_scenario("localization_single")
    session = open_session(SimProvider(scenario), load_config(None, scenario.site().config_overrides()), record=True)
    m = session.mission

    def run(seconds: float) -> None:  # of mission time, stepped as the console's runner does
        clock = session.backend.clock
        t_end = clock.now() + seconds
        while clock.now() < t_end:
            assert safe_step(m), m.snapshot().last_error
            session.observe(m)

    try:
        run(5.0)  # 50 /tf samples at 10 Hz, had anything been recorded
        assert _messages(session, tmp_path / "idle") == 0
        m.launch_survey()
        run(3.0)
        flying = _messages(session, tmp_path / "flying")
        assert flying >= 25  # /tf at 10 Hz, the link's events on /rosout
        m.abort()
        run(1.0)
        ended = _messages(session, tmp_path / "ended")
        assert ended > flying  # the final state and the abort's events
        run(5.0)
        assert _messages(session, tmp_path / "later") == ended
    finally:
        session.close()


def _record(bag: RosbagRecorder, points: int, steps: int) -> None:
    """`steps` obstacle clouds of `points` points, one a second, as the sampler hands a survey's
    changing cloud (a big arena's changes at every step) to the rosbag2."""
    cloud = np.zeros((points, 3), np.float32)
    for _ in range(steps):
        bag.add(CloudSample(bag.messages + 1.0, OBSTACLES_TOPIC, "map", cloud))


def test_the_rosbag_spools_to_disk_and_keeps_nothing_in_memory(tmp_path):
    """Held in memory, the rosbag2 grew a survey of the 100 x 100 m arena by about 10 MB per mission
    minute (its obstacle cloud, whole at each change): 100 clouds of 120 kB now leave the process's
    Python memory where it was, and the bag has them all."""
    bag = RosbagRecorder.from_config(load_config(None, []).recording)
    try:
        _record(bag, 10_000, 2)  # the typestore's and the spool's first allocations
        gc.collect()
        tracemalloc.start()
        before = tracemalloc.get_traced_memory()[0]
        _record(bag, 10_000, 100)
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
        tracemalloc.stop()
        assert grown < 1_000_000, grown  # 12 MB of clouds recorded (it was that much more)
        assert bag.spooled_bytes > 100 * 120_000
        where = tmp_path / "bag"
        where.mkdir()
        zipfile.ZipFile(io.BytesIO(bag.zip_bytes("bag"))).extractall(where)
        with AnyReader([where / "bag"], default_typestore=get_typestore(Stores.ROS2_KILTED)) as reader:
            clouds = [c for c in reader.connections if c.topic == "/uav/obstacles"]
            assert sum(1 for _ in reader.messages(connections=clouds)) == 102
            times = [t for _, t, _ in reader.messages()]
            assert times == sorted(times)
    finally:
        tracemalloc.stop()
        bag.close()


def test_the_rosbag_stops_at_the_recording_caps():
    """The [recording] caps hold for the rosbag2 as for the MCAP recording: size and duration."""
    config = load_config(None, ["recording.max_mb=1.0"])
    bag = RosbagRecorder.from_config(config.recording)
    try:
        _record(bag, 10_000, 20)  # 120 kB a cloud: the cap after 8
        assert bag.full and bag.spooled_bytes <= 1_000_000 and bag.messages < 20
    finally:
        bag.close()
    bag = RosbagRecorder.from_config(load_config(None, ["recording.max_duration_s=10.0"]).recording)
    try:
        _record(bag, 10, 20)
        assert bag.full and bag.messages < 20
    finally:
        bag.close()
