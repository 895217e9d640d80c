"""Designs the test modules share, made once a session (each takes seconds of LMI synthesis)."""
import subprocess
import sys

import pytest


@pytest.fixture(scope="session")
def default_designs(tmp_path_factory):
    """The default config's mixed and pure H∞ inner loops (`gspd.bench.write_designs`), written
    once; each call loads fresh copies, so no module sees another's changes."""
    from gspd.bench import write_designs
    from gspd.config import load_config
    from gspd.design.artifact import load_artifact

    paths = write_designs(load_config(), tmp_path_factory.mktemp("designs"))
    return lambda: {kind: load_artifact(p) for kind, p in paths.items()}


@pytest.fixture(scope="session")
def designed_by_cli(tmp_path_factory):
    """`gspd design` on the defaults (the mixed design), as a lab runs it: the artifact's path."""
    out = tmp_path_factory.mktemp("cli-design") / "controller.json"
    r = subprocess.run([sys.executable, "-m", "gspd", "design", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out
