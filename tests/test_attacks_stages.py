"""Attack stages on real MAVLink 2 frames (pymavlink-encoded; checked by pymavlink, Verifier).

Exact scenario times are passed in, so the window edges are tested to the
nanosecond; the loopback tests (test_attacks_loopback.py) run the same stages
through the proxy over real sockets.
"""

from __future__ import annotations

import hashlib
import math
import statistics
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agents.config import SigningConfig
from agents.errors import ConfigError
from attacks import build_stage, disturbance_for, parse_attack_table, registered_kinds
from attacks.spec import AttackSpec
from bridge.signing import Signer, Verdict, Verifier

AGENTS = (1, 2, 3, 4, 5, 6)
KEY = hashlib.sha256(b"mavguard-test-key").digest()
SIGNING = SigningConfig(enabled=True, key=KEY, link_id=0)
MS = 1_000_000  # ns per ms
PERIOD_NS = 20 * MS  # 50 Hz


def spec(**kw: Any) -> AttackSpec:
    return parse_attack_table(kw, agents=AGENTS, duration_s=100.0)


class Sender:
    """One genuine agent: its own pymavlink MAVLink object, optionally signing with our Signer."""

    def __init__(self, sysid: int, *, signed: bool = False) -> None:
        self.mav = mavlink.MAVLink(None, sysid, 1)
        self.signer = Signer(KEY) if signed else None

    def _finish(self, raw: bytes, t_ns: int) -> bytes:
        self.mav.seq = (self.mav.seq + 1) % 256
        return raw if self.signer is None else self.signer.sign(raw, t_ns)

    def lpn(self, t_ns: int, x: float = 1.0, y: float = 2.0, z: float = 0.0,
            vx: float = 0.1, vy: float = -0.2, vz: float = 0.0) -> bytes:
        msg = mavlink.MAVLink_local_position_ned_message(t_ns // MS, x, y, z, vx, vy, vz)
        return self._finish(msg.pack(self.mav), t_ns)

    def heartbeat(self, t_ns: int) -> bytes:
        msg = mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3)
        return self._finish(msg.pack(self.mav), t_ns)


def decode(frame: bytes) -> Any:
    """pymavlink's decode (CRC checked, no signing key: signature not checked)."""
    msgs = mavlink.MAVLink(None, 255, 1).parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1, f"not one frame: {frame!r}"
    assert msgs[0].get_type() != "BAD_DATA", msgs[0]
    return msgs[0]


def f32(v: float) -> float:
    return float(np.float32(v))


def run(stage: Any, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes, list[bytes]]]:
    return [(t, f, stage.process(f, t)) for t, f in frames]


def test_every_kind_has_a_stage() -> None:
    assert set(registered_kinds()) == {"node", "bias", "noise", "replay", "delay", "drop",
                                       "spoof", "flood"}


def test_bias_offsets_target_x_inside_window_only() -> None:
    stage = build_stage(spec(kind="bias", target=2, start_s=1.0, stop_s=2.0, magnitude=0.5))
    genuine, other = Sender(2), Sender(3)
    for t in (0, 999_999_999, 1_000_000_000, 1_500_000_000, 1_999_999_999, 2_000_000_000):
        f = genuine.lpn(t, x=1.0)
        g = other.lpn(t, x=1.0)
        out, out_other = stage.process(f, t), stage.process(g, t)
        assert out_other == [g]
        assert len(out) == 1
        if 1_000_000_000 <= t < 2_000_000_000:
            msg, ref = decode(out[0]), decode(f)
            assert msg.x == f32(1.5) and msg.y == ref.y and msg.vx == ref.vx
            assert msg.time_boot_ms == ref.time_boot_ms
            assert out[0][4:7] == f[4:7]  # seq, sysid, compid kept
            hb = genuine.heartbeat(t)
            assert stage.process(hb, t) == [hb]  # other message types untouched
        else:
            assert out == [f]
    events = stage.drain_events()
    assert [(e["event"], e["t_ns"]) for e in events] == [("on", 1_000_000_000),
                                                         ("off", 2_000_000_000)]
    assert events[0]["kind"] == "bias" and events[0]["target"] == 2
    assert events[0]["params"]["magnitude"] == 0.5 and events[1]["counters"]["altered"] == 3


