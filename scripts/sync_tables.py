"""Keep the tables in the docs pages equal to the sweep outputs they come from.

A docs page marks a generated table with the file it comes from::

    <!-- table: runs/sweeps/fetch-d7/tables/evaluation.md -->
    | task | model | ... |
    <!-- end table -->

``python scripts/sync_tables.py`` rewrites every marked block of ``docs/*.md`` and ``README.md``
from its file (written by ``gatelord table SWEEP`` or ``gatelord sweep``); ``--check`` only
reports blocks that differ and exits 1 if any does. Blocks whose file is missing (a sweep not
run on this machine) are left as they are and listed.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- table: (?P<src>[^ ]+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def sync_text(text: str, root: Path) -> tuple[str, list[str], list[str]]:
    """``text`` with every marked block replaced by its source file's content.

    Returns:
        (new text, sources whose block changed, sources that are missing).
    """
    changed: list[str] = []
    missing: list[str] = []

    def replace(match: re.Match) -> str:
        src = match["src"]
        path = root / src
        if not path.is_file():
            missing.append(src)
            return match[0]
        body = path.read_text()
        body = body if body.endswith("\n") else body + "\n"
        if body != match["body"]:
            changed.append(src)
        return match[1] + body + match[4]

    return BLOCK.sub(replace, text), changed, missing


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only report differing blocks")
    args = parser.parse_args()
    differing = False
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = page.read_text()
        new, changed, missing = sync_text(text, ROOT)
        for src in missing:
            print(f"{page.relative_to(ROOT)}: {src} not found (sweep not run here), kept")
        for src in changed:
            print(f"{page.relative_to(ROOT)}: {src} {'differs' if args.check else 'updated'}")
        differing |= bool(changed)
        if changed and not args.check:
            page.write_text(new)
    return 1 if args.check and differing else 0


if __name__ == "__main__":
    sys.exit(main())
