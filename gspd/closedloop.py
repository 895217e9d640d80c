"""A controller pipeline closed around the lockstep rig, every byte through the real codecs.

The host side does what the daemon does on the lab PC: program the AHRS (header 0x4F, slots
tared Euler + corrected gyro, interval = the loop period, stream started with 0xF9; no tare, the
virtual sensor's frame is the world's and its base already moves), centre the
servos, then each tick read the newest frame, run the pipeline, and send one SSC-32 group move.
Simulated time, no ptys: deterministic for a scenario and seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_protocol import ssc32, yei3space as yei
from firmware_protocol.sessions import ahrs_startup
from sim.lockstep import Lockstep
from sim.plant import BaseMotion
from sim.scenario import Scenario

from . import effort
from .config import AXES, Config
from .control.euler import ContinuousYaw
from .control.pipeline import Pipeline
from .io.devices import SLOTS, SessionRunner
from .io.mount import MountedDecoder, platform_decoder

SERVO_CENTRE_S = 0.05  # rig time of the centring move
STREAM_START_S = 0.10  # rig time the stream is started, whatever the session before took (a committed setting
                       # it replaced adds bytes to it): the frames' phase against the ticks is the same on every rig
LOOP_START_S = 0.11  # rig time of the first tick


class ScenarioReference:
    """The scenario's reference trajectory: sinusoids and raised-cosine steps per axis (rad, rad/s).

    Callable at one time, and vectorized over a horizon (`horizon`), which the MPC asks for every
    outer tick."""

    def __init__(self, scenario: Scenario):
        ref = scenario["reference"]
        self.sin = [(AXES.index(s["axis"]), np.radians(s["amplitude_deg"]), 2 * np.pi * s["frequency_hz"], np.radians(s["phase_deg"])) for s in ref["sinusoid"]]
        self.steps = [(AXES.index(s["axis"]), s["at"], np.radians(s["amplitude_deg"]), s["rise_s"]) for s in ref["step"]]
        self._r, self._rd = np.zeros(3), np.zeros(3)
        self._motion = BaseMotion({**ref, "noise": []}, np.random.default_rng(0))

    def horizon(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        r = np.zeros((3,) + t.shape)
        rd = np.zeros((3,) + t.shape)
        for k, amp, w, ph in self.sin:
            r[k] += amp * np.sin(w * t + ph)
            rd[k] += amp * w * np.cos(w * t + ph)
        for k, at, amp, rise in self.steps:
            x = np.clip((t - at) / rise, 0.0, 1.0)
            r[k] += amp * 0.5 * (1.0 - np.cos(np.pi * x))
            rd[k] += np.where((x > 0) & (x < 1), amp * 0.5 * np.pi / rise * np.sin(np.pi * x), 0.0)
        return r, rd

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        a, r = self._motion.state(t)  # the same sinusoids and steps as the base motion's, at one time
        self._r[:], self._rd[:] = a, r
        return self._r, self._rd


def reference_of(scenario: Scenario) -> ScenarioReference:
    return ScenarioReference(scenario)


@dataclass
class Run:
    """Time series of one closed-loop run (rad, µs) and the pipeline's counters."""

    t: np.ndarray
    attitude: np.ndarray  # true platform attitude (pitch, yaw, roll)
    reference: np.ndarray
    base: np.ndarray | None  # true base attitude; None in a recording that has none
    command: np.ndarray  # servo angles the pulses command
    pulses: np.ndarray
    measured: np.ndarray
    stats: dict
    platform_rate: np.ndarray | None = None  # platform body rate (pitch, yaw, roll axes), rad/s
    joint_rate: np.ndarray | None = None  # servo angle rates, rad/s
    load: dict | None = None  # what the servos turn (gspd.effort): with the rates, the moment figures


