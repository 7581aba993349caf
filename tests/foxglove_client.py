"""A minimal Foxglove WebSocket client (``websockets``, subprotocol ``foxglove.sdk.v1``)
for the Foxglove tests: advertise, subscribe, decode binary message frames."""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 1
_MESSAGE_HEAD = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)


def connect(url: str, timeout_s: float = 10.0) -> Any:
    """A connected client, retrying until the server listens (bounded)."""
    from websockets.sync.client import connect as ws_connect

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return ws_connect(url, subprotocols=[SUBPROTOCOL], open_timeout=2.0)  # type: ignore[list-item]
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def advertised(ws: Any, want: Iterable[str], timeout_s: float = 5.0) -> dict[str, dict[str, Any]]:
    """Channels by topic once every topic of ``want`` is advertised."""
    want = set(want)
    channels: dict[str, dict[str, Any]] = {}
    deadline = time.monotonic() + timeout_s
    while not want <= set(channels):
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"not advertised: {sorted(want - set(channels))}")
        msg = ws.recv(timeout=left)
        if isinstance(msg, str):
            body = json.loads(msg)
            if body.get("op") == "advertise":
                for ch in body["channels"]:
                    channels[ch["topic"]] = ch
    return channels


def subscribe(ws: Any, channels: dict[str, dict[str, Any]],
              topics: Iterable[str]) -> dict[int, str]:
    """Subscribe to ``topics``; subscription id -> topic."""
    subs = {k: t for k, t in enumerate(topics, start=1)}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": k, "channelId": channels[t]["id"]} for k, t in subs.items()]}))
    return subs


def collect(ws: Any, subs: dict[int, str], done: Callable[[dict[str, list[Any]]], bool],
            timeout_s: float, poke: Callable[[], None] | None = None) -> dict[str, list[Any]]:
    """Decoded JSON messages by topic until ``done(messages)`` or the timeout; ``poke`` is
    called between receives (to keep feeding a server)."""
    got: dict[str, list[Any]] = {t: [] for t in subs.values()}
    deadline = time.monotonic() + timeout_s
    while not done(got) and time.monotonic() < deadline:
        if poke is not None:
            poke()
        try:
            msg = ws.recv(timeout=0.05 if poke is not None else deadline - time.monotonic())
        except TimeoutError:
            continue
        if isinstance(msg, bytes) and msg[0] == OP_MESSAGE_DATA:
            _, sub, log_ns = _MESSAGE_HEAD.unpack_from(msg)
            got[subs[sub]].append((log_ns, json.loads(msg[_MESSAGE_HEAD.size:])))
    return got
