"""The ``udp:HOST:PORT`` address syntax of the command line, in one place.

:func:`parse_udp` splits and checks it (the proxy's ``--listen`` / ``--forward``,
``attacks.endpoints``); :func:`resolve_udp` also resolves a destination now, so a
mistake in ``--gcs``, ``--publish`` or ``--forward`` is one clear line before any work.
"""

from __future__ import annotations

import socket
from typing import Any

from agents.errors import ConfigError

__all__ = ["parse_udp", "resolve_udp"]


def parse_udp(uri: str) -> tuple[str, int]:
    """``udp:HOST:PORT`` -> (host, port); ConfigError naming the URI otherwise."""
    body = uri[len("udp:"):]
    host, sep, port_text = body.rpartition(":")
    if not sep or not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ConfigError(f"bad UDP URI {uri!r} (want udp:HOST:PORT, PORT 0..65535)")
    return host, int(port_text)


def resolve_udp(uri: str, option: str, family: int = socket.AF_UNSPEC) -> tuple[int, Any]:
    """``(address family, socket address)`` of a destination ``udp:HOST:PORT``: checked by
    :func:`parse_udp`, a port 1..65535, the host (a name, IPv4, or IPv6 with or without
    brackets) resolved now, so that a mistake is one line before any work.

    Raises
    ------
    ConfigError
        Naming ``option`` (the command-line flag) and the URI.
    """
    if not uri.startswith("udp:"):
        raise ConfigError(f"{option} must be udp:HOST:PORT, got {uri!r}")
    try:
        host, port = parse_udp(uri)
    except ConfigError as exc:
        raise ConfigError(f"{option}: {exc}") from None
    if port == 0:
        raise ConfigError(f"{option} {uri}: port must be 1..65535 for a destination, got 0")
    host = host.removeprefix("[").removesuffix("]")
    try:
        found = socket.getaddrinfo(host, port, family, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        reason = exc.strerror if isinstance(exc, socket.gaierror) else str(exc)
        raise ConfigError(f"{option} {uri}: cannot resolve host {host!r} ({reason})") from None
    af, _, _, _, address = found[0]
    return int(af), address
