"""A process that used zenoh exits with its own exit code: what its native threads do as the
interpreter exits must not abort it (a daemon's unit would read as failed, a recording's exit code
as a crash)."""

import subprocess
import sys

import pytest

CLOSE_RIGHT_AFTER_UP = """
import sys, time
from gspd.config import load_config
from gspd.telemetry import Telemetry
t = Telemetry(sys.argv[1], dict(load_config(None)["telemetry"], mode="peer", listen="", connect=""))
t.open()
end = time.monotonic() + 10
while t.state != "up" and time.monotonic() < end:
    time.sleep(0.01)
for i in range(50):
    t.submit("telemetry", {"i": i}); t.kick(); time.sleep(0.005)
t.close()
print(t.state, t.published)
"""


@pytest.mark.parametrize("runs", [pytest.param(10), pytest.param(80, marks=pytest.mark.slow)])
def test_a_process_that_closes_its_telemetry_exits_cleanly(runs):
    """The rivals' claims came in a callback on zenoh's threads: as the session closed, our own
    claim's DELETE reached it, and where that was as the interpreter exited, the process aborted
    (SIGABRT, "FATAL: exception not rethrown"): 13 of 80 processes that close right after coming up
    (2 of 40 under load before that), and once a `gspd run` after parking, in the hang-up HIL test.
    Drained from a ring by the publisher thread now: none of 80. Ten runs catch the old code with
    a probability of 0.84."""
    for i in range(runs):
        p = subprocess.run([sys.executable, "-c", CLOSE_RIGHT_AFTER_UP, f"exits{i}"], capture_output=True, text=True, timeout=60)
        assert p.returncode == 0 and p.stdout.split()[0] == "up", (i, p.returncode, p.stdout, p.stderr[-500:])
