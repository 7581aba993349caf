"""The committed dialect module is exactly what mavgen makes of our XML, and its ids are free."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from pymavlink.dialects.v20 import all as mavlink_all
from pymavlink.dialects.v20 import common

from bridge.dialect import mavguard

ROOT = Path(__file__).resolve().parent.parent
OUR_IDS = {
    "MAVGUARD_TICK": 43000,
    "MAVGUARD_MONITOR": 43001,
    "MAVGUARD_ACCUSATION": 43002,
    "MAVGUARD_GRAPH": 43003,
    "MAVGUARD_HELD": 43004,
    "MAVGUARD_SATURATION": 43005,
}
STANDARD_IDS = {"PROTOCOL_VERSION": 300}
"""Standard MAVLink messages our dialect defines because pymavlink's common.xml lacks them."""


def _load_gen_tool():
    spec = importlib.util.spec_from_file_location("gen_dialect", ROOT / "tools" / "gen_dialect.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["gen_dialect"] = module
    spec.loader.exec_module(module)
    return module


def test_regenerated_module_matches_committed(tmp_path: Path) -> None:
    gen = _load_gen_tool()
    out = tmp_path / "mavguard.py"
    gen.generate(out)
    committed = (ROOT / "bridge" / "dialect" / "mavguard.py").read_text()
    assert out.read_text() == committed, "run `python tools/gen_dialect.py` and commit the result"


def test_our_messages_have_the_design_ids_and_wire_protocol_2() -> None:
    assert mavguard.WIRE_PROTOCOL_VERSION == "2.0"
    for name, msgid in OUR_IDS.items():
        cls = mavguard.mavlink_map[msgid]
        assert cls.msgname == name


def test_our_ids_collide_with_nothing_in_pymavlink_all() -> None:
    for msgid in OUR_IDS.values():
        assert msgid not in mavlink_all.mavlink_map, msgid
        assert msgid not in common.mavlink_map, msgid
    names_in_all = {cls.msgname for cls in mavlink_all.mavlink_map.values()}
    assert not set(OUR_IDS) & names_in_all


def test_dialect_includes_all_of_common_unchanged() -> None:
    for msgid, cls in common.mavlink_map.items():
        ours = mavguard.mavlink_map[msgid]
        assert ours.msgname == cls.msgname
        assert ours.crc_extra == cls.crc_extra
    assert set(mavguard.mavlink_map) == (set(common.mavlink_map) | set(OUR_IDS.values())
                                         | set(STANDARD_IDS.values()))


def test_standard_messages_missing_from_common_have_their_standard_crc() -> None:
    # PROTOCOL_VERSION: in the MAVLink standard, not in pymavlink 2.4.50's common.xml
    assert mavguard.mavlink_map[STANDARD_IDS["PROTOCOL_VERSION"]].crc_extra == 217
