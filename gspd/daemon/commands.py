"""The command room: zenoh queries in, replies out, the control loop never waits.

A thread of its own takes the queries on gspd/<rig>/cmd/** from the queryable's channel (never in a
zenoh callback), rate-limits them, parses them (gspd.commands), and hands what passes to the
control thread through a bounded deque. It works in the loop's idle time: the loop kicks it after
each tick (as it kicks the telemetry thread), and it then spends at most `BUDGET_S` before waiting
for the next kick, so its share of the GIL never lands on a tick's start; queries wait meanwhile in
zenoh's own channel, outside Python. The control thread takes at most `PER_TICK` a tick, applies
them (`apply`: the reference generator, the pipelines, the supervisor) and sets each one's reply;
the command thread waits for that reply at most `commands.reply_timeout_s`. A flood is refused at
the rate limiter, in the command thread, and costs the loop nothing but the GIL it takes.
"""

from __future__ import annotations

import collections
import math
import threading
import time

from ..commands import Command, RateLimiter, Reply, parse
from ..config import AXES
from ..control.reference import FOLLOW, LOCK

PER_TICK = 4  # commands the control thread applies in one tick
BUDGET_S = 0.001  # the command thread's work per kick


class Pending:
    __slots__ = ("command", "done", "reply")

    def __init__(self, command: Command):
        self.command = command
        self.done = threading.Event()
        self.reply: Reply | None = None

    def finish(self, reply: Reply) -> None:
        self.reply = reply
        self.done.set()


class CommandServer:
    def __init__(self, c: dict, clock=time.monotonic):
        self.limiter = RateLimiter(c["rate_per_s"], c["burst"])
        self.timeout = c["reply_timeout_s"]
        self.inbox: collections.deque = collections.deque(maxlen=64)
        self.clock = clock
        self.counts = collections.Counter()
        self._queryable = None
        self._thread: threading.Thread | None = None
        self._kick = threading.Event()
        self._stop = False

    # ---- command thread -----------------------------------------------------------------------
    def attach(self, session, prefix: str) -> None:
        """Declare the queryable on the telemetry session and start serving it (again, after a `close`)."""
        self._stop = False
        self._queryable = session.declare_queryable(f"{prefix}/cmd/**")
        self._thread = threading.Thread(target=self._serve, args=(self._queryable, prefix), name="gspd-commands", daemon=True)
        self._thread.start()

    def kick(self) -> None:
        """The loop has finished a tick: the command thread may use the idle time."""
        self._kick.set()

    def _serve(self, queryable, prefix: str) -> None:
        while not self._stop:
            self._kick.wait(0.05)  # a loop that is not ticking (STARTING, a stall) still gets answers
            self._kick.clear()
            end = time.monotonic() + BUDGET_S
            while time.monotonic() < end:
                try:
                    query = queryable.try_recv()
                except Exception:  # noqa: BLE001 - undeclared at close: the channel ends
                    return
                if query is None:
                    break
                self._answer(query, prefix)

    def _answer(self, query, prefix: str) -> None:
        key = str(query.key_expr)
        verb = key[len(prefix) + 5:] if key.startswith(prefix + "/cmd/") else key
        payload = query.payload.to_bytes() if query.payload is not None else None
        reply = self.handle(verb, payload)
        try:
            query.reply(query.key_expr, reply.to_json())
        except Exception:  # noqa: BLE001 - the querier left; nothing to answer
            self.counts["reply_errors"] += 1

    def handle(self, verb: str, payload: bytes | None) -> Reply:
        """Rate-limit (before any parsing: a flood costs a token check each), parse, hand over, wait
        for the loop's answer (bounded)."""
        self.counts["received"] += 1
        if not self.limiter.allow(self.clock()):
            self.counts["denied"] += 1
            return Reply(verb[:40], "denied", f"rate limited: more than {self.limiter.rate:g} commands a second "
                                              f"(burst {self.limiter.burst:g}; commands.rate_per_s)")
        parsed = parse(verb, payload)
        if isinstance(parsed, Reply):
            self.counts[parsed.result] += 1
            return parsed
        pending = Pending(parsed)
        self.inbox.append(pending)
        if not pending.done.wait(self.timeout):
            self.counts["failed"] += 1
            return Reply(verb, "failed", f"the control loop did not take it within {self.timeout:g} s")
        self.counts[pending.reply.result] += 1
        return pending.reply

    def close(self) -> None:
        self._stop = True
        self._kick.set()
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:  # noqa: BLE001 - the session is going anyway
                pass
            self._queryable = None
        if self._thread is not None:
            self._thread.join(1.0)

    # ---- control thread -----------------------------------------------------------------------
    def take(self) -> list[Pending]:
        out = []
        while self.inbox and len(out) < PER_TICK:
            try:
                out.append(self.inbox.popleft())
            except IndexError:
                break
        return out


