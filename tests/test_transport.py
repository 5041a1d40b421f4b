"""MAVLink 2 byte transports: the memory pipe and pymavlink UDP on loopback, with impairments."""

from __future__ import annotations

import time

import pytest

from app.mavlink.transport import Impairment, mavlink2 as mav, memory_pipe, udp_endpoint, udp_pair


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
