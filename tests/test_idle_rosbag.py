"""The console's rosbag2 (held in memory until downloaded) records what the MCAP recording records:
nothing while idle, the mission while it runs, its final state once, then nothing. Before, its
/tf at 10 Hz grew an idle console by about 0.15 MB a minute without end (bench/console_idle_trace.py)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from app.backends.sim import SimProvider
from app.config import load_config
from app.mission.runner import safe_step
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
        t_end = m.t + seconds
        while m.t < t_end:
            assert safe_step(m), m.last_error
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
