"""The payload side of a MAVLink message: field views and packers, no frame header.

:class:`MessageView` is the field tuple :data:`bridge.framing.VIEW_DECODERS` decodes a
message into (readable by name, as the pymavlink message's attributes);
:func:`payload_packer` packs a message's fields into its payload without building the
message (the frames an agent sends every tick). The frame around a payload, its header,
CRC and signature, is :mod:`bridge.framing`'s.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import Any

__all__ = ["MessageView", "payload_packer", "plain_template", "view_class"]


class MessageView(tuple[Any, ...]):
    """Base of the field views of :data:`VIEW_DECODERS`: a tuple of the message's fields
    (constructor order) read by name like the pymavlink message's attributes."""

    __slots__ = ()
    id: int = -1
    msgname: str = ""
    _type: str = ""

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return self.id


def view_class(cls: Any, names: tuple[str, ...]) -> type[MessageView] | None:
    """The :class:`MessageView` subclass of message class ``cls`` (fields ``names``); None
    when a field name is one of the view's own attributes (the full message is built)."""
    if any(n in _VIEW_OWN for n in names):  # (tuple's count and index may be shadowed)
        return None
    body: dict[str, Any] = {n: property(itemgetter(i)) for i, n in enumerate(names)}
    body.update(__slots__=(), id=int(cls.id), msgname=cls.msgname, _type=cls.msgname,
                _fieldnames=list(cls.fieldnames))
    return type(f"{cls.__name__}_view", (MessageView,), body)


_VIEW_OWN = frozenset({"id", "msgname", "_type", "_fieldnames", "get_type", "get_msgId"})


def plain_template(cls: Any, names: tuple[str, ...],
                    zero_args: Sequence[Any]) -> dict[str, Any] | None:
    """The instance ``__dict__`` of ``cls`` without its fields, when its constructor only
    stores each argument under its field name (in ``names`` order) next to fixed
    attributes; None otherwise (char-array messages decode their text: those run the
    constructor). Checked by building one instance from distinct sentinels."""
    try:
        sentinels = [object() for _ in names]
        probe = cls(*sentinels).__dict__
        proto = cls(*zero_args).__dict__
    except Exception:
        return None
    if list(probe) != list(proto) or any(probe.get(n, None) is not v
                                         for n, v in zip(names, sentinels, strict=True)):
        return None
    fixed = [k for k in proto if k not in names]
    if any(k not in _REPLACED and probe[k] != proto[k] for k in fixed):
        return None
    return dict(proto)


_REPLACED = frozenset({"_header", "_msgbuf", "_payload", "_crc"})
"""Instance attributes every decode sets anew."""


def payload_packer(cls: Any) -> Callable[..., bytes]:
    """``pack(*fields)``: the payload ``cls(*fields).pack`` packs, without the message.

    ``fields`` in the constructor's order (``cls.fieldnames``), arrays as sequences of their
    full length; the bytes are what the generated ``pack`` hands to ``_pack`` (wire order,
    ``cls.unpacker``), before MAVLink 2 trims trailing zeros. For the messages an agent
    sends every tick (:func:`bridge.codec.state_packed`, :func:`bridge.codec.monitor_packed`).
    """
    pack = cls.unpacker.pack
    orders = list(cls.orders)
    lengths = list(cls.array_lengths)  # wire order
    if orders == list(range(len(orders))) and not any(lengths):
        return pack
    wire_of = sorted(range(len(orders)), key=orders.__getitem__)  # wire slot -> field
    arrays = [lengths[orders[f]] > 0 for f in wire_of]

    def packer(*fields: Any) -> bytes:
        flat: list[Any] = []
        for f, is_array in zip(wire_of, arrays, strict=True):
            if is_array:
                flat.extend(fields[f])
            else:
                flat.append(fields[f])
        return pack(*flat)

    return packer
