"""Zenoh session configurations for deployments over several machines: endpoints, TLS, auth.

A deployment is one Zenoh router per machine, the routers linked to each other
(``connect``), and the agents' sessions (peers or clients) connected to the router
of their machine. Two access controls, both Zenoh's own and both optional:

TLS (:class:`Tls`)
    Mutual TLS: every node holds a certificate and key signed by the deployment's
    CA and trusts only that CA (``transport/link/tls``: ``root_ca_certificate``,
    ``listen_certificate``/``listen_private_key``, ``connect_certificate``/
    ``connect_private_key`` with the same pair, ``enable_mtls = true``). A node
    whose certificate the CA did not sign, or that trusts another CA, cannot open a
    link. Endpoints are ``tls/HOST:PORT`` (or ``quic/``); a plain ``tcp/`` endpoint
    next to TLS is refused, it would bypass it. The server name is verified
    (zenoh's ``verify_name_on_connect``): a router's certificate must name the host
    (DNS name or IP address in subjectAltName) that the others connect to.
User/password (:class:`UserPassword`)
    ``transport/auth/usrpwd``: ``user``/``password`` is what a node presents on the
    links it opens or accepts, ``dictionary_file`` (``credentials``) the ``user:password``
    lines it accepts from the other side. Measured with zenoh 1.10.2: once a node has
    any usrpwd setting, every link it accepts must authenticate; a listening node with
    a user but no dictionary refuses every incoming link (so it is refused here);
    a node without usrpwd settings refuses a node that presents credentials. Hence
    every router of an authenticated deployment has ``credentials`` and its own
    ``user``/``password`` (for its links to the other routers), and every client or
    peer has a ``user``/``password`` (a listening peer the ``credentials`` too).

API (the dict is the mavguard part of a zenoh JSON5 configuration, nested as zenoh's
``DEFAULT_CONFIG.json5``; passwords appear in it in clear, never print it)::

    conf = router_config(["tls/0.0.0.0:7447"], ["tls/other:7447"], tls=Tls(...),
                         auth=UserPassword("r1", "pw", credentials=Path("users.txt")))
    router = open_configured(conf)              # a zenoh.Session; close() it
    conf = client_config(["tls/router:7447"], tls=..., auth=UserPassword("u", "pw"))
    conf = client_config(["tcp/router:7447"], mode="peer", listen=["tcp/0.0.0.0:0"])
    zenoh_conf = to_zenoh(conf)                 # a zenoh.Config, to open yourself

:func:`to_zenoh` starts from :func:`bridge.transport.zenoh.zenoh_config` (mode,
endpoints, multicast scouting off, gossip on, no scouting delay) and adds the
``transport`` part. Every path and value is checked here, before zenoh sees it
(:class:`agents.errors.ConfigError` naming the bad argument), because zenoh's own
errors for a missing file or a refused handshake are a connect timeout at best.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from agents.errors import ConfigError

PROTOCOLS = ("tcp", "udp", "tls", "quic")
"""Endpoint protocols accepted (``proto/HOST:PORT``)."""
TLS_PROTOCOLS = ("tls", "quic")
"""Protocols that use the ``transport/link/tls`` settings."""


def check_endpoint(endpoint: str, option: str = "endpoint") -> str:
    """``endpoint`` if it looks like ``proto/HOST:PORT`` with a known protocol and a port
    0..65535; otherwise :class:`ConfigError` naming ``option`` (e.g. ``--listen``)."""
    proto, sep, address = endpoint.partition("/")
    if not sep or proto not in PROTOCOLS:
        raise ConfigError(f"{option} must look like tcp/HOST:PORT (protocol "
                          f"{', '.join(PROTOCOLS)}), got {endpoint!r}")
    host, colon, port = address.rpartition(":")
    if not colon or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"{option} {endpoint!r}: the port must be 0..65535")
    return endpoint


def _existing_file(path: Path, option: str) -> Path:
    if not path.is_file():
        raise ConfigError(f"{option} {str(path)!r}: no such file")
    return path


@dataclass(frozen=True)
class Tls:
    """Mutual TLS of one node: its certificate and private key (PEM) and the CA (PEM)
    it trusts and that signed every node's certificate."""

    cert: Path
    key: Path
    ca: Path

    def __post_init__(self) -> None:
        for path, option in ((self.cert, "--tls-cert"), (self.key, "--tls-key"),
                             (self.ca, "--tls-ca")):
            _existing_file(path, option)

    @classmethod
    def from_options(cls, cert: str | None, key: str | None, ca: str | None) -> Tls | None:
        """From the three command-line options: all or none (None: no TLS)."""
        given = {"--tls-cert": cert, "--tls-key": key, "--tls-ca": ca}
        if not any(given.values()):
            return None
        missing = [option for option, value in given.items() if not value]
        if missing:
            raise ConfigError(f"TLS needs --tls-cert, --tls-key and --tls-ca together; "
                              f"missing {', '.join(missing)}")
        return cls(Path(str(cert)), Path(str(key)), Path(str(ca)))

    def section(self) -> dict[str, Any]:
        """The ``transport/link/tls`` section."""
        cert, key = str(self.cert), str(self.key)
        return {"root_ca_certificate": str(self.ca), "enable_mtls": True,
                "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key,
                "verify_name_on_connect": True}


def read_credentials(path: Path) -> dict[str, str]:
    """The ``user:password`` lines of a credentials file (blank lines and ``#`` comments
    skipped); :class:`ConfigError` naming the line if one is malformed or none is there."""
    _existing_file(path, "--credentials")
    users: dict[str, str] = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, colon, password = line.partition(":")
        if not colon or not user or not password:
            raise ConfigError(f"--credentials {str(path)!r} line {number}: expected "
                              f"user:password")
        users[user] = password
    if not users:
        raise ConfigError(f"--credentials {str(path)!r}: no user:password line")
    return users


