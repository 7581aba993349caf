"""A naive MAVLink 2 endpoint: pymavlink's own receive and signing check, on purpose.

``python -m tools.reference_endpoint --listen udp:127.0.0.1:PORT --signing-key HEX``
answers ``PARAM_REQUEST_READ`` (a table of four parameters) with ``PARAM_VALUE`` and
``COMMAND_LONG`` ``MAV_CMD_REQUEST_MESSAGE`` with ``COMMAND_ACK`` ACCEPTED, to whoever sent
the request, signing its answers. Every datagram goes through one pymavlink ``MAVLink``
object's ``parse_buffer`` with ``signing.secret_key`` set: what pymavlink accepts is
obeyed. It therefore inherits pymavlink's signing flaws (``MAVLink.check_signature``
stores a new stream's timestamp before it verifies the signature, and never advances a
known stream's), which is what it is for: ``mavguard audit`` must find them. Never use it
as a real endpoint.

Two options add flaws of other implementations, so that the cases that pymavlink passes
can be shown to find them: ``--per-peer`` keeps one ``MAVLink`` object per UDP source,
hence one replay table per link (the C library's per-channel state: cross-link replay,
mavlink/mavlink #1619); ``--accept-unsigned`` obeys unsigned frames
(``allow_unsigned_callback``), as a relay that forwards or re-signs them does.
``--lose-every N`` is no flaw but a lossy link: every Nth request it would answer goes
unanswered, so that an audit can be shown not to take a lost answer for a harmed stream.

It prints ``listening on udp:HOST:PORT`` (the bound port when 0 was asked) and serves
until SIGTERM, Ctrl-C or ``--duration``.
"""

from __future__ import annotations

import argparse
import signal
import socket
import sys
import time
from collections.abc import Sequence
from typing import Any

from agents.errors import ConfigError
from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.signing import timestamp_from_unix_ns

PARAMS = (("REF_ALPHA", 1.0), ("REF_BETA", 2.0), ("REF_GAMMA", 3.0), ("REF_DELTA", 4.0))
"""The endpoint's parameters (REAL32): name and value."""


class ReferenceEndpoint:
    """The naive endpoint on one bound UDP socket (module docstring)."""

    def __init__(self, address: tuple[str, int], key: bytes | None, sysid: int = 1, *,
                 per_peer: bool = False, accept_unsigned: bool = False,
                 lose_every: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(0.1)
        self.sysid = sysid
        self.key = key
        self.per_peer = per_peer
        self.accept_unsigned = accept_unsigned
        self.lose_every = lose_every
        self.mav = self._new_mav()
        self._peers: dict[Any, Any] = {}
        self.answered = 0
        self.lost = 0
        self._requests = 0

    def _new_mav(self) -> Any:
        mav = codec.new_mavlink(self.sysid, 1)
        mav.robust_parsing = True
        if self.key is not None:  # as mavutil's setup_signing: the clock's timestamp to start
            mav.signing.secret_key = self.key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = 0
            mav.signing.timestamp = timestamp_from_unix_ns(time.time_ns())
            if self.accept_unsigned:
                mav.signing.allow_unsigned_callback = lambda _mav, _msgid: True
        return mav

    def mav_for(self, source: Any) -> Any:
        """The ``MAVLink`` object that parses ``source``'s datagrams."""
        if not self.per_peer:
            return self.mav
        mav = self._peers.get(source)
        if mav is None:
            mav = self._peers[source] = self._new_mav()
        return mav

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return host, port

    def serve(self, stop: Any, duration_s: float | None = None) -> None:
        """Answer requests until ``stop()`` is true or ``duration_s`` passed."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while not stop() and (end is None or time.monotonic() < end):
            try:
                data, source = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                continue
            mav = self.mav_for(source)
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink raising on junk must not stop it
                continue
            for msg in msgs:
                answers = self.answers(msg)
                if answers and self.lose_every:
                    self._requests += 1
                    if self._requests % self.lose_every == 0:
                        self.lost += 1
                        continue
                for answer in answers:
                    self.sock.sendto(bytes(answer.pack(mav)), source)
                    self.answered += 1

    def answers(self, msg: Any) -> list[Any]:
        """What the endpoint sends back for ``msg`` (nothing unless it is for it)."""
        kind = msg.get_type()
        if getattr(msg, "target_system", None) not in (0, self.sysid):
            return []
        if kind == "PARAM_REQUEST_READ":
            index = int(msg.param_index)
            if index < 0:
                name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else ""
                index = next((i for i, (n, _) in enumerate(PARAMS) if n == name), -1)
            if not 0 <= index < len(PARAMS):
                return []
            name, value = PARAMS[index]
            return [dialect.MAVLink_param_value_message(
                name.encode(), value, dialect.MAV_PARAM_TYPE_REAL32, len(PARAMS), index)]
        if kind == "COMMAND_LONG" and msg.command == dialect.MAV_CMD_REQUEST_MESSAGE:
            return [dialect.MAVLink_command_ack_message(
                msg.command, dialect.MAV_RESULT_ACCEPTED, 0, 0, msg.get_srcSystem(),
                msg.get_srcComponent())]
        return []

    def close(self) -> None:
        self.sock.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.reference_endpoint",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--listen", required=True, metavar="udp:HOST:PORT")
    parser.add_argument("--signing-key", default=None, metavar="HEX",
                        help="64 hex digits or a passphrase (SHA-256); none: no signing")
    parser.add_argument("--sysid", type=int, default=1)
    parser.add_argument("--duration", type=float, default=None, metavar="S")
    parser.add_argument("--per-peer", action="store_true",
                        help="one pymavlink parser (replay table) per UDP source")
    parser.add_argument("--accept-unsigned", action="store_true",
                        help="obey unsigned frames (allow_unsigned_callback)")
    parser.add_argument("--lose-every", type=int, default=0, metavar="N",
                        help="leave every Nth answerable request unanswered (a lossy link)")
    args = parser.parse_args(argv)
    from attacks.proxy import signing_from_hex
    from bridge.udp_uri import parse_udp

    try:
        if not args.listen.startswith("udp:"):
            raise ConfigError(f"--listen must be udp:HOST:PORT, got {args.listen!r}")
        host, port = parse_udp(args.listen)
        signing = signing_from_hex(args.signing_key)
        if not 1 <= args.sysid <= 254:
            raise ConfigError(f"--sysid must be 1..254, got {args.sysid}")
        if args.lose_every < 0 or args.lose_every == 1:
            raise ConfigError(f"--lose-every must be 0 (none) or >= 2, got {args.lose_every}")
        endpoint = ReferenceEndpoint((host, port), signing.key if signing else None,
                                     args.sysid, per_peer=args.per_peer,
                                     accept_unsigned=args.accept_unsigned,
                                     lose_every=args.lose_every)
    except (ConfigError, OSError) as exc:
        print(f"reference_endpoint: error: {exc}", file=sys.stderr)
        return 2
    stopped = []
    signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
    bound_host, bound_port = endpoint.address
    print(f"listening on udp:{bound_host}:{bound_port}", flush=True)
    try:
        endpoint.serve(lambda: bool(stopped), args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        endpoint.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
