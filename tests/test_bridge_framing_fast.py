"""bridge.framing fast paths: our decoders equal pymavlink's parser for every message of
the dialect; whole_frame agrees with the scanner."""

from __future__ import annotations

import random

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import codec
from bridge.dialect import mavguard as dialect
from bridge.framing import decode_payload, frame_crc, pack_header, scan, whole_frame
from bridge.link import Link


def _frame(msgid: int, payload: bytes, *, seq: int = 7, sysid: int = 3, compid: int = 1) -> bytes:
    payload = payload.rstrip(b"\0")  # MAVLink 2 strips trailing zero bytes
    head = pack_header(len(payload), 0, seq, sysid, compid, msgid)
    body = head + payload
    return body + frame_crc(body, codec.crc_extra(msgid) or 0).to_bytes(2, "little")


def _fields(msg: object) -> dict[str, str]:
    """Everything of a decoded message, comparable (repr: NaN equals NaN, list is not tuple)."""
    out = {}
    for k, v in vars(msg).items():
        out[k] = repr(vars(v)) if k == "_header" else f"{type(v).__name__}:{v!r}"
    return out


def test_every_message_decodes_exactly_as_pymavlink_does() -> None:
    rnd = random.Random(5)
    for msgid, cls in sorted(dialect.mavlink_map.items()):
        size = cls.unpacker.size
        for trial in range(6):
            n = size if trial == 0 else rnd.randrange(0, size + 1)
            payload = bytes(rnd.randrange(256) for _ in range(n))
            raw = _frame(msgid, payload, seq=trial)
            assert whole_frame(raw) == msgid
            ours = decode_payload(raw, raw[1], raw[2], raw[4], raw[5], raw[6], msgid)
            theirs = dialect.MAVLink(None).decode(bytearray(raw))
            a, b = _fields(ours), _fields(theirs)
            # pymavlink's _payload is a slice that starts inside the header (its quirk);
            # ours is the payload as on the wire
            assert a.pop("_payload") == f"bytes:{raw[10 : 10 + raw[1]]!r}"
            b.pop("_payload")
            assert list(a) == list(b) and a == b, cls.msgname


def test_signed_frames_keep_the_link_id_and_stay_unverified() -> None:
    key = bytes(range(32))
    from bridge.signing import sign_frame

    raw = sign_frame(Link(2).encode(codec.tick_message(9), 0), key, 7, 1000)
    msg = decode_payload(raw, raw[1], raw[2], raw[4], raw[5], raw[6], whole_frame(raw))
    assert msg.tick == 9 and msg.get_link_id() == 7 and msg.get_signed() is False
    assert msg.get_header().incompat_flags == 1 and msg.get_crc() == raw[-15] | raw[-14] << 8


def _genuine() -> list[bytes]:
    link = Link(2)
    msgs = [
        codec.state_message(np.array([1.0, -2.0, 3.5, 0.0]), 2, 4, 50),
        codec.monitor_message(4, "isolated", 3, True, [(1, 0.5, 9.0), (3, 12.0, 9.0)]),
        codec.accusation_message(4, 2, 3, "node"),
        codec.tick_message(4),
        *codec.statustext_messages("an alert"),
    ]
    return [link.encode(m, 0) for m in msgs]


@settings(max_examples=400, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 4),
            st.integers(0, 300),
            st.integers(0, 255),
            st.sampled_from(["keep", "flip", "cut", "extend", "join"]),
        ),
        min_size=1,
        max_size=3,
    ),
    st.binary(max_size=20),
)
def test_whole_frame_agrees_with_the_scanner(edits, junk) -> None:
    frames = _genuine()
    data = b""
    for which, at, value, how in edits:
        f = bytearray(frames[which])
        if how == "flip":
            f[at % len(f)] ^= value or 1
        elif how == "cut":
            del f[at % len(f) :]
        elif how == "extend":
            f += junk
        elif how == "join":
            f += frames[(which + 1) % len(frames)]
        data += bytes(f)
    items, used = scan(data, final=False)
    one_valid = (
        used == len(data)
        and len(items) == 1
        and items[0].status == codec.FrameStatus.VALID
        and items[0].raw == data
    )
    got = whole_frame(data)
    assert (got >= 0) == one_valid
    if one_valid:
        assert got == items[0].msgid
