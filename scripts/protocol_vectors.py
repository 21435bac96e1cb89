#!/usr/bin/env python3
"""Write the golden vectors and JSON Schemas of the robot protocol from the Python codec.

    scripts/protocol_vectors.py            # write docs/protocol-vectors.json, docs/schemas/*.schema.json
                                           # and the vectors section of docs/protocol.md
    scripts/protocol_vectors.py --check    # exit 1 if any of them differs from what would be written

``tests/test_protocol_vectors.py`` checks that the committed files equal what this writes
(:mod:`workbench.robot.protocol.vectors`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from submodels.io import write_text_atomic
from workbench.robot.protocol.vectors import build_vectors, markdown, schema_files

ROOT = Path(__file__).resolve().parents[1]
BEGIN = "<!-- protocol-vectors:begin (scripts/protocol_vectors.py writes this section) -->"
END = "<!-- protocol-vectors:end -->"


def as_json(obj) -> str:
    return json.dumps(obj, indent=2) + "\n"


def outputs(root: Path = ROOT) -> dict[Path, str]:
    """Every file this script writes, with its text."""
    vectors = build_vectors()
    out = {root / "docs" / "protocol-vectors.json": as_json(vectors)}
    out.update({root / "docs" / "schemas" / name: as_json(s) for name, s in schema_files().items()})
    doc = root / "docs" / "protocol.md"
    text = doc.read_text(encoding="utf-8")
    head, sep, rest = text.partition(BEGIN)
    _, sep2, tail = rest.partition(END)
    if not (sep and sep2):
        raise SystemExit(f"{doc}: the markers {BEGIN!r} and {END!r} are missing")
    out[doc] = head + BEGIN + "\n" + markdown(vectors) + END + tail
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 on a difference")
    args = parser.parse_args(argv)
    differ = []
    for path, text in outputs().items():
        if path.exists() and path.read_text(encoding="utf-8") == text:
            continue
        differ.append(path)
        if not args.check:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(path, text)
    for path in differ:
        print(f"{'differs' if args.check else 'wrote'}: {path.relative_to(ROOT)}")
    return 1 if args.check and differ else 0


if __name__ == "__main__":
    sys.exit(main())
