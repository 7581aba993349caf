"""Property tests of the attacker's frame surgery (attacks.mavframe) vs pymavlink, Verifier."""

from __future__ import annotations

import hashlib
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from attacks import mavframe
from bridge.framing import frame_signed, split_frames
from bridge.signing import Signer, Verdict, Verifier, signing_timestamp

KEY = hashlib.sha256(b"frames").digest()
floats32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
fields_st = st.tuples(st.integers(0, 2**32 - 1), floats32, floats32, floats32, floats32,
                      floats32, floats32)


def genuine(sysid: int, seq: int, fields: tuple, signed: bool) -> bytes:
    mav = mavlink.MAVLink(None, sysid, 1)
    mav.seq = seq
    raw = mavlink.MAVLink_local_position_ned_message(*fields).pack(mav)
    return Signer(KEY).sign(raw, 10**9) if signed else raw


def decoded(frame: bytes) -> tuple:
    (msg,) = mavlink.MAVLink(None, 255, 1).parse_buffer(frame)
    assert msg.get_type() == "LOCAL_POSITION_NED", msg
    return (msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz), msg


@settings(max_examples=200, deadline=None)
@given(sysid=st.integers(1, 255), seq=st.integers(0, 255), old=fields_st, new=fields_st,
       signed=st.booleans(), keyed=st.booleans())
def test_replace_lpn_is_a_valid_frame_with_the_new_fields(sysid: int, seq: int, old: tuple,
                                                          new: tuple, signed: bool,
                                                          keyed: bool) -> None:
    frame = genuine(sysid, seq, old, signed)
    assert mavframe.lpn_fields(frame) == list(decoded(frame)[0])
    key = mavframe.SigningKey(KEY) if keyed else None
    out = mavframe.replace_lpn(frame, list(new), key=key)
    values, msg = decoded(out)  # CRC right, payload trimmed correctly
    assert values == tuple(float(np.float32(v)) if i else v for i, v in enumerate(new))
    assert (msg.get_srcSystem(), msg.get_seq()) == (sysid, seq)
    assert frame_signed(out) == signed
    if signed:
        verdict = Verifier(KEY).verify(out, 10**9)
        # Compare the payload bytes, not the floats: 0.0 == -0.0 but their bytes differ.
        same = struct.pack("<I6f", *new) == struct.pack("<I6f", *(mavframe.lpn_fields(frame) or []))
        assert verdict == (Verdict.OK if keyed or same else Verdict.BAD_SIGNATURE)
        assert signing_timestamp(out) == signing_timestamp(frame)


@given(st.lists(st.tuples(st.integers(1, 255), fields_st, st.booleans()), min_size=1,
                max_size=5))
def test_split_frames_recovers_concatenated_frames(parts: list) -> None:
    frames = [genuine(s, 0, f, signed) for s, f, signed in parts]
    assert split_frames(b"".join(frames), v1=True) == frames
