"""The daemon, in rooms: `core.Daemon` orders a tick; `scheduler` keeps its deadlines, `guard`
vets AHRS frames, `faults` names what is wrong, `supervisor` runs the modes, `injector` injects
test faults, `reporter` speaks (journal, zenoh, systemd), `timing` measures. Links: `gspd.io.devices`."""

from .core import EXIT_UNAVAILABLE, Daemon, ListenInUse
from .faults import FAULTS, LIMIT_BITS, fault_names
from .guard import EventWindow, framing_errors
from .timing import Timing

__all__ = ["Daemon", "EXIT_UNAVAILABLE", "EventWindow", "FAULTS", "LIMIT_BITS", "ListenInUse", "Timing", "fault_names",
           "framing_errors"]
