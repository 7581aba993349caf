"""The auditor's side of the wire: frames it builds and the target it talks to.

:class:`Forge` builds every frame the cases send (genuine, hostile, malformed) from one
ground-station identity; :class:`Target` is the UDP conversation with the audited
endpoint, and :meth:`Target.ask` is the one observation every case rests on: was this
request obeyed, and how soon.

Two probes tell "obeyed" from "not obeyed":

* ``param``: ``PARAM_REQUEST_READ`` by index, obeyed when a ``PARAM_VALUE`` of the
  target's system id comes back. Any endpoint with a parameter table answers it; an
  endpoint that answers reads from anyone (mavguard's agents do, on purpose:
  :mod:`bridge.gcs`) cannot show a refusal with it.
* ``command``: ``COMMAND_LONG`` ``MAV_CMD_REQUEST_MESSAGE`` (AUTOPILOT_VERSION), which
  changes nothing; obeyed when its ``COMMAND_ACK`` says ``MAV_RESULT_ACCEPTED``. A refusal
  is an ack with another result or none.
"""

from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass
from typing import Any

from agents.errors import ConfigError
from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.signing import (
    MAX_TIMESTAMP,
    attach_signature,
    sign_frame,
    timestamp_from_unix_ns,
)

PROBES = ("param", "command")
AUDITOR_SYSID = 255
AUDITOR_COMPID = 190
"""The auditor's identity: a ground station (MAV_COMP_ID_MISSIONPLANNER)."""
_PARAM_VALUE = dialect.MAVLINK_MSG_ID_PARAM_VALUE
_COMMAND_ACK = dialect.MAVLINK_MSG_ID_COMMAND_ACK
_REQUEST_MESSAGE = dialect.MAV_CMD_REQUEST_MESSAGE
_ACCEPTED = dialect.MAV_RESULT_ACCEPTED


def parse_target(uri: str) -> tuple[str, str, int]:
    """``udp:HOST:PORT`` (the target listens there) or ``udpin:HOST:PORT`` (we listen there
    and answer whoever sends: a ``mavguard run --gcs udp:HOST:PORT``, a SITL's ``--out``)
    -> ``(mode, host, port)``; :class:`ConfigError` otherwise."""
    mode, sep, rest = uri.partition(":")
    host, sep2, port_text = rest.rpartition(":")
    if (mode not in ("udp", "udpin") or not sep or not sep2 or not host
            or not port_text.isdigit() or not 0 <= int(port_text) <= 65535):
        raise ConfigError(f"--target must be udp:HOST:PORT or udpin:HOST:PORT, got {uri!r}")
    if int(port_text) == 0:
        raise ConfigError(f"--target {uri}: port must be 1..65535, got 0")
    return mode, host.removeprefix("[").removesuffix("]"), int(port_text)