def _clamped(d, a: dict) -> str:
    """What an attitude command cannot have: past commands.<axis>_limit_deg, or past the servo's reach
    from where the base is now (the pulse range, servos.<axis>.pulse_min_us / pulse_max_us)."""
    ref, out = d.reference, []
    for name, x in a["angles"].items():
        i = AXES.index(name)
        lock = a["lock"][name]
        if ref.past_travel(i, x, lock):
            frame = "earth frame" if lock and name != "yaw" else "from the vehicle"
            out.append(f"{name} to ±{math.degrees(ref.lim.travel[i]):.1f}° {frame} (commands.{name}_limit_deg)")
            continue
        goal = x if lock else ref.center[i] + x
        if not ref.reachable(i, goal):
            edge = math.degrees(ref.clamp(i, goal, earth=lock))
            out.append(f"{name} to {edge:+.1f}°, the servo's reach of ±{math.degrees(ref.lim.reach[i]):.1f}° "
                       f"from the base's {math.degrees(ref.base[i]):+.1f}° (servos.{name} pulse range)")
    return "clamped: " + "; ".join(out) if out else ""


def apply(d, cmd: Command) -> Reply:
    """Carry out one command on the daemon `d` (control thread). Pointing commands are taken in any
    mode but STOPPING (they act when control resumes); the reply says when they wait."""
    mode, ref, v = d.mode, d.reference, cmd.verb
    if mode == "STOPPING":
        return Reply(v, "denied", "the daemon is stopping")
    waits = "" if d.controlling else f"; the rig is {mode}: it acts when control resumes"
    a = cmd.args
    if v == "attitude":
        for name, angle in a["angles"].items():
            i = AXES.index(name)
            if a["lock"][name]:
                ref.set_axis(i, LOCK, angle)
            else:
                ref.set_axis(i, FOLLOW, angle, deadband=0.0, speed=math.inf)
        return Reply(v, "accepted", _clamped(d, a) + waits)
    if v == "rate":
        for name, rate in a["rates"].items():
            ref.set_rate(AXES.index(name), rate)
        return Reply(v, "accepted", f"for {ref.lim.rate_timeout_s:g} s unless renewed" + waits)
    if v == "neutral":
        ref.set_axis(0, LOCK, 0.0)
        ref.set_axis(2, LOCK, 0.0)
        ref.set_axis(1, FOLLOW, 0.0)
        return Reply(v, "accepted", "level, yaw with the vehicle" + waits)
    if v == "retract":
        for i in range(3):
            ref.set_axis(i, FOLLOW, d.safe_angles[i])
        return Reply(v, "accepted", "the safe pose relative to the vehicle" + waits)
    if v == "follow":
        i = AXES.index(a["axis"])
        if a["enabled"]:
            ref.set_axis(i, FOLLOW, a["offset"], deadband=a["deadband"], speed=a["speed"], lpf_hz=a["lpf_hz"])
            return Reply(v, "accepted", waits.lstrip("; "))
        ref.hold(i)
        return Reply(v, "accepted", "locked where it points" + waits)
    if v == "configuration":
        return d.switch_configuration(a["name"])
    if v == "tare":
        return Reply(v, "unsupported", "taring mid-run would jump the attitude under the loop: set ahrs.tare = true "
                                       "and restart with the platform level and still")
    if v == "reset":
        return d.reset()
    return Reply(v, "unsupported", "no handler")
