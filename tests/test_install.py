"""gspd as a plain `pip install` has it: no test extras (no slycot), the design still works."""

import pytest
import json
import subprocess
import sys

pytestmark = pytest.mark.design  # LMI syntheses or closed loops on designed controllers

BLOCK_SLYCOT = (
    "import sys; sys.modules['slycot'] = None\n"  # `import slycot` now raises ImportError, as without the package
    "import control\n"
    "assert not control.slycot_check(), 'slycot still importable'\n"
    "from gspd.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def test_design_needs_no_slycot(tmp_path):
    out = tmp_path / "controller.json"
    r = subprocess.run([sys.executable, "-c", BLOCK_SLYCOT, "design", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "9/9 stable" in r.stdout
    art = json.loads(out.read_text())
    assert art["design"]["closed_loop_discrete"]["stable"]
