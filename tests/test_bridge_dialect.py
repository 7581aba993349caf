"""The committed dialect modules are exactly what mavgen makes of our XML, its ids are free,
and a host's core module is the whole dialect's messages, the same ones."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

from pymavlink.dialects.v20 import all as mavlink_all
from pymavlink.dialects.v20 import common

from bridge.dialect import core, mavguard, table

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


def test_regenerated_modules_match_committed(tmp_path: Path) -> None:
    gen = _load_gen_tool()
    gen.generate(tmp_path)
    for name in gen.MODULES:
        committed = (ROOT / "bridge" / "dialect" / name).read_text()
        assert (tmp_path / name).read_text() == committed, \
            f"{name}: run `python tools/gen_dialect.py` and commit the result"


def test_core_holds_the_host_messages_as_the_whole_dialect_defines_them() -> None:
    names = {cls.msgname for cls in core.mavlink_map.values()}
    assert names == {"HEARTBEAT", "LOCAL_POSITION_NED", "STATUSTEXT", *OUR_IDS, *STANDARD_IDS}
    for msgid, cls in core.mavlink_map.items():
        whole = mavguard.mavlink_map[msgid]
        assert (cls.msgname, cls.crc_extra, cls.fieldnames, cls.fieldtypes, cls.orders,
                cls.lengths, cls.unpacker.format) == (
            whole.msgname, whole.crc_extra, whole.fieldnames, whole.fieldtypes, whole.orders,
            whole.lengths, whole.unpacker.format), cls.msgname
    assert core.enums.keys() <= mavguard.enums.keys()


def test_the_table_names_every_message_with_its_crc_extra() -> None:
    assert table.MSGID == {cls.msgname: msgid for msgid, cls in mavguard.mavlink_map.items()}
    assert table.CRC_EXTRA == {msgid: cls.crc_extra for msgid, cls in mavguard.mavlink_map.items()}


def test_a_host_imports_neither_the_whole_dialect_nor_the_ground_station() -> None:
    """A host process without ``--gcs`` imports ``core`` only (1.6 MB of memory where the
    whole dialect takes 6.0): checked in a fresh interpreter."""
    probe = ("import sys\n"
             "import tools.commands.agent, bridge.host, bridge.runtime, bridge.recorder\n"
             "import bridge.transport.udp, bridge.transport.zenoh_host, tools.scenario\n"
             "print(sorted(m for m in ('bridge.dialect.mavguard', 'bridge.gcs', "
             "'bridge.telemetry', 'bridge.params', 'bridge.commands') if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                          text=True, timeout=60, check=True)
    assert done.stdout.strip() == "[]"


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
