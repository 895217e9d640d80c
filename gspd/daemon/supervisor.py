"""The mode machine: STARTING → RUNNING ⇄ SAFE, RUNNING → DEGRADED ⇄ SAFE, and STOPPING; its
transitions as a table.

Pure: each tick it takes the time, the fault bits and whether a fresh frame came, and answers what
the servos do (`control`, `hold` the last pulses, or slew to the `safe_pose`) and what happened
(events for the journal and telemetry). Faults latch until recovery, and a fault is reported as new
once per episode, not on every flicker. In SAFE the last pulses are held for `safe.hold_s`, then the
servos go to the safe pose; once the data has been good for `safe.recover_s`, RUNNING resumes
(servo_unresponsive again and again: each spell twice the last, up to BACKOFF_MAX_S).
DEGRADED (the loop guard handed the gimbal to the fallback baseline) is left by a reset command or
a restart: a fault in it goes to SAFE as from RUNNING, and recovery comes back to DEGRADED. A reset
in SAFE with no fault active resumes RUNNING at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .faults import FAULTS, fault_names

UNRESPONSIVE = FAULTS["servo_unresponsive"] & ~0xFFFF  # its own bit (the MAVLink bits below 16 are shared)
BACKOFF_MAX_S = 30.0  # the longest SAFE spell a servo_unresponsive repeated back to back waits for
BACKOFF_CLEAR_S = 30.0  # this long in control without it, and the next one waits recover_s again

# (from, trigger, to, reason); "*" is any mode; a reason of None is the trigger's own.
TRANSITIONS = (
    ("STARTING", "healthy", "RUNNING", "start-up complete"),
    ("RUNNING", "fault", "SAFE", None),
    ("DEGRADED", "fault", "SAFE", None),
    ("RUNNING", "degrade", "DEGRADED", None),
    ("SAFE", "recovered", "RUNNING", "data good for recover_s"),
    ("SAFE", "recovered_degraded", "DEGRADED", "data good for recover_s (degraded until a reset or a restart)"),
    ("DEGRADED", "reset", "RUNNING", "reset command"),
    ("SAFE", "reset", "RUNNING", "reset command, no fault active"),
    ("*", "stop", "STOPPING", None),
)
OUTPUT = {"STARTING": "hold", "RUNNING": "control", "DEGRADED": "control", "SAFE": "hold", "STOPPING": "safe_pose"}
CONTROLLING = ("RUNNING", "DEGRADED")


@dataclass
class Event:
    kind: str
    fields: dict = field(default_factory=dict)


class Supervisor:
    def __init__(self, safe: dict):
        self.hold_s, self.recover_s = safe["hold_s"], safe["recover_s"]
        self.mode = "STARTING"
        self.faults = 0  # latched since the last recovery
        self.degraded = False  # latched until a restart
        self._good_since: float | None = None
        self._fault_since = 0.0
        self.active = 0  # this tick's fault bits
        # servo_unresponsive back to back (the servos' supply still off): each SAFE spell waits twice
        # the last, so the servos sit at the safe pose rather than wherever the loop drove them when
        # the supply comes back
        self._unresponsive = 0  # such episodes since control last lasted BACKOFF_CLEAR_S
        self._controlling_since = 0.0

    def _fire(self, trigger: str, reason: str | None, events: list[Event]) -> bool:
        for frm, trig, to, why in TRANSITIONS:
            if trig == trigger and frm in (self.mode, "*"):
                events.append(Event("transition", {"from": self.mode, "to": to, "reason": why or reason}))
                self.mode = to
                return True
        return False

    def step(self, now: float, bits: int, fresh: bool) -> list[Event]:
        """One tick's faults; the events it causes, in order. `self.mode` and `output()` then say
        what the daemon does this tick (a transition to RUNNING: restart the pipeline bumplessly)."""
        events: list[Event] = []
        self.active = bits
        newly = bits & ~self.faults
        if self.mode in CONTROLLING and now - self._controlling_since >= BACKOFF_CLEAR_S:
            self._unresponsive = 0
        if bits:
            self.faults |= bits
            self._good_since = None
            if newly:
                events.append(Event("fault", {"new": fault_names(newly)}))
            if self.mode in CONTROLLING:
                self._unresponsive += bool(bits & UNRESPONSIVE)
                self._fire("fault", ",".join(fault_names(bits)), events)
                self._fault_since = now
        elif self.mode == "SAFE" and self._good_since is None:
            self._good_since = now
        if self.mode == "STARTING" and not bits and fresh:
            self.faults = 0
            self._fire("healthy", None, events)
            self._controlling_since = now
        elif self.mode == "SAFE" and self._good_since is not None and now - self._good_since >= self.recover_wait():
            sticky = FAULTS["degraded"] if self.degraded else 0
            events.append(Event("recovered", {"cleared": fault_names(self.faults & ~sticky),
                                              "waited_s": round(now - self._good_since, 3)}))
            self.faults = sticky
            self._fire("recovered_degraded" if self.degraded else "recovered", None, events)
            self._controlling_since = now
        return events

    def recover_wait(self) -> float:
        """How long the data must be good before SAFE resumes control: recover_s, doubled for each
        servo_unresponsive after the first in a row (at most BACKOFF_MAX_S)."""
        if not self.faults & UNRESPONSIVE or self._unresponsive <= 1:
            return self.recover_s
        return min(self.recover_s * 2.0 ** (self._unresponsive - 1), max(BACKOFF_MAX_S, self.recover_s))

    def degrade(self, reason: str) -> list[Event]:
        """The loop guard tripped: the fallback takes over, for good (until a restart)."""
        events: list[Event] = []
        if self.mode == "RUNNING":
            self.degraded = True
            self.faults |= FAULTS["degraded"]
            events.append(Event("fault", {"new": ["degraded"]}))
            self._fire("degrade", reason, events)
        return events

    def reset(self) -> list[Event]:
        """The reset command: DEGRADED → RUNNING; SAFE → RUNNING when no fault is active this tick,
        the loop guard's latch (a DEGRADED before the fault) cleared with the rest: the operator's
        reset is the action DEGRADED waits for."""
        events: list[Event] = []
        if self.mode == "DEGRADED":
            self.degraded = False
            self.faults &= ~FAULTS["degraded"]
            self._fire("reset", None, events)
        elif self.mode == "SAFE" and not self.active:
            events.append(Event("recovered", {"cleared": fault_names(self.faults)}))
            self.faults = 0
            self.degraded = False
            self._good_since = None
            self._unresponsive = 0  # the operator says the servos are back
            self._fire("reset", None, events)
        return events

    def output(self, now: float) -> str:
        if self.mode == "SAFE":
            return "safe_pose" if now - self._fault_since >= self.hold_s else "hold"
        return OUTPUT[self.mode]

    def stop(self, reason: str) -> list[Event]:
        events: list[Event] = []
        self._fire("stop", reason, events)
        return events
