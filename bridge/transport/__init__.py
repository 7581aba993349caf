"""Transports: one small :class:`Transport` interface, UDP, Zenoh and in-memory.

``bridge.transport.udp.UdpTransport`` (one socket per agent, sends every frame
to every peer), ``bridge.transport.zenoh.ZenohTransport`` (one Zenoh session
per agent, key expressions from :func:`bridge.transport.zenoh.keyexpr`) and
``bridge.transport.memory.MemoryHub`` (unit tests). The implementations are
imported from their modules so that ``import bridge.transport`` stays cheap.
"""

from bridge.transport.base import Transport, TransportBase

__all__ = ["Transport", "TransportBase"]
