"""`gspd run`: the fixed-rate control loop. `Daemon` only orders the work of a tick; each job has
its room: links (`gspd.io.devices`), the frame guard, fault rules, the mode supervisor, the tick
scheduler, the injector and the reporter (this package).

A tick: poll the links (open, hand-shake: never blocking), take the AHRS frames through the guard,
detect faults, let the supervisor decide the mode, then control / hold / slew to the safe pose, write
the pulses, solve the next outer QP ahead, and queue telemetry. Between ticks the loop waits for the
deadline reading the AHRS as its bytes arrive, and pings systemd's watchdog: the loop's liveness, in
every mode, so that SAFE and STARTING spells (an unplugged AHRS, reopen backoff) are the daemon's
to handle; health goes in STATUS= and the telemetry. SIGTERM/SIGINT: park at the safe pose, exit 0.
"""

from __future__ import annotations

import collections
import json
import math
import os
import select
import signal
import sys
import threading
import time

import numpy as np

from .. import service
from ..commands import Reply
from ..config import AXES, Config, credentials, tls_files
from ..control.estimator import RESYNC_S, sway_hz
from ..control.limits import servo_reach
from ..control.pipeline import CONFIGURATIONS, Pipeline, guard_fallback
from ..control.reference import Limits, ReferenceGenerator
from ..design.artifact import artifact_for
from ..io.devices import rig_links
from ..io.ports import PortLost
from ..telemetry import SCHEMA_VERSION, Telemetry, endpoint_list, listen_conflicts, who_holds
from .faults import UNRESPONSIVE_WINDOW_S, Observations, detect, fault_names
from .guard import FrameGuard
from .headingwatch import HeadingWatch
from .injector import Injector
from .loopguard import LoopGuard
from .commands import CommandServer, apply as apply_command
from .reporter import Reporter, Stabilization
from .scheduler import TickScheduler
from .supervisor import CONTROLLING, Supervisor
from .swayadopt import Adoption, SwayAdopter, config_lines, describe as describe_sway
from .swaywatch import SwayWatch
from .timing import Timing
from .zenohlog import Refusals, ZenohLogTap

EXIT_UNAVAILABLE = 69  # sysexits.h EX_UNAVAILABLE: a resource the daemon needs is taken


class ListenInUse(Exception):
    """A telemetry listen endpoint is taken (another gspd on this machine?)."""


_STDERR = threading.Lock()


def stderr_line(s: str) -> None:
    """One whole line to stderr (the journal's line), in one write under a lock: the device threads,
    the reporter and the loop log at once, and print's text and newline, written apart, interleaved."""
    with _STDERR:
        sys.stderr.write(s + "\n")
        sys.stderr.flush()


def zenoh_auth(cfg: Config) -> dict | None:
    """With commands secured (commands.credentials_file): the daemon's usrpwd identity, the dictionary
    every peer must authenticate against, and the users whose queries on cmd/** zenoh drops."""
    c = cfg["commands"]
    if not (c["enabled"] and c["credentials_file"]):
        return None
    path = cfg.path_of(c["credentials_file"])
    creds = credentials(path)
    readers = sorted(u for u in creds if u not in c["users"] and u != c["user"])
    return {"user": c["user"], "password": creds[c["user"]], "dictionary_file": str(path.resolve()),
            "deny_commands": readers, "rig": cfg["rig"]["name"]}