def read_password_file(path: Path) -> str:
    """The password in ``path``: its first line, without the line ending."""
    _existing_file(path, "--password-file")
    lines = path.read_text().splitlines()
    if not lines or not lines[0]:
        raise ConfigError(f"--password-file {str(path)!r}: the first line is empty")
    return lines[0]


@dataclass(frozen=True)
class UserPassword:
    """Zenoh user/password authentication of one node.

    ``user``/``password``: what the node presents (both or neither); ``credentials``:
    a file of the ``user:password`` lines it accepts (read and checked here)."""

    user: str | None = None
    password: str | None = field(default=None, repr=False)
    credentials: Path | None = None

    def __post_init__(self) -> None:
        if (self.user is None) != (self.password is None):
            raise ConfigError("--user and --password (or --password-file) go together")
        if self.user is not None and (not self.user or ":" in self.user
                                      or "\n" in self.user):
            raise ConfigError(f"--user must be non-empty, without ':' or newline: "
                              f"got {self.user!r}")
        if self.password is not None and (not self.password or "\n" in self.password):
            raise ConfigError("--password must be non-empty, without newline")
        if self.user is None and self.credentials is None:
            raise ConfigError("user/password authentication needs --user/--password "
                              "or --credentials")
        if self.credentials is not None:
            read_credentials(self.credentials)

    def section(self) -> dict[str, Any]:
        """The ``transport/auth/usrpwd`` section."""
        out: dict[str, Any] = {}
        if self.user is not None:
            out.update(user=self.user, password=self.password)
        if self.credentials is not None:
            out["dictionary_file"] = str(self.credentials)
        return out


def _check(mode: str, listen: Sequence[str], connect: Sequence[str], tls: Tls | None,
           auth: UserPassword | None) -> None:
    for option, endpoints in (("--listen", listen), ("--connect", connect)):
        for ep in endpoints:
            check_endpoint(ep, option)
            proto = ep.partition("/")[0]
            if tls is not None and proto not in TLS_PROTOCOLS:
                raise ConfigError(f"{option} {ep!r}: with TLS every endpoint must be "
                                  f"tls/HOST:PORT (a {proto}/ endpoint would bypass it)")
            if tls is None and proto in TLS_PROTOCOLS:
                raise ConfigError(f"{option} {ep!r} needs --tls-cert, --tls-key and "
                                  f"--tls-ca")
    if auth is not None and listen and auth.user is not None and auth.credentials is None:
        raise ConfigError(f"a {mode} that listens and has --user needs --credentials too "
                          "(zenoh refuses every incoming link of a node with a user and no "
                          "credentials to check)")


def _config(mode: str, listen: Sequence[str], connect: Sequence[str], tls: Tls | None,
            auth: UserPassword | None, connect_timeout_s: float | None) -> dict[str, Any]:
    _check(mode, listen, connect, tls, auth)
    conf: dict[str, Any] = {"mode": mode, "listen": {"endpoints": list(listen)},
                            "connect": {"endpoints": list(connect)}}
    if connect_timeout_s is not None:
        if not connect_timeout_s >= 0:
            raise ConfigError(f"connect timeout must be >= 0 s, got {connect_timeout_s:g}")
        conf["connect"]["timeout_ms"] = round(connect_timeout_s * 1000)
    transport: dict[str, Any] = {}
    if tls is not None:
        transport["link"] = {"tls": tls.section()}
    if auth is not None:
        transport["auth"] = {"usrpwd": auth.section()}
    if transport:
        conf["transport"] = transport
    return conf


def router_config(listen: Sequence[str], connect: Sequence[str] = (), *,
                  tls: Tls | None = None, auth: UserPassword | None = None) -> dict[str, Any]:
    """A router listening on ``listen`` and linked to the routers at ``connect``
    (zenoh retries those links in the background; a router opens without them)."""
    if not listen:
        raise ConfigError("a router needs at least one --listen endpoint")
    return _config("router", listen, connect, tls, auth, None)


def client_config(connect: Sequence[str], *, mode: str = "client",
                  listen: Sequence[str] = (), tls: Tls | None = None,
                  auth: UserPassword | None = None,
                  connect_timeout_s: float | None = None) -> dict[str, Any]:
    """A ``client`` (or ``peer``) session connected to the router(s) at ``connect``.

    ``connect_timeout_s``: how long opening waits for the links (zenoh's defaults:
    a client fails at once when none opens, a peer opens anyway and keeps trying)."""
    if mode not in ("client", "peer"):
        raise ConfigError(f"mode must be client or peer, got {mode!r}")
    if not connect:
        raise ConfigError(f"a {mode} needs at least one --connect endpoint")
    if mode == "client" and listen:
        raise ConfigError("a client does not listen")
    return _config(mode, listen, connect, tls, auth, connect_timeout_s)


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping):
            yield from _leaves(value, path + "/")
        else:
            yield path, value


def to_zenoh(conf: Mapping[str, Any]) -> zenoh.Config:
    """The :class:`zenoh.Config` of a :func:`router_config` / :func:`client_config` dict."""
    from bridge.transport.zenoh import zenoh_config

    base = zenoh_config(conf["mode"], conf["listen"]["endpoints"],
                        conf["connect"]["endpoints"])
    for path, value in _leaves(conf):
        if path not in ("mode", "listen/endpoints", "connect/endpoints"):
            base.insert_json5(path, json.dumps(value))
    return base


def open_configured(conf: Mapping[str, Any]) -> zenoh.Session:
    """Open a session with ``conf`` (:func:`to_zenoh`); errors as TransportError."""
    from bridge.transport.zenoh import open_session

    return open_session(to_zenoh(conf))
