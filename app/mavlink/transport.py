"""Byte transports that carry real MAVLink 2 bytes between the ground link and a vehicle.

Every endpoint shares one small interface (:class:`Endpoint`): `mav` is the pymavlink
`MAVLink` object that encodes (`end.mav.heartbeat_send(...)`), `poll()` returns every message
that has arrived (decoded by pymavlink), `close()` releases the socket, `enable_signing(key)`
turns MAVLink 2 signing on (every packet we send is signed; unsigned or badly signed packets
are dropped and counted in `rx_stats()`).

- :func:`memory_pipe`: an in-memory bidirectional pipe for deterministic, single-threaded,
  faster-than-real-time runs. Bytes written by one end are readable by the other on its next
  `poll()`; no threads, no sleeping.
- :class:`UdpEndpoint` (:func:`udp_pair`, :func:`udp_endpoint`): `udpin:HOST:PORT` listens (on a
  port no other socket may share) and answers exactly one peer; `udpout:HOST:PORT` sends to one
  address and hears only it.
- :func:`mavlink_endpoint`: any pymavlink connection (TCP, or serial for a real PX4); UDP URLs
  get a :class:`UdpEndpoint`.

All take an optional :class:`Impairment` that drops packets (seeded, a probability per
packet and per direction, applied where the packet is sent) and can cut the link for a while
(`cut()` ... `restore()`, or `cut_until(t)` against the clock the caller passes to `poll`).
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import socket
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

# pymavlink picks the wire protocol from the environment when mavutil sets its dialect.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

log = logging.getLogger(__name__)

DIALECT = "common"


class TransportError(ValueError):
    """A MAVLink connection that cannot be opened; the message names the URL and why."""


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
    bad_data: int = 0  # frames pymavlink could not accept (bad CRC, unknown id, bad signature, ...)
    stray_datagrams: int = 0  # UDP datagrams from an address that is not our peer
    peer_changes: int = 0  # an unpinned UDP link answering a new sender instead of the one before
    pinned: bool = False  # only one other end can ever be heard and answered (see UdpEndpoint)

    def poll(self, now_s: float | None = None) -> list:
        """Every MAVLink message received since the last poll (pymavlink message objects)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def set_source(self, system: int, component: int) -> None:
        """Our MAVLink system and component ids, written into every packet we send."""
        self.mav.srcSystem = system
        self.mav.srcComponent = component

    def enable_signing(self, key: bytes, *, link_id: int = 0) -> None:
        """MAVLink 2 signing with the 32-byte secret `key`: sign every packet we send, accept only
        packets signed with the same key and a newer timestamp (https://mavlink.io/en/guide/message_signing.html).
        """
        if len(key) != 32:
            raise ValueError(f"signing key: {len(key)} bytes, MAVLink 2 signing needs 32")
        sig = self.mav.signing
        sig.secret_key, sig.sign_outgoing, sig.link_id = bytes(key), True, int(link_id)
        # the callback refuses every unsigned packet; having one makes pymavlink count them
        sig.allow_unsigned_callback = lambda _mav, _msg_id: False
        # timestamp: 10 us units since 2015-01-01, as the signing spec (and pymavlink's mavutil) sets it
        sig.timestamp = max(sig.timestamp, int((time.time() - 1420070400) * 100_000))
        _keep_stream_time_on_bad_signature(self.mav)

    @property
    def signed(self) -> bool:
        """Signing is on: every message `poll()` returns was signed with our key."""
        return self.mav.signing.secret_key is not None

    def rx_stats(self) -> dict[str, int]:
        """What was received and refused: `bad_signature` (signed with another key, or replayed),
        `unsigned` (no signature while signing is on), `bad_data` (every frame refused, these
        included), `stray_datagrams` (UDP from someone other than our peer); and `peer_changes`
        (an unpinned UDP link that went on answering another sender)."""
        sig = self.mav.signing
        return {"bad_signature": sig.badsig_count, "unsigned": sig.reject_count - sig.badsig_count,
                "bad_data": self.bad_data, "stray_datagrams": self.stray_datagrams,
                "peer_changes": self.peer_changes}

    def _parse(self, data: bytes) -> list:
        """Decode one datagram with a parser of its own: MAVLink over UDP (and our memory pipe)
        puts whole packets in a datagram, so a partial frame at its end is garbage and must not
        swallow the start of the next datagram (a burst of truncated frames would eat every
        genuine command). Signing state is shared with `mav`. BAD_DATA is counted and left out."""
        parser = mavlink2.MAVLink(None)  # 1.7 us
        parser.robust_parsing = True
        parser.signing = self.mav.signing
        parser.check_signature = self.mav.check_signature  # with the stream-timestamp guard, when signing
        out = []
        for m in parser.parse_buffer(data) or ():
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                out.append(m)
        return out