def host_setup(rig: Lockstep, cfg: Config) -> yei.StreamDecoder | MountedDecoder:
    """The daemon's hand-shake in simulated time: centre the servos, then the very AHRS start-up
    session the daemon drives (no tare: the virtual sensor's frame is the world's, its base moves)."""
    centre = {cfg["servos"][a]["channel"]: int(round(cfg["servos"][a]["center_us"])) for a in AXES}
    session, _ = ahrs_startup(int(round(1e6 / cfg["loop"]["rate_hz"])), False, SLOTS, flush_s=0.04,
                              compass=cfg["ahrs"]["compass"])
    start = yei.encode_command(0x55, header=True)

    def write(data: bytes) -> int:
        if data == start:
            if rig.t > STREAM_START_S + 1e-9:
                raise RuntimeError(f"the AHRS start-up took until {rig.t:.3f} s, past the stream's start at {STREAM_START_S} s")
            rig.run_until(STREAM_START_S)
        rig.write("ahrs", data)
        return len(data)

    runner = SessionRunner(session, write, lambda: rig.read("ahrs"))
    centred = False
    while runner.poll(rig.t) == "busy":
        if not centred and rig.t >= SERVO_CENTRE_S:
            rig.write("servo", ssc32.encode_pulses(centre))
            centred = True
        rig.advance(0.001)
    if session.state != "done":
        raise RuntimeError(f"AHRS start-up failed: {session.error}")
    dec = platform_decoder(yei.StreamDecoder(SLOTS, yei.HEADER_GSPD), cfg["ahrs"]["mount"], False)
    dec.feed(session.leftover)
    # The first tick at the same rig time as before the session existed: the base motion's phase
    # against the reference, and the frames' against the ticks, are part of a lockstep run's figures.
    rig.run_until(LOOP_START_S)
    dec.feed(rig.read("ahrs"))  # frames before the first tick are not the loop's
    return dec


def run(cfg: Config, scenario: Scenario, pipeline: Pipeline, duration: float, seed: int | None = None,
        guard: tuple | None = None, missed=(), coast: bool = True, switch: tuple | None = None) -> Run:
    """Close `pipeline` around the lockstep rig for `duration` s; `seed` overrides the scenario's.
    `guard` = (LoopGuard, fallback Pipeline): the daemon's run-time guard, in simulated time; when it
    trips, the fallback takes over (stats["guard_trip"] = (t, reason)). `missed`: the ticks after
    which the loop misses a deadline, as an overrunning daemon does (the rig goes a period on with
    the pulses it has; the pipeline `coast`s through it, unless `coast` is False). `switch` = (t, Pipeline):
    at rig time `t` after the start that pipeline takes over bumplessly, as the daemon's `configuration`
    command or its adoption of a measured sway hands the gimbal over."""
    missed = set(missed)
    rig = Lockstep(scenario, seed=seed)
    dec = host_setup(rig, cfg)
    dt = pipeline.dt
    channels = [cfg["servos"][a]["channel"] for a in AXES]
    centre = [int(round(cfg["servos"][a]["center_us"])) for a in AXES]
    pipeline.start(centre)
    n = int(round(duration / dt))
    out = {k: np.zeros((n, 3)) for k in ("attitude", "reference", "base", "command", "pulses", "measured",
                                         "platform_rate", "joint_rate")}
    t = np.zeros(n)
    angles, rates = np.zeros(3), np.zeros(3)
    yaw = ContinuousYaw()  # as the daemon's frame guard reads the heading
    t_start = rig.t
    trip = None
    for k in range(n):
        rig.advance(dt)
        frames = dec.feed(rig.read("ahrs"))
        fresh = bool(frames)
        if fresh:
            f = frames[-1]
            angles[:], rates[:] = f.slots[0], f.slots[1]
            angles[1] = yaw(angles[1])
        if switch is not None and rig.t - t_start >= switch[0]:
            switch[1].take_over(pipeline, list(pipeline.limits.last), angles, rates)
            pipeline, switch = switch[1], None
        pulses = pipeline.tick(angles, rates, fresh)
        if guard is not None and trip is None:
            why = guard[0].update(pipeline.error, pipeline.correction, pipeline.ref_rate)
            if why is not None:
                trip = (rig.t - t_start, why)
                guard[1].take_over(pipeline, list(pulses), angles, rates)
                pipeline = guard[1]
        rig.write("servo", ssc32.encode_pulses(dict(zip(channels, pulses))))
        pipeline.after_send()
        if k in missed:
            rig.advance(dt)
            if coast:
                pipeline.coast(1)
        t[k] = rig.t - t_start
        out["attitude"][k], out["platform_rate"][k] = rig.plant.platform_state()
        out["joint_rate"][k] = rig.plant.rate
        out["reference"][k] = pipeline.reference(pipeline.t - dt)[0]
        out["base"][k] = rig.plant.base_state()[0]
        out["command"][k] = pipeline.servo
        out["pulses"][k] = pulses
        out["measured"][k] = angles
    stats = {"decoder": dec.stats, "estimator": pipeline.estimator.stats, "limits": pipeline.limits.stats,
             "ticks": pipeline.stats.ticks, "fresh": pipeline.stats.fresh}
    if pipeline.double:
        stats["mpc"] = pipeline.mpc.stats
    if guard is not None:
        stats["guard_trip"] = trip
    return Run(t, **out, stats=stats, load=scenario["load"])