class Daemon:
    def __init__(self, cfg: Config, *, log=None, status_lines: bool = False):
        self.cfg = cfg
        self.log = log or stderr_line
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        self.configuration = cfg["controller"]["configuration"]
        self.artifact = artifact_for(cfg)  # ArtifactError: refuse to start
        tel = cfg["telemetry"]
        if tel["mode"] != "off":
            taken = listen_conflicts(endpoint_list(tel["listen"]))
            if taken:
                raise ListenInUse(f"telemetry.listen: {taken[0]} {who_holds(taken[0])}")
        self.ahrs, self.servo = rig_links(cfg, int(round(self.dt * 1e6)), cfg["ahrs"]["tare"], self.log)
        c = cfg["commands"]
        self.reference = ReferenceGenerator(Limits(
            travel=tuple(math.radians(c[f"{a}_limit_deg"]) for a in AXES), vmax=math.radians(c["max_rate_dps"]),
            amax=math.radians(c["max_accel_dps2"]), rate_timeout_s=c["rate_timeout_s"], reach=servo_reach(cfg),
            follow_hz=c["follow_lpf_hz"]))
        # every configuration a command may switch to, built now (an OSQP setup mid-run would overrun a tick)
        kind = self.artifact.meta.get("kind") if self.artifact else None
        names = [n for n in CONFIGURATIONS if "/" not in n or (kind and n.endswith("/" + kind))]
        if not c["enabled"]:
            names = [self.configuration]
        self.pipelines = {n: Pipeline(cfg, n, self.artifact if "/" in n else None, reference=self.reference) for n in names}
        self.pipeline = self.primary = self.pipelines[self.configuration]  # `pipeline`: the one running
        self.limits = self.pipeline.limits
        g = cfg["guard"]
        self.loopguard = None
        if g["enabled"] and (self.primary.double or c["enabled"]):
            from ..design.guardbounds import guard_bounds  # the whole loop's linear model: numpy only

            self.guard_bounds = {n: guard_bounds(cfg, self.artifact, n) for n, p in self.pipelines.items() if p.double}
            self.loopguard = LoopGuard(g, self.dt, self.guard_bounds.get(self.configuration))
        self.fallback = guard_fallback(cfg, self.reference) if self.loopguard else None  # not mid-run
        self.safe_angles = [math.radians(cfg["safe"][f"{a}_deg"]) for a in AXES]
        self.commands = CommandServer(c) if c["enabled"] else None
        auth, tls = zenoh_auth(cfg), tls_files(cfg.raw, cfg.source)
        # what zenoh's ACL, authentication and TLS refuse, read from its log (gspd.daemon.zenohlog): secured commands only
        self.refusals = Refusals() if c["enabled"] and (auth or tls) and tel["mode"] != "off" else None
        self.telemetry = Telemetry(cfg["rig"]["name"], tel, on_state=self._telemetry_state, auth=auth, tls=tls,
                                   commands=self.commands)
        self.reporter = Reporter(self.telemetry, self.log, tel["decimation"], status_lines)
        self.supervisor = Supervisor(cfg["safe"])
        self.guard = FrameGuard(self.dt, cfg["estimator"]["max_jump_deg"])
        self.injector = Injector(cfg["inject"])
        self.stabilization = Stabilization(int(round(cfg["loop"]["rate_hz"])))
        self._stab_error = np.zeros(3)
        self.sway = SwayWatch(cfg["loop"]["rate_hz"], sway_hz(cfg))
        self.heading = HeadingWatch() if cfg["ahrs"]["compass"] else None  # a compass the servos' magnets pull
        self.sway_model = sway_hz(cfg)  # what the double loops' estimator models (Hz per axis; 0: none)
        self._sway_worker = None  # the process that checks a measured sway (gspd.design.swaycheck), while it runs
        self.adopter = SwayAdopter(self._build_sway, self.sway_model) \
            if cfg["estimator"]["sway_adopt"] and any(p.double for p in self.pipelines.values()) else None
        self.timing = Timing()
        self.counters: collections.Counter = collections.Counter()
        self.t = 0.0
        self._stop = False
        self._pulses = [int(round(self.limits.pulse_of(i, self.safe_angles[i]))) for i in range(3)]
        self.limits.last[:] = list(self._pulses)
        self._obs = Observations()
        self._overrun_streak = 0
        self._resyncs: collections.deque[float] = collections.deque()  # when the running estimator resynced
        self._max_error = math.radians(cfg["guard"]["max_error_deg"])
        self._unheld_since: float | None = None  # since when the attitude error has been beyond guard.max_error_deg
        self._unheld_said = False
        self._unheld_far = np.zeros(3)
        self._unheld_axis, self._unheld_off = 0, 0.0
        self._next_overrun_event = 0.0
        self._tick_compute_us = self._tick_jitter_us = 0.0  # the previous tick's, for the telemetry record
        self._sent_at = 0.0
        self._arrival: float | None = None
        self.ready_sent = False

    @property
    def mode(self) -> str:
        return self.supervisor.mode

    @property
    def controlling(self) -> bool:
        """RUNNING or DEGRADED: a pipeline commands the servos."""
        return self.supervisor.mode in CONTROLLING

    # ---- lifecycle ------------------------------------------------------------------------------
    def stop(self, *_: object) -> None:
        self._stop = True

    def event(self, kind: str, **fields) -> None:
        self.reporter.event(self.t, self.mode, self.supervisor.faults, kind, **fields)

    def _telemetry_state(self, state: str, detail: str) -> None:  # publisher thread: queue and log only
        if state == "up":
            self.event("telemetry", state="up")
        else:
            self.log(f"gspd: telemetry {state}: {detail}; control goes on, zenoh is retried in the background")

    def run(self, duration: float | None = None) -> int:
        # SIGHUP too: a `gspd run` in an ssh session that drops must park the servos, not die where they stand
        old = {s: signal.signal(s, self.stop) for s in service.STOP_SIGNALS}
        self.t0 = time.monotonic()
        try:
            if self.refusals is not None:
                try:  # before the session: its refusals are logged from then on
                    ZenohLogTap(self.refusals, self.log).start()
                except OSError as exc:  # no fd 1 to take over (a service started with stdout closed)
                    self.refusals = None
                    self.log(f"gspd: zenoh's refusals will not be events: its log cannot be read ({exc.strerror or exc})")
            self.telemetry.open()
            self.event("starting", configuration=self.configuration,
                       artifact=self.artifact.fingerprint if self.artifact else None)
            if self.loopguard is not None:
                for name, b in self.guard_bounds.items():
                    self.event("guard", configuration=name, **b.as_dict())
            for line in service.apply_realtime(self.cfg["realtime"]):
                self.log(f"gspd: realtime: {line}")
            if self.injector:
                self.event("inject", schedule=self.injector.schedule)
                self.log("gspd: WARNING: fault injection is configured ([[inject]]): this run will fault on purpose")
            self._loop(duration)
        finally:
            self._shutdown()
            for s, h in old.items():
                signal.signal(s, h)
        return 0

    def _shutdown(self) -> None:
        if self.timing.k:
            self.log("gspd: run summary: " + json.dumps(self.timing.summary(whole=True)))
        for e in self.supervisor.stop("signal" if self._stop else "duration reached"):
            self.event(e.kind, **e.fields)
        service.notify("STATUS=STOPPING: parking at the safe pose")
        service.notify("STOPPING=1")
        end = time.monotonic() + 1.5  # park: slew to the safe pose, bounded
        while time.monotonic() < end and self.servo.ready:
            self._to_safe_pose()
            if self._send() and all(abs(self.limits.pulse_of(i, self.safe_angles[i]) - self._pulses[i]) < 1 for i in range(3)):
                break
            time.sleep(self.dt)
        if self.ahrs.ready:
            self.ahrs.stop()
        self.ahrs.close()
        self.servo.close()
        self.telemetry.close()
        if self._sway_worker is not None and self._sway_worker.poll() is None:
            self._sway_worker.kill()  # a check under way is moot: nothing it finds would be used

    # ---- the loop -------------------------------------------------------------------------------
    def _loop(self, duration: float | None) -> None:
        rt = self.cfg["realtime"]
        spin = rt["spin_us"] * 1e-6
        frame_wait = rt["frame_wait_us"] * 1e-6
        wd = service.watchdog_interval()
        next_wd = next_status = 0.0
        sched = TickScheduler(self.dt, time.perf_counter())
        while not self._stop:
            self._arrival = None
            deadline = sched.deadline
            while True:  # wait for the deadline, reading the AHRS as its bytes arrive
                wait = deadline - spin - time.perf_counter()
                if wait <= 0:
                    break
                if self.ahrs.ready:
                    self._wait_frame(wait)
                else:
                    time.sleep(wait)
            while time.perf_counter() < deadline:  # spin, polling the AHRS so a frame's arrival is timed
                if self.ahrs.ready and self._arrival is None:
                    self._wait_frame(0.0)
            woke = time.perf_counter()
            jitter = woke - deadline  # the scheduler's lateness
            self.t = time.monotonic() - self.t0
            if duration is not None and self.t >= duration:
                break
            if self._arrival is None and self.ahrs.ready and self.controlling and frame_wait > 0:
                # No frame this period yet: it is usually a few hundred µs away. Wait for it, bounded,
                # rather than act on a 5 ms old sample (counted in the latency, not in the jitter).
                self._wait_frame(frame_wait)
            start = time.perf_counter()
            cpu_start = time.thread_time()  # CPU time of this thread: wall ≫ CPU means it was kept off the CPU
            fresh_arrival = self._arrival
            was_running = self.controlling
            self._tick(start)
            end = time.perf_counter()
            self.telemetry.kick()
            if self.commands is not None:
                self.commands.kick()
            latency = (self._sent_at - fresh_arrival) * 1e6 if fresh_arrival is not None and self._sent_at >= start else math.nan
            self._tick_compute_us, self._tick_jitter_us = (end - start) * 1e6, jitter * 1e6  # telemetry: every mode
            if was_running:  # only RUNNING ticks are the loop's timing
                self.timing.add(jitter * 1e6, (end - start) * 1e6, latency)
            missed = sched.finished(end, fresh_arrival, self.controlling).missed
            if not missed:
                self._overrun_streak = 0
            elif self.controlling:
                self.pipeline.coast(missed)  # the model goes through the periods the rig did without a tick
                if was_running:
                    self._overran(missed, end - start, jitter, start - woke, time.thread_time() - cpu_start)
            if wd and self.t >= next_wd:
                service.notify("WATCHDOG=1")  # the loop's liveness, in every mode: a hung loop still dies
                next_wd = self.t + wd
            if self.t >= next_status:
                self._status()
                next_status += 1.0

    def _overran(self, missed: int, compute: float, jitter: float, frame_wait: float, cpu: float) -> None:
        self.timing.overruns += 1
        self.timing.missed += missed
        self._overrun_streak += 1
        if self.t >= self._next_overrun_event:  # at most one a second: the why, not a flood
            self.event("overrun", compute_us=round(compute * 1e6), jitter_us=round(jitter * 1e6),
                       frame_wait_us=round(frame_wait * 1e6), cpu_us=round(cpu * 1e6),
                       missed=missed, overruns=self.timing.overruns)
            self._next_overrun_event = self.t + 1.0

    def _poll_links(self, now: float) -> None:
        if self.servo.poll(now):
            self.event("link", device="servo", state="up", version=self.servo.version)
        if self.ahrs.poll(now):
            self.guard.new_link(self.ahrs.decoder.stats)
            i = self.ahrs.info
            self.event("link", device="ahrs", state="up", firmware=i.firmware, hardware=i.hardware.strip(), serial=i.serial,
                       replaced=i.overridden())

    def _wait_frame(self, timeout: float) -> None:
        """Wait up to `timeout` for AHRS bytes; decode them; note when a frame completed."""
        try:
            ready, _, _ = select.select([self.ahrs.fileno()], [], [], timeout)
            if ready and self.ahrs.pump(readable=True):
                self._arrival = time.perf_counter()
        except (PortLost, OSError, ValueError):
            self._lose_ahrs(time.perf_counter())

    def _lose_ahrs(self, now: float) -> None:
        if self.ahrs.ready:
            self.ahrs.lose(now)
            self.event("link", device="ahrs", state="down")

    def _read_ahrs(self, now: float) -> bool:
        if not self.ahrs.ready:
            return False
        try:
            self.ahrs.pump()
        except PortLost:
            self._lose_ahrs(now)
            return False
        return self.guard.update(self.ahrs.take(), self.ahrs.decoder.stats, now)

    def _observe(self, fresh: bool) -> Observations:
        """This tick's observations, written into one preallocated record (the hot path allocates little)."""
        o, g, p = self._obs, self.guard, self.pipeline
        o.ahrs_ready, o.stale_ticks, o.servo_ready = self.ahrs.ready, g.stale, self.servo.ready
        o.corrupt_last_s, o.implausible_last_s, o.frame_rejected = len(g.corrupt), len(g.implausible), fresh and not g.frame_ok
        o.running, o.overrun_streak = self.controlling, self._overrun_streak
        o.solver_fail_streak = p.mpc.stats.fail_streak if p.double else 0
        while self._resyncs and self._resyncs[0] < self.t - UNRESPONSIVE_WINDOW_S:
            self._resyncs.popleft()
        o.resyncs_recent = len(self._resyncs)
        o.unheld_s = 0.0 if self._unheld_since is None else self.t - self._unheld_since
        return o

    def _watch_unheld(self) -> None:
        """Time how far the gimbal is from where it was commanded, on any axis: the controller's error
        against the reference, and on a locked axis whose base (as the estimator sees it) is itself
        beyond the servo's reach, what that reach took from the target. The reference generator holds
        such a goal at the edge of the reach, so a base estimate run off with a servo that turns the
        other way gives a reference the platform does follow; a target out of reach of a base within
        it (pitch -50° on a base pitched 20°) is an operator's, held at the edge as before. Beyond
        guard.max_error_deg for safe.unheld_s is servo_unresponsive (`_say_unheld` says why, once)."""
        far = self._unheld_far
        np.abs(self.pipeline.error, out=far)
        for i in range(3):
            far[i] = max(far[i], self.reference.reach_taken(i))
        worst = int(np.argmax(far))
        if far[worst] <= self._max_error:
            self._unheld_since, self._unheld_said = None, False
            return
        self._unheld_axis, self._unheld_off = worst, float(far[worst])
        if self._unheld_since is None:
            self._unheld_since = self.t

    def _say_unheld(self) -> None:
        """The event that explains a servo_unresponsive from safe.unheld_s, once, before its transition."""
        if self._unheld_said or self._obs.unheld_s < self.cfg["safe"]["unheld_s"]:
            return
        self._unheld_said = True
        a, off = AXES[self._unheld_axis], math.degrees(self._unheld_off)
        self.event("unheld", axis=a, off_deg=round(off, 1), seconds=self.cfg["safe"]["unheld_s"],
                   controller=self.pipeline.configuration,
                   reason=f"{a} stayed {off:.1f}° from where it was commanded for {self.cfg['safe']['unheld_s']:g} s "
                          f"(safe.unheld_s; beyond guard.max_error_deg) under {self.pipeline.configuration}: the servos do "
                          f"not move as commanded: the {a} servo turning the other way from servos.{a}.direction (gspd "
                          "identify checks it), jammed, unpowered or on another channel; the AHRS sitting otherwise than "
                          "ahrs.mount says (identify checks that too); or a base beyond the servo's reach")

    def _count_resyncs(self) -> None:
        """A resync of the running pipeline's estimator (gspd.control.estimator.RESYNC_S): an event
        saying what it means; safe.unresponsive_resyncs of them within the window are a fault."""
        est = self.pipeline.estimator
        if not est.resynced:
            return
        self._resyncs.append(self.t)
        far = [a for a, g in zip(AXES, est.resync_gap) if abs(g) > est.max_jump]
        self.event("resync", axes=far, gap_deg=[round(math.degrees(g), 1) for g in est.resync_gap],
                   reason=f"the attitude stayed more than {math.degrees(est.max_jump):g}° from where the estimator had the "
                          f"platform for {RESYNC_S:g} s ({', '.join(far) or 'all axes'}); the estimate restarts from the "
                          "sample. The servos did not move as commanded (their supply VS off? a servo jammed, unplugged, "
                          "on another channel, or turning the other way from its servos.<axis>.direction? the AHRS sitting "
                          "otherwise than ahrs.mount says?), or the base turned faster than the estimator models")

    def _tick(self, now: float) -> None:
        if self.commands is not None and self.commands.inbox:
            for p in self.commands.take():
                reply = apply_command(self, p.command)
                p.finish(reply)
                self.event("command", verb=reply.verb, result=reply.result, reason=reply.reason,
                           args={k: v for k, v in p.command.args.items()})
        if self.refusals is not None:
            for r in self.refusals.take():  # summed a second at a time: a flood of refusals is one event
                self.event("refused", **r)
        self._poll_links(now)
        fresh = self._read_ahrs(now)
        bits = detect(self._observe(fresh), self.cfg["safe"])
        self._say_unheld()
        was = self.mode
        for e in self.supervisor.step(now, bits, fresh):
            self.event(e.kind, **e.fields)
            if e.kind == "transition":
                service.notify(f"STATUS={e.fields['to']}: {e.fields['reason']}")
        if self.controlling and was not in CONTROLLING:
            self._begin_running()
        out = self.supervisor.output(now)
        g = self.guard
        if out == "control":
            self.reference.update(self.pipeline.t, self.pipeline.base_estimate())
            if self.injector:
                self.injector.apply(self.pipeline, self.t)
            self._pulses[:] = self.pipeline.tick(g.angles, g.rates, fresh)
            self._count_resyncs()
            self._watch_unheld()
            if self.pipeline is self.primary and self.primary.double and self.loopguard is not None:
                why = self.loopguard.update(self.pipeline.error, self.pipeline.correction, self.pipeline.ref_rate)
                if why is not None:
                    self._degrade(why)
        elif out == "safe_pose":
            self._to_safe_pose()
        sent = self._send()
        if self.controlling:
            self.pipeline.after_send()  # the next outer tick's QP, now that the pulses are on the wire
            if sent and not self.ready_sent:
                service.notify("READY=1")  # after the first good tick
                self.ready_sent = True
        base = self.pipeline.base_observed()
        # the platform's error, not its attitude: a pointing move or a followed turn is not base motion let through
        np.subtract(g.angles, self.pipeline.reference_now, out=self._stab_error)
        self.stabilization.add(base, self._stab_error)
        if fresh and self.controlling:
            self.sway.add(self.t, base)
            if self.heading is not None:
                self.heading.add(self.t, g.angles[1], self.pipeline.euler_rates[1], self.pipeline.servo[1])
        self.reporter.record(self.t, self.mode, self.supervisor.faults, fresh, g.angles, g.rates, self.pipeline,
                             self._pulses, self._tick_compute_us, self._tick_jitter_us)

    def _begin_running(self) -> None:
        """Bumpless: the pipeline restarts from the pulses the servos hold and the newest sample."""
        self.pipeline.start(list(self._pulses), self.guard.angles, self.guard.rates)
        if self.pipeline.double:
            self.pipeline.mpc.stats.fail_streak = 0
        if self.loopguard is not None:
            self.loopguard.reset()
        self._overrun_streak = 0
        self._resyncs.clear()  # a new episode: resyncs before the SAFE spell do not count in it
        self._unheld_since, self._unheld_said = None, False

    def _degrade(self, why: str) -> None:
        """The guard tripped: the fallback baseline takes the gimbal from the pulses just computed
        (bumpless: they go out this tick, and the baseline starts from them), until a restart."""
        for e in self.supervisor.degrade(why):
            self.event(e.kind, **e.fields)
            if e.kind == "transition":
                service.notify(f"STATUS=DEGRADED: {why}")
        self.fallback.take_over(self.primary, list(self._pulses), self.guard.angles, self.guard.rates)
        self.pipeline, self.limits = self.fallback, self.fallback.limits

    def switch_configuration(self, name: str) -> Reply:
        """The `configuration` command: another prebuilt pipeline takes the gimbal bumplessly."""
        if name == self.pipeline.configuration:
            return Reply("configuration", "accepted", f"{name} is already running")
        if name not in self.pipelines:
            kind = self.artifact.meta.get("kind") if self.artifact else None
            return Reply("configuration", "failed", f"{name} needs a {name.split('/')[1]} artifact; the loaded one is "
                         f"{kind or 'none'} (gspd design with design.kind, then controller.artifact)")
        if self.mode == "DEGRADED":
            return Reply("configuration", "denied", "DEGRADED: the loop guard holds the gimbal; send reset first")
        new = self.pipelines[name]
        if self.controlling:
            new.take_over(self.pipeline, list(self._pulses), self.guard.angles, self.guard.rates)
        self.pipeline = self.primary = new
        self.limits = new.limits
        self.configuration = name
        if self.loopguard is not None:
            if name in self.guard_bounds:
                self.loopguard.bounds = self.guard_bounds[name]
            self.loopguard.reset()
        return Reply("configuration", "accepted", f"{name} runs now (bumpless)")

    def reset(self) -> Reply:
        """The `reset` command: DEGRADED → RUNNING (the double loop takes the gimbal back); SAFE → RUNNING
        once no fault is active (as the supervisor's recovery would, now)."""
        mode = self.mode
        for e in self.supervisor.reset():
            self.event(e.kind, **e.fields)
        if mode == "DEGRADED" and self.mode == "RUNNING":
            self.primary.take_over(self.pipeline, list(self._pulses), self.guard.angles, self.guard.rates)
            self.pipeline, self.limits = self.primary, self.primary.limits
            if self.loopguard is not None:
                self.loopguard.reset()
            return Reply("reset", "accepted", f"{self.configuration} has the gimbal again")
        if mode == "SAFE":
            if self.mode == "SAFE":
                return Reply("reset", "failed", "faults still active: " + ",".join(fault_names(self.supervisor.active)))
            was = self.pipeline
            self.pipeline, self.limits = self.primary, self.primary.limits  # a DEGRADED before the fault is cleared too
            self._begin_running()
            return Reply("reset", "accepted", "no fault active: RUNNING"
                         + (f", {self.configuration} has the gimbal again" if was is not self.primary else ""))
        return Reply("reset", "accepted", f"nothing to reset ({mode})")

    def _to_safe_pose(self) -> None:
        """One slew-limited step toward the safe pose (through the same limits as every command)."""
        self.limits.last[:] = list(self._pulses)
        self.limits.apply(self.safe_angles, self._pulses)

    def _send(self) -> bool:
        if not self.servo.ready:
            return False
        try:
            if self.servo.send(self._pulses):
                self._sent_at = time.perf_counter()
                return True
            return False
        except PortLost:
            self.servo.lose(time.perf_counter())
            self.event("link", device="servo", state="down")
            return False

    # ---- status -----------------------------------------------------------------------------------
    def _build_sway(self, freqs: tuple[float, float, float]) -> Adoption:
        """Background thread: the loop with the sway modelled at `freqs` verified over the set, in a
        worker process (`gspd.design.swaycheck`; seconds of numpy in this process would hold the GIL
        against the ticks: 90 overruns on `make run`'s rig); where it holds, every double-loop
        pipeline built with it (tens of ms of Python, which yields the GIL every switch interval)."""
        import pickle
        import subprocess

        t0 = time.monotonic()
        service.leave_realtime(self.cfg["realtime"])  # this thread was started by the control thread
        names = [n for n, p in self.pipelines.items() if p.double]
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # one core, no BLAS pool spinning on the others
        proc = self._sway_worker = subprocess.Popen(
            [sys.executable, "-m", "gspd.design.swaycheck"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, start_new_session=True, env=env)
        out, err = proc.communicate(pickle.dumps((self.cfg, self.artifact, freqs, names if self.loopguard is not None else [])))
        try:
            kind, value = pickle.loads(out)
        except Exception:
            tail = err.decode(errors="replace").strip().splitlines()[-1:] or [f"exit {proc.returncode}"]
            raise RuntimeError(f"the check's worker process ended without a verdict ({tail[0]})") from None
        if kind != "ok":
            raise RuntimeError(value)
        v, bounds = value
        if not v.ok:
            return Adoption(freqs, False, v.reason, time.monotonic() - t0)
        pipes = {n: Pipeline(v.cfg, n, self.artifact, reference=self.reference) for n in names}
        return Adoption(freqs, True, v.reason, time.monotonic() - t0, pipes, bounds)

    def _adopt_sway(self) -> None:
        """At a status: propose a settled sway (RUNNING only), or switch to a verified one."""
        a = self.adopter
        done = a.take()
        if done is None:
            if self.mode == "RUNNING":
                freqs = a.consider(self.sway.lines, self.sway.span())
                if freqs is not None:
                    self.event("sway_model", state="checking", frequencies_hz=list(freqs), modelled_hz=list(self.sway_model),
                               reason=f"the base sways at {describe_sway(freqs)}: checking the loop with it over the uncertainty set")
            return
        if not done.ok:
            self.event("sway_model", state="refused", frequencies_hz=list(done.freqs), modelled_hz=list(self.sway_model),
                       seconds=round(done.seconds, 2), reason=done.reason)
            return
        running = self.pipeline is self.primary
        self.pipelines.update(done.pipelines)
        if self.loopguard is not None:
            self.guard_bounds.update(done.guard_bounds)
        new = self.pipelines.get(self.configuration, self.primary)
        if new is not self.primary:
            if running and self.controlling:
                new.take_over(self.primary, list(self._pulses), self.guard.angles, self.guard.rates)
            if running:
                self.pipeline, self.limits = new, new.limits
            self.primary = new
            if self.loopguard is not None and self.configuration in self.guard_bounds:
                self.loopguard.bounds = self.guard_bounds[self.configuration]
                self.loopguard.reset()
        self.sway_model = self.sway.modelled = done.freqs
        self.event("sway_model", state="adopted", frequencies_hz=list(done.freqs), seconds=round(done.seconds, 2),
                   reason=done.reason, config=config_lines(done.freqs),
                   advice=f"{self.configuration} models the sway at {describe_sway(done.freqs)} now (bumpless); "
                          f"to start with it: {config_lines(done.freqs)}, then gspd design")

    def _status(self) -> None:
        for e in self.sway.update():
            self.event("sway", **e)
        for e in self.heading.update() if self.heading is not None else ():
            self.event("heading", **e)
        if self.adopter is not None:
            self._adopt_sway()
        p = self.pipeline
        solver = None
        if p.double:
            s = p.mpc.stats
            solver = {"solves": s.solves, "solved": s.solved, "fallbacks": s.fallbacks, "weight_updates": s.weight_updates,
                      "iterations_max": s.iterations_max}
        dec = self.ahrs.decoder.stats if self.ahrs.decoder else None
        sv = self.servo
        status = {
            "v": SCHEMA_VERSION, "t": self.t, "mode": self.mode, "faults": self.supervisor.faults,
            "fault_names": fault_names(self.supervisor.faults),
            "configuration": self.pipeline.configuration, "artifact": self.artifact.fingerprint if self.artifact else None,
            "degraded_from": self.configuration if self.pipeline is not self.primary else None,
            "links": {"ahrs": "up" if self.ahrs.ready else "down", "servo": "up" if sv.ready else "down"},
            "link_problems": {"ahrs": self.ahrs.problem, "servo": sv.problem},
            "telemetry": {"state": self.telemetry.state, "detail": self.telemetry.detail},
            "timing": self.timing.summary(), "solver": solver,
            "stabilization": self.stabilization.ratios(),
            "sway": self.sway.status(),
            "sway_model_hz": list(self.sway_model),
            "guard": self.loopguard.status() if self.loopguard is not None and self.primary.double else None,
            "counters": {
                "ticks": p.stats.ticks, "frames": dec.frames if dec else 0,
                "decoder_errors": dec.errors if dec else 0, "skipped_bytes": dec.skipped_bytes if dec else 0,
                "estimator_rejected": p.estimator.stats.rejected, "limits_clamped": self.limits.stats.clamped,
                "limits_slewed": self.limits.stats.slewed, "non_finite": self.limits.stats.non_finite,
                "telemetry_dropped": self.telemetry.dropped, "ahrs_reopens": self.ahrs.port.opens,
                "servo_reopens": sv.port.opens, "ahrs_open_failures": self.ahrs.port.failed_opens,
                "servo_open_failures": sv.port.failed_opens,
                "ahrs_handshake_failures": self.ahrs.handshake_failures,
                "servo_handshake_failures": sv.handshake_failures,
                "servo_writes_dropped": sv.dropped, "servo_writes_partial": sv.partial, "servo_resyncs": sv.resyncs,
                "timestamp_jumps": self.guard.timestamp_jumps, "implausible_frames": self.guard.implausible_frames,
                **self.counters,
            },
        }
        self.reporter.status(status, self.guard.angles, p, self._pulses)
