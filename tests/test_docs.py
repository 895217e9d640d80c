"""The docs' reference tables are what the schemas render, the README shows the two commands, and
every `gspd …` line the docs show names a command and options the CLI has."""

import argparse
import re
from pathlib import Path

from gspd import docgen
from gspd.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent


def test_reference_tables_are_current():
    assert docgen.stale() == [], "run `python -m gspd.docgen` and commit the docs"


def test_readme_starts_with_the_two_commands():
    head = (ROOT / "README.md").read_text().split("\n\n")[:3]
    text = "\n".join(head)
    assert "make run" in text and "make test" in text


def _code(text: str) -> list[tuple[int, str]]:
    """(line number, code) of the fenced blocks' lines and the inline `code` spans of a markdown text."""
    out, fenced = [], False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            out.append((n, line))
        else:
            out += [(n, span) for span in re.findall(r"`([^`]+)`", line)]
    return out


def _subcommands(parser: argparse.ArgumentParser) -> dict:
    return next((a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {})


def test_every_gspd_command_line_in_the_docs_parses():
    """A renamed option or command leaves no doc behind that tells a lab to type it."""
    top, wrong, seen = build_parser(), [], 0
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for n, code in _code(doc.read_text()):
            for m in re.finditer(r"(?:^|[\s(/])gspd ([^|;&)#]*)", code):
                words, parser, path = m.group(1).split(), top, []
                while words[len(path):] and words[len(path)] in _subcommands(parser):
                    word = words[len(path)]
                    parser = _subcommands(parser)[word]
                    path.append(word)
                rest = words[len(path):]
                if not path:
                    if rest and re.fullmatch(r"[a-z]+", rest[0]):
                        wrong.append(f"{doc.name}:{n}: no command {rest[0]!r}: {code.strip()}")
                    continue
                seen += 1
                subs = _subcommands(parser)
                if subs and rest and re.fullmatch(r"[a-z][a-z-]+", rest[0]):
                    wrong.append(f"{doc.name}:{n}: gspd {' '.join(path)} has no command {rest[0]!r}: {code.strip()}")
                options = {s for a in parser._actions for s in a.option_strings}
                for w in rest:
                    opt = w.split("=")[0].rstrip(".,:'\"")
                    if re.fullmatch(r"--[a-z][a-z0-9-]*", opt) and opt not in options:
                        wrong.append(f"{doc.name}:{n}: gspd {' '.join(path)} has no option {opt}: {code.strip()}")
    assert seen > 50, f"only {seen} gspd lines found: the extraction is broken"
    assert not wrong, "\n".join(wrong)
