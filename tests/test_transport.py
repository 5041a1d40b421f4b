"""MAVLink 2 byte transports: the memory pipe and pymavlink UDP on loopback, with impairments; a
udpin port nobody else can bind, and whom a UDP link answers."""

from __future__ import annotations

import errno
import json
import os
import pwd
import socket
import time

import pytest

from app.mavlink.transport import (Impairment, TransportError, mavlink2 as mav, memory_pipe, udp_endpoint,
                                   udp_pair)
from app.sim.vehicle import main as vehicle_main


def _heartbeats(end, n):
    for i in range(n):
        end.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, i, 0)


def _poll_udp(end, want, timeout=2.0):
    got, t0 = [], time.monotonic()
    while len(got) < want and time.monotonic() - t0 < timeout:
        got += end.poll()
        time.sleep(0.001)
    return got


def test_memory_pipe_carries_mavlink2_both_ways():
    a, b = memory_pipe()
    a.set_source(245, 190)
    b.set_source(1, 1)
    a.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert a.poll() == []  # nothing comes back to the sender
    (msg,) = b.poll()
    assert msg.get_type() == "COMMAND_LONG" and msg.param1 == 1.0
    assert msg.get_srcSystem() == 245 and msg.get_srcComponent() == 190
    assert msg.get_msgbuf()[0] == 0xFD  # MAVLink 2 start byte
    b.mav.command_ack_send(msg.command, mav.MAV_RESULT_ACCEPTED, 0, 0, 245, 190)
    (ack,) = a.poll()
    assert ack.get_type() == "COMMAND_ACK" and ack.target_system == 245  # a v2 extension field
    assert b.poll() == []


def test_loss_is_per_direction_seeded_and_near_its_rate():
    def run(seed):
        a, b = memory_pipe(loss_a_to_b=0.2, seed=seed)
        _heartbeats(a, 3000)
        _heartbeats(b, 500)
        got = [m.custom_mode for m in b.poll()]
        assert len(a.poll()) == 500  # the other direction is clean
        return got
    got = run(4)
    assert 0.17 < 1 - len(got) / 3000 < 0.23
    assert got == run(4) and got != run(5)
    assert got == sorted(got)  # dropped, never reordered


def test_cut_and_restore():
    a, b = memory_pipe()
    a.impairment.cut()
    _heartbeats(a, 5)
    _heartbeats(b, 5)
    assert a.poll() == [] and b.poll() == [] and not a.impairment.is_up
    a.impairment.restore()
    _heartbeats(a, 2)
    assert len(b.poll()) == 2
    b.impairment.cut_until(10.0)  # shared by both ends
    b.poll(9.9)
    _heartbeats(a, 1)
    assert b.poll(9.95) == []
    a.poll(10.0)  # the clock passes the end of the cut
    _heartbeats(a, 1)
    assert len(b.poll(10.0)) == 1


def test_bad_probability_is_named():
    with pytest.raises(ValueError, match="loss_b_to_a"):
        Impairment(loss_b_to_a=1.5)
    with pytest.raises(ValueError, match="udpin"):
        udp_endpoint("tcp:127.0.0.1:5760")


def test_udp_pair_on_loopback():
    ground, vehicle = udp_pair()
    try:
        assert ground.port > 0
        vehicle.set_source(1, 1)
        _heartbeats(vehicle, 3)  # the vehicle speaks first, as PX4 does
        got = _poll_udp(ground, 3)
        assert [m.custom_mode for m in got] == [0, 1, 2] and got[0].get_srcSystem() == 1
        ground.set_source(245, 190)
        _heartbeats(ground, 2)  # the ground answers to where the vehicle spoke from
        back = _poll_udp(vehicle, 2)
        assert len(back) == 2 and back[0].get_srcSystem() == 245
        assert back[0].get_msgbuf()[0] == 0xFD
    finally:
        ground.close()
        vehicle.close()


