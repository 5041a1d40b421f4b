"""A ground link that trusts only its vehicle: the forgeries of issue 13 against a survey.

Each forged packet claims to be the vehicle (system 1, component 1). Signed link: forged
packets are put on the vehicle's own path (an attacker on the radio), unsigned or signed with
another key, or a genuine packet replayed; none may be believed. UDP: a stray socket sends the
same forgeries and a flood; it must never become a recipient nor be believed. Unsigned link:
the plausibility checks alone stop absurd time and positions. A udpin link neither signed nor
given `mavlink.peer` (issue 21): one forged HEARTBEAT does not take it for good, and it warns.
"""

from __future__ import annotations

import socket
import time

import numpy as np

from app.backends.sim import SimBackend
from app.config import load_config
from app.mavlink.link import UavLink
from app.mavlink.px4 import enu_to_ned, px4_custom_mode
from app.mavlink.transport import mavlink2 as mav, udp_endpoint
from app.mission.mission import Mission
from app.sim.px4 import SimulatedPx4
from app.sim.scenario import load_scenario
from test_uav_link import FAST, SMALL, Rig

KEY = "mavlink.signing_key=correct horse battery staple"
LOITER = px4_custom_mode("AUTO.LOITER")


class _Into:
    """A file-like writer for a pymavlink encoder: each packet to `sink`, counted in `sent`."""

    def __init__(self, sink):
        self.sink = sink
        self.sent = 0

    def write(self, buf) -> None:
        self.sent += 1
        self.sink(bytes(buf))


def _forger(sink, *, key: bytes | None = None) -> mav.MAVLink:
    """An encoder that claims to be the vehicle; `f.file.sent` counts what it sent."""
    f = mav.MAVLink(_Into(sink), srcSystem=1, srcComponent=1)
    if key is not None:
        f.signing.secret_key, f.signing.sign_outgoing, f.signing.link_id = key, True, 0
        f.signing.timestamp = int((time.time() - 1420070400) * 100_000) + 10**9  # from the future
    return f


def _forge_all(f: mav.MAVLink, rig: Rig) -> None:
    """One of each forgery of the issue, aimed at what the link is doing right now."""
    link = rig.link
    f.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                     | mav.MAV_MODE_FLAG_SAFETY_ARMED, (LOITER[1] << 24) | (LOITER[0] << 16), mav.MAV_STATE_ACTIVE)
    t_ms = int(rig.veh.time_boot_s * 1000) + 5
    if link.plan is not None and link.wp < len(link.plan.waypoints):
        x, y, z = enu_to_ned(link.plan.waypoints[link.wp])  # "the waypoint is reached"
        f.local_position_ned_send(t_ms, x, y, z, 0.0, 0.0, 0.0)
    f.local_position_ned_send(4_000_000_000, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)  # absurd time_boot_ms
    if link._cmd is not None:
        f.command_ack_send(link._cmd.command, mav.MAV_RESULT_DENIED, 0, 0, 245, 190)


def test_signed_link_believes_no_forged_or_replayed_packet():
    rig = Rig(*FAST, KEY)
    inbox = rig.ground_end._inbox  # the vehicle-to-ground direction of the memory pipe
    unsigned = _forger(inbox.append)
    wrong_key = _forger(inbox.append, key=b"\x07" * 32)
    replays = {"n": 0}
    captured: list[bytes] = []
    state = {"next": 0.0}

    writer = rig.vehicle_end.mav.file
    send = writer._write

    def tap(buf: bytes) -> None:
        if not captured:
            captured.append(buf)  # a genuine signed packet, to replay later
        send(buf)
    writer._write = tap

    def attack(now: float) -> None:
        if captured and now >= state["next"] and rig.link.phase not in ("idle", "done"):
            state["next"] = now + 0.1
            _forge_all(unsigned, rig)
            _forge_all(wrong_key, rig)
            inbox.append(captured[0])  # the replay
            replays["n"] += 1
    rig.hooks.append(attack)
    rig.fly()
    rig.assert_complete()  # every lane flown, every waypoint reached where the vehicle truly was
    stats = rig.link.rx_stats()
    sent = unsigned.file.sent + wrong_key.file.sent + replays["n"]
    assert sent > 1000 and stats["unsigned"] + stats["bad_signature"] == sent, (sent, stats)
    assert stats["unsigned"] == unsigned.file.sent
    assert not [e for e in rig.link.events if e["type"] in ("survey_interrupted", "survey_failed",
                                                             "command_failed")]
    assert stats["rx_errors"] == 0 and rig.veh.rx_errors == 0


def test_unsigned_packets_never_reach_a_signed_vehicle():
    rig = Rig(*FAST, KEY)
    forger = _forger(rig.vehicle_end._inbox.append)  # towards the vehicle
    for _ in range(20):
        forger.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)
    run = 0.0
    while run < 2.0:
        rig.veh.step(run)
        run += 0.01
    assert not rig.veh.armed and rig.veh.commands_received == []
    assert rig.veh.end.rx_stats()["unsigned"] == 20