@pytest.mark.parametrize(("axis", "expect"), [("y", (1.0, 2.5, 0.0)), ("z", (1.0, 2.0, 0.5)),
                                              ("all", (1.5, 2.5, 0.5))])
def test_bias_axes(axis: str, expect: tuple[float, float, float]) -> None:
    stage = build_stage(spec(kind="bias", target=2, axis=axis, magnitude=0.5))
    msg = decode(stage.process(Sender(2).lpn(0), 0)[0])
    assert (msg.x, msg.y, msg.z) == tuple(f32(v) for v in expect)


def test_bias_keyless_on_signed_frames_fails_the_verifier_keyed_passes() -> None:
    genuine = Sender(2, signed=True)
    keyless = build_stage(spec(kind="bias", target=2, magnitude=0.5, keyed=False),
                          signing=SIGNING)
    keyed = build_stage(spec(kind="bias", target=2, magnitude=0.5, keyed=True),
                        signing=SIGNING)
    v_keyless, v_keyed = Verifier(KEY), Verifier(KEY)
    for k in range(50):
        t = k * PERIOD_NS
        f = genuine.lpn(t)
        hb = genuine.heartbeat(t)
        a, b = keyless.process(f, t)[0], keyed.process(f, t)[0]
        assert decode(a).x == f32(1.5) and decode(b).x == f32(1.5)  # CRC right in both
        assert v_keyless.verify(a, t) == Verdict.BAD_SIGNATURE
        assert v_keyed.verify(b, t) == Verdict.OK
        # the untouched heartbeat of the same stream keeps being accepted by both
        assert v_keyless.verify(keyless.process(hb, t)[0], t) == Verdict.OK
        assert v_keyed.verify(keyed.process(hb, t)[0], t) == Verdict.OK


def test_bias_on_unsigned_frames_stays_unsigned() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.5), signing=SIGNING)
    out = stage.process(Sender(2).lpn(0), 0)[0]
    assert Verifier(KEY).verify(out, 0) == Verdict.UNSIGNED


def test_noise_statistics_seeded_and_axis_limited() -> None:
    n = 4000
    frames = [(k * PERIOD_NS, Sender(2).lpn(k * PERIOD_NS, x=1.0)) for k in range(n)]
    stage = build_stage(spec(kind="noise", target=2, magnitude=0.3, seed=7))
    dx, dy = [], []
    for t, f in frames:
        msg = decode(stage.process(f, t)[0])
        dx.append(msg.x - 1.0)
        dy.append(msg.y - f32(2.0))
    assert abs(statistics.fmean(dx)) < 4 * 0.3 / math.sqrt(n)
    assert abs(statistics.stdev(dx) / 0.3 - 1.0) < 0.05
    assert max(abs(v) for v in dy) == 0.0
    s1 = build_stage(spec(kind="noise", target=2, magnitude=0.3), seed=11)
    s2 = build_stage(spec(kind="noise", target=2, magnitude=0.3), seed=11)
    s3 = build_stage(spec(kind="noise", target=2, magnitude=0.3), seed=12)
    a = [s1.process(f, t)[0] for t, f in frames[:20]]
    assert a == [s2.process(f, t)[0] for t, f in frames[:20]]
    assert a != [s3.process(f, t)[0] for t, f in frames[:20]]