def test_udp_loss_and_cut():
    ground, vehicle = udp_pair(loss_b_to_a=0.3, seed=2)
    try:
        _heartbeats(vehicle, 200)  # few enough for the socket buffer
        got = _poll_udp(ground, 200, timeout=0.5)
        assert 0.2 < 1 - len(got) / 200 < 0.4
        ground.impairment.cut()
        _heartbeats(vehicle, 10)
        assert _poll_udp(ground, 1, timeout=0.2) == []
        ground.impairment.restore()
        _heartbeats(ground, 5)
        assert len(_poll_udp(vehicle, 5, timeout=0.5)) == 5  # the vehicle-bound direction is clean
    finally:
        ground.close()
        vehicle.close()


# --- a udpin port is ours alone -------------------------------------------------------------------

def _bind_errno(host: str, port: int, *options: int) -> int:
    """0 when a UDP socket with the SOL_SOCKET `options` set binds (host, port), else the errno."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for opt in options:
            s.setsockopt(socket.SOL_SOCKET, opt, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            return exc.errno
        return 0


def _binds_as(uid: int, port: int) -> dict:
    """In a forked child running as `uid`: what each way of sharing `port` gets, as the attacker of
    issue 21 tried it (same address with SO_REUSEADDR, with SO_REUSEPORT too, the wildcard), and a
    free port as the control. The answer comes back through a pipe."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: nothing but sockets, then out without running the parent's cleanup
        try:
            os.close(r)
            os.setuid(uid)
            out = {"uid": os.getuid(), "free": _bind_errno("127.0.0.1", 0),
                   "reuseaddr": _bind_errno("127.0.0.1", port, socket.SO_REUSEADDR),
                   "reuseport": _bind_errno("127.0.0.1", port, socket.SO_REUSEADDR, socket.SO_REUSEPORT),
                   "wildcard": _bind_errno("0.0.0.0", port, socket.SO_REUSEADDR)}
        except Exception as exc:  # noqa: BLE001 - said to the parent, which fails the test with it
            out = {"error": repr(exc)}
        os.write(w, json.dumps(out).encode())
        os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        text = f.read()
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0 and text, (status, text)
    return json.loads(text)


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping to another uid needs root")
def test_another_user_cannot_bind_the_udpin_port_beside_the_link():
    ground = udp_endpoint("udpin:127.0.0.1:0")
    port, nobody = ground.port, pwd.getpwnam("nobody").pw_uid
    try:
        got = _binds_as(nobody, port)
        assert got.get("uid") == nobody and got["free"] == 0, got  # the child can bind, just not our port
        assert {got[k] for k in ("reuseaddr", "reuseport", "wildcard")} == {errno.EADDRINUSE}, got
    finally:
        ground.close()
    # and the port is free again once the link lets it go: the refusal was ours
    assert _binds_as(nobody, port)["reuseaddr"] == 0


def test_a_second_bind_of_a_udpin_port_is_an_error_naming_it(capsys):
    ground = udp_endpoint("udpin:127.0.0.1:0")
    url = f"udpin:127.0.0.1:{ground.port}"
    try:
        with pytest.raises(TransportError, match=f"^{url}: port 127.0.0.1:{ground.port} already in use"):
            udp_endpoint(url)
        with pytest.raises(ValueError, match="already in use"):  # what callers catch
            udp_endpoint(f"udpin:0.0.0.0:{ground.port}")
        # `python -m app vehicle --connect udpin:` says so and exits, no traceback
        assert vehicle_main(["--connect", url, "--duration", "0.1"]) == 2
        err = capsys.readouterr().err
        assert f"error: {url}: port 127.0.0.1:{ground.port} already in use" in err and "Traceback" not in err
    finally:
        ground.close()


# --- whom a UDP link answers ---------------------------------------------------------------------------

