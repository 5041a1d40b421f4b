"""`python -m app vehicle` flown by a plain pymavlink script that knows nothing of our ground link."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPEED = 2.0  # the vehicle's clock runs twice the wall clock to keep the test short


class Script:
    """What a hand-written offboard script does: heartbeats, a setpoint stream, commands."""

    def __init__(self, conn):
        self.c = conn
        self.sp = None  # NED position
        self._next_sp = self._next_hb = 0.0
        self.pos = None
        self.mode = None
        self.armed = False
        self.landed_state = None
        self.acks = []

    def spin(self, seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.monotonic()
            if now >= self._next_hb:
                self._next_hb = now + 1.0
                self.c.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            if self.sp is not None and now >= self._next_sp:
                self._next_sp = now + 0.1  # 10 Hz
                self.c.mav.set_position_target_local_ned_send(
                    0, self.c.target_system, self.c.target_component, mavutil.mavlink.MAV_FRAME_LOCAL_NED,
                    0b0000_1111_1111_1000, *self.sp, 0, 0, 0, 0, 0, 0, 0, 0)
            while (m := self.c.recv_match(blocking=False)) is not None:
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self.pos = (m.x, m.y, m.z)
                elif kind == "HEARTBEAT" and m.get_srcSystem() == 1:
                    self.mode = self.c.flightmode
                    self.armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                elif kind == "EXTENDED_SYS_STATE":
                    self.landed_state = m.landed_state
                elif kind == "COMMAND_ACK":
                    self.acks.append(m)
            if until is not None and until():
                return True
            time.sleep(0.005)
        return False

    def command(self, command, *params):
        n = len(self.acks)
        p = list(params) + [0.0] * (7 - len(params))
        self.c.mav.command_long_send(self.c.target_system, self.c.target_component, command, 0, *p)
        assert self.spin(2.0, until=lambda: len(self.acks) > n), "no COMMAND_ACK"
        return self.acks[-1].result

    def near(self, target, tol):
        return self.pos is not None and math.dist(self.pos, target) < tol


@pytest.mark.slow
@pytest.mark.realtime  # the vehicle process in real time against a plain pymavlink script: the serial lane
def test_plain_pymavlink_script_flies_the_vehicle():
    ground = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                        dialect="common")
    port = ground.port.getsockname()[1]
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "app", "vehicle", "--scenario", "full_two_ugvs", "--connect",
         f"udpout:127.0.0.1:{port}", "--set", f"sim.world.speed={SPEED}", "--duration", "40"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        hb = ground.wait_heartbeat(timeout=15)
        assert hb is not None, "no heartbeat from python -m app vehicle"
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavutil.mavlink.MAV_TYPE_QUADROTOR
        s = Script(ground)
        assert s.spin(5.0, until=lambda: s.pos is not None), "no LOCAL_POSITION_NED"
        start = s.pos  # NED: x = map y, y = map x
        assert math.dist(start[:2], (0.2, 0.2)) < 0.02 and abs(start[2]) < 0.02
        offboard = (mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        # PX4 rule: OFFBOARD is refused until setpoints have streamed
        assert s.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, *offboard) == \
            mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        s.sp = (start[0], start[1], -1.0)
        s.spin(1.2)
        assert s.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, *offboard) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert s.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert s.spin(6.0, until=lambda: s.near(s.sp, 0.05)), f"did not climb: {s.pos}"
        assert s.mode == "OFFBOARD" and s.armed
        s.sp = (1.0, 0.6, -1.0)
        assert s.spin(8.0, until=lambda: s.near(s.sp, 0.02)), f"did not reach the point: {s.pos}"
        assert s.command(mavutil.mavlink.MAV_CMD_NAV_LAND) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        landed = lambda: (s.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND and not s.armed)
        assert s.spin(8.0, until=landed), f"did not land and disarm: {s.pos} {s.landed_state} {s.armed}"
        assert math.dist(s.pos[:2], (1.0, 0.6)) < 0.06 and abs(s.pos[2]) < 0.02
        assert s.mode == "LAND"
    finally:
        vehicle.terminate()
        out, _ = vehicle.communicate(timeout=10)
        ground.close()
    assert "simulated PX4" in out


def test_vehicle_cli_rejects_bad_options(capsys):
    from app.sim.vehicle import main
    assert main(["--set", "sim.px4.com_of_loss_t_s=-1"]) == 2
    assert "sim.px4.com_of_loss_t_s" in capsys.readouterr().err
    assert main(["--scenario", "no_such_arena"]) == 2
    assert "no_such_arena" in capsys.readouterr().err


def _vehicle_process(port: int, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return subprocess.Popen([sys.executable, "-m", "app", "vehicle", "--connect", f"udpout:127.0.0.1:{port}",
                             "--set", f"sim.world.speed={SPEED}", "--duration", "40", *extra],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_no_datagram_stops_the_vehicle_process():
    """The issue's killers (NaN and inf where the command protocol allows them, as MAVSDK sends
    them) and a burst of garbage: every command answered, the process flies on."""
    ground = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                        dialect="common")
    vehicle = _vehicle_process(ground.port.getsockname()[1])
    nan, inf = math.nan, math.inf
    try:
        assert ground.wait_heartbeat(timeout=15) is not None
        s = Script(ground)
        M = mavutil.mavlink
        assert s.spin(10.0, until=lambda: s.pos is not None), "no position estimate"
        assert s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, nan, nan, nan, nan, nan, nan) == M.MAV_RESULT_ACCEPTED
        assert s.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, inf, nan, nan, nan, nan, nan) == M.MAV_RESULT_ACCEPTED
        assert s.command(M.MAV_CMD_DO_SET_MODE, nan, 6, 0) == M.MAV_RESULT_DENIED
        assert s.command(M.MAV_CMD_REQUEST_MESSAGE, inf) == M.MAV_RESULT_DENIED
        for i in range(500):
            ground.write(bytes([0xFD, i % 256, 0, 0, 0, 1, 1]) + os.urandom(i % 40))
        assert s.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
        assert vehicle.poll() is None
    finally:
        vehicle.terminate()
        out, _ = vehicle.communicate(timeout=10)
        ground.close()
    assert "Traceback" not in out


def test_signed_vehicle_answers_only_signed_commands():
    key = "vehicle cli signing test"
    ground = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                        dialect="common")
    vehicle = _vehicle_process(ground.port.getsockname()[1], "--set", f"mavlink.signing_key={key}")
    try:
        assert ground.wait_heartbeat(timeout=15) is not None  # signed packets parse for anyone
        s = Script(ground)
        M = mavutil.mavlink
        n = len(s.acks)
        ground.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                     0, 0, 0, 0, 0, 0)
        s.spin(1.0)
        assert len(s.acks) == n  # unsigned: dropped, no answer
        import hashlib
        ground.setup_signing(hashlib.sha256(key.encode()).digest(), sign_outgoing=True)
        assert s.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    finally:
        vehicle.terminate()
        vehicle.communicate(timeout=10)
        ground.close()
