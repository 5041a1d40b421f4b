"""The emergency stop on ROS 2, for a joystick or a hardware button that needs no web server:

- `/console/estop` (std_msgs/Bool, reliable, depth 10): `true` engages the console's emergency
  stop (the same action as `POST /api/estop`); `false` is ignored, said once in the log:
  releasing stays the operator's, on the console, with the token;
- `/console/estop_state` (std_msgs/Bool, reliable + transient local, depth 1): the console's
  emergency stop, published once at start and on every change (a late joiner gets the last).

The node is the E-stop's alone, with its own executor thread: a `true` is acted on while the
backend's executor is busy with camera frames, and the stop it runs (which reaches every vehicle
without waiting for the mission's step) blocks no sensor callback nor the UGVs' repeated zero
commands.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from std_msgs.msg import Bool

from app.ros2.node import COMMAND_QOS, LATCHED_QOS, RosNode

log = logging.getLogger(__name__)

ESTOP_TOPIC = "/console/estop"
STATE_TOPIC = "/console/estop_state"


class RosEstop:
    """`engage()` on every `true` while `engaged()` is False; `sync()` publishes `engaged()` when it
    changed since the last publication: its owner calls it after anything that may change it
    (`engage()` included)."""

    def __init__(self, engage: Callable[[], None], engaged: Callable[[], bool], *, domain: int = -1):
        self._engage = engage
        self._engaged = engaged
        self._lock = threading.Lock()  # orders the publications: the newest reading is the last one sent
        self._published: bool | None = None
        self._closed = False
        self._false_said = False
        self.ros = RosNode("uav_console_estop", domain=domain)
        self._state = self.ros.node.create_publisher(Bool, STATE_TOPIC, LATCHED_QOS)
        self.sync()
        self.ros.node.create_subscription(Bool, ESTOP_TOPIC, self._on_estop, COMMAND_QOS)

    def sync(self) -> None:
        with self._lock:
            if self._closed:
                return
            engaged = bool(self._engaged())
            if engaged != self._published:
                self._state.publish(Bool(data=engaged))
                self._published = engaged

    def _on_estop(self, msg: Bool) -> None:
        if not msg.data:
            if not self._false_said:
                self._false_said = True
                log.warning("%s: false ignored (said once): the emergency stop is released on the console only",
                            ESTOP_TOPIC)
            return
        # a button node may repeat true while it is held: each would send the UAV NAV_LAND again
        if self._engaged():
            return
        log.warning("%s: emergency stop requested", ESTOP_TOPIC)
        try:
            self._engage()
        except Exception:  # an exception would end the executor's spin, and with it this topic
            log.exception("the emergency stop requested on %s failed", ESTOP_TOPIC)

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self.ros.close()
