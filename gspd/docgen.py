"""Keep the docs' reference tables true to the schemas: `python -m gspd.docgen` rewrites them.

Each table lives in a docs file between `<!-- BEGIN name -->` and `<!-- END name -->`; the tests fail
when a block differs from what the schema renders.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from .tomlschema import Table, reference

DOCS = Path(__file__).resolve().parent.parent / "docs"
HEADER = "| key | type / allowed | default | meaning |\n|---|---|---|---|\n"


def blocks() -> dict[str, tuple[Path, Table]]:
    from sim.scenario import SCENARIO

    from .config import CONFIG

    return {"scenario-reference": (DOCS / "scenario.md", SCENARIO), "config-reference": (DOCS / "config.md", CONFIG)}


def render(spec: Table) -> str:
    return HEADER + "\n".join(reference(spec)) + "\n"


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- BEGIN {name} -->\n)(.*?)(<!-- END {name} -->)", re.S)


def stale() -> list[str]:
    """Names of blocks whose text differs from the schema."""
    out = []
    for name, (path, spec) in blocks().items():
        m = _pattern(name).search(path.read_text()) if path.exists() else None
        if m is None or m.group(2) != render(spec):
            out.append(name)
    return out


def main() -> int:
    for name, (path, spec) in blocks().items():
        text = path.read_text()
        new, n = _pattern(name).subn(lambda m: m.group(1) + render(spec) + m.group(3), text)
        if n != 1:
            print(f"{path}: no block {name}", file=sys.stderr)
            return 1
        path.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
