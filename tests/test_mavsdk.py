"""MAVSDK (the `mavsdk` 4.x wheel: libmavsdk in process, an independent ground station) flies
`python -m app vehicle` over UDP, as a new user would: connect and health, telemetry rates,
parameters, take-off and landing, an offboard square, RTL, the offboard-loss failsafe and a
mission. The vehicle is a real subprocess on a free port, run `SPEED` times faster than real
time; every wait is on a condition with a generous timeout, never on a fixed sleep.

The tests share one vehicle and run in file order (each leaves it landed and disarmed).
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.plugins.action.action import Action  # noqa: E402
from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.offboard.offboard import Offboard, PositionNedYaw  # noqa: E402
from mavsdk.plugins.param.param import Param  # noqa: E402
from mavsdk.plugins.telemetry.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

# every test flies the simulated PX4 (one vehicle, in real time x SPEED): in the serial lane (Makefile)
pytestmark = [pytest.mark.slow, pytest.mark.realtime]

ROOT = Path(__file__).resolve().parent.parent
SPEED = 3.0  # vehicle time runs this many times faster than the wall clock
WAIT_S = 30.0  # wall-clock bound of any single wait (far above what a step needs)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(what: str, cond, timeout: float = WAIT_S, every: float = 0.02):
    """Poll `cond()` until it returns something truthy; fail naming `what` after `timeout` [s]."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        value = cond()
        if value:
            return value
        time.sleep(every)
    pytest.fail(f"timed out after {timeout:g} s waiting for {what}")


class Drone:
    """MAVSDK's plugins on the first autopilot it finds, and the vehicle process behind them."""

    def __init__(self, proc: subprocess.Popen, sdk, system):
        self.proc, self.sdk, self.system = proc, sdk, system
        self.telemetry, self.action, self.param = Telemetry(system), Action(system), Param(system)
        self.mission = Mission(system)

    def ned(self):
        return self.telemetry.position_velocity_ned().position

    def landed_and_disarmed(self) -> bool:
        return not self.telemetry.armed() and self.telemetry.landed_state() == LandedState.ON_GROUND

    def take_off(self, height_m: float) -> None:
        self.action.set_takeoff_altitude(height_m)
        wait_for("armable", lambda: self.telemetry.health().is_armable)
        self.action.arm()
        self.action.takeoff()
        wait_for(f"{height_m} m", lambda: abs(-self.ned().down_m - height_m) < 0.1)


@pytest.fixture(scope="module")
def drone():
    port = _free_udp_port()
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    log = open(f"/tmp/mavsdk_vehicle_{port}.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "app", "vehicle", "--connect", f"udpout:127.0.0.1:{port}",
                             "--set", f"sim.world.speed={SPEED}", "--set", "sim.px4.com_fail_act_t_s=1.0",
                             "--duration", "600"], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    sdk = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION))
    try:
        assert sdk.add_any_connection(f"udpin://0.0.0.0:{port}") == mavsdk.ConnectionResult.SUCCESS
        system = sdk.first_autopilot(WAIT_S)
        assert system is not None, "MAVSDK found no autopilot"
        yield Drone(proc, sdk, system)
    finally:
        sdk.destroy()
        proc.terminate()
        proc.wait(10)
        log.close()
    # the vehicle survived everything MAVSDK sent (it would have exited on a crash)
    assert proc.returncode in (0, -15), Path(log.name).read_text()[-2000:]


def test_connect_and_health(drone):
    health = wait_for("health ok", lambda: (h := drone.telemetry.health()).is_armable
                      and h.is_local_position_ok and h.is_home_position_ok and h)
    assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
    assert drone.telemetry.flight_mode() != FlightMode.UNKNOWN
    assert drone.proc.poll() is None


