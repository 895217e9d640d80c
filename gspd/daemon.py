"""`gspd run`: the fixed-rate control loop on the devices, its modes and faults.

Modes (design.md): STARTING → RUNNING → SAFE → RUNNING, and STOPPING. In SAFE the last pulses are
held for `safe.hold_s`, then the servos move to the safe pose slew-limited; lost ports reopen with
backoff; once data has been good for `safe.recover_s` the pipeline restarts bumplessly from the
pulses the servos hold. SIGTERM/SIGINT: park at the safe pose, stop the stream, exit 0.

The loop keeps absolute deadlines (no drift): it sleeps to `spin_us` before the deadline, spins the
rest, runs one tick, and skips (never bursts through) deadlines it overran, counting them.
"""

from __future__ import annotations

import collections
import json
import math
import select
import signal
import sys
import time

import numpy as np

from firmware_protocol import yei3space as yei

from . import service
from .config import AXES, Config
from .control.estimator import angle_gap, in_range
from .control.pipeline import Pipeline
from .design.artifact import load_artifact, check_fingerprint
from .io.devices import Ahrs, Servo
from .io.ports import Port, PortLost
from .telemetry import SCHEMA_VERSION, Telemetry

# Fault bits: MAVLink GIMBAL_DEVICE_ERROR_FLAGS where they fit (low bits), gspd's own above 1 << 16.
MAV_AT_ROLL_LIMIT, MAV_AT_PITCH_LIMIT, MAV_AT_YAW_LIMIT = 1, 2, 4
MAV_ENCODER_ERROR, MAV_SOFTWARE_ERROR, MAV_COMMS_ERROR = 8, 64, 128
FAULTS = {
    "ahrs_stale": (1 << 16) | MAV_COMMS_ERROR,
    "ahrs_lost": (1 << 17) | MAV_COMMS_ERROR,
    "ahrs_corrupt": (1 << 18) | MAV_COMMS_ERROR,
    "ahrs_implausible": (1 << 19) | MAV_ENCODER_ERROR,
    "servo_lost": (1 << 20) | MAV_COMMS_ERROR,
    "solver": (1 << 21) | MAV_SOFTWARE_ERROR,
    "overrun": (1 << 22) | MAV_SOFTWARE_ERROR,
}
LIMIT_BITS = (MAV_AT_PITCH_LIMIT, MAV_AT_YAW_LIMIT, MAV_AT_ROLL_LIMIT)  # in AXES order


def fault_names(bits: int) -> list[str]:
    return [n for n, b in FAULTS.items() if bits & (b & ~0xFFFF)]


class EventWindow:
    """How many events of a kind fell in the last `span` seconds, from a monotonically growing counter."""

    def __init__(self, span: float = 1.0):
        self.span = span
        self.times: collections.deque = collections.deque()
        self.seen = 0

    def update(self, total: int, now: float) -> int:
        for _ in range(total - self.seen):
            self.times.append(now)
        self.seen = max(self.seen, total)
        while self.times and self.times[0] < now - self.span:
            self.times.popleft()
        return len(self.times)

    def reset(self, total: int) -> None:
        """A new decoder: its counters start again from `total`."""
        self.seen = total

    def __len__(self) -> int:
        return len(self.times)


def framing_errors(st: yei.StreamStats) -> int:
    """What `ahrs_corrupt` counts: packets in sync whose header or checksum fails, and resyncs
    (values that are not physical count as `ahrs_implausible` instead)."""
    return st.checksum_errors + st.header_errors + st.resyncs


