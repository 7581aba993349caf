"""Sans-IO MAVLink 2 link of one agent: bytes and time in, messages and bytes out.

A :class:`Link` owns one pymavlink ``MAVLink`` object (our dialect) for the
agent's ``(sysid, compid)``, its outgoing sequence number, an optional
:class:`~bridge.signing.Signer` and :class:`~bridge.signing.Verifier`, and a
:class:`~bridge.codec.FrameScanner`. It opens no socket and reads no clock.

* :meth:`Link.encode` packs one message into one frame and advances ``seq``
  (pymavlink's ``pack()`` does not).
* :meth:`Link.receive` accepts any chunking or concatenation of frames
  (datagrams, stream pieces), checks CRC, sender and signature, and NEVER
  raises: every frame or piece of junk is counted in exactly one counter of
  :class:`FrameCounters` (``received == accepted + rejections``).

Check order on receive: framing -> CRC (``bad_crc``; unknown ids and junk are
``malformed``) -> own sysid (``own_sysid``, ignored) -> signing when enabled
(``unsigned``, ``bad_signature``, ``stale_timestamp``; the signature is
verified before the stream timestamp is touched) -> decode (``malformed``).
With signing disabled signed frames are accepted without checking them
(``ReceivedMessage.signed`` is then False).

:func:`reencode` rebuilds a modified frame for attack stages: a keyed attacker
re-signs it, a keyless one can fix the CRC but keeps the old signature block,
which the receiver then rejects as ``bad_signature``.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any, NamedTuple

from agents.config import SigningConfig
from agents.errors import CodecError
from bridge import codec
from bridge.framing import (
    DECODERS,
    VIEW_DECODERS,
    crc16,
    pack_header,
    whole_frame,
)
from bridge.payload import MessageView
from bridge.signing import (
    Signer,
    TimestampSource,
    Verdict,
    Verifier,
    attach_signature,
    compute_signature,
    sign_frame,
    signature_fields,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameCounters:
    """Snapshot of a link's receive counters.

    ``received`` counts every frame and every run of junk bytes handed to
    :meth:`Link.receive`; each lands in exactly one of the other counters.
    """

    received: int = 0
    accepted: int = 0
    bad_crc: int = 0
    bad_signature: int = 0
    stale_timestamp: int = 0
    unsigned: int = 0
    malformed: int = 0
    own_sysid: int = 0

    @property
    def rejected(self) -> int:
        """Frames refused by a check (SPEC ``frames.rejected``): CRC, signature, timestamp."""
        return self.bad_crc + self.bad_signature + self.stale_timestamp + self.unsigned

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ReceivedMessage(NamedTuple):
    """One accepted message: the decoded object, its exact frame bytes and sender."""

    msg: Any
    raw: bytes
    sysid: int
    compid: int
    signed: bool
    """True when the signature was verified (signing enabled and the frame passed)."""


# slots of Link._c, in FrameCounters field order
(_RECEIVED, _ACCEPTED, _BAD_CRC, _BAD_SIGNATURE, _STALE, _UNSIGNED, _MALFORMED, _OWN) = range(8)
_VERDICT_COUNTER = {
    Verdict.UNSIGNED: _UNSIGNED,
    Verdict.BAD_SIGNATURE: _BAD_SIGNATURE,
    Verdict.STALE_TIMESTAMP: _STALE,
}
_VALID = codec.FrameStatus.VALID
_BAD = codec.FrameStatus.BAD_CRC
_new_tuple = tuple.__new__
_CRC = struct.Struct("<H")
_SIGN_HEAD = struct.Struct("<BQ")
_IFLAG_SIGNED = codec.IFLAG_SIGNED
_BYTE = [bytes((i,)) for i in range(256)]


def _framed(payload: bytes, crc_extra: int, seq: int, sysid: int, compid: int, msgid: int,
            signature: tuple[int, int, bytes] | None) -> bytes:
    """The MAVLink 2 frame of ``payload`` (its trailing zeros stripped), signed when
    ``signature`` = ``(link_id, timestamp, key)`` is given."""
    body = payload.rstrip(b"\0") or payload[:1]
    buf = pack_header(len(body), 0 if signature is None else _IFLAG_SIGNED, seq, sysid,
                      compid, msgid) + body
    buf += _CRC.pack(crc16(buf[1:] + _BYTE[crc_extra]))
    if signature is not None:
        link_id, timestamp, key = signature
        buf += _SIGN_HEAD.pack(link_id, timestamp)[:7]
        buf += compute_signature(key, buf)
    return buf


class Link:
    """The MAVLink endpoint of one agent (sans-IO).

    Parameters
    ----------
    sysid, compid
        The agent's MAVLink system and component id.
    signing
        Sign every outgoing frame and require valid signatures on every
        incoming one when given and ``enabled``.
    timestamp_source, now_ts
        Signing timestamp sources (``t_ns -> timestamp``) for sending and for
        the receiver's new-stream window; default
        :class:`~bridge.signing.ScenarioTimestamp`.
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        *,
        signing: SigningConfig | None = None,
        timestamp_source: TimestampSource | None = None,
        now_ts: TimestampSource | None = None,
    ) -> None:
        self.sysid = sysid
        self.compid = compid
        self._mav = codec.new_encoder(sysid, compid)
        self._seq = 0
        self._scanner = codec.FrameScanner()
        self._c = [0] * 8
        self.sent = 0
        self.signer: Signer | None = None
        self.verifier: Verifier | None = None
        if signing is not None and signing.enabled:
            self.signer = Signer(signing.key, signing.link_id, timestamp_source)
            self.verifier = Verifier(signing.key, now_ts or timestamp_source)
            s = self._mav.signing
            s.secret_key = self.signer.key
            s.link_id = self.signer.link_id
            s.sign_outgoing = True

    @property
    def seq(self) -> int:
        """Sequence number the next frame will carry."""
        return self._seq

    @property
    def pending(self) -> int:
        """Bytes kept as the start of a frame not complete yet (counted once the
        next :meth:`receive` or :meth:`flush` decides what they are)."""
        return self._scanner.pending

    @property
    def counters(self) -> FrameCounters:
        """Frozen snapshot of the receive counters."""
        return FrameCounters(*self._c)

    # ----------------------------------------------------------------- send

    def encode(self, msg: Any, t_ns: int) -> bytes:
        """One frame for ``msg`` sent at scenario time ``t_ns`` (signed when enabled).

        The payload is packed by the message's own generated ``pack`` (pymavlink's
        struct and checks); the frame around it by :meth:`_frame`, which builds the
        same bytes as pymavlink's ``MAVLink_message._pack`` in fewer steps (that one
        trims trailing zeros in a Python loop and builds a header object and a CRC
        object per frame). The message object is not updated with the frame
        (``_msgbuf``, ``_header``, ``_crc`` stay as constructed). A
        :class:`bridge.codec.Packed` (payload packed already) gives the same frame as
        its message.

        Raises
        ------
        CodecError
            If a field does not fit its wire type.
        """
        if type(msg) is codec.Packed:  # packed already (codec.state_packed ...): frame it
            return self.encode_payload(msg.msgid, msg.crc_extra, msg.payload, t_ns)
        mav = self._mav
        mav.seq = self._seq
        if self.signer is not None:
            mav.signing.timestamp = self.signer.next_timestamp(t_ns)
        try:
            self._msgid = msg._header.msgId
            msg._pack = self._frame  # the instance attribute shadows MAVLink_message._pack
            try:
                raw = msg.pack(mav)
            finally:
                del msg._pack
        except (struct.error, TypeError, ValueError, OverflowError, AttributeError) as exc:
            raise CodecError(f"cannot encode {getattr(msg, 'msgname', msg)!r}: {exc}") from exc
        self._seq = (self._seq + 1) & 0xFF
        self.sent += 1
        return raw

    def encode_payload(self, msgid: int, crc_extra: int, payload: bytes, t_ns: int) -> bytes:
        """:meth:`encode` of a message packed already (``payload``, before MAVLink 2 trims
        its trailing zeros; :class:`bridge.codec.Packed`): the same frame, seq and
        signing timestamp, built from the link's own state in one step (no pymavlink
        object is touched: :meth:`encode` sets the one it packs with each time)."""
        seq = self._seq
        signer = self.signer
        buf = _framed(payload, crc_extra, seq, self.sysid, self.compid, msgid,
                      None if signer is None
                      else (signer.link_id, signer.next_timestamp(t_ns), signer.key))
        self._seq = (seq + 1) & 0xFF
        self.sent += 1
        return buf

    def _frame(self, mav: Any, crc_extra: int, payload: bytes,
               force_mavlink1: bool = False) -> bytes:
        """``MAVLink_message._pack`` of the message being encoded (id ``self._msgid``):
        the MAVLink 2 frame of ``payload`` for ``mav``'s seq, ids and signing state."""
        if force_mavlink1:
            raise ValueError("Link encodes MAVLink 2 frames only")
        signing = mav.signing
        sign = signing.sign_outgoing
        buf = _framed(payload, crc_extra, mav.seq, mav.srcSystem, mav.srcComponent,
                      self._msgid,
                      (signing.link_id, signing.timestamp, signing.secret_key) if sign else None)
        if sign:
            signing.timestamp += 1
        return buf

    # -------------------------------------------------------------- receive

    def receive(self, data: bytes, t_ns: int, unit: bool = False) -> list[ReceivedMessage]:
        """Messages accepted from ``data`` (any chunk of the incoming byte stream; ``unit``:
        a whole unit of a datagram, as :meth:`receive_views` says).

        Never raises; rejected frames and junk are counted (:attr:`counters`).
        A chunk that is exactly one valid frame (how the runtime and replay
        deliver frames) skips the scanner: :func:`bridge.framing.whole_frame`
        says so, with the scanner's verdict for it.
        """
        return self._receive(data, t_ns, DECODERS, unit)

    def receive_views(self, data: bytes, t_ns: int,
                      decoders: Mapping[int, Any] = VIEW_DECODERS,
                      unit: bool = False) -> list[ReceivedMessage]:
        """:meth:`receive` whose messages are :data:`bridge.framing.VIEW_DECODERS` views.

        The same checks, counters, signing verdicts and stream timestamps as
        :meth:`receive` (one code path, only the decoder table differs); the ``msg`` of
        each item is a :class:`bridge.payload.MessageView` (fields only) where its class
        allows, else the full message. For readers of fields (replay's
        ``InputAssembler``), which get the same values either way. ``decoders`` may be
        a table of the same decoders memoised (replay shares one per tick between the
        agents it replays); the message objects are then shared and must not be changed.

        ``unit``: ``data`` is a whole unit of its own, one frame or run of junk of a datagram
        (what an agent takes from UDP or a Zenoh sample, split at its frames): a frame it
        leaves incomplete is junk, counted ``malformed`` now, not the start of the next
        unit's frame (a stranger's truncated frame would otherwise take the next sender's
        first bytes and lose its frame).
        """
        return self._receive(data, t_ns, decoders, unit)

    def receive_with(self, decoders: Mapping[int, Any], unit: bool = False
                     ) -> Callable[[bytes, int], list[ReceivedMessage]]:
        """``receive_views`` with the decoder table ``decoders`` (and ``unit``) bound: a
        callable ``(data, t_ns)`` without the extra Python call per frame (replay's hot
        loop)."""
        return partial(self._receive, decoders=decoders, unit=unit)

    def _receive(self, data: bytes, t_ns: int, decoders: Mapping[int, Any],
                 unit: bool = False) -> list[ReceivedMessage]:
        try:
            msgid = whole_frame(data) if type(data) is bytes and not self._scanner.partial else -1
            if msgid >= 0:
                items = []
            else:
                items = self._scanner.feed(data)
                if unit and self._scanner.partial:
                    items += self._scanner.flush()
        except Exception:  # defensive: the scanner is not expected to raise
            log.exception("frame scanner failed; %d bytes dropped", len(data))
            self._scanner = codec.FrameScanner()
            self._c[_RECEIVED] += 1
            self._c[_MALFORMED] += 1
            return []
        if msgid >= 0:
            return self._accept(data, msgid, t_ns, decoders)
        return self._handle(items, t_ns, decoders)

    def flush(self, t_ns: int) -> list[ReceivedMessage]:
        """End of stream: an incomplete frame kept is counted as malformed."""
        return self._handle(self._scanner.flush(), t_ns)

    def _handle(self, items: list[codec.Scanned], t_ns: int,
                decoders: Mapping[int, Any] = DECODERS) -> list[ReceivedMessage]:
        c = self._c
        out: list[ReceivedMessage] = []
        for it in items:
            status = it.status
            if status is _VALID:
                out += self._accept(it.raw, it.msgid, t_ns, decoders)
                continue
            c[_RECEIVED] += 1
            if status is _BAD:
                c[_BAD_CRC] += 1
            else:
                c[_MALFORMED] += 1
            log.debug("rejected %s (%d bytes)", status.name, len(it.raw))
        return out

    def accept_whole(self, data: bytes, msgid: int, t_ns: int) -> bool | None:
        """:meth:`receive`'s checks and counters for ``data`` that is one whole frame of
        ``msgid``, without decoding it: True accepted, False rejected (counted).

        For the messages whose decode cannot fail (a fixed payload layout: the receive
        path of :func:`bridge.codec.state_from_frame`, ``report_from_frame``), so an
        accepted frame counts as :meth:`receive` counts it. None, nothing counted, when
        ``data`` is not exactly one CRC-valid frame of ``msgid`` (or the scanner holds
        the start of a frame): then :meth:`receive` it, the scanner decides.
        """
        if type(data) is not bytes or self._scanner.partial or whole_frame(data) != msgid:
            return None
        if self._checked(data, t_ns) is None:
            return False
        self._c[_ACCEPTED] += 1
        return True

    def _checked(self, raw: bytes, t_ns: int) -> bool | None:
        """Own-sysid and signing checks of one CRC-valid frame, counted in ``received``
        and, when refused, in its counter: None refused, else whether it was signed
        (verified)."""
        c = self._c
        c[_RECEIVED] += 1
        sysid = raw[5]
        if sysid == self.sysid:
            c[_OWN] += 1
            return None
        verifier = self.verifier
        if verifier is not None:
            verdict = verifier.verify(raw, t_ns)
            if verdict:
                c[_VERDICT_COUNTER[verdict]] += 1
                log.debug("rejected %s from sysid %d", verdict.name, sysid)
                return None
            return True
        return False

    def _accept(self, raw: bytes, msgid: int, t_ns: int,
                decoders: Mapping[int, Any] = DECODERS) -> list[ReceivedMessage]:
        """Own-sysid, signing and decode checks of one CRC-valid frame; counts it once.

        Never raises (an exception of the verifier is not expected; one of the
        decoder is a frame with nonsense fields: ``malformed``).
        """
        signed = self._checked(raw, t_ns)
        if signed is None:
            return []
        c = self._c
        sysid = raw[5]
        compid = raw[6]
        try:
            msg = decoders[msgid](raw, raw[1], raw[2], raw[4], sysid, compid)
        except Exception as exc:  # nonsense fields in a CRC-valid frame
            c[_MALFORMED] += 1
            log.debug("undecodable msgid %d: %s", msgid, exc)
            return []
        if signed and not isinstance(msg, MessageView):
            msg._signed = True  # the decoder leaves it False (a view has no such flag)
        c[_ACCEPTED] += 1
        # ReceivedMessage(msg, raw, sysid, compid, signed), without the generated __new__
        return [_new_tuple(ReceivedMessage, (msg, raw, sysid, compid, signed))]