def test_telemetry_rates(drone):
    """set_rate_* goes through SET_MESSAGE_INTERVAL; the rate that arrives follows it."""
    def rate(subscribe, unsubscribe, seconds: float = 1.0) -> float:
        stamps = []
        handle = subscribe(lambda *_: stamps.append(time.monotonic()))
        time.sleep(seconds)
        unsubscribe(handle)
        return len(stamps) / seconds

    tel = drone.telemetry
    tel.set_rate_position(2.0)  # [Hz] of vehicle time, which runs SPEED times faster than ours
    slow = rate(tel.subscribe_position, tel.unsubscribe_position)
    tel.set_rate_position(10.0)
    fast = rate(tel.subscribe_position, tel.unsubscribe_position)
    # rates per wall-clock second are figures, not bounds (they sag under load, issue 26); the rate
    # that arrives follows the one set
    print(f"position at 2 Hz: {slow:.1f}/s (expected {2.0 * SPEED:.0f}), at 10 Hz: {fast:.1f}/s "
          f"(expected {10.0 * SPEED:.0f})")
    assert 0.0 < slow < fast, (slow, fast)
    assert tel.position().relative_altitude_m == pytest.approx(0.0, abs=0.05)


def test_params_get_set_all(drone):
    p = drone.param
    assert p.get_param_int("COM_DL_LOSS_T") == 10  # an int32 in PX4
    assert p.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
    p.set_param_float("MPC_XY_CRUISE", 1.5)
    assert p.get_param_float("MPC_XY_CRUISE") == pytest.approx(1.5)
    p.set_param_int("COM_DL_LOSS_T", 12)
    assert p.get_param_int("COM_DL_LOSS_T") == 12
    every = p.get_all_params()
    names = {x.name for x in every.int_params} | {x.name for x in every.float_params}
    assert {"MAV_SYS_ID", "NAV_DLL_ACT", "MPC_XY_VEL_MAX", "RTL_RETURN_ALT"} <= names
    with pytest.raises(mavsdk.MavsdkError):
        p.set_param_float("MPC_XY_VEL_MAX", -1.0)  # out of range: refused
    assert p.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(2.0)


def test_takeoff_and_land(drone):
    drone.take_off(1.0)
    assert drone.telemetry.in_air()
    drone.action.land()
    wait_for("landed and disarmed", drone.landed_and_disarmed)


def _offboard_square(drone, side_m: float, height_m: float) -> Offboard:
    """Offboard from the air: one setpoint, start, then the corners of a square."""
    off = Offboard(drone.system)
    here = drone.ned()
    off.set_position_ned(PositionNedYaw(here.north_m, here.east_m, -height_m, 0.0))
    off.start()
    wait_for("OFFBOARD", lambda: drone.telemetry.flight_mode() == FlightMode.OFFBOARD)
    for dn, de in ((side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)):
        corner = (here.north_m + dn, here.east_m + de)
        off.set_position_ned(PositionNedYaw(corner[0], corner[1], -height_m, 0.0))
        wait_for(f"corner {corner}", lambda c=corner: math.hypot(drone.ned().north_m - c[0],
                                                                 drone.ned().east_m - c[1]) < 0.08)
    return off


def test_offboard_square(drone):
    drone.take_off(1.0)
    off = _offboard_square(drone, 0.6, 1.0)
    off.stop()
    drone.action.land()
    wait_for("landed and disarmed", drone.landed_and_disarmed)


def test_return_to_launch(drone):
    home = drone.telemetry.home()
    drone.take_off(1.0)
    off = Offboard(drone.system)
    here = drone.ned()
    off.set_position_ned(PositionNedYaw(here.north_m + 0.8, here.east_m + 0.8, -1.0, 0.0))
    off.start()
    wait_for("away from home", lambda: math.hypot(drone.ned().north_m - here.north_m,
                                                  drone.ned().east_m - here.east_m) > 1.0)
    drone.action.return_to_launch()
    wait_for("RTL", lambda: drone.telemetry.flight_mode() == FlightMode.RETURN_TO_LAUNCH)
    wait_for("landed and disarmed", drone.landed_and_disarmed)
    pos = drone.telemetry.position()
    assert abs(pos.latitude_deg - home.latitude_deg) * 111_320 < 0.1  # [m], landed at home
    assert abs(pos.longitude_deg - home.longitude_deg) * 111_320 * math.cos(math.radians(home.latitude_deg)) < 0.1


