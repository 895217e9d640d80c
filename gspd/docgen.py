"""Keep the docs' reference tables true to the schemas: `python -m gspd.docgen` rewrites them.

Each table lives in a docs file between `<!-- BEGIN name -->` and `<!-- END name -->`; the tests fail
when a block differs from what the schema renders.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from .tomlschema import REQUIRED, ArrayOf, Field, Table, _describe, reference

DOCS = Path(__file__).resolve().parent.parent / "docs"
HEADER = "| key | type / allowed | default | meaning |\n|---|---|---|---|\n"


def blocks() -> dict[str, tuple[Path, Table]]:
    from sim.scenario import SCENARIO

    from .config import CONFIG
    from .paper.params import PAPER

    return {"scenario-reference": (DOCS / "scenario.md", SCENARIO), "config-reference": (DOCS / "config.md", CONFIG),
            "paper-reference": (DOCS / "paper.md", PAPER)}


def render_toml(spec: Table, header: str) -> str:
    """A complete config file: every table and key with its default, the range and the meaning as comments."""
    out = [header.rstrip() + "\n"]

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(v)

    def walk(t: Table, prefix: str) -> None:
        scalars = [(k, f) for k, f in t.fields.items() if isinstance(f, Field)]
        if scalars:
            out.append(f"\n[{prefix}]\n" if prefix else "\n")
            for k, f in scalars:
                out.append(f"# {f.doc} ({_describe(f)})\n{k} = {value(f.default)}\n")
        for k, f in t.fields.items():
            if isinstance(f, Table):
                walk(f, f"{prefix}.{k}" if prefix else k)
        for k, f in t.fields.items():  # arrays of tables: empty by default, shown commented out
            if isinstance(f, ArrayOf):
                name = f"{prefix}.{k}" if prefix else k
                out.append(f"\n# {f.doc}; none by default. Each entry:\n# [[{name}]]\n")
                for kk, ff in f.table.fields.items():
                    shown = "…" if ff.default is REQUIRED else value(ff.default)
                    out.append(f"# {kk} = {shown}  # {ff.doc} ({_describe(ff)}{', required' if ff.default is REQUIRED else ''})\n")

    walk(spec, "")
    return "".join(out)


TOML_HEADER = """# gspd config: every key with its default (generated from the schema by `python -m gspd.docgen`;
# the reference is docs/config.md). Copy to /etc/gspd/gspd.toml and change what your rig needs;
# keys you leave out take these defaults. `gspd config check FILE` validates a file.
"""
TOML_EXAMPLE = DOCS.parent / "systemd" / "gspd.toml"


def render(spec: Table) -> str:
    return HEADER + "\n".join(reference(spec)) + "\n"


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- BEGIN {name} -->\n)(.*?)(<!-- END {name} -->)", re.S)


def stale() -> list[str]:
    """Names of blocks whose text differs from the schema."""
    from .config import CONFIG

    out = [] if TOML_EXAMPLE.exists() and TOML_EXAMPLE.read_text() == render_toml(CONFIG, TOML_HEADER) else ["systemd/gspd.toml"]
    for name, (path, spec) in blocks().items():
        m = _pattern(name).search(path.read_text()) if path.exists() else None
        if m is None or m.group(2) != render(spec):
            out.append(name)
    return out


def main() -> int:
    from .config import CONFIG

    TOML_EXAMPLE.write_text(render_toml(CONFIG, TOML_HEADER))
    for name, (path, spec) in blocks().items():
        text = path.read_text()
        body = render(spec)
        new, n = _pattern(name).subn(lambda m, body=body: m.group(1) + body + m.group(3), text)
        if n != 1:
            print(f"{path}: no block {name}", file=sys.stderr)
            return 1
        path.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
