"""Regenerate ``bridge/dialect/mavguard.py`` from ``bridge/dialect/mavguard.xml``.

Runs pymavlink's own ``mavgen`` (language Python3, wire protocol 2.0, XML
validation on) on our XML, with the ``common.xml`` it includes (and its own
includes) taken from the installed pymavlink, so the committed module always
matches the pymavlink version pinned in ``pyproject.toml``.

Usage::

    python tools/gen_dialect.py            # rewrite bridge/dialect/mavguard.py
    python tools/gen_dialect.py OUT.py     # write somewhere else (the test does)
"""

from __future__ import annotations

import contextlib
import io
import shutil
import sys
import tempfile
from pathlib import Path

import pymavlink
from pymavlink.generator import mavgen, mavparse

ROOT = Path(__file__).resolve().parent.parent
DIALECT_XML = ROOT / "bridge" / "dialect" / "mavguard.xml"
DIALECT_PY = ROOT / "bridge" / "dialect" / "mavguard.py"
INCLUDED_XML = ("common.xml", "standard.xml", "minimal.xml")
"""XML files the dialect pulls in (common.xml and its includes), from pymavlink."""


def generate(out_path: Path, xml_path: Path = DIALECT_XML) -> None:
    """Run mavgen on ``xml_path`` and write the python module to ``out_path``.

    Raises
    ------
    RuntimeError
        If mavgen reports a failure (its output is included in the message).
    """
    source_dir = Path(pymavlink.__file__).resolve().parent / "dialects" / "v20"
    with tempfile.TemporaryDirectory(prefix="mavguard-gen-") as tmp:
        work = Path(tmp)
        for name in INCLUDED_XML:
            shutil.copyfile(source_dir / name, work / name)
        shutil.copyfile(xml_path, work / "mavguard.xml")
        opts = mavgen.Opts(
            str(work / "mavguard.py"),
            wire_protocol=mavparse.PROTOCOL_2_0,
            language="Python3",
            validate=True,
        )
        log = io.StringIO()
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            ok = mavgen.mavgen(opts, [str(work / "mavguard.xml")])
        if not ok:
            raise RuntimeError(f"mavgen failed:\n{log.getvalue()}")
        out_path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(work / "mavguard.py", out_path)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    out = Path(args[0]) if args else DIALECT_PY
    generate(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