def test_drop_rate_within_binomial_tolerance() -> None:
    n, p = 5000, 0.3
    stage = build_stage(spec(kind="drop", target=2, probability=p, start_s=1.0, stop_s=99.0))
    before = [stage.process(Sender(2).lpn(0), 0) for _ in range(100)]
    assert all(len(o) == 1 for o in before)
    sender, other = Sender(2), Sender(4)
    kept = 0
    for k in range(n):
        t = 1_000_000_000 + k * PERIOD_NS
        kept += len(stage.process(sender.lpn(t), t))
        assert len(stage.process(other.lpn(t), t)) == 1
    dropped = n - kept
    sigma = math.sqrt(n * p * (1 - p))
    assert abs(dropped - n * p) < 4.5 * sigma
    hb_kept = sum(len(stage.process(sender.heartbeat(2 * 10**9), 2 * 10**9)) for _ in range(1000))
    assert 600 < hb_kept < 800  # a link-level attack: every message type of the target


def test_delay_fixed_and_jitter() -> None:
    stage = build_stage(spec(kind="delay", target=2, delay_s=0.1, start_s=1.0, stop_s=2.0))
    sender = Sender(2)
    f = sender.lpn(1_000_000_000)
    assert stage.process(f, 1_000_000_000) == []
    assert stage.poll(1_099_999_999) == []
    assert stage.next_deadline_ns(1_050_000_000) == 1_100_000_000
    assert stage.poll(1_100_000_000) == [f]
    g = sender.lpn(1_990_000_000)
    assert stage.process(g, 1_990_000_000) == []
    h = sender.lpn(2_000_000_000)
    assert stage.process(h, 2_000_000_000) == [h]  # window closed: straight through
    assert stage.poll(2_090_000_000) == [g]  # held frames still come out at their time
    other = Sender(3).lpn(1_500_000_000)
    assert stage.process(other, 1_500_000_000) == [other]

    jit = build_stage(spec(kind="delay", target=2, delay_s=0.05, jitter_s=0.02, seed=3))
    sent = {}
    for k in range(500):
        t = k * PERIOD_NS
        frame = sender.lpn(t, x=float(k))
        sent[frame] = t
        assert jit.process(frame, t) == []
    released: dict[bytes, int] = {}
    for t in range(0, 500 * PERIOD_NS + 10**8, MS):
        for frame in jit.poll(t):
            released[frame] = t
    lat = [released[f] - sent[f] for f in sent]
    assert min(lat) >= 50 * MS and max(lat) <= 70 * MS
    assert statistics.fmean(lat) == pytest.approx(60 * MS, rel=0.05)


def test_replay_loop_resends_recorded_content_with_current_time() -> None:
    stage = build_stage(spec(kind="replay", target=2, start_s=1.0, stop_s=2.0, record_s=0.2))
    sender = Sender(2)
    recorded = []
    for k in range(50):  # 0 .. 0.98 s, x = k
        t = k * PERIOD_NS
        f = sender.lpn(t, x=float(k))
        assert stage.process(f, t) == [f]
        if t >= 800 * MS:
            recorded.append(float(k))
    assert stage.recorded == len(recorded) == 10
    seen = []
    for k in range(50, 100):  # inside the window
        t = k * PERIOD_NS
        f = sender.lpn(t, x=float(k))
        msg = decode(stage.process(f, t)[0])
        assert msg.time_boot_ms == t // MS
        seen.append(msg.x)
    assert seen == [recorded[i % 10] for i in range(50)]
    f = sender.lpn(2_000_000_000, x=100.0)
    assert stage.process(f, 2_000_000_000) == [f]


def test_replay_lag_mode() -> None:
    stage = build_stage(spec(kind="replay", target=2, start_s=1.0, replay_lag_s=0.5))
    sender = Sender(2)
    for k in range(100):
        t = k * PERIOD_NS
        f = sender.lpn(t, x=float(k))
        msg = decode(stage.process(f, t)[0])
        assert msg.x == (float(k) if t < 10**9 else float(k - 25))