def test_hold_return_and_land_as_a_ground_station_sends_them(drone):
    """The guided commands of the console (Hold, Return, Land) from MAVSDK: each is accepted
    (MAVSDK raises on any other COMMAND_ACK) and the vehicle does what PX4 does."""
    home = drone.ned()
    drone.take_off(1.0)
    off = Offboard(drone.system)
    off.set_position_ned(PositionNedYaw(home.north_m + 1.0, home.east_m + 0.6, -1.0, 0.0))
    off.start()
    wait_for("on its way", lambda: math.hypot(drone.ned().north_m - home.north_m, drone.ned().east_m - home.east_m) > 0.4)
    drone.action.hold()  # DO_SET_MODE AUTO.LOITER
    wait_for("HOLD", lambda: drone.telemetry.flight_mode() == FlightMode.HOLD)
    speed = lambda: math.hypot(*(lambda v: (v.north_m_s, v.east_m_s))(drone.telemetry.position_velocity_ned().velocity))
    wait_for("holding still", lambda: speed() < 0.03)
    samples = []
    wait_for("100 samples of the hold", lambda: samples.append(drone.ned()) or len(samples) >= 100)
    spread = max(math.hypot(a.north_m - samples[0].north_m, a.east_m - samples[0].east_m) for a in samples)
    assert spread < 0.05 and drone.telemetry.in_air(), spread
    off.destroy()
    drone.action.return_to_launch()
    wait_for("RTL", lambda: drone.telemetry.flight_mode() == FlightMode.RETURN_TO_LAUNCH)
    wait_for("returning", lambda: speed() > 0.2)
    drone.action.land()  # on the way home: land where it is
    wait_for("LAND", lambda: drone.telemetry.flight_mode() == FlightMode.LAND)
    at = drone.ned()
    wait_for("landed and disarmed", drone.landed_and_disarmed)
    end = drone.ned()
    assert math.hypot(end.north_m - at.north_m, end.east_m - at.east_m) < 0.3  # landed in place (after braking)
    assert math.hypot(end.north_m - home.north_m, end.east_m - home.east_m) > 0.2  # not flown home


def test_offboard_loss_failsafe(drone):
    """The setpoint stream stops (the offboard plugin goes away): PX4 holds, then lands."""
    drone.take_off(1.0)
    off = Offboard(drone.system)
    here = drone.ned()
    off.set_position_ned(PositionNedYaw(here.north_m, here.east_m, -1.0, 0.0))
    off.start()
    wait_for("OFFBOARD", lambda: drone.telemetry.flight_mode() == FlightMode.OFFBOARD)
    off.destroy()  # MAVSDK stops streaming; its heartbeats go on, so it is no data-link loss
    wait_for("failsafe hold", lambda: drone.telemetry.flight_mode() == FlightMode.HOLD)
    wait_for("failsafe land", lambda: drone.telemetry.flight_mode() == FlightMode.LAND)
    wait_for("landed and disarmed", drone.landed_and_disarmed)


def test_mission_uploaded_downloaded_and_flown(drone):
    home = drone.telemetry.home()
    dlat = 0.5 / 111_320  # [deg] per 0.5 m north
    dlon = 0.5 / (111_320 * math.cos(math.radians(home.latitude_deg)))
    corners = [(home.latitude_deg + dlat, home.longitude_deg), (home.latitude_deg + dlat, home.longitude_deg + dlon),
               (home.latitude_deg, home.longitude_deg + dlon)]
    plan = MissionPlan([MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=1.0, speed_m_s=1.0,
                                    is_fly_through=False, acceptance_radius_m=0.1) for lat, lon in corners])
    drone.mission.set_return_to_launch_after_mission(True)
    drone.mission.upload_mission(plan)
    down = drone.mission.download_mission()
    assert len(down.mission_items) == len(corners)
    assert down.mission_items[1].latitude_deg == pytest.approx(corners[1][0], abs=1e-7)
    wait_for("armable", lambda: drone.telemetry.health().is_armable)
    drone.action.arm()
    drone.mission.start_mission()
    wait_for("MISSION", lambda: drone.telemetry.flight_mode() == FlightMode.MISSION)
    wait_for("mission finished", drone.mission.is_mission_finished)
    wait_for("landed and disarmed (return after the mission)", drone.landed_and_disarmed)
    drone.mission.clear_mission()
    assert drone.mission.download_mission().mission_items == []
