"""The units pass `systemd-analyze verify`, and gspd.service's exposure stays at or below 2.5."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
UNITS = ("gspd.service", "gspd-virtual.service", "gspd-virtual-rig.service")
NO_SYSTEMD = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze on this machine")


def installed(tmp_path: Path) -> list[Path]:
    """The units as installed: /opt/gspd is where the README puts the checkout."""
    out = []
    for u in UNITS:
        p = tmp_path / u
        p.write_text((ROOT / "systemd" / u).read_text().replace("/opt/gspd", str(ROOT)))
        out.append(p)
    return out


@NO_SYSTEMD
def test_units_verify(tmp_path):
    r = subprocess.run(["systemd-analyze", "verify", *map(str, installed(tmp_path))], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@NO_SYSTEMD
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
    # An unplug is the daemon's to handle: the unit neither stops with a device nor needs one to start,
    # and udev asks for the unit again when a device appears.
    assert not {"BindsTo", "Requires", "Requisite", "PartOf"} & set(directives)
    rules = (ROOT / "systemd/99-gspd.rules").read_text()
    assert rules.count('ENV{SYSTEMD_WANTS}+="gspd.service"') == 2
    assert rules.count('ENV{ID_MM_DEVICE_IGNORE}="1"') == 2  # ModemManager's probes would hold the ports


def _exec_lines(unit: str, key: str) -> list[str]:
    return [ln.split("=", 1)[1] for ln in unit.splitlines() if ln.startswith(key + "=")]


@pytest.mark.hil
def test_the_virtual_bench_works_as_installed(tmp_path):
    """The README's install of the bench units, on a scratch root: the shipped config in <root>/etc/gspd,
    the rig's ports in <root>/run/gspd-sim, the state in <root>/var/lib/gspd; the units' own ExecStartPre
    and ExecStart lines run (paths substituted), and the daemon reaches RUNNING on the virtual rig."""
    import os
    import signal
    import socket
    import sys
    import time

    root = tmp_path / "root"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subst = {"/opt/gspd/.venv/bin/python": sys.executable, "/opt/gspd/.venv/bin/gspd": f"{sys.executable} -m gspd",
             "/opt/gspd": str(ROOT), "/etc/gspd": str(root / "etc/gspd"), "/run/gspd-sim": str(root / "run/gspd-sim"),
             "/var/lib/gspd": str(root / "var/lib/gspd"), "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{port}"}

    def install(text: str) -> str:
        for a, b in subst.items():
            text = text.replace(a, b)
        return text

    for d in ("etc/gspd", "var/lib/gspd"):  # ConfigurationDirectory=, StateDirectory=
        (root / d).mkdir(parents=True)
    (root / "etc/gspd/gspd-virtual.toml").write_text(install((ROOT / "systemd/gspd-virtual.toml").read_text()))
    rig_unit = install((ROOT / "systemd/gspd-virtual-rig.service").read_text())
    daemon_unit = install((ROOT / "systemd/gspd-virtual.service").read_text())
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    sim = subprocess.Popen(_exec_lines(rig_unit, "ExecStart")[0], shell=True, env=env, start_new_session=True,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    daemon = None
    try:
        for pre in _exec_lines(daemon_unit, "ExecStartPre"):  # waits for the ports, designs the controller
            r = subprocess.run(pre, shell=True, env=env, capture_output=True, text=True, timeout=300)
            assert r.returncode == 0, (pre, r.stdout, r.stderr)
        assert (root / "var/lib/gspd/controller.json").exists()
        daemon = subprocess.Popen(_exec_lines(daemon_unit, "ExecStart")[0] + " --duration 8", shell=True, env=env,
                                  start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, err = daemon.communicate(timeout=60)
        assert daemon.returncode == 0, err
        assert "to=RUNNING" in err and "to=SAFE" not in err, err
        # a restart keeps the artifact; one after the config changed designs it again (the daemon refuses a stale one)
        art, conf = root / "var/lib/gspd/controller.json", root / "etc/gspd/gspd-virtual.toml"
        designed = art.stat().st_mtime_ns
        design_pre = [pre for pre in _exec_lines(daemon_unit, "ExecStartPre") if " design " in pre]
        assert len(design_pre) == 1
        assert subprocess.run(design_pre[0], shell=True, env=env, capture_output=True, timeout=300).returncode == 0
        assert art.stat().st_mtime_ns == designed
        later = time.time() + 5.0
        os.utime(conf, (later, later))
        r = subprocess.run(design_pre[0], shell=True, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "wrote" in r.stdout and art.stat().st_mtime_ns != designed, r.stderr
    finally:
        for p in (daemon, sim):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                p.wait(10)
        time.sleep(0.1)