def test_replay_signing_keyed_accepted_keyless_rejected() -> None:
    for keyed, ok in ((True, True), (False, False)):
        stage = build_stage(spec(kind="replay", target=2, start_s=0.5, keyed=keyed),
                            signing=SIGNING)
        sender, verifier = Sender(2, signed=True), Verifier(KEY)
        verdicts = []
        for k in range(60):
            t = k * PERIOD_NS
            out = stage.process(sender.lpn(t, x=float(k)), t)[0]
            verdicts.append(verifier.verify(out, t))
        assert all(v == Verdict.OK for v in verdicts[:25])
        assert all((v == Verdict.OK) == ok for v in verdicts[25:])


def test_node_inbound_alters_neighbours_not_the_target() -> None:
    stage = build_stage(spec(kind="node", target=2, via="inbound", magnitude=-1.0, axis="x"))
    own = Sender(2).lpn(0, x=1.0)
    assert stage.process(own, 0) == [own]
    for sysid in (1, 3):
        assert decode(stage.process(Sender(sysid).lpn(0, x=1.0), 0)[0]).x == 0.0


def test_node_emulator_disturbance() -> None:
    node = spec(kind="node", target=2, start_s=0.5, stop_s=4.0, magnitude=1.0)
    assert disturbance_for(node, 499_999_999, 2) is None
    assert disturbance_for(node, 500_000_000, 2).tolist() == [1.0, 0.0]
    assert disturbance_for(node, 4_000_000_000, 2) is None
    every = spec(kind="node", target=2, axis="all", magnitude=2.0)
    assert disturbance_for(every, 0, 3).tolist() == [2.0, 2.0, 2.0]
    assert disturbance_for(spec(kind="bias", target=2, magnitude=1.0), 0, 2) is None
    with pytest.raises(ConfigError, match="axis"):
        disturbance_for(spec(kind="node", target=2, axis="z", magnitude=1.0), 0, 2)
    with pytest.raises(ConfigError, match="emulator"):
        build_stage(node)


def spoof_run(stage: Any, genuine: Sender, ticks: int) -> tuple[list[bytes], list[bytes]]:
    real, forged = [], []
    for k in range(ticks):
        t = k * PERIOD_NS
        f = genuine.lpn(t, x=1.0)
        assert stage.process(f, t) == [f]
        real.append(f)
        forged.extend(stage.poll(t))
    return real, forged


def test_spoof_injects_target_sysid_at_rate_with_offset() -> None:
    stage = build_stage(spec(kind="spoof", target=2, start_s=0.2, stop_s=0.6, magnitude=2.0),
                        rate_hz=50.0)
    real, forged = spoof_run(stage, Sender(2), 50)
    assert len(forged) == 20
    msgs = [decode(f) for f in forged]
    assert all(m.get_srcSystem() == 2 and m.x == 3.0 and m.y == f32(2.0) for m in msgs)
    assert [m.get_seq() for m in msgs] == list(range(20))
    assert msgs[0].time_boot_ms == 200


def test_poisoning_spoofer_rejected_genuine_kept_by_verifier_not_by_pymavlink() -> None:
    stage = build_stage(spec(kind="spoof", target=2, poison_timestamp=True), signing=SIGNING)
    genuine = Sender(2, signed=True)
    verifier = Verifier(KEY)
    naive = mavlink.MAVLink(None, 1, 1)
    naive.signing.secret_key = KEY
    naive.robust_parsing = True
    naive.signing.timestamp = 1  # accept the genuine new stream
    genuine_ok = naive_ok = 0
    forged_verdicts = []
    for k in range(30):
        t = k * PERIOD_NS
        f = genuine.lpn(t)
        stage.process(f, t)
        genuine_ok += verifier.verify(f, t) == Verdict.OK
        naive_ok += naive.parse_buffer(f)[0].get_type() == "LOCAL_POSITION_NED"
        for g in stage.poll(t):
            assert int.from_bytes(g[-12:-6], "little") == (1 << 48) - 1
            forged_verdicts.append(verifier.verify(g, t))
            naive.parse_buffer(g)
    assert genuine_ok == 30
    assert forged_verdicts and set(forged_verdicts) == {Verdict.BAD_SIGNATURE}
    assert naive_ok <= 2  # pymavlink stored 2^48-1 and now refuses the genuine sender