def test_udp_link_bound_to_its_vehicle_ignores_a_stray_sender_and_a_flood():
    rig = Rig(*FAST, transport="udp")
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(("127.0.0.1", 0))
    stray.setblocking(False)
    port = rig.ground_end.port
    forger = _forger(lambda buf: stray.sendto(buf, ("127.0.0.1", port)))
    state = {"next": 0.0, "flooded": False}

    def attack(now: float) -> None:
        if now >= state["next"] and rig.link.phase not in ("idle", "done"):
            state["next"] = now + 0.2
            _forge_all(forger, rig)
        if not state["flooded"] and rig.link.phase == "survey":
            state["flooded"] = True
            for _ in range(3000):
                forger.file.write(b"\xfd")
    rig.hooks.append(attack)
    rig.fly_udp(max_wall_s=60.0)
    got = 0
    while True:
        try:
            stray.recv(65535)
            got += 1
        except BlockingIOError:
            break
    stray.close()
    rig.assert_complete()
    stats = rig.link.rx_stats()
    assert got == 0  # the stray socket never became a recipient
    # every stray datagram that the kernel did not drop (a 3000-datagram burst overflows the socket
    # buffer) was counted and refused unparsed
    assert 1000 < stats["stray_datagrams"] <= forger.file.sent, (forger.file.sent, stats)
    assert stats["bad_data"] == 0 and stats["wrong_system"] == 0
    assert not [e for e in rig.link.events if e["type"] in ("link_lost", "survey_interrupted", "survey_failed")]


def test_unsigned_link_plausibility_keeps_absurd_time_and_jumps_out():
    rig = Rig(*FAST)
    forger = _forger(rig.ground_end._inbox.append)
    state = {"next": 0.0, "n": 0}

    def attack(now: float) -> None:
        if rig.link.phase == "survey" and now >= state["next"]:
            state["next"] = now + 0.5
            t_ms = int(rig.veh.time_boot_s * 1000) + 2
            forger.local_position_ned_send(4_000_000_000, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)
            forger.local_position_ned_send(t_ms, 50.0, 50.0, -1.0, 0.0, 0.0, 0.0)  # 70 m away in 2 ms
            forger.local_position_ned_send(t_ms, float("nan"), 0.0, -1.0, 0.0, 0.0, 0.0)
            forger.command_ack_send(mav.MAV_CMD_NAV_LAND, mav.MAV_RESULT_DENIED, 0, 0, 245, 190)
            state["n"] += 1
    rig.hooks.append(attack)
    rig.fly()
    rig.assert_complete()
    stats = rig.link.rx_stats()
    n = state["n"]
    assert n > 10 and stats["time_jump"] >= n and stats["not_finite"] >= n, stats
    assert stats["position_jump"] + stats["time_not_monotone"] >= n and stats["unexpected_ack"] >= n - 1, stats
    assert stats["reanchored"] == 0
    # the pose buffer kept following the vehicle (it was frozen by one absurd stamp before)
    t_last, T = rig.link.pose_buffer.latest()
    assert abs(t_last - rig.veh.time_boot_s) < 0.1 and np.linalg.norm(T[:3, 3] - rig.veh.p) < 0.05


def test_a_vehicle_reboot_is_taken_as_a_new_time_base():
    rig = Rig(*FAST)
    t = 0.0
    while t < 3.0:
        rig.veh.step(t)
        rig.link.update(t)
        t += 0.01
    rig.veh.boot_s = rig.veh.now_s - 0.5  # the vehicle "reboots": its clock restarts near 0
    while t < 5.0:
        rig.veh.step(t)
        rig.link.update(t)
        t += 0.01
    assert rig.link.rx_stats()["reanchored"] == 1
    assert abs(rig.link.pose_buffer.latest()[0] - rig.veh.time_boot_s) < 0.1


# --- whom an unsigned udpin link answers (issue 21) ----------------------------------------------------

def _stray_forger(port: int) -> tuple[socket.socket, mav.MAVLink]:
    """A socket of its own on loopback and an encoder that sends, as the vehicle, to `port`."""
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stray.bind(("127.0.0.1", 0))
    stray.setblocking(False)
    return stray, _forger(lambda buf: stray.sendto(buf, ("127.0.0.1", port)))


def _forged_heartbeat(f: mav.MAVLink) -> None:
    f.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                     | mav.MAV_MODE_FLAG_SAFETY_ARMED, (LOITER[1] << 24) | (LOITER[0] << 16), mav.MAV_STATE_ACTIVE)


def _run_until(cond, *steppers, timeout_s: float = 30.0) -> bool:
    """Step everything on the wall clock until `cond()` (False at the timeout)."""
    t0 = time.monotonic()
    while not cond():
        now = time.monotonic() - t0
        if now > timeout_s:
            return False
        for step in steppers:
            step(now)
        time.sleep(0.002)
    return True