def _keep_stream_time_on_bad_signature(mav: mavlink2.MAVLink) -> None:
    """pymavlink records a packet's signing timestamp before it checks the signature, so one forged
    packet with a far-future timestamp would make every genuine packet after it "old". Put the
    stream's timestamp back when the signature is wrong."""
    check = mav.check_signature

    def checked(msgbuf, src_system: int, src_component: int) -> bool:
        key = (msgbuf[-13], src_system, src_component)
        before = mav.signing.stream_timestamps.get(key)
        ok = check(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                mav.signing.stream_timestamps.pop(key, None)
            else:
                mav.signing.stream_timestamps[key] = before
        return ok

    mav.check_signature = checked


def signing_key(text: str, key_file: str = "") -> bytes | None:
    """The 32-byte signing secret from config: 64 hex digits as they are, any other text as a
    passphrase hashed with SHA-256 (as QGroundControl and MAVProxy derive it); `key_file`'s first
    line when `text` is empty; None when both are empty (no signing)."""
    if not text and key_file:
        try:
            text = Path(key_file).read_text().splitlines()[0].strip()
        except (OSError, IndexError) as exc:
            raise ValueError(f"mavlink.signing_key_file = {key_file!r}: no key in it ({exc})") from None
    if not text:
        return None
    try:
        raw = bytes.fromhex(text)
        if len(raw) == 32:
            return raw
    except ValueError:
        pass
    return hashlib.sha256(text.encode()).digest()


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

    pinned = True  # an in-process pipe has exactly one other end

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
            out.extend(self._parse(self._inbox.popleft()))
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
    """A pymavlink connection from a URL: `tcp:HOST:PORT`, or a serial device `/dev/ttyACM0`
    (with `baud`). UDP goes through :class:`UdpEndpoint`."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = 0, baud: int = 57600,
                 impairment: Impairment | None = None, direction: str = "a_to_b"):
        self.url = url
        self.impairment = impairment
        try:
            self.conn = mavutil.mavlink_connection(url, baud=baud, source_system=source_system,
                                                   source_component=source_component, dialect=DIALECT)
        except (OSError, ValueError) as exc:
            raise TransportError(f"connection {url!r}: {exc}") from None
        self.conn.first_byte = False  # we speak MAVLink 2 from the start
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self.mav.file = _ImpairedWriter(self.conn.write, impairment, direction)

    def poll(self, now_s: float | None = None) -> list:
        if self.impairment is not None:
            self.impairment.tick(now_s)
        out = []
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() == "BAD_DATA":
                self.bad_data += 1
            # what arrives while cut models the packets the far end sent into a dead link
            elif self.impairment is None or self.impairment.is_up:
                out.append(msg)
        return out

    def close(self) -> None:
        self.conn.close()


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise TransportError(f"{what} {text!r}: needs HOST:PORT")
    return host or "0.0.0.0", int(port)


def _open_error(url: str, addr: tuple[str, int], exc: OSError) -> TransportError:
    if exc.errno == errno.EADDRINUSE:
        return TransportError(f"{url}: port {addr[0]}:{addr[1]} already in use by another process "
                              "(another ground station, or another user's); stop it or choose another port")
    return TransportError(f"connection {url!r}: {exc}")


_RX_BUDGET = 20000  # datagrams read per poll at most, so that a flood cannot keep poll() busy


class UdpEndpoint(Endpoint):
    """MAVLink over UDP, answering one peer at a time.

    `udpin:HOST:PORT` listens, without SO_REUSEADDR (which pymavlink's udpin sets): another
    socket, of any user, cannot bind the port beside us to read the vehicle's traffic and speak
    from our address, and a port already taken is an error that names it. pymavlink's udpin also
    adds every address that ever sent it a datagram as a recipient, for good. Here the peer is
    `peer` ("HOST:PORT", pinned) when given; otherwise the sender of a datagram that decodes into
    a message `accept(msg)` approves (set it with :meth:`bind_when`; by default any valid MAVLink
    message). With signing on, that first sender is pinned for good: its messages were signed with
    our key. Unsigned, nothing proves who a sender is, so the endpoint follows the latest such
    sender, as any unauthenticated link does (counted in `peer_changes`): a forged message
    takes the link only until the vehicle speaks again. Until there is a peer it sends nothing.
    `udpout:HOST:PORT` sends to that address and, as a connected socket, hears only it (pinned).
    Datagrams from anyone else are dropped unparsed and counted in `stray_datagrams`.
    """

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = 0, peer: str = "",
                 impairment: Impairment | None = None, direction: str = "a_to_b"):
        self.url = url
        self.impairment = impairment
        scheme, _, rest = url.partition(":")
        if scheme not in ("udpin", "udpout", "udp"):
            raise TransportError(f"connection {url!r}: a UDP endpoint needs udpin:HOST:PORT or udpout:HOST:PORT")
        addr = _host_port(rest, "connection")
        peer_addr = _host_port(peer, "mavlink.peer") if peer else None
        self.peer: tuple[str, int] | None = None
        self._accept: Callable[[object], bool] = lambda _msg: True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # room for a burst of datagrams while the owner is busy (flood or slow step)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            if scheme == "udpout":
                self.sock.connect(addr)
                self.pin(self.sock.getpeername())
            else:
                self.sock.bind(addr)
                if peer_addr is not None:
                    self.pin((socket.gethostbyname(peer_addr[0]), peer_addr[1]))
        except OSError as exc:
            self.sock.close()
            raise _open_error(url, addr, exc) from None
        self.sock.setblocking(False)
        self.mav = mavlink2.MAVLink(_ImpairedWriter(self._send, impairment, direction),
                                    srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True

    @property
    def port(self) -> int:
        """The local UDP port (useful after binding port 0)."""
        return int(self.sock.getsockname()[1])

    def bind_when(self, accept: Callable[[object], bool]) -> None:
        """Unless pinned, the peer is a sender of a message for which `accept(msg)` is true."""
        self._accept = accept

    def pin(self, addr: tuple[str, int]) -> None:
        """Hear and answer only `addr` from now on."""
        self.peer, self.pinned = addr, True

    def _take_peer(self, addr: tuple[str, int]) -> None:
        """`addr` sent a message we accept: answer it, for good when it was signed."""
        if self.signed:
            self.pin(addr)
            log.info("%s: bound to peer %s:%d (signed)", self.url, *addr)
            return
        if self.peer is None:
            log.info("%s: answering %s:%d (unsigned: the latest sender of a valid message)", self.url, *addr)
        else:
            self.peer_changes += 1
            if self.peer_changes == 1:  # once: a sender flapping the link must not flood the log
                log.warning("%s: unsigned link now answers %s:%d instead of %s:%d (changes are counted in "
                            "rx_stats()['peer_changes'])", self.url, *addr, *self.peer)
        self.peer = addr

    def _send(self, buf: bytes) -> None:
        if self.peer is None:
            return  # nobody to answer yet: the vehicle speaks first
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:
            pass  # nobody listening there (yet): UDP is fire and forget

    def poll(self, now_s: float | None = None) -> list:
        if self.impairment is not None:
            self.impairment.tick(now_s)
        out = []
        for _ in range(_RX_BUDGET):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. ICMP port unreachable reported on a connected socket
            if self.pinned and addr != self.peer:
                self.stray_datagrams += 1
                continue
            # what arrives while cut models the packets the far end sent into a dead link
            if self.impairment is not None and not self.impairment.is_up:
                continue
            msgs = self._parse(data)
            if addr != self.peer:
                if not any(self._accept(m) for m in msgs):
                    self.stray_datagrams += 1
                    continue
                self._take_peer(addr)
            out.extend(msgs)
        return out

    def close(self) -> None:
        self.sock.close()


def mavlink_endpoint(url: str, *, source_system: int = 255, source_component: int = 0, baud: int = 57600,
                     peer: str = "", impairment: Impairment | None = None,
                     direction: str = "a_to_b") -> MavutilEndpoint | UdpEndpoint:
    """An endpoint from any pymavlink connection string (config.toml's `mavlink.connection`)."""
    if url.startswith(("udpin:", "udpout:", "udp:")):
        return UdpEndpoint(url, source_system=source_system, source_component=source_component, peer=peer,
                           impairment=impairment, direction=direction)
    return MavutilEndpoint(url, source_system=source_system, source_component=source_component, baud=baud,
                           impairment=impairment, direction=direction)


def udp_endpoint(url: str, *, source_system: int = 255, source_component: int = 0, peer: str = "",
                 impairment: Impairment | None = None, direction: str = "a_to_b") -> UdpEndpoint:
    """A UDP endpoint (`udpin:HOST:PORT` or `udpout:HOST:PORT`)."""
    return UdpEndpoint(url, source_system=source_system, source_component=source_component, peer=peer,
                       impairment=impairment, direction=direction)


def udp_pair(*, host: str = "127.0.0.1", loss_a_to_b: float = 0.0, loss_b_to_a: float = 0.0,
             seed: int = 0, impairment: Impairment | None = None) -> tuple[UdpEndpoint, UdpEndpoint]:
    """Ground `udpin` on a free loopback port and a vehicle `udpout` to it, sharing one Impairment.

    The ground is pinned to the vehicle's address, as `mavlink.peer` would pin it: the pair knows
    both ends, so any third socket sending to the port is a stray.
    """
    imp = impairment or Impairment(loss_a_to_b, loss_b_to_a, seed)
    ground = udp_endpoint(f"udpin:{host}:0", impairment=imp, direction="a_to_b")
    vehicle = udp_endpoint(f"udpout:{host}:{ground.port}", impairment=imp, direction="b_to_a")
    ground.pin(vehicle.sock.getsockname())
    return ground, vehicle