class Timing:
    """Start jitter, compute time and frame-to-servo latency (µs) of every tick, in O(1) a tick and
    fixed memory: the last `window` ticks in ring buffers (the status's percentiles, cheap to take
    once a second in the loop) and the whole run in 10 µs histograms (the run summary, however
    long the run; a percentile over 65 k raw samples cost 5–10 ms, an overrun every second)."""

    BIN_US = 10.0
    BINS = 5000  # up to 50 ms; the last bin holds everything beyond
    KINDS = ("jitter", "compute", "latency")

    def __init__(self, window: int = 2000):
        self.n = window
        self.recent = {k: np.full(window, np.nan) for k in self.KINDS}
        self.hist = {k: np.zeros(self.BINS, dtype=np.int64) for k in self.KINDS}
        self.peak = dict.fromkeys(self.KINDS, 0.0)
        self.k = 0
        self.overruns = 0
        self.missed = 0

    def add(self, jitter_us: float, compute_us: float, latency_us: float) -> None:
        i = self.k % self.n
        for kind, v in (("jitter", jitter_us), ("compute", compute_us), ("latency", latency_us)):
            self.recent[kind][i] = v
            if v == v:  # not NaN: a tick with no fresh frame has no latency
                self.hist[kind][min(int(v / self.BIN_US), self.BINS - 1)] += 1
                if v > self.peak[kind]:
                    self.peak[kind] = v
        self.k += 1

    def _percentiles(self, kind: str, whole: bool) -> dict | None:
        if whole:
            h = self.hist[kind]
            total = int(h.sum())
            if not total:
                return None
            c = np.cumsum(h)
            at = lambda q: float((np.searchsorted(c, q * total) + 1) * self.BIN_US)  # bin's upper edge
            return {"p50": at(0.5), "p99": at(0.99), "max": float(self.peak[kind])}
        v = self.recent[kind][: min(self.k, self.n)]
        v = v[np.isfinite(v)]
        if not v.size:
            return None
        return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}

    def summary(self, whole: bool = False) -> dict:
        """p50/p99/max of the last `window` ticks, or (`whole`) of the run, to 10 µs."""
        if not self.k:
            return {}
        out = {"overruns": self.overruns, "missed_deadlines": self.missed, "ticks": self.k,
               "window": "run" if whole else min(self.k, self.n)}
        for kind in self.KINDS:
            p = self._percentiles(kind, whole)
            if p is not None:
                out[f"{kind}_us"] = p
        return out


