"""The MAVLink 2 frame layout is written down once: ``bridge/framing.py`` (and the
generated dialect). This test reads the sources of the four packages for stray copies:
the STX byte ``0xFD`` (MAVLink 1's ``0xFE``), a ``*_LEN`` header constant bound to a
number, the message-id
bytes 7-9 (``b[7] | b[8] << 8 | b[9] << 16``, ``b[7:10]``), a CRC function of its own,
and reads of the signature block (``b[-13]``, ``b[-12:-6]``; their owner is
``bridge/signing.py``, :func:`bridge.signing.signature_fields`). Everyone else asks
``bridge.framing`` (constants, ``frame_crc``, ``pack_header``, ``frame_msgid``,
``frame_sysid``, ``split_frames``) or ``bridge.signing``."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agents", "attacks", "bridge", "tools")
OWNER = "bridge/framing.py"
SIGNATURE_OWNER = "bridge/signing.py"

MSGID = re.compile(r"\[\s*(?:[\w.]+\s*\+\s*)?8\s*\][^\n]{0,30}?<<\s*8\b|\[\s*7\s*:\s*10\s*\]")
TRAILER = re.compile(r"\[\s*-13\s*\]|\[\s*-12\s*:\s*-6\s*\]")
CRC = re.compile(r"\b(x25crc|mcrf4xx)\b")
LEN_NAME = re.compile(r"(HEADER|SIGNATURE|CRC)_LEN(_V1)?$")

KNOWN: Counter[tuple[str, str]] = Counter()
"""Copies left, each counted: one fixed lowers its count here, one more fails the test."""


def _code_only(src: str) -> tuple[list[str], list[tokenize.TokenInfo]]:
    """The source lines with comments and string literals blanked, and its tokens."""
    tokens = list(tokenize.generate_tokens(io.StringIO(src).readline))
    lines = [list(line) for line in src.split("\n")]
    for tok in tokens:
        if tok.type in (tokenize.COMMENT, tokenize.STRING):
            (r0, c0), (r1, c1) = tok.start, tok.end
            for r in range(r0, r1 + 1):
                line = lines[r - 1]
                for i in range(c0 if r == r0 else 0, c1 if r == r1 else len(line)):
                    line[i] = " "
    return ["".join(line) for line in lines], tokens


def stray_copies(path: str, src: str) -> list[tuple[int, str]]:
    """``(line, what)`` of every copy of the frame layout in one module's source."""
    found = []
    lines, tokens = _code_only(src)
    for tok in tokens:
        if tok.type == tokenize.NUMBER and tok.string.lower() in ("0xfd", "0xfe"):
            found.append((tok.start[0], "stx"))
        if tok.type == tokenize.STRING and tok.string[:1] in "bB" and (
                "\\xfd" in tok.string.lower() or "\\xfe" in tok.string.lower()):
            found.append((tok.start[0], "stx"))
    for n, line in enumerate(lines, 1):
        if MSGID.search(line):
            found.append((n, "msgid"))
        if CRC.search(line):
            found.append((n, "crc"))
        if path != SIGNATURE_OWNER and TRAILER.search(line):
            found.append((n, "signature"))
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Assign | ast.AnnAssign) and isinstance(node.value, ast.Constant):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if isinstance(node.value.value, int) and any(
                isinstance(t, ast.Name) and LEN_NAME.search(t.id) for t in targets
            ):
                found.append((node.lineno, "length"))
    return found


def test_the_scan_finds_each_kind_of_copy() -> None:
    src = (
        'STX = 0xFD\nHEADER_LEN = 10\nSIGNATURE_LEN: int = 13\n'
        "m = f[7] | (f[8] << 8) | (f[9] << 16)\nn = u8[h + 7] | (u8[h + 8].astype(int) << 8)\n"
        'ok = f[7:10] == t and f[:1] == b"\\xfd"\nc = mavlink.x25crc(f)\nlink = f[-13]\n'
        '"""0xFD f[7] | f[8] << 8 in a docstring"""  # and f[7:10] in a comment\n'
        "V1 = 0xFE\nHEADER_LEN_V1 = 6\n"
    )
    assert sorted(stray_copies("x.py", src)) == [
        (1, "stx"), (2, "length"), (3, "length"), (4, "msgid"), (5, "msgid"), (6, "msgid"),
        (6, "stx"), (7, "crc"), (8, "signature"), (10, "stx"), (11, "length"),
    ]
    assert stray_copies(SIGNATURE_OWNER, "link = f[-13]\n") == []


def test_the_frame_header_is_described_in_framing_only() -> None:
    found: Counter[tuple[str, str]] = Counter()
    where: dict[tuple[str, str], list[int]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel == OWNER or rel.startswith("bridge/dialect/"):
                continue
            for line, what in stray_copies(rel, path.read_text(encoding="utf-8")):
                found[rel, what] += 1
                where.setdefault((rel, what), []).append(line)
    extra = {k: where[k] for k in found if found[k] > KNOWN[k]}
    assert not extra, f"copies of the frame layout outside {OWNER}: {extra}"
    fixed = {k: n - found[k] for k, n in KNOWN.items() if found[k] < n}
    assert not fixed, f"fewer copies than KNOWN lists (lower its counts): {fixed}"
