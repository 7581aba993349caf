"""The one error root of mavguard and its few subclasses.

Every error the project raises on purpose derives from :class:`MavguardError`;
the subclasses also derive from the closest built-in so callers that only know
Python's exceptions still catch them.
"""

from __future__ import annotations


class MavguardError(Exception):
    """Root of every error mavguard raises on purpose."""


class ConfigError(MavguardError, ValueError):
    """A scenario, attack spec or command-line value is wrong (exit status 2)."""


class DesignError(MavguardError):
    """The design is infeasible: unstable gains, no UIO, a removal that disconnects."""


class CodecError(MavguardError):
    """A MAVLink frame could not be built (bad field, unknown message)."""


class TransportError(MavguardError, OSError):
    """A transport could not be opened or used."""