class Daemon:
    def __init__(self, cfg: Config, *, log=None, status_lines: bool = False):
        self.cfg = cfg
        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.dt = 1.0 / cfg["loop"]["rate_hz"]
        self.configuration = cfg["controller"]["configuration"]
        self.artifact = None
        if "/" in self.configuration:
            self.artifact = load_artifact(cfg.path_of(cfg["controller"]["artifact"]))  # ArtifactError: refuse
            check_fingerprint(self.artifact, cfg)
            kind = self.configuration.split("/")[1]
            if self.artifact.meta.get("kind") != kind:
                from .design.artifact import ArtifactError

                raise ArtifactError(f"controller.configuration {self.configuration!r} needs a {kind!r} artifact, "
                                    f"{cfg['controller']['artifact']} holds a {self.artifact.meta.get('kind')!r} one")
        backoff = cfg["safe"]["reopen_backoff_s"]
        self.ahrs_port = Port(str(cfg.path_of(cfg["ahrs"]["port"])), cfg["ahrs"]["baud"], backoff)
        self.servo_port = Port(str(cfg.path_of(cfg["servo"]["port"])), cfg["servo"]["baud"], backoff)
        self.ahrs = Ahrs(self.ahrs_port, int(round(self.dt * 1e6)), cfg["ahrs"]["tare"])
        self.servo = Servo(self.servo_port, [cfg["servos"][a]["channel"] for a in AXES])
        self.ahrs_ready = self.servo_ready = False
        self.pipeline = Pipeline(cfg, self.configuration, self.artifact)
        self.limits = self.pipeline.limits
        self.safe_angles = [math.radians(cfg["safe"][f"{a}_deg"]) for a in AXES]
        self.telemetry = Telemetry(cfg["rig"]["name"], cfg["telemetry"])
        self.mode = "STARTING"
        self.faults = 0
        self.timing = Timing()
        self.seq = 0
        self._stop = False
        self._pulses = [int(round(self.limits.pulse_of(i, self.safe_angles[i]))) for i in range(3)]
        self.limits.last[:] = list(self._pulses)
        self._angles, self._rates = np.zeros(3), np.zeros(3)
        self._stale = 0
        self._last_ts = None
        self._good_since = None
        self._fault_since = 0.0
        self._corrupt = EventWindow()  # framing errors and resyncs of the AHRS stream, last second
        self._implausible = EventWindow()  # well-framed packets with impossible values, last second
        self._trusted, self._trusted_valid, self._frame_ok = np.zeros(3), False, False  # last plausible frame
        self._max_jump = math.radians(cfg["estimator"]["max_jump_deg"])
        self._overrun_streak = 0
        self._next_overrun_event = 0.0
        self._tick_compute_us = self._tick_jitter_us = 0.0  # the previous tick's, for the telemetry record
        self.inject = list(cfg["inject"])  # fault injection schedule (HIL tests); empty on a rig
        self._starved = False
        self.counters = collections.Counter()
        self._last_new = 0
        self._sent_at = 0.0
        self._arrival = None
        self.ready_sent = False
        self.status_lines = status_lines

    # ---- lifecycle ------------------------------------------------------------------------------
    def stop(self, *_: object) -> None:
        self._stop = True

    def event(self, kind: str, **fields) -> None:
        payload = {"v": SCHEMA_VERSION, "t": self.t, "kind": kind, "mode": self.mode, "faults": self.faults,
                   "fault_names": fault_names(self.faults), **fields}
        self.telemetry.submit("event", payload)
        self.log(f"gspd: {kind}: " + " ".join(f"{k}={v}" for k, v in payload.items() if k not in ("v", "kind")))

    def transition(self, to: str, reason: str) -> None:
        frm, self.mode = self.mode, to
        self.event("transition", **{"from": frm, "to": to, "reason": reason})
        service.notify(f"STATUS={to}: {reason}")

    def run(self, duration: float | None = None) -> int:
        old = {s: signal.signal(s, self.stop) for s in (signal.SIGTERM, signal.SIGINT)}
        self.t0 = time.monotonic()
        self.t = 0.0
        try:
            self.telemetry.open()
            self.event("starting", configuration=self.configuration,
                       artifact=self.artifact.fingerprint if self.artifact else None)
            for line in service.apply_realtime(self.cfg["realtime"]):
                self.log(f"gspd: realtime: {line}")
            if self.inject:
                self.event("inject", schedule=self.inject)
                self.log("gspd: WARNING: fault injection is configured ([[inject]]): this run will fault on purpose")
            self._loop(duration)
        finally:
            self._shutdown()
            for s, h in old.items():
                signal.signal(s, h)
        return 0

    def _shutdown(self) -> None:
        self.log("gspd: run summary: " + json.dumps(self.timing.summary(whole=True)))
        self.transition("STOPPING", "signal" if self._stop else "duration reached")
        service.notify("STOPPING=1")
        end = time.monotonic() + 1.5  # park: slew to the safe pose, bounded
        while time.monotonic() < end and self.servo_ready:
            self._to_safe_pose()
            if self._send():
                if all(abs(self.limits.pulse_of(i, self.safe_angles[i]) - self._pulses[i]) < 1 for i in range(3)):
                    break
            time.sleep(self.dt)
        if self.ahrs_ready:
            self.ahrs.stop()
        for p in (self.ahrs_port, self.servo_port):
            if p.is_open:
                p.lose(0.0)
        self.telemetry.close()

    # ---- the loop -------------------------------------------------------------------------------
    def _loop(self, duration: float | None) -> None:
        rt = self.cfg["realtime"]
        spin = rt["spin_us"] * 1e-6
        period = self.dt
        wd = service.watchdog_interval()
        next_wd = 0.0
        next_status = 0.0
        deadline = time.perf_counter()
        lock_gain, lock_step, margin = 0.05, 5e-5, 3e-4  # phase lock: ticks start ~0.3 ms after a frame lands
        frame_wait = rt["frame_wait_us"] * 1e-6
        while not self._stop:
            self._arrival = None
            while True:  # wait for the deadline, reading the AHRS as its bytes arrive
                now = time.perf_counter()
                wait = deadline - spin - now
                if wait <= 0:
                    break
                if self.ahrs_ready:
                    self._wait_frame(wait)
                else:
                    time.sleep(wait)
            while time.perf_counter() < deadline:  # spin, polling the AHRS so a frame's arrival is timed
                if self.ahrs_ready and self._arrival is None:
                    self._wait_frame(0.0)
            woke = time.perf_counter()
            jitter = woke - deadline  # the scheduler's lateness
            self.t = time.monotonic() - self.t0
            if duration is not None and self.t >= duration:
                break
            if self._arrival is None and self.ahrs_ready and self.mode == "RUNNING" and frame_wait > 0:
                # No frame this period yet: it is usually a few hundred µs away. Wait for it, bounded,
                # rather than act on a 5 ms old sample (counted in the latency, not in the jitter).
                self._wait_frame(frame_wait)
            start = time.perf_counter()
            cpu_start = time.thread_time()  # CPU time of this thread: wall ≫ CPU means it was kept off the CPU
            fresh_arrival = self._arrival
            was_running = self.mode == "RUNNING"
            self._tick(start)
            end = time.perf_counter()
            self.telemetry.kick()
            latency = (self._sent_at - fresh_arrival) * 1e6 if fresh_arrival is not None and self._sent_at >= start else math.nan
            self._tick_compute_us, self._tick_jitter_us = (end - start) * 1e6, jitter * 1e6  # telemetry: every mode
            if was_running:  # STARTING and SAFE ticks block on hand-shakes by design: not the loop's timing
                self.timing.add(jitter * 1e6, (end - start) * 1e6, latency)
            deadline += period
            if fresh_arrival is not None and self.mode == "RUNNING":
                # Nudge the schedule toward frame arrival + margin (the AHRS clock sets the rhythm).
                err = (fresh_arrival + margin) - (deadline - period)  # deadline - period: this tick's
                err -= period * round(err / period)
                nudged = deadline + max(-lock_step, min(lock_step, lock_gain * err))
                if nudged > end:  # never pull the next deadline into this tick: that would hide an overrun
                    deadline = nudged
            if end > deadline:  # overran: skip the deadlines already past, never burst to catch up
                missed = math.ceil((end - deadline) / period)
                deadline += missed * period
                if was_running and self.mode == "RUNNING":  # STARTING and SAFE block on bounded hand-shakes by design
                    self.timing.overruns += 1
                    self.timing.missed += missed
                    self._overrun_streak += 1
                    if self.t >= self._next_overrun_event:  # at most one a second: the why, not a flood
                        self.event("overrun", compute_us=round((end - start) * 1e6), jitter_us=round(jitter * 1e6),
                                   frame_wait_us=round((start - woke) * 1e6), cpu_us=round((time.thread_time() - cpu_start) * 1e6),
                                   missed=missed, overruns=self.timing.overruns)
                        self._next_overrun_event = self.t + 1.0
            else:
                self._overrun_streak = 0
            healthy = self.mode == "RUNNING"
            if wd and healthy and self.t >= next_wd:
                service.notify("WATCHDOG=1")  # pinged from the loop's health, not from a timer thread
                next_wd = self.t + wd
            if self.t >= next_status:
                self._status()
                next_status += 1.0

    def _ensure_ports(self, now: float) -> None:
        if not self.servo_ready and self.servo_port.try_open(now):
            try:
                self.servo.handshake()
                self.servo_ready = True
                self.event("link", device="servo", state="up", version=self.servo.version)
            except PortLost as exc:
                self.servo_port.lose(now)
                self.counters["servo_handshake_failures"] += 1
                self.log(f"gspd: servo hand-shake failed: {exc}")
        if not self.ahrs_ready and self.ahrs_port.try_open(now):
            try:
                self.ahrs.handshake()
                self.ahrs_ready = True
                self._stale = 0
                self._last_ts = None
                self._trusted_valid = False  # a re-made link may come back tared differently
                st = self.ahrs.decoder.stats
                self._corrupt.reset(framing_errors(st))
                self._implausible.reset(st.implausible)
                self.event("link", device="ahrs", state="up", firmware=self.ahrs.info.firmware, serial=self.ahrs.info.serial)
            except PortLost as exc:
                self.ahrs_port.lose(now)
                self.counters["ahrs_handshake_failures"] += 1
                self.log(f"gspd: AHRS hand-shake failed: {exc}")

    def _wait_frame(self, timeout: float) -> None:
        """Wait up to `timeout` for AHRS bytes; decode them; note when a frame completed."""
        try:
            ready, _, _ = select.select([self.ahrs.fileno()], [], [], timeout)
            if ready and self.ahrs.pump(readable=True):
                self._arrival = time.perf_counter()
        except (PortLost, OSError, ValueError):
            self._lose_ahrs(time.perf_counter())

    def _lose_ahrs(self, now: float) -> None:
        if self.ahrs_ready:
            self.ahrs_ready = False
            self.ahrs_port.lose(now)
            self.event("link", device="ahrs", state="down")

    def _read_ahrs(self, now: float) -> bool:
        """Frames that arrived since the last tick; True when a fresh, valid one is among them."""
        if not self.ahrs_ready:
            return False
        try:
            self.ahrs.pump()
        except PortLost:
            self._lose_ahrs(now)
            return False
        frames = self.ahrs.take()
        st = self.ahrs.decoder.stats
        self._corrupt.update(framing_errors(st), now)
        self._implausible.update(st.implausible, now)
        if not frames:
            self._stale += 1
            return False
        f = frames[-1]
        ts = f.timestamp_us
        gap = math.inf
        if self._last_ts is not None:
            gap = ((ts - self._last_ts) % yei.TIMESTAMP_MODULUS) * 1e-6
            if gap > 2.0:  # more than 2 s between consecutive samples: a flipped timestamp bit
                self.counters["timestamp_jumps"] += 1
                self._last_ts = ts
                return False
        self._last_ts = ts
        self._angles[:] = f.slots[0]
        self._rates[:] = f.slots[1]
        self._stale = 0
        self._frame_ok = self._plausible_frame(gap)
        return True

    def _plausible_frame(self, gap: float) -> bool:
        """In range, and no faster than `estimator.max_jump_deg` a tick from the last trusted frame:
        a sustained jump stays implausible until the data comes back (or the link is re-made)."""
        if not in_range(self._angles, self._rates):
            return False
        if self._trusted_valid:
            allowed = self._max_jump * max(1.0, gap / self.dt)  # after a gap the platform may have moved
            if any(angle_gap(self._angles[i], self._trusted[i]) > allowed for i in range(3)):
                self.counters["implausible_frames"] += 1
                return False
        self._trusted[:] = self._angles
        self._trusted_valid = True
        return True

    def _current_faults(self, fresh: bool) -> int:
        s = self.cfg["safe"]
        bits = 0
        if not self.ahrs_ready:
            bits |= FAULTS["ahrs_lost"]
        elif self._stale >= s["stale_ticks"]:
            bits |= FAULTS["ahrs_stale"]
        if len(self._corrupt) > s["corrupt_per_s"]:
            bits |= FAULTS["ahrs_corrupt"]
        if len(self._implausible) or (fresh and not self._frame_ok):
            bits |= FAULTS["ahrs_implausible"]  # the decoder's (not finite, out of range) or a jump
        if not self.servo_ready:
            bits |= FAULTS["servo_lost"]
        if self.mode == "RUNNING":  # the loop's own faults exist only while it runs; SAFE retries after recover_s
            if self.pipeline.double and self.pipeline.mpc.stats.fail_streak >= s["solver_fail_streak"]:
                bits |= FAULTS["solver"]
            if self._overrun_streak >= s["overrun_streak"]:
                bits |= FAULTS["overrun"]
        return bits

    def _injecting(self, kind: str) -> dict | None:
        for f in self.inject:
            if f["kind"] == kind and f["at"] <= self.t < f["at"] + f["duration"]:
                return f
        return None

    def _tick(self, now: float) -> None:
        self._ensure_ports(now)
        fresh = self._read_ahrs(now)
        new = self._current_faults(fresh)
        if new & ~self._last_new:
            self.event("fault", new=fault_names(new & ~self._last_new))
        self._last_new = new
        if new:
            self.faults |= new  # latched until recovery
            self._good_since = None
            if self.mode == "RUNNING":
                self.transition("SAFE", ",".join(fault_names(new)))
                self._fault_since = now
        elif self.mode == "SAFE" and self._good_since is None:
            self._good_since = now
        if self.mode == "STARTING" and not new and fresh:
            self.faults = 0
            self._begin_running("start-up complete")
        elif self.mode == "SAFE" and self._good_since is not None and now - self._good_since >= self.cfg["safe"]["recover_s"]:
            self.event("recovered", cleared=fault_names(self.faults))
            self.faults = 0
            self._begin_running("data good for recover_s")
        if self.mode == "RUNNING":
            if self.inject:
                self._apply_injection()
            self._pulses[:] = self.pipeline.tick(self._angles, self._rates, fresh)
        elif self.mode == "SAFE" and now - self._fault_since >= self.cfg["safe"]["hold_s"]:
            self._to_safe_pose()
        sent = self._send()
        if self.mode == "RUNNING":
            self.pipeline.after_send()  # the next outer tick's QP, now that the pulses are on the wire
            if sent and not self.ready_sent:
                service.notify("READY=1")  # after the first good tick
                self.ready_sent = True
        self._record(fresh)

    def _begin_running(self, reason: str) -> None:
        self.pipeline.start(list(self._pulses), self._angles, self._rates)  # bumpless: from the pulses the servos hold
        if self.pipeline.double:
            self.pipeline.mpc.stats.fail_streak = 0
        self._overrun_streak = 0
        self.transition("RUNNING", reason)

    def _apply_injection(self) -> None:
        """The configured internal faults, through the real paths: a starved solver, a slow tick."""
        starve = self._injecting("solver") is not None and self.pipeline.double
        if starve != self._starved:
            self.pipeline.mpc.starve(starve)
            self._starved = starve
        f = self._injecting("overrun")
        if f is not None:
            end = time.perf_counter() + f["overrun_ms"] * 1e-3
            while time.perf_counter() < end:
                pass

    def _to_safe_pose(self) -> None:
        """One slew-limited step toward the safe pose (through the same limits as every command)."""
        self.limits.last[:] = list(self._pulses)
        self.limits.apply(self.safe_angles, self._pulses)

    def _send(self) -> bool:
        if not self.servo_ready:
            return False
        try:
            self.servo.send(self._pulses)
            self._sent_at = time.perf_counter()
            return True
        except PortLost:
            self.servo_ready = False
            self.servo_port.lose(time.perf_counter())
            self.event("link", device="servo", state="down")
            return False

    # ---- telemetry --------------------------------------------------------------------------------
    def _record(self, fresh: bool) -> None:
        self.seq += 1
        if self.seq % self.cfg["telemetry"]["decimation"]:
            return
        p = self.pipeline
        r = p.reference(p.t)[0]
        self.telemetry.submit("telemetry", {
            "v": SCHEMA_VERSION, "t": self.t, "seq": self.seq, "mode": self.mode, "faults": self.faults,
            "fresh": fresh, "attitude": self._angles.tolist(), "rate": self._rates.tolist(),
            "reference": r.tolist(), "error": (self._angles - r).tolist(),
            "command": [self.limits.realized(i) for i in range(3)], "pulse_us": list(self._pulses),
            "tick": {"compute_us": self._tick_compute_us, "jitter_us": self._tick_jitter_us},
        })

    def _status(self) -> None:
        p = self.pipeline
        solver = None
        if p.double:
            s = p.mpc.stats
            solver = {"solves": s.solves, "solved": s.solved, "fallbacks": s.fallbacks, "weight_updates": s.weight_updates,
                      "iterations_max": s.iterations_max}
        dec = self.ahrs.decoder.stats if self.ahrs.decoder else None
        status = {
            "v": SCHEMA_VERSION, "t": self.t, "mode": self.mode, "faults": self.faults, "fault_names": fault_names(self.faults),
            "configuration": self.configuration, "artifact": self.artifact.fingerprint if self.artifact else None,
            "links": {"ahrs": "up" if self.ahrs_ready else "down", "servo": "up" if self.servo_ready else "down"},
            "timing": self.timing.summary(), "solver": solver,
            "counters": {
                "ticks": p.stats.ticks, "frames": dec.frames if dec else 0,
                "decoder_errors": dec.errors if dec else 0, "skipped_bytes": dec.skipped_bytes if dec else 0,
                "estimator_rejected": p.estimator.stats.rejected, "limits_clamped": self.limits.stats.clamped,
                "limits_slewed": self.limits.stats.slewed, "non_finite": self.limits.stats.non_finite,
                "telemetry_dropped": self.telemetry.dropped, "ahrs_reopens": self.ahrs_port.opens,
                "servo_reopens": self.servo_port.opens, **self.counters,
            },
        }
        self.telemetry.submit("status", status)
        tm = status["timing"]
        if self.status_lines and tm:
            e = np.degrees(self._angles - p.reference(p.t)[0])
            self.log(f"t={self.t:7.1f}s {self.mode:8s} faults={','.join(status['fault_names']) or '-':12s} "
                     f"error[p,y,r]=[{e[0]:+5.2f} {e[1]:+5.2f} {e[2]:+5.2f}]deg pulses={self._pulses} "
                     f"jitter p99 {tm['jitter_us']['p99']:.0f}us compute p99 {tm['compute_us']['p99']:.0f}us "
                     f"overruns {tm['overruns']} frames {status['counters']['frames']}")
        if tm:
            service.notify(f"STATUS={self.mode} faults={','.join(status['fault_names']) or '-'} "
                           f"jitter p99 {tm['jitter_us']['p99']:.0f} us compute p99 {tm['compute_us']['p99']:.0f} us")