# ------------------------------------------------------------ frame rework


def reencode(
    frame: bytes,
    modify: Callable[[Any], Any] | None = None,
    *,
    signer: Signer | None = None,
    t_ns: int = 0,
    keep_timestamp: bool = True,
    fix_crc: bool = True,
) -> bytes:
    """Rebuild one frame after changing its message (for attack stages).

    The header (seq, sysid, compid, msgid) is kept. ``modify(msg)`` changes
    the decoded message in place or returns a replacement message (of any
    type; the frame then carries the replacement's msgid).

    Parameters
    ----------
    frame
        One complete, CRC-valid frame (signed or not).
    signer
        A keyed attacker: the result is correctly signed. With
        ``keep_timestamp`` (default) and a signed input the original link id
        and timestamp are reused (the forged frame takes the genuine one's
        place in the stream); otherwise ``signer.next_timestamp(t_ns)``.
    keep_timestamp
        See ``signer``.
    fix_crc
        False leaves the original CRC bytes in place (a careless attacker:
        the receiver counts ``bad_crc`` when the payload changed).

    Without a signer a signed input keeps its original signature block (the
    attacker cannot sign), so the receiver counts ``bad_signature``.

    Raises
    ------
    CodecError
        If ``frame`` is not one valid frame or the modified message cannot be packed.
    """
    frame = bytes(frame)
    msg = codec.decode_frame(frame)
    if modify is not None:
        replaced = modify(msg)
        if replaced is not None:
            msg = replaced
    mav = codec.new_encoder(frame[5], frame[6])
    mav.seq = frame[4]
    try:
        unsigned = bytes(msg.pack(mav))
    except (struct.error, TypeError, ValueError, OverflowError, AttributeError) as exc:
        raise CodecError(f"cannot re-encode modified message: {exc}") from exc
    was_signed = bool(frame[2] & codec.IFLAG_SIGNED)
    if signer is not None:
        if keep_timestamp and was_signed:
            out = sign_frame(unsigned, signer.key, *signature_fields(frame))
        else:
            out = signer.sign(unsigned, t_ns)
    elif was_signed:  # the original block, now wrong: the attacker cannot sign
        out = attach_signature(unsigned, *signature_fields(frame), frame[-6:])
    else:
        out = unsigned
    if not fix_crc:
        plen = out[1]
        crc_at = codec.HEADER_LEN + plen
        old_crc_at = codec.HEADER_LEN + frame[1]
        out = (
            out[:crc_at]
            + frame[old_crc_at : old_crc_at + codec.CRC_LEN]
            + out[crc_at + codec.CRC_LEN :]
        )
    return out
