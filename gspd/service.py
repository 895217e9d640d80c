"""systemd integration and process set-up: sd_notify by its documented datagram protocol, the
watchdog interval, real-time scheduling of the control thread only, memory locking, GC policy."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import signal
import socket
import sys

# What ends a gspd process cleanly (the daemon parks the servos, a recorder closes its file): SIGINT,
# SIGTERM, and SIGHUP, which a terminal sends when the ssh session it runs in drops.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def notify(message: str) -> bool:
    """Send one sd_notify datagram (READY=1, WATCHDOG=1, STATUS=…, STOPPING=1); False when not under systemd."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    if path.startswith("@"):
        path = "\0" + path[1:]  # abstract namespace (sd_notify(3))
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(path)
            s.sendall(message.encode())
        return True
    except OSError:
        return False


def watchdog_interval() -> float | None:
    """A quarter of WATCHDOG_USEC in seconds (ping that often), or None when the watchdog is off.
    sd_watchdog_enabled(3) asks for at least every half; a quarter leaves a loaded machine's
    scheduling stalls three quarters of the interval before systemd would kill a live loop."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and int(pid) != os.getpid()):
        return None
    return int(usec) / 4e6


def leave_realtime(rt: dict) -> list[str]:
    """For a background thread the control thread started (a thread inherits its creator's
    SCHED_FIFO and CPU pinning): the normal policy and the process's other CPUs, so that neither it
    nor a process it starts competes with the ticks at their priority or on their CPU."""
    done = []
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            done.append("SCHED_OTHER")
    except (AttributeError, OSError):
        pass
    others = set(range(os.cpu_count() or 1)) - {rt["cpu"]}
    if rt["cpu"] >= 0 and others:
        try:
            os.sched_setaffinity(0, others)
            done.append(f"cpus {sorted(others)}")
        except OSError:
            pass
    return done


def apply_realtime(rt: dict) -> list[str]:
    """Set up the calling (control) thread; returns what was applied or refused, for the journal."""
    done = []
    sys.setswitchinterval(rt["switch_interval_s"])
    done.append(f"switchinterval {rt['switch_interval_s']} s")
    if rt["cpu"] >= 0:
        try:
            os.sched_setaffinity(0, {rt["cpu"]})
            done.append(f"cpu {rt['cpu']}")
        except OSError as exc:
            done.append(f"cpu {rt['cpu']} refused: {exc.strerror}")
    if rt["mlockall"]:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        MCL_CURRENT, MCL_FUTURE = 1, 2
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            done.append("mlockall")
        else:
            done.append(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
    if rt["sched_fifo_priority"] > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt["sched_fifo_priority"]))  # this thread only
            done.append(f"SCHED_FIFO {rt['sched_fifo_priority']}")
        except OSError as exc:
            done.append(f"SCHED_FIFO refused: {exc.strerror}")
    if rt["gc"] != "default":
        gc.collect()
        gc.freeze()  # everything allocated at start-up moves to the permanent generation
        if rt["gc"] == "disable":
            gc.disable()
        else:
            gc.set_threshold(50_000, 50, 100)
        done.append(f"gc {rt['gc']}")
    return done
