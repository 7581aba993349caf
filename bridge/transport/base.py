"""The one transport interface of mavguard.

A transport moves whole frames (bytes objects) between one agent and every
other agent of the run: ``send`` broadcasts one frame, ``recv`` returns
everything queued, waiting up to ``timeout_s`` for the first frame
(``timeout_s = 0`` never blocks). ``recv(timeout_s, want=n)`` is a hint that
the caller waits for ``n`` messages (the lockstep barrier: one per silent
sender): a transport may then wake its caller once instead of per message
(Zenoh does; UDP and memory return at the first one). Frames of one sender arrive in the order
sent; a transport never delivers an agent its own frames. Transports are
context managers and ``close`` is idempotent; ``send`` or ``recv`` after
``close`` raise :class:`~agents.errors.TransportError`.
"""

from __future__ import annotations

from types import TracebackType
from typing import Protocol, Self, runtime_checkable


@runtime_checkable
class Transport(Protocol):
    """``send`` / ``recv`` / ``close`` and a context manager (see the module docstring)."""

    def send(self, data: bytes) -> None: ...

    def recv(self, timeout_s: float, want: int = 1) -> list[bytes]: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class TransportBase:
    """Context manager and counters shared by the implementations."""

    def __init__(self) -> None:
        self.closed = False
        self.frames_sent = 0
        self.frames_received = 0

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
