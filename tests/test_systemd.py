"""The units pass `systemd-analyze verify`, and gspd.service's exposure stays at or below 2.5."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNITS = ("gspd.service", "gspd-virtual.service", "gspd-virtual-rig.service")
pytestmark = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze on this machine")


def installed(tmp_path: Path) -> list[Path]:
    """The units as installed: /opt/gspd is where the README puts the checkout."""
    out = []
    for u in UNITS:
        p = tmp_path / u
        p.write_text((ROOT / "systemd" / u).read_text().replace("/opt/gspd", str(ROOT)))
        out.append(p)
    return out


def test_units_verify(tmp_path):
    r = subprocess.run(["systemd-analyze", "verify", *map(str, installed(tmp_path))], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_gspd_service_exposure(tmp_path):
    unit = installed(tmp_path)[0]
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True, text=True)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    assert float(m.group(1)) <= 2.5
    text = unit.read_text()
    directives = [l.split("=")[0] for l in text.splitlines() if l and not l.startswith("#")]
    assert "RestrictRealtime" not in directives and "PrivateDevices" not in directives  # they break SCHED_FIFO, /dev/tty*
    assert "Type=notify" in text and "WatchdogSec=" in text and "RestartPreventExitStatus=78" in text