class _Sender:
    """A plain socket of its own address that sends MAVLink (pymavlink's encoder, `mav`) to `port`."""

    def __init__(self, system: int, port: int = 0, key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.to = ("127.0.0.1", port)
        self.mav = mav.MAVLink(self, srcSystem=system, srcComponent=1)
        if key is not None:
            sig = self.mav.signing
            sig.secret_key, sig.sign_outgoing, sig.timestamp = key, True, int((time.time() - 1420070400) * 100_000)

    @property
    def addr(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def write(self, buf) -> None:
        self.sock.sendto(bytes(buf), self.to)

    def heartbeat(self, custom_mode: int = 0) -> None:
        self.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, custom_mode, 0)

    def heard(self):
        """The next MAVLink message this socket receives (within its timeout)."""
        (msg,) = mav.MAVLink(None).parse_buffer(self.sock.recv(65535))
        return msg

    def close(self) -> None:
        self.sock.close()


def _poll_until(end, cond, timeout: float = 10.0) -> list:
    """Poll `end` until `cond(messages so far)` holds (or the timeout: the caller's asserts say what failed)."""
    got, t0 = [], time.monotonic()
    while not cond(got) and time.monotonic() - t0 < timeout:
        got += end.poll()
        time.sleep(0.001)
    return got


def test_unsigned_udpin_follows_the_latest_valid_sender_and_counts_each_change():
    ground = udp_endpoint("udpin:127.0.0.1:0", source_system=245)
    stray, vehicle = _Sender(1, ground.port), _Sender(1, ground.port)
    try:
        assert not ground.pinned and not ground.signed
        stray.heartbeat()  # a forged heartbeat first
        _poll_until(ground, bool)
        assert ground.peer == stray.addr
        vehicle.heartbeat()
        _poll_until(ground, bool)
        assert ground.peer == vehicle.addr and ground.rx_stats()["peer_changes"] == 1
        ground.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert vehicle.heard().get_srcSystem() == 245  # the answer goes to the latest sender
        stray.write(b"\xfd\x00garbage")  # no valid message: not followed
        _poll_until(ground, lambda _: ground.stray_datagrams)
        assert ground.stray_datagrams == 1 and ground.peer == vehicle.addr
    finally:
        for s in (ground, stray, vehicle):
            s.close()


def test_udpin_with_a_peer_hears_and_answers_only_it():
    vehicle = _Sender(1)  # its address is known before the link opens (PX4 SITL sends from 14580)
    ground = udp_endpoint("udpin:127.0.0.1:0", source_system=245, peer="127.0.0.1:%d" % vehicle.addr[1])
    vehicle.to = ("127.0.0.1", ground.port)
    stray = _Sender(1, ground.port)
    try:
        assert ground.pinned and ground.peer == vehicle.addr
        ground.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert vehicle.heard().get_srcSystem() == 245  # pinned: it speaks before the vehicle does
        for i in range(5):
            stray.heartbeat(100 + i)
        vehicle.heartbeat(7)
        got = _poll_until(ground, lambda got: got and ground.stray_datagrams == 5)
        assert [m.custom_mode for m in got] == [7] and ground.stray_datagrams == 5
        assert ground.peer == vehicle.addr and ground.rx_stats()["peer_changes"] == 0
    finally:
        for s in (ground, stray, vehicle):
            s.close()


def test_signed_udpin_pins_its_first_signed_sender_for_good():
    key = bytes(range(32))
    ground = udp_endpoint("udpin:127.0.0.1:0", source_system=245)
    ground.enable_signing(key)
    vehicle = _Sender(1, ground.port, key=key)
    holder = _Sender(1, ground.port, key=key)  # the key, but another address
    try:
        vehicle.heartbeat()
        _poll_until(ground, bool)
        assert ground.pinned and ground.peer == vehicle.addr
        holder.heartbeat()
        _poll_until(ground, lambda _: ground.stray_datagrams)
        assert ground.stray_datagrams == 1 and ground.peer == vehicle.addr
    finally:
        for s in (ground, vehicle, holder):
            s.close()
