"""tools.fuzz_receive against a live swarm (UDP, lockstep), at a tiny frame count."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bridge.framing import split_frames
from tools import fuzz_receive
from tools.fuzz_frames import CLASSES, Attacker, Target, piece_sysid
from tools.fuzz_receive import COUNTERS


def test_attacker_accounts_every_piece_it_sends() -> None:
    attacker = Attacker(Target(victim=1, neighbour=2, attacker=66, key=bytes(32)),
                        CLASSES, per_datagram=3, seed=5)
    sent = []
    for _ in range(200):
        cls, data = attacker.datagram()
        attacker.sent(cls, data)
        sent.append(data)
    figures = attacker.figures
    assert sum(f.datagrams for f in figures.values()) == 200
    assert all(f.units == 3 * f.datagrams for c, f in figures.items() if c != "oversized")
    pieces = [p for d in sent for p in split_frames(d)]
    assert sum(f.pieces for f in figures.values()) == len(pieces)
    own = sum(f.own_sysid for f in figures.values())
    taken = [attacker.take(p) for p in pieces if piece_sysid(p) != 1]
    assert None not in taken and len(taken) == len(pieces) - own
    assert attacker.sent_pieces == {}  # each sending taken once
    assert attacker.take(pieces[0]) is None


def test_bad_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert fuzz_receive.main(["--classes", "nonsense", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"fuzz_receive: unknown class 'nonsense' (one of {', '.join(CLASSES)})")
    assert fuzz_receive.main(["--victim", "9", "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_udp_flood_is_counted_exactly_and_changes_nothing(tmp_path: Path) -> None:
    per_class = 2_000
    # lockstep: the attack-free hexagon then makes no decision whatever the machine's load
    status = fuzz_receive.main(["--transport", "udp", "--clock", "lockstep",
                                "--frames", str(per_class * len(CLASSES)),
                                "--duration-s", "30", "--start-s", "0.2", "--margin-s", "1",
                                "--no-clean", "--quiet", "--out", str(tmp_path),
                                "--stranger-limit", "off"])  # every datagram to the checks
    result = json.loads((tmp_path / "fuzz.json").read_text())
    flood = result["flood"]
    assert status == 0, flood
    assert flood["crashes"] == [] and flood["attacker_error"] == ""
    assert flood["accounting_problems"] == []
    assert flood["frames_sent"] >= per_class * len(CLASSES)
    assert flood["udp_kernel_drops"] == 0
    assert flood["victim"]["frames"]["stranger_datagrams"] == flood["datagrams_sent"]
    assert flood["victim"]["frames"]["stranger_datagrams_dropped"] == 0
    for cls, row in flood["classes"].items():
        assert row["units"] >= per_class or cls == "oversized", (cls, row)
        assert row["not_delivered"] == 0, (cls, row)
        assert row["delivered"] + row["own_sysid_ignored"] == row["pieces"]
        counted = row["counted"]
        assert "accepted" not in counted, (cls, counted)  # the attacker has no key
        if cls in ("random", "mavlink1", "truncated", "bitflip", "wrong_length"):
            assert counted.get("malformed", 0) + counted.get("bad_crc", 0) > 0
    assert flood["classes"]["future"]["counted"].get("bad_signature") == \
        flood["classes"]["future"]["delivered"]
    assert flood["classes"]["replay"]["counted"].get("stale_timestamp") == \
        flood["classes"]["replay"]["delivered"]
    frames = flood["victim"]["frames"]
    assert frames["checked"] == sum(frames[k] for k in COUNTERS)
    assert all(flood["agents_completed"].values())
    assert flood["decisions"] == [] and flood["alarms"] == [] and flood["removed"] == []
