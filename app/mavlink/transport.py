"""Byte transports that carry real MAVLink 2 bytes between the ground link and a vehicle.

Two kinds of endpoint share one small interface (:class:`Endpoint`): `mav` is the pymavlink
`MAVLink` object that encodes (`end.mav.heartbeat_send(...)`), `poll()` returns every message
that has arrived (decoded by pymavlink), `close()` releases the socket.

- :func:`memory_pipe`: an in-memory bidirectional pipe for deterministic, single-threaded,
  faster-than-real-time runs. Bytes written by one end are readable by the other on its next
  `poll()`; no threads, no sleeping.
- :func:`udp_pair`, :func:`udp_endpoint`, :func:`mavlink_endpoint`: pymavlink's own connections
  (`udpin:`/`udpout:` as PX4 SITL is reached, or TCP and serial for a real PX4).

Both take an optional :class:`Impairment` that drops packets (seeded, a probability per
packet and per direction, applied where the packet is sent) and can cut the link for a while
(`cut()` ... `restore()`, or `cut_until(t)` against the clock the caller passes to `poll`).
"""

from __future__ import annotations

import logging
import os
from collections import deque
from dataclasses import dataclass, field

import numpy as np

# pymavlink picks the wire protocol from the environment when mavutil sets its dialect.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

log = logging.getLogger(__name__)

DIALECT = "common"


@dataclass
class Impairment:
    """Packet loss and link cuts shared by the two ends of one link.

    `loss_a_to_b` / `loss_b_to_a` are per-packet drop probabilities (0..1) for each direction
    (`a` is the first end returned by :func:`memory_pipe` / :func:`udp_pair`, the ground side).
    While cut, every packet in both directions is dropped.
    """

    loss_a_to_b: float = 0.0
    loss_b_to_a: float = 0.0
    seed: int = 0
    _down: bool = False
    _down_until: float | None = None
    _rng: np.random.Generator = field(init=False, repr=False)
    dropped: dict[str, int] = field(default_factory=lambda: {"a_to_b": 0, "b_to_a": 0})
    sent: dict[str, int] = field(default_factory=lambda: {"a_to_b": 0, "b_to_a": 0})

    def __post_init__(self) -> None:
        for name in ("loss_a_to_b", "loss_b_to_a"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} = {p!r}: must be a probability in [0, 1]")
        self._rng = np.random.default_rng(self.seed)

    def cut(self) -> None:
        """Drop everything, both ways, until :meth:`restore`."""
        self._down, self._down_until = True, None

    def cut_until(self, t_s: float) -> None:
        """Drop everything until the clock passed to `poll()`/`tick()` reaches `t_s` [s]."""
        self._down, self._down_until = True, float(t_s)

    def restore(self) -> None:
        self._down, self._down_until = False, None

    def tick(self, now_s: float | None) -> None:
        if self._down and self._down_until is not None and now_s is not None and now_s >= self._down_until:
            self.restore()

    @property
    def is_up(self) -> bool:
        return not self._down

    def passes(self, direction: str) -> bool:
        """Decide the fate of one packet sent in `direction` ('a_to_b' or 'b_to_a')."""
        self.sent[direction] += 1
        p = self.loss_a_to_b if direction == "a_to_b" else self.loss_b_to_a
        # draw even when cut so the loss pattern does not depend on when a cut happens
        keep = self._rng.random() >= p
        if self._down or not keep:
            self.dropped[direction] += 1
            return False
        return True


class Endpoint:
    """One end of a MAVLink link: encode with `mav`, decode with `poll()`."""

    mav: mavlink2.MAVLink

    def poll(self, now_s: float | None = None) -> list:
        """Every MAVLink message received since the last poll (pymavlink message objects)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def set_source(self, system: int, component: int) -> None:
        """Our MAVLink system and component ids, written into every packet we send."""
        self.mav.srcSystem = system
        self.mav.srcComponent = component


class _ImpairedWriter:
    """File-like shim between pymavlink's encoder and the real writer: one write = one packet."""

    def __init__(self, write, impairment: Impairment | None, direction: str):
        self._write = write
        self._impairment = impairment
        self._direction = direction

    def write(self, buf: bytes) -> None:
        if self._impairment is None or self._impairment.passes(self._direction):
            self._write(bytes(buf))


PIPE_DATAGRAMS = 4096  # per direction of a memory pipe