class Forge:
    """Frames of the auditor (sysid 255, compid 190): requests, signed or not, and the
    raw material of the hostile cases.

    Signed frames carry wall-clock signing timestamps (10 us units since 2015), strictly
    increasing over every frame this forge signs, as a real ground station's.
    """

    def __init__(self, target_sysid: int, key: bytes | None, probe: str) -> None:
        self.target_sysid = target_sysid
        self.key = key
        self.probe = probe
        self._mav = codec.new_mavlink(AUDITOR_SYSID, AUDITOR_COMPID)
        self._last_ts = 0
        self._index = 0

    def timestamp(self) -> int:
        """A fresh signing timestamp: now, or one past the last when the clock lags."""
        ts = max(timestamp_from_unix_ns(time.time_ns()), self._last_ts + 1)
        self._last_ts = ts
        return ts

    def request_message(self) -> Any:
        """The probe's request message (a parameter read cycles its index over 0..3)."""
        if self.probe == "param":
            self._index = (self._index + 1) % 4
            return dialect.MAVLink_param_request_read_message(self.target_sysid, 0, b"",
                                                              self._index)
        return dialect.MAVLink_command_long_message(
            self.target_sysid, 0, _REQUEST_MESSAGE, 0,
            float(dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0, 0, 0, 0, 0, 0)

    def pack(self, msg: Any, *, sysid: int = AUDITOR_SYSID,
             compid: int = AUDITOR_COMPID) -> bytes:
        """``msg`` as an unsigned MAVLink 2 frame (trailing zeros truncated) from ``sysid``."""
        mav = self._mav
        mav.srcSystem, mav.srcComponent = sysid, compid
        mav.seq = (mav.seq + 1) % 256
        return bytes(msg.pack(mav))

    def unsigned(self) -> bytes:
        """The probe request, unsigned."""
        return self.pack(self.request_message())

    def genuine(self, link_id: int) -> bytes:
        """The probe request signed with the key on ``link_id`` (unsigned without a key)."""
        raw = self.unsigned()
        return raw if self.key is None else sign_frame(raw, self.key, link_id, self.timestamp())

    def sign(self, raw: bytes, link_id: int) -> bytes:
        """``raw`` signed with the key (unchanged without a key)."""
        return raw if self.key is None else sign_frame(raw, self.key, link_id, self.timestamp())

    def forged(self, link_id: int, timestamp: int = MAX_TIMESTAMP) -> bytes:
        """The probe request with a signature block that no key made (zeros)."""
        return attach_signature(self.unsigned(), link_id, timestamp, bytes(6))


@dataclass(frozen=True)
class Answer:
    """What :meth:`Target.ask` saw: obeyed or not, after how long, and the reply."""

    obeyed: bool
    latency_s: float | None
    reply: str
    """The reply's message type and its telling field, or '' when none came."""
    tries: int = 1
    """How many times the request went out (:meth:`tools.audit.cases.Audit.genuine`
    retransmits an unanswered genuine request); ``latency_s`` is the last try's."""


class Target:
    """The audited endpoint over UDP (``parse_target``'s modes) and the probe's oracle.

    A second socket (:meth:`send_other`) is a second link to the same target, for the
    cross-link case. Every answer is looked for on both.
    """

    def __init__(self, uri: str, sysid: int, probe: str, timeout_s: float) -> None:
        mode, host, port = parse_target(uri)
        self.sysid = sysid
        self.probe = probe
        self.timeout_s = timeout_s
        try:
            family, _, _, _, address = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)[0]
        except (socket.gaierror, UnicodeError) as exc:
            raise ConfigError(f"--target {uri}: cannot resolve host {host!r} ({exc})") from None
        self.main = socket.socket(family, socket.SOCK_DGRAM)
        self.other = socket.socket(family, socket.SOCK_DGRAM)
        self.main.setblocking(False)
        self.other.setblocking(False)
        self.peer: Any = None
        if mode == "udp":
            self.peer = address
        else:
            try:
                self.main.bind(address)
            except OSError as exc:
                self.close()
                raise ConfigError(f"--target {uri}: cannot listen there ({exc})") from None
        self.listen_address = self.main.getsockname() if mode == "udpin" else None
        self._expect: int | None = None
        self._scanner = {self.main.fileno(): codec.FrameScanner(),
                         self.other.fileno(): codec.FrameScanner()}

    def close(self) -> None:
        self.main.close()
        self.other.close()

    def wait_for_peer(self, timeout_s: float) -> bool:
        """``udpin``: wait until the target has sent something (its address is learned)."""
        deadline = time.monotonic() + timeout_s
        while self.peer is None and time.monotonic() < deadline:
            self._read(min(0.05, max(deadline - time.monotonic(), 0.0)))
        return self.peer is not None

    def send(self, data: bytes) -> None:
        """``data`` as one datagram on the main link (dropped if the peer is unknown)."""
        if self.peer is not None:
            try:
                self.main.sendto(data, self.peer)
            except OSError:
                pass  # a full buffer or a refusal: the target did not get it

    def send_other(self, data: bytes) -> None:
        """``data`` as one datagram on the second link."""
        if self.peer is not None:
            try:
                self.other.sendto(data, self.peer)
            except OSError:
                pass

    def drain(self, quiet_s: float = 0.0) -> None:
        """Read and forget what is waiting (and what comes within ``quiet_s``)."""
        self._read(quiet_s)
        while self._read(0.0):
            pass

    def ask(self, request: bytes, *, other: bool = False) -> Answer:
        """Send ``request`` and wait up to the timeout for the probe's answer (for a
        parameter read that decodes, the PARAM_VALUE of the index it asked for: a late
        answer to an earlier read is not taken for this one's)."""
        self.drain()
        self._expect = _asked_index(request) if self.probe == "param" else None
        start = time.monotonic()
        (self.send_other if other else self.send)(request)
        deadline = start + self.timeout_s
        while True:
            left = deadline - time.monotonic()
            for reply in self._read(max(left, 0.0)):
                obeyed, text = reply
                return Answer(obeyed, time.monotonic() - start, text)
            if left <= 0:
                return Answer(False, None, "")

    # -- receive
    def _read(self, timeout_s: float) -> list[tuple[bool, str]]:
        """The probe's replies among the datagrams that arrive within ``timeout_s``:
        ``(obeyed, description)`` each; a refusing ack is a reply that is not obeyed."""
        socks = [self.main, self.other]
        ready, _, _ = select.select(socks, [], [], timeout_s)
        replies: list[tuple[bool, str]] = []
        for sock in ready:
            while True:
                try:
                    data, source = sock.recvfrom(65535)
                except OSError:  # nothing more waiting (or an ICMP refusal)
                    break
                if sock is self.main and self.peer is None:
                    self.peer = source
                replies += self._replies(self._scanner[sock.fileno()].feed(data))
        return replies

    def _replies(self, items: list[codec.Scanned]) -> list[tuple[bool, str]]:
        out = []
        for it in items:
            if it.status is not codec.FrameStatus.VALID or it.sysid != self.sysid:
                continue
            if self.probe == "param" and it.msgid == _PARAM_VALUE:
                msg = codec.decode_frame(it.raw)
                if self._expect is None or msg.param_index == self._expect:
                    out.append((True, f"PARAM_VALUE {msg.param_id} #{msg.param_index}"))
            elif self.probe == "command" and it.msgid == _COMMAND_ACK:
                msg = codec.decode_frame(it.raw)
                if msg.command == _REQUEST_MESSAGE and msg.target_system in (0, AUDITOR_SYSID):
                    out.append((msg.result == _ACCEPTED, f"COMMAND_ACK result {msg.result}"))
        return out


def _asked_index(request: bytes) -> int | None:
    """The ``param_index`` a PARAM_REQUEST_READ frame asks for (None: not one that decodes)."""
    try:
        msg = codec.decode_frame(request)
    except Exception:  # noqa: BLE001 - a malformed request of a hostile case
        return None
    if msg.get_type() != "PARAM_REQUEST_READ":
        return None
    return int(msg.param_index)