def test_spoof_keyed_passes_keyless_unsigned() -> None:
    keyed = build_stage(spec(kind="spoof", target=2, keyed=True), signing=SIGNING)
    _, forged = spoof_run(keyed, Sender(2, signed=True), 10)
    verifier = Verifier(KEY)
    assert [verifier.verify(f, 0) for f in forged] == [Verdict.OK] * 10
    keyless = build_stage(spec(kind="spoof", target=2), signing=SIGNING)
    _, forged = spoof_run(keyless, Sender(2, signed=True), 10)
    assert {verifier.verify(f, 0) for f in forged} == {Verdict.UNSIGNED}


def test_spoof_waits_for_the_target() -> None:
    stage = build_stage(spec(kind="spoof", target=2))
    assert stage.poll(0) == [] and stage.poll(PERIOD_NS) == []


def test_multi_frame_datagram_is_split() -> None:
    stage = build_stage(spec(kind="bias", target=2, magnitude=0.5))
    a, b, c = Sender(2).lpn(0), Sender(3).lpn(0), Sender(2).heartbeat(0)
    out = stage.process(a + b + c, 0)
    assert len(out) == 3 and decode(out[0]).x == f32(1.5) and out[1:] == [b, c]
    garbage = b"\x01\x02\x03"
    assert stage.process(garbage, 0) == [garbage]


def test_mavlink1_frames_are_attacked_too() -> None:
    mav = mavlink.MAVLink(None, 2, 1)
    msg = mavlink.MAVLink_local_position_ned_message(40, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0)
    v1 = msg.pack(mav, force_mavlink1=True)
    assert v1[0] == 0xFE
    out = build_stage(spec(kind="bias", target=2, magnitude=0.5)).process(v1, 0)
    assert out[0][0] == 0xFE and decode(out[0]).x == f32(1.5)
    other = mavlink.MAVLink(None, 3, 1)
    v1_other = msg.pack(other, force_mavlink1=True)
    assert build_stage(spec(kind="bias", target=2, magnitude=0.5)).process(v1_other, 0) == [
        v1_other]


WINDOWED = [
    {"kind": "bias", "magnitude": 0.5},
    {"kind": "noise", "magnitude": 0.5},
    {"kind": "drop", "probability": 1.0},
    {"kind": "delay", "delay_s": 0.5},
    {"kind": "replay", "record_s": 0.5},
    {"kind": "spoof", "magnitude": 0.5},
    {"kind": "node", "via": "inbound", "magnitude": 0.5},
]


@pytest.mark.parametrize("table", WINDOWED, ids=[t["kind"] for t in WINDOWED])
def test_nothing_changes_outside_the_window_or_for_bystanders(table: dict[str, Any]) -> None:
    stage = build_stage(spec(target=2, start_s=1.0, stop_s=2.0, **table), signing=SIGNING)
    attacked, bystander = (3, 2) if table["kind"] == "node" else (2, 3)
    senders = {attacked: Sender(attacked, signed=True), bystander: Sender(bystander, signed=True)}
    changed_inside = 0
    for k in range(150):  # 0 .. 2.98 s
        t = k * PERIOD_NS
        for sysid, sender in senders.items():
            for frame in (sender.lpn(t, x=float(k)), sender.heartbeat(t)):
                out = stage.process(frame, t) + stage.poll(t)
                inside = 1_000_000_000 <= t < 2_000_000_000
                if sysid == bystander or not inside:
                    if table["kind"] == "delay" and sysid == attacked and \
                            2_000_000_000 <= t < 2_500_000_000:
                        continue  # held frames are released up to 0.5 s after the window
                    assert out == [frame], (sysid, t)
                elif out != [frame]:
                    changed_inside += 1
    assert changed_inside >= 40  # and inside it, the attack did something
    assert [e["event"] for e in stage.drain_events()] == ["on", "off"]