class MemoryEndpoint(Endpoint):
    """An end of :func:`memory_pipe`."""

    def __init__(self, inbox: deque, outbox: deque, impairment: Impairment | None, direction: str):
        self._inbox = inbox
        self.impairment = impairment
        self.mav = mavlink2.MAVLink(_ImpairedWriter(outbox.append, impairment, direction))
        self.mav.robust_parsing = True

    def poll(self, now_s: float | None = None) -> list:
        if self.impairment is not None:
            self.impairment.tick(now_s)
        out = []
        while self._inbox:
            msgs = self.mav.parse_buffer(self._inbox.popleft())
            if msgs:
                out.extend(m for m in msgs if m.get_type() != "BAD_DATA")
        return out


def memory_pipe(*, loss_a_to_b: float = 0.0, loss_b_to_a: float = 0.0, seed: int = 0,
                impairment: Impairment | None = None) -> tuple[MemoryEndpoint, MemoryEndpoint]:
    """Two connected in-memory endpoints `(a, b)`: `a` for the ground link, `b` for the vehicle.

    Both share `a.impairment` (also `b.impairment`) for loss and link cuts.
    """
    imp = impairment or Impairment(loss_a_to_b, loss_b_to_a, seed)
    # bounded like a socket's receive buffer: an end nobody reads drops its oldest datagrams
    a_to_b: deque = deque(maxlen=PIPE_DATAGRAMS)
    b_to_a: deque = deque(maxlen=PIPE_DATAGRAMS)
    return (MemoryEndpoint(b_to_a, a_to_b, imp, "a_to_b"),
            MemoryEndpoint(a_to_b, b_to_a, imp, "b_to_a"))


class MavutilEndpoint(Endpoint):
    """A pymavlink connection from a URL: `udpin:HOST:PORT` (listen), `udpout:HOST:PORT` (send
    first), `tcp:HOST:PORT`, or a serial device `/dev/ttyACM0` (with `baud`)."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = 0, baud: int = 57600,
                 impairment: Impairment | None = None, direction: str = "a_to_b"):
        self.url = url
        self.impairment = impairment
        try:
            self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=source_system,
                                                   source_component=source_component, dialect=DIALECT)
        except (OSError, ValueError) as exc:
            raise ValueError(f"connection {url!r}: {exc}") from None
        self.conn.first_byte = False  # we speak MAVLink 2 from the start
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self.mav.file = _ImpairedWriter(self.conn.write, impairment, direction)

    @property
    def port(self) -> int:
        """The local UDP/TCP port (useful after binding port 0)."""
        return int(self.conn.port.getsockname()[1])

    def poll(self, now_s: float | None = None) -> list:
        if self.impairment is not None:
            self.impairment.tick(now_s)
        out = []
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            # what arrives while cut models the packets the far end sent into a dead link
            if msg.get_type() != "BAD_DATA" and (self.impairment is None or self.impairment.is_up):
                out.append(msg)
        return out

    def close(self) -> None:
        self.conn.close()


def mavlink_endpoint(url: str, *, source_system: int = 255, source_component: int = 0, baud: int = 57600,
                     impairment: Impairment | None = None, direction: str = "a_to_b") -> MavutilEndpoint:
    """An endpoint from any pymavlink connection string (config.toml's `mavlink.connection`)."""
    return MavutilEndpoint(url, source_system=source_system, source_component=source_component, baud=baud,
                           impairment=impairment, direction=direction)


def udp_endpoint(url: str, *, source_system: int = 255, source_component: int = 0,
                 impairment: Impairment | None = None, direction: str = "a_to_b") -> MavutilEndpoint:
    """A UDP endpoint (`udpin:HOST:PORT` or `udpout:HOST:PORT`)."""
    if not url.startswith(("udpin:", "udpout:", "udp:")):
        raise ValueError(f"connection {url!r}: a UDP endpoint needs udpin:HOST:PORT or udpout:HOST:PORT")
    return MavutilEndpoint(url, source_system=source_system, source_component=source_component,
                           impairment=impairment, direction=direction)


def udp_pair(*, host: str = "127.0.0.1", loss_a_to_b: float = 0.0, loss_b_to_a: float = 0.0,
             seed: int = 0, impairment: Impairment | None = None) -> tuple[MavutilEndpoint, MavutilEndpoint]:
    """Ground `udpin` on a free loopback port and a vehicle `udpout` to it, sharing one Impairment.

    The vehicle must speak first (PX4 does: it sends heartbeats), so the ground side learns
    where to answer, exactly as with PX4 SITL.
    """
    imp = impairment or Impairment(loss_a_to_b, loss_b_to_a, seed)
    ground = udp_endpoint(f"udpin:{host}:0", impairment=imp, direction="a_to_b")
    vehicle = udp_endpoint(f"udpout:{host}:{ground.port}", impairment=imp, direction="b_to_a")
    return ground, vehicle