def metrics(run: Run, disturbance_window: tuple[float, float] | None = None, settle_s: float = 1.0) -> dict:
    """The comparison metrics (degrees; the same definitions in `gspd bench compare` and reports):
    effort_rms — RMS servo command about its mean (the position effort); effort_rate_rms — RMS
    command rate (deg/s); with the run's load and rates (gspd.effort) control_moment_rms — the
    servos' moment (mN·m) — and power_mean — the electrical power proxy (W);
    tracking_rms / tracking_max — attitude error against the reference after `settle_s`;
    disturbance_rms — the stabilization error: per axis, the samples where that axis's reference is
    steady (|ṙ| < 0.5°/s) and its base moves (|base rate| > 1°/s), or all samples in the window."""
    keep = run.t >= settle_s
    err_all = np.degrees(run.attitude - run.reference)
    err = err_all[keep]
    cmd = np.degrees(run.command)[keep]
    dt = run.t[1] - run.t[0]
    if disturbance_window is not None:
        mask = ((run.t >= disturbance_window[0]) & (run.t < disturbance_window[1]))[:, None] & np.ones((1, 3), bool)
    else:
        base_rate = np.abs(np.gradient(np.degrees(run.base), dt, axis=0))
        ref_rate = np.abs(np.gradient(np.degrees(run.reference), dt, axis=0))
        mask = (base_rate > 1.0) & (ref_rate < 0.5)
    mask &= keep[:, None]
    dist_err = err_all[mask] if mask.any() else err.ravel()
    moment = {}
    if run.load is not None and run.platform_rate is not None and run.joint_rate is not None:
        moment = effort.figures(run.t, run.platform_rate, run.joint_rate, run.load, keep)
    return {
        **moment,
        "effort_rms": float(np.sqrt(np.mean((cmd - cmd.mean(axis=0)) ** 2))),
        "effort_rate_rms": float(np.sqrt(np.mean(np.diff(cmd, axis=0) ** 2)) / dt),
        "tracking_rms": float(np.sqrt(np.mean(err ** 2))),
        "tracking_max": float(np.max(np.abs(err))),
        "disturbance_rms": float(np.sqrt(np.mean(dist_err ** 2))),
        "per_axis_tracking_rms": {a: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, a in enumerate(AXES)},
    }


def pulses_in_limits(run: Run, cfg: Config) -> bool:
    lo = np.array([cfg["servos"][a]["pulse_min_us"] for a in AXES])
    hi = np.array([cfg["servos"][a]["pulse_max_us"] for a in AXES])
    return bool(np.all(run.pulses >= np.floor(lo)) and np.all(run.pulses <= np.ceil(hi)))

