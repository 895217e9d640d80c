"""The docs' reference tables are what the schemas render, and the README shows the two commands."""

from pathlib import Path

from gspd import docgen

ROOT = Path(__file__).resolve().parent.parent


def test_reference_tables_are_current():
    assert docgen.stale() == [], "run `python -m gspd.docgen` and commit the docs"


def test_readme_starts_with_the_two_commands():
    head = (ROOT / "README.md").read_text().split("\n\n")[:3]
    text = "\n".join(head)
    assert "make run" in text and "make test" in text