def _ground_heard_by(veh: SimulatedPx4) -> bool:
    return any(kind == "HEARTBEAT" and sysid == 245 for _, kind, sysid, _, _ in veh.rx_log)


def test_unsigned_udpin_link_without_peer_is_not_taken_for_good_by_a_forged_heartbeat_and_warns():
    cfg = load_config("/dev/null", ["mavlink.connection=udpin:127.0.0.1:0"])
    link = UavLink.from_config(cfg)
    stray, forger = _stray_forger(link.end.port)
    vehicle_end = udp_endpoint(f"udpout:127.0.0.1:{link.end.port}")
    veh = SimulatedPx4(cfg, SMALL, vehicle_end, seed=1)
    try:
        warning = link.trust_warning
        assert warning and link.end.url in warning and "unsigned" in warning
        assert "mavlink.signing_key_file" in warning and "mavlink.peer" in warning
        _forged_heartbeat(forger)  # before the vehicle speaks: the old rule bound the stray for good
        assert _run_until(lambda: link.end.peer == stray.getsockname(), link.update)
        # the real vehicle speaks: the link follows it, believes its mode and answers it
        assert _run_until(lambda: link.end.peer == vehicle_end.sock.getsockname() and _ground_heard_by(veh)
                          and link.telemetry.mode == veh.mode, veh.step, link.update)
        assert not link.telemetry.armed and link.end.rx_stats()["peer_changes"] == 1
        assert link.trust_warning == warning  # following is not trusting: it still warns
    finally:
        for s in (link, vehicle_end, stray):
            s.close()


def test_udpin_link_with_a_peer_ignores_every_other_address():
    vehicle_end = udp_endpoint("udpin:127.0.0.1:0")  # the vehicle sends from a known port, as PX4's 14580
    cfg = load_config("/dev/null", ["mavlink.connection=udpin:127.0.0.1:0",
                                    f"mavlink.peer=127.0.0.1:{vehicle_end.port}"])
    link = UavLink.from_config(cfg)
    vehicle_end.pin(("127.0.0.1", link.end.port))
    veh = SimulatedPx4(cfg, SMALL, vehicle_end, seed=1)
    stray, forger = _stray_forger(link.end.port)
    state = {"next": 0.0}

    def attack(now: float) -> None:
        if now >= state["next"]:
            state["next"] = now + 0.1
            _forged_heartbeat(forger)
            forger.local_position_ned_send(int(veh.time_boot_s * 1000) + 5, 9.0, 9.0, -3.0, 0.0, 0.0, 0.0)
    try:
        assert link.trust_warning is None
        assert _run_until(lambda: forger.file.sent >= 40 and np.isfinite(link.telemetry.position_enu).all(),
                          attack, veh.step, link.update)
        assert _run_until(lambda: link.end.stray_datagrams >= forger.file.sent, link.update, timeout_s=10.0)
        assert link.end.peer == vehicle_end.sock.getsockname() and link.end.rx_stats()["peer_changes"] == 0
        assert not link.telemetry.armed and link.telemetry.mode == veh.mode  # no forged LOITER, armed
        assert np.linalg.norm(link.telemetry.position_enu[:2] - veh.p[:2]) < 0.5  # no forged position
        try:
            got = stray.recv(65535)
        except BlockingIOError:
            got = None
        assert got is None  # never answered
    finally:
        for s in (link, vehicle_end, stray):
            s.close()


def test_trust_warning_only_where_anyone_could_speak_for_the_vehicle():
    assert Rig(*FAST).link.trust_warning is None  # the in-process pipe
    assert Rig(*FAST, transport="udp").link.trust_warning is None  # udp_pair: pinned to its vehicle
    signed = UavLink.from_config(load_config("/dev/null", ["mavlink.connection=udpin:127.0.0.1:0", KEY]))
    try:
        assert signed.trust_warning is None
    finally:
        signed.close()


def test_mission_raises_a_warning_alarm_for_an_untrusted_link(monkeypatch):
    s = load_scenario("localization_single")
    config = load_config(None, s.site().config_overrides())
    backend = SimBackend(config, s, seed=1)
    untrusted = udp_endpoint("udpin:127.0.0.1:0")  # as a ros2 backend's PX4 without signing or peer
    monkeypatch.setattr(backend, "mavlink", lambda: untrusted)
    try:
        m = Mission(config, backend)
        m.step()
        (alarm,) = [a for a in m.status().alarms if a.id == "link_untrusted"]
        assert alarm.severity == "warning" and alarm.text == m._uav.link.trust_warning
        assert [e.level for e in m.events() if e.source == "alarm" and e.message == alarm.text] == ["warning"]
    finally:
        untrusted.close()
        backend.close()
