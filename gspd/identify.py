"""`gspd identify`: measure each servo and the loop delay through the devices' bytes, and write the
design model's numbers.

The excitation, one axis at a time with the base still: a hold, steps up and down (sent as steps,
so the servo's own slew shows), a multisine from 0.2 to 20 Hz (Schroeder phases, amplitudes
falling above 2 Hz so its rate stays below half the configured slew; the SSC-32's 50 Hz frames
cannot carry more than 25 Hz), then a staircase of 1 µs stairs for the dead band. Every pulse is clamped to the axis's pulse limits. The AHRS is read
every millisecond and each frame stamped with its arrival.

The fit, per axis, by nonlinear least squares (scipy) on the simulated response: the commands held
by the SSC-32's frames (the frame period from the config, its phase searched), the servo's
θ̈ = ωn²(g·u − θ) − 2ζωn θ̇ with |θ̇| ≤ slew at 1 kHz (g: the servo's own turn per commanded angle,
so its µs per rad is the config's ÷ g), and a pure delay from the servo to the host's attitude. Intervals are
±1.96 σ from the Jacobian at the optimum (the residuals are coloured: they are optimistic, and
said so in the report). The frames' own timestamps say when each was sampled: the fit puts those
instants on the host's clock, so the AHRS latency (sample to arrival at the host: filter output,
frame transmission, reading) comes out separate from the servo's phase. The total loop delay is the
one gspd.delays models: half a frame, the servo string, the AHRS latency.

The rig is the config's serial ports (the real rig, or `gspd sim`'s ptys), in wall-clock time, or
with `--scenario` the lockstep virtual rig in simulated time (values the tool is not told). Refused,
with the reason: an axis that does not follow its commands (a servo unplugged), a base that moves during
the run, a stalled AHRS, an attitude reading its own gyro contradicts (a compass a magnet pulls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_protocol import ssc32

from . import atomicfile
from .config import AXES, Config
from .delays import SSC32_STRING_BYTES

READ_DT = 0.001  # s between AHRS reads during the run


class IdentifyError(Exception):
    """A run or a fit refused, with the reason."""


@dataclass
class Record:
    axis: int
    t_cmd: np.ndarray  # command issue times, s
    u: np.ndarray  # the commanded angle of the excited axis (after the pulse clamp), rad
    t_meas: np.ndarray  # AHRS frame arrival times, s
    y: np.ndarray  # (n, 3) measured attitude, rad
    t_sensor: np.ndarray  # the frames' own timestamps (the AHRS's clock, s): when each was sampled
    truth: dict | None = None  # the virtual rig's own timing (its frame phase, each frame's sample time): benches only
    gyro: np.ndarray | None = None  # (n, 3) the frames' corrected gyro (x, y, z), rad/s (None: a recording from before it was kept)


def step_size(servo: dict, travel_rad: float) -> float:
    """A step whose response would peak at 1.5× the configured slew on the configured servo (a second
    order's step peaks at ≈ 0.5·ωn·A), so the servo's own slew limit shows; at most 80 % of the
    travel the pulse limits allow, rad."""
    wn = 2 * math.pi * servo["natural_freq_hz"]
    return min(3.0 * math.radians(servo["slew_deg_s"]) / wn, 0.8 * travel_rad)


# The servo's turn per commanded angle the fit may find (× what us_per_rad says): wide on purpose,
# so only a pulse-to-angle figure off by 3× or more (or a servo that barely turns) ends at a bound,
# which the fit refuses.
SCALE_BOUNDS = (0.3, 3.0)
STEP_HOLDS_S = (0.5, 1.0, 1.0, 1.0, 1.0)  # the excitation's hold, +step, back, −step, back
MULTISINE_PERIOD_S = 5.0  # its multisine's period (lines on the 0.2 Hz grid), two periods run
MULTISINE_S = (sum(STEP_HOLDS_S), sum(STEP_HOLDS_S) + 2 * MULTISINE_PERIOD_S)  # s from the run's start
DEADBAND_STAIRS = 12  # 1 µs stairs, 0.25 s each: where the servo first moves is its dead band


def excitation(rate_hz: float, slew_rad_s: float, *, step_rad: float, pulse_rad: float, amp_deg: float = 3.0) -> np.ndarray:
    """The command sequence at the loop rate, rad: 0.5 s hold, ±step, two 5 s multisine periods, and a
    staircase of 1 µs stairs (`pulse_rad` = one µs of pulse, rad) for the dead band."""
    dt = 1.0 / rate_hz
    step_deg = math.degrees(step_rad)
    seg = lambda v, s: np.full(int(round(s / dt)), math.radians(v))  # noqa: E731
    steps = np.concatenate([seg(v, h) for v, h in zip((0, step_deg, 0, -step_deg, 0), STEP_HOLDS_S)])
    T = MULTISINE_PERIOD_S
    f = np.unique(np.round(np.geomspace(0.2, 20.0, 30) * T) / T)  # lines on the 0.2 Hz grid
    a = 1.0 / np.maximum(1.0, f / 2.0)
    phase = -np.pi * np.arange(1, len(f) + 1) * np.arange(len(f)) / len(f)  # Schroeder: a low crest factor
    t = np.arange(int(round(2 * T / dt))) * dt
    ms = np.sum(a[:, None] * np.sin(2 * np.pi * f[:, None] * t + phase[:, None]), axis=0)
    ms *= math.radians(amp_deg) / np.max(np.abs(ms))
    rate = np.max(np.abs(np.diff(ms))) / dt
    if rate > 0.5 * slew_rad_s:
        ms *= 0.5 * slew_rad_s / rate
    stairs = np.concatenate([np.full(int(round(0.25 / dt)), k * pulse_rad) for k in range(1, DEADBAND_STAIRS + 1)])
    # -2° and back first: whatever the dead band, the servo's target is then exactly 0 when the stairs start
    return np.concatenate([steps, ms, seg(-2.0, 0.3), seg(0, 0.5), stairs, seg(0, 0.5)])


def run(cfg: Config, scenario, axis: int, progress=lambda frac: None, step_rad: float | None = None) -> Record:
    """One axis's excitation on the lockstep rig, through the SSC-32's and the AHRS's bytes."""
    from sim.lockstep import Lockstep

    from .closedloop import host_setup
    from .control.limits import Limits

    rig = Lockstep(scenario)
    dec = host_setup(rig, cfg)
    lim = Limits(cfg)
    rate = cfg["loop"]["rate_hz"]
    s = cfg["servos"][AXES[axis]]
    travel = min(abs(lim.angle_of(axis, lim.hi[axis])), abs(lim.angle_of(axis, lim.lo[axis])), math.radians(s["travel_deg"]))
    u = excitation(rate, math.radians(s["slew_deg_s"]), step_rad=min(step_rad, 0.8 * travel) if step_rad else step_size(s, travel),
                   pulse_rad=1.0 / s["us_per_rad"])
    channels = [cfg["servos"][a]["channel"] for a in AXES]
    t0 = rig.t
    t_cmd, sent, t_meas, ys, ts, gs = [], [], [], [], [], []
    per_tick = int(round(1.0 / rate / READ_DT))
    last_frame = t0
    for k, angle in enumerate(u):
        pulses = [int(round(lim.center[i])) for i in range(3)]
        p = lim.pulse_of(axis, angle)
        pulses[axis] = int(round(min(max(p, lim.lo[axis]), lim.hi[axis])))  # the pulse limits, always
        rig.write("servo", ssc32.encode_pulses(dict(zip(channels, pulses))))
        t_cmd.append(rig.t - t0)
        sent.append(lim.angle_of(axis, pulses[axis]))
        for _ in range(per_tick):
            rig.advance(READ_DT)
            for f in dec.feed(rig.read("ahrs")):
                t_meas.append(rig.t - t0)
                ys.append(f.slots[0])
                gs.append(f.slots[1])
                ts.append(f.timestamp_us)
                last_frame = rig.t
            if rig.t - last_frame > 0.1:
                raise IdentifyError(f"{AXES[axis]}: the AHRS stopped sending at {rig.t - t0:.2f} s into the run; aborted "
                                    "(the servos are left at the last pulses)")
        if k % 200 == 0:
            progress(k / len(u))
    progress(1.0)
    if not ts or any(x is None for x in ts):
        raise IdentifyError("the AHRS frames carry no timestamp: the start-up session must program the timestamp header")
    sensor = np.unwrap(np.array(ts, dtype=float), period=2.0 ** 32) * 1e-6
    ts_start = rig.ahrs.timestamp_us(t0)
    truth = {"frame_phase_s": (-t0) % (cfg["servo"]["frame_ms"] * 1e-3),
             "sample_t": np.array([((x - ts_start + 2 ** 31) % 2 ** 32 - 2 ** 31) * 1e-6 for x in ts])}
    return Record(axis, np.array(t_cmd), np.array(sent), np.array(t_meas), np.unwrap(np.array(ys, dtype=float), axis=0), sensor, truth,
                  np.array(gs, dtype=float))


def run_ports(cfg: Config, axis: int, progress=lambda frac: None, step_rad: float | None = None,
              log=lambda s: None, connect_s: float = 10.0) -> Record:
    """The same excitation on the config's serial ports (the real rig, or `gspd sim`'s ptys), in
    wall-clock time: the daemon's links and hand-shakes, commands at the loop rate, the AHRS read
    every millisecond. A lost port or a stalled AHRS aborts to the safe pose ([safe]) with the reason."""
    import time

    from .control.limits import Limits
    from .io.devices import rig_links
    from .io.ports import PortLost

    rate = cfg["loop"]["rate_hz"]
    ahrs, servo = rig_links(cfg, int(round(1e6 / rate)), False, log)
    lim = Limits(cfg)
    safe = [int(round(lim.pulse_of(i, math.radians(cfg["safe"][f"{a}_deg"])))) for i, a in enumerate(AXES)]
    end = time.monotonic() + connect_s
    while not (ahrs.ready and servo.ready):
        now = time.monotonic()
        if now > end:
            why = "; ".join(f"{link.name}: {link.problem}" for link in (ahrs, servo) if not link.ready)
            raise IdentifyError(f"the rig's devices are not ready after {connect_s:g} s: {why}")
        ahrs.poll(now)
        servo.poll(now)
        time.sleep(0.002)
    s = cfg["servos"][AXES[axis]]
    travel = min(abs(lim.angle_of(axis, lim.hi[axis])), abs(lim.angle_of(axis, lim.lo[axis])), math.radians(s["travel_deg"]))
    u = excitation(rate, math.radians(s["slew_deg_s"]), step_rad=min(step_rad, 0.8 * travel) if step_rad else step_size(s, travel),
                   pulse_rad=1.0 / s["us_per_rad"])
    t_cmd, sent, t_meas, ys, ts, gs = [], [], [], [], [], []
    t0 = time.monotonic()
    last_frame = t0
    try:
        for k, angle in enumerate(u):
            deadline = t0 + k / rate
            while (now := time.monotonic()) < deadline:
                if ahrs.pump():
                    for f in ahrs.take():
                        t_meas.append(now - t0)
                        ys.append(f.slots[0])
                        gs.append(f.slots[1])
                        ts.append(f.timestamp_us)
                        last_frame = now
                time.sleep(READ_DT / 2)
            if now - last_frame > 0.1:
                raise IdentifyError(f"{AXES[axis]}: the AHRS stopped sending at {now - t0:.2f} s into the run; "
                                    "aborted to the safe pose")
            pulses = list(safe)
            pulses[axis] = int(round(min(max(lim.pulse_of(axis, angle), lim.lo[axis]), lim.hi[axis])))
            servo.send(pulses)
            t_cmd.append(time.monotonic() - t0)
            sent.append(lim.angle_of(axis, pulses[axis]))
            if k % 200 == 0:
                progress(k / len(u))
    except PortLost as exc:
        raise IdentifyError(f"{AXES[axis]}: a port was lost mid-run ({exc}); aborted") from None
    finally:
        try:
            servo.send(safe)  # the safe pose, whatever happened
        except PortLost:
            pass
        ahrs.stop()
        ahrs.close()
        servo.close()
    progress(1.0)
    if not ts or any(x is None for x in ts):
        raise IdentifyError("the AHRS frames carry no timestamp: the start-up session must program the timestamp header")
    sensor = np.unwrap(np.array(ts, dtype=float), period=2.0 ** 32) * 1e-6
    return Record(axis, np.array(t_cmd), np.array(sent), np.array(t_meas), np.unwrap(np.array(ys, dtype=float), axis=0), sensor,
                  gyro=np.array(gs, dtype=float))


def deadband_from_stairs(rec: Record, us_per_rad: float) -> tuple[float, float]:
    """[lo, hi) µs: the dead band between the last stair that left the servo still and the first that
    moved it (each stair's settled attitude, the last 0.15 s of its 0.25 s, against the hold before)."""
    t_end = rec.t_cmd[-1] + (rec.t_cmd[1] - rec.t_cmd[0])
    t0 = t_end - 0.5 - 0.25 * DEADBAND_STAIRS  # the stairs' start (the excitation's last 0.5 s is a hold)
    y = rec.y[:, rec.axis] * us_per_rad
    hold = y[(rec.t_meas >= t0 - 0.3) & (rec.t_meas < t0)]
    if len(hold) < 10:
        raise IdentifyError("the record has no dead-band staircase (an older record?)")
    ref = float(np.mean(hold))
    for k in range(1, DEADBAND_STAIRS + 1):
        w = y[(rec.t_meas >= t0 + 0.25 * (k - 1) + 0.1) & (rec.t_meas < t0 + 0.25 * k)]
        if len(w) and abs(float(np.mean(w)) - ref) > 0.5:
            return float(k - 1), float(k)
    raise IdentifyError(f"the servo did not move on a {DEADBAND_STAIRS} µs staircase: a dead band above "
                        f"{DEADBAND_STAIRS} µs, or a servo that does not follow small commands")


LATE_WARN_S = 0.010  # a frame's arrival this much later than usual: the host or the rig was stalled
LATE_WARN_SHARE = 0.005  # more frames than this that late: `gspd identify` warns


def late_share(rec: Record) -> tuple[float, float]:
    """(share of frames, worst s): how many AHRS frames reached the host more than LATE_WARN_S later
    than usual after their own sample instant. A loaded host (or a lagging virtual rig) reads in
    bursts, and its commands go out late too: the fit's delay and servo numbers are then less sure."""
    d = rec.t_meas - rec.t_sensor
    late = d - np.percentile(d, 5)
    return float(np.mean(late > LATE_WARN_S)), float(late.max())


def check(rec: Record, cfg: Config) -> None:
    """Refuse data that would give a confident number from nothing, from a sensor that reads another
    axis, or from a servo mounted the other way round: a model that turns with the command fitted to a
    platform that turns against it ends at the fit's bounds (ωn 0.5 Hz, ζ 5, 100 ms of delay), and its
    fragment's uncertainty set would be nonsense."""
    a = AXES[rec.axis]
    turn = Turn.of(rec)
    check_mount(rec, turn, cfg)
    others = [i for i in range(3) if i != rec.axis]
    # what the command does not explain (a sensor a few degrees off its mount turns the others with it)
    drift = np.degrees(np.ptp(turn.residual[:, others], axis=0)).max()
    if drift > 1.0:
        raise IdentifyError(f"{a}: the base moved during the run (the other axes' attitude moved {drift:.1f}°; "
                            "identification needs the base still)")
    resp = np.degrees(np.ptp(rec.y[:, rec.axis]))
    if resp < 0.2 * np.degrees(np.ptp(rec.u)):
        raise IdentifyError(f"{a}: the attitude moved {resp:.2f}° for {np.degrees(np.ptp(rec.u)):.1f}° of command: the "
                            "axis does not respond (servo unplugged, unpowered, or on another channel?)")
    du, dy = turn.du, rec.y[:, rec.axis] - rec.y[:, rec.axis].mean()
    gain = float(du @ dy / (du @ du))
    if gain < 0:
        raise IdentifyError(f"{a}: the platform turned against the command ({gain:+.2f}° per commanded °): the servo turns "
                            f"the other way from its config: set servos.{a}.direction = {-cfg['servos'][a]['direction']} (a "
                            "servo mounted mirrored, or its linkage reversed), then identify again; if the "
                            f"{'roll' if a == 'pitch' else 'pitch'} axis turns the other way too, it is the AHRS that sits "
                            "turned half round about the up axis (ahrs.mount.yaw_deg 180 from what the config says). "
                            "The daemon would run such an axis away to its travel stop")
    check_reading(rec, cfg)


READING_GYRO_TOL = 0.05  # the excited axis's reading may turn within ±5 % of what the AHRS's own gyro integrates
#                          (the virtual rig's: within 0.1 %; 3° of magnet at the yaw servo reads 1.05, 10° 1.17)


def reading_per_gyro(rec: Record) -> float | None:
    """How far the excited axis's angle turned per radian that its rate from the gyro integrates
    (gspd.control.euler; a constant bias fitted out) over the multisine: 1 where the orientation
    filter follows its gyro. The multisine, not the steps: integrated across a step's 30 ms rate
    pulse sampled every 4-8 ms, the gyro read the yaw turn 1.5 % short; across the multisine within
    0.3 %. None for a recording without the gyro."""
    from .control.euler import rates_from_gyro

    if rec.gyro is None or len(rec.gyro) != len(rec.t_sensor):
        return None
    keep = (rec.t_meas >= MULTISINE_S[0]) & (rec.t_meas < MULTISINE_S[1])
    if keep.sum() < 100:
        return None
    out = [0.0, 0.0, 0.0]
    r = np.empty(int(keep.sum()))
    for k, (ang, w) in enumerate(zip(rec.y[keep].tolist(), rec.gyro[keep].tolist())):
        rates_from_gyro(ang, w, out)
        r[k] = out[rec.axis]
    t = rec.t_sensor[keep] - rec.t_sensor[keep][0]
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(t))])
    coef, *_ = np.linalg.lstsq(np.column_stack([integral, np.ones_like(t), t]), rec.y[keep, rec.axis], rcond=None)
    return float(coef[0])


def check_reading(rec: Record, cfg: Config) -> None:
    """Refuse a run whose attitude reading turned otherwise than the AHRS's own gyro says: with the
    compass on, a magnet that stays with the base while the sensor turns past it (a servo motor's,
    the bench's steel) pulls the heading by an amount that grows with the yaw servo's angle, and the
    fit would take that pull for the servo (10° of it read yaw 1.17× the gyro's turn: its natural frequency,
    damping and slew then describe the magnet as much as the servo)."""
    ratio = reading_per_gyro(rec)
    if ratio is None or abs(ratio - 1.0) <= READING_GYRO_TOL:
        return
    a = AXES[rec.axis]
    seen = f"{a}: the AHRS's {a} turned {ratio:.2f}× what its own gyro measured over the run"
    if a == "yaw" and cfg["ahrs"]["compass"]:
        why = ("its heading is pulled: with the compass on (ahrs.compass = true) a magnet the sensor turns past, a servo "
               "motor's or the bench's steel, moves the heading with the yaw servo's angle. Identify with "
               "ahrs.compass = false (the heading then follows the gyro for the run), or move the sensor away from the "
               "motor; the loop would see the same pull as a pointing error (docs/daemon.md, `ahrs.compass`)")
    else:
        why = ("its orientation filter does not follow its gyro (a filter mode other than Kalman, a sensor still "
               "calibrating, or an accelerometer or compass reference that is off): check the AHRS's settings, then "
               "identify again")
    raise IdentifyError(f"{seen}: {why}")


MOUNT_TILT_DEG = 30.0  # the platform read as tilted by more, at the servos' centres, on a base that must be still
MOUNT_AXIS_DEG = 8.0  # a servo's turn read about an axis further from its own: at the centres the gimbal's joint
#                       axes are the platform's own, so a sensor on its mount reads them within a degree or two


def _held(rec: Record) -> np.ndarray:
    """The command each frame saw, rad."""
    return rec.u[np.clip(np.searchsorted(rec.t_cmd, rec.t_meas, side="right") - 1, 0, None)]


@dataclass
class Turn:
    """How the platform turned in a run, as the config reads the AHRS: from its rest at the servos'
    centres (the 0.5 s hold), about the platform's own axes, wrap-free."""

    up: np.ndarray  # the platform's "up" at rest, in the frame the config reads (the mount error's Dᵀ·ŷ)
    tilt_deg: float  # how far that is from the reading's own up
    du: np.ndarray  # the command each frame saw, less its mean, rad
    gain: np.ndarray  # the turn per commanded rad, about (x, y, z): ∝ Dᵀ·e_axis
    residual: np.ndarray  # (n, 3) what the command does not explain, rad

    @classmethod
    def of(cls, rec: Record) -> "Turn":
        from scipy.spatial.transform import Rotation

        att = Rotation.from_euler("YXZ", rec.y[:, [1, 0, 2]])
        rest = rec.t_meas < min(0.45, float(rec.t_meas[-1]))
        r0 = att[rest].mean() if rest.any() else att[0]
        up = r0.inv().apply([0.0, 1.0, 0.0])
        turn = (r0.inv() * att).as_rotvec()
        turn -= turn.mean(axis=0)
        held = _held(rec)
        du = held - held.mean()
        gain = du @ turn / (du @ du)
        return cls(up, math.degrees(math.acos(min(1.0, max(-1.0, float(up[1]))))), du, gain, turn - np.outer(du, gain))


def check_mount(rec: Record, turn: Turn, cfg: Config) -> None:
    """Refuse a run whose AHRS sits on the platform otherwise than `ahrs.mount` says: the servo's turn
    then reads about another axis (a roll read as pitch), or the platform reads tilted at the servos'
    centres (a sensor on its side or upside down). Read as they are, the loop turns the wrong servo:
    every controller swung by 22-71° RMS on the compare scenario. The message gives the mount that
    reads the run right, from the turn's axis and the rest's up (the base taken as level)."""
    g = turn.gain
    responds = float(np.linalg.norm(g)) > 0.2
    off_axis = math.degrees(math.acos(min(1.0, abs(float(g[rec.axis])) / float(np.linalg.norm(g))))) if responds else 0.0
    if turn.tilt_deg <= MOUNT_TILT_DEG and off_axis <= MOUNT_AXIS_DEG:
        return
    a = AXES[rec.axis]
    m = cfg["ahrs"]["mount"]
    now = f"yaw {m['yaw_deg']:g}°, pitch {m['pitch_deg']:g}°, roll {m['roll_deg']:g}°"
    if off_axis > MOUNT_AXIS_DEG:
        names = ("right (pitch)", "up (yaw)", "forward (roll)")
        seen = (f"commanding {a} turned the platform about what the AHRS reads as its {names[int(np.argmax(np.abs(g)))]} "
                f"axis ({off_axis:.0f}° from its {a} axis; " + ", ".join(f"{AXES[j]} {g[j]:+.2f}" for j in range(3))
                + " per commanded °)")
    else:
        seen = f"the AHRS reads the platform tilted by {turn.tilt_deg:.0f}° with the servos at their centres"
    hint = _mount_hint(rec.axis, g, turn.up, cfg) if responds else None
    raise IdentifyError(f"{a}: {seen}: the AHRS sits on the platform otherwise than ahrs.mount says ({now}), or the base "
                        "is not level and still; set [ahrs.mount] "
                        + (f"{hint} (the mount that reads this run right, the base taken as level)" if hint else
                           "to how it sits (docs/config.md; a pitch or roll run computes it)")
                        + ", then identify again. The daemon would turn the wrong servo")


def _mount_hint(axis: int, turn_axis: np.ndarray, up: np.ndarray, cfg: Config) -> str | None:
    """The `ahrs.mount` that reads this run right: the mount error D maps the platform's up and the
    stepped axis to where the run saw them (Dᵀ·ŷ = up, Dᵀ·e_axis ∝ the turn), so M = D·M_config.
    None for the yaw axis (its turn is the up axis: nothing fixes the turn about it) or a base that is
    not level enough to tell."""
    from .control.euler import euler_yxz
    from .io.mount import mount_matrix

    if axis == 1:
        return None
    u = np.asarray(up, dtype=float)
    a = turn_axis / np.linalg.norm(turn_axis)
    a = a - (a @ u) * u
    if np.linalg.norm(a) < 0.5:
        return None
    a /= np.linalg.norm(a)
    e, y = np.eye(3)[axis], np.array([0.0, 1.0, 0.0])
    dt = np.column_stack([a, u, np.cross(a, u)]) @ np.column_stack([e, y, np.cross(e, y)]).T  # Dᵀ
    yaw, pitch, roll = (math.degrees(v) for v in euler_yxz((dt.T @ np.array(mount_matrix(cfg["ahrs"]["mount"]))).tolist()))
    if abs(pitch) > 89.5:  # on its back or face: Ry(y)·Rx(±90°)·Rz(r) = Ry(y ∓ r)·Rx(±90°), in one number
        yaw, pitch, roll = math.remainder(yaw - roll if pitch > 0 else yaw + roll, 360.0), math.copysign(90.0, pitch), 0.0
    yaw, pitch, roll = (round(v) + 0.0 for v in (yaw, pitch, roll))
    return f"yaw_deg = {yaw:g}, pitch_deg = {pitch:g}, roll_deg = {roll:g}"


def simulate(rec: Record, wn: float, zeta: float, slew: float, frame_s: float, phase_s: float, serial_s: float,
             deadband_us: float, us_per_rad: float, scale: float = 1.0, dt: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """The servo angle at 1 kHz for the record's commands: frames, dead band (compared in µs, as a
    servo's electronics see pulse widths), second order toward `scale` × the commanded angle (the
    servo's own turn per µs against `us_per_rad`'s), slew."""
    n = int(math.ceil((rec.t_meas[-1] + 0.1) / dt))
    t = np.arange(n) * dt
    arrive = rec.t_cmd + serial_s
    frames = np.arange(phase_s, t[-1], frame_s)
    idx = np.searchsorted(arrive, frames, side="right") - 1
    held = np.where(idx >= 0, rec.u[np.maximum(idx, 0)], 0.0)
    which = np.searchsorted(frames, t, side="right") - 1
    goal_per_step = np.where(which >= 0, held[np.maximum(which, 0)], 0.0)
    th = [0.0] * n
    a = r = held = target = 0.0
    # Python floats, not numpy scalars (the fit's parameters are): the fit calls this ~1000 times, and
    # the same IEEE arithmetic on floats runs several times faster
    wn, zeta, slew, dt, deadband_us, us_per_rad, scale = map(float, (wn, zeta, slew, dt, deadband_us, us_per_rad, scale))
    w2, c = wn * wn, 2.0 * zeta * wn
    for k, g in enumerate(goal_per_step.tolist()):
        if abs(g - held) * us_per_rad > deadband_us:
            held = g
            target = scale * g
        r += (w2 * (target - a) - c * r) * dt
        r = slew if r > slew else (-slew if r < -slew else r)
        a += r * dt
        th[k] = a
    return t, np.array(th)


def string_time_s(cfg: Config) -> float:
    """The time one tick's SSC-32 string takes on the line, s."""
    return len(ssc32.encode_pulses({cfg["servos"][a]["channel"]: 1500 for a in AXES})) * 10 / cfg["servo"]["baud"]


def fitted_response(rec: Record, f: "Fit", cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """The fitted servo's angle at 1 kHz for the record's commands (`simulate` at the fit's values)."""
    return simulate(rec, 2 * math.pi * f.natural_freq_hz, f.damping, math.radians(f.slew_deg_s), cfg["servo"]["frame_ms"] * 1e-3,
                    f.frame_phase_ms * 1e-3, string_time_s(cfg), f.deadband_us, cfg["servos"][f.axis]["us_per_rad"], f.scale)


def command_wait(t_cmd: np.ndarray, serial_s: float, frame_s: float, phase_s: float) -> float:
    """Mean time from a command's issue to the SSC-32 frame that takes it (string, then the next frame)."""
    arrive = t_cmd + serial_s
    nxt = phase_s + np.ceil((arrive - phase_s) / frame_s) * frame_s
    return float(np.mean(nxt - t_cmd))


@dataclass
class Fit:
    axis: str
    natural_freq_hz: float
    damping: float
    slew_deg_s: float
    ahrs_latency_s: float
    ci: dict  # 95 % half-widths, same keys
    residual_rms_deg: float
    frame_phase_ms: float
    total_delay_s: float  # command issue → the attitude that shows it at the host: the command's wait + the AHRS's latency
    slew_reached: bool = True  # False: the steps never drove the servo to its slew limit: slew_deg_s is a lower bound
    deadband_us: float = math.nan
    deadband_ci_us: tuple[float, float] = (math.nan, math.nan)  # [lo, hi): between the last still and the first moving stair
    scale: float = 1.0  # the servo's turn per commanded angle: its own µs per rad is servos.<axis>.us_per_rad ÷ this

    def design_latency_s(self, cfg: Config) -> float:
        """ahrs.latency_s for the design model, whose delay is half a frame + the string + this
        (gspd.delays): the total delay identified, less what the model already counts."""
        return max(0.0, self.total_delay_s - cfg["servo"]["frame_ms"] * 1e-3 / 2 - SSC32_STRING_BYTES * 10 / cfg["servo"]["baud"])


def fit(rec: Record, cfg: Config) -> Fit:
    import scipy.optimize

    a = AXES[rec.axis]
    s = cfg["servos"][a]
    frame_s = cfg["servo"]["frame_ms"] * 1e-3
    serial = string_time_s(cfg)
    y = rec.y[:, rec.axis]
    # Each frame's sample instant on the host's clock is t_sensor + c: the response fits c, and the
    # AHRS latency is then what is left between that instant and the frame's arrival (c0 − c).
    c0 = float(np.mean(rec.t_meas - rec.t_sensor))
    # (ωn Hz, ζ, slew in 100 °/s, AHRS latency in 10 ms, the servo's turn per commanded angle)
    x0 = np.array([s["natural_freq_hz"], s["damping"], s["slew_deg_s"] / 100.0, cfg["ahrs"]["latency_s"] * 100.0, 1.0])
    lo, hi = np.array([0.5, 0.05, 0.1, 0.0, SCALE_BOUNDS[0]]), np.array([100.0, 5.0, 50.0, 10.0, SCALE_BOUNDS[1]])
    x0 = np.clip(x0, lo + 1e-6, hi - 1e-6)
    period = 1.0 / cfg["loop"]["rate_hz"]

    def solve(phase: float, x_start: np.ndarray):
        def resid(x):
            t, th = simulate(rec, 2 * math.pi * x[0], x[1], math.radians(x[2] * 100.0), frame_s, phase, serial,
                             s["deadband_us"], s["us_per_rad"], x[4])
            return np.interp(rec.t_sensor + c0 - x[3] / 100.0, t, th) - y

        return scipy.optimize.least_squares(resid, x_start, bounds=(lo, hi), diff_step=1e-3, x_scale="jac", max_nfev=60)

    def search(x_start: np.ndarray):
        """The frames' phase against the ticks: a tick-period grid, then 1 ms around the best."""
        best = min(((solve(ph, x_start), ph) for ph in np.arange(0.0, frame_s - 1e-9, period)), key=lambda rp: rp[0].cost)
        fine = [best[1] + d for d in (-0.002, -0.001, 0.001, 0.002)]
        return min([best] + [(solve(ph % frame_s, best[0].x), ph % frame_s) for ph in fine], key=lambda rp: rp[0].cost)

    # The dead band from the staircase: its first stair that moves the servo is the dead band plus
    # one (a servo moves when the pulse changed by more than it), then everything refitted at it.
    lo_db, hi_db = deadband_from_stairs(rec, s["us_per_rad"])
    res, phase = search(x0)
    db = 0.5 * (lo_db + hi_db)
    if db != s["deadband_us"]:
        s = {**s, "deadband_us": db}
        res, phase = search(res.x)
    inside = np.array([lo_db, hi_db])
    r = res.fun
    dof = max(1, len(r) - len(res.x))
    s2 = float(r @ r) / dof
    JtJ = res.jac.T @ res.jac
    half = np.full(len(res.x), math.inf)  # a parameter the data does not move has no interval
    live = np.abs(np.diag(JtJ)) > 1e-12 * max(1.0, float(np.max(np.abs(np.diag(JtJ)))))
    if live.any():
        try:
            cov = s2 * np.linalg.inv(JtJ[np.ix_(live, live)])
            half[live] = 1.96 * np.sqrt(np.clip(np.diag(cov), 0, None))
        except np.linalg.LinAlgError:
            pass
    units = np.array([1.0, 1.0, 100.0, 0.01, 1.0])
    x, h = res.x * units, half * units
    total = command_wait(rec.t_cmd, serial, frame_s, phase) + float(x[3])
    # did the fitted servo run at its slew limit long enough to pin it (≥ 10 ms on each of ≥ 2 steps)?
    # A model that only grazes the limit fits a servo that never reached it as well: a lower bound then.
    t, th = simulate(rec, 2 * math.pi * x[0], x[1], math.radians(x[2]), frame_s, phase, serial, s["deadband_us"], s["us_per_rad"],
                     x[4])
    at = np.abs(np.diff(th)) / (t[1] - t[0]) >= 0.999 * math.radians(x[2])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], at.astype(int), [0]])))
    runs = (edges[1::2] - edges[::2]) * (t[1] - t[0])
    reached = int(np.sum(runs >= 0.010)) >= 2
    if not reached:  # the fastest the fitted servo turned: the fit's slew itself is free above it
        x[2], h[2] = min(float(x[2]), math.degrees(float(np.max(np.abs(np.diff(th)))) / (t[1] - t[0]))), math.inf
    for i, (name, unit) in ((0, ("natural frequency", "Hz")), (1, ("damping", "")),
                            (4, ("turn per commanded angle", "× the config's servos." + a + ".us_per_rad"))):
        if min(res.x[i] - lo[i], hi[i] - res.x[i]) <= 1e-3 * (hi[i] - lo[i]):  # the search stopped at its bound, not a minimum
            raise IdentifyError(f"{a}: the fit ended at the bound of its {name} ({x[i]:g}{' ' + unit if unit else ''}; "
                                f"residual {np.degrees(np.sqrt(np.mean(r ** 2))):.2f}° RMS): a second-order servo does not "
                                "describe this axis's response; check the servo, its linkage and its supply")
    return Fit(a, float(x[0]), float(x[1]), float(x[2]), float(x[3]),
               {"natural_freq_hz": float(h[0]), "damping": float(h[1]), "slew_deg_s": float(h[2]), "ahrs_latency_s": float(h[3]),
                "scale": float(h[4])},
               float(np.degrees(np.sqrt(np.mean(r ** 2)))), phase * 1e3, total, reached, db,
               (float(inside.min()), float(inside.max())), float(x[4]))


def identify_axis(cfg: Config, scenario, axis: int, progress=lambda frac: None) -> tuple[Record, Fit]:
    """Run, check, fit; when the steps did not reach the servo's slew (a servo slower than the config
    says), run again with steps sized from the identified natural frequency for 1.5× the configured
    slew (within the travel), and keep the run that shows it. `scenario` None: the config's ports."""
    def run_(step_rad=None):
        if scenario is None:
            return run_ports(cfg, axis, progress, step_rad=step_rad)
        return run(cfg, scenario, axis, progress, step_rad=step_rad)

    rec = run_()
    check(rec, cfg)
    f = fit(rec, cfg)
    if not f.slew_reached:
        s = cfg["servos"][AXES[axis]]
        step = 3.0 * 1.5 * math.radians(s["slew_deg_s"]) / (2 * math.pi * f.natural_freq_hz)
        rec2 = run_(step)
        check(rec2, cfg)
        f2 = fit(rec2, cfg)
        if f2.slew_reached or f2.slew_deg_s > f.slew_deg_s:
            rec, f = rec2, f2
    return rec, f


def fragment(fits: list[Fit], cfg: Config) -> str:
    """A config fragment with the identified values; intervals and the fit's quality as comments."""
    lines = ["# gspd identify: values measured on the rig (95 % intervals from the fit's Jacobian: coloured residuals",
             "# make them optimistic). Merge into a config (gspd identify --apply writes a new file beside the old).", ""]
    lat = float(np.median([f.design_latency_s(cfg) for f in fits]))
    lines += ["[ahrs]", f"latency_s = {lat:.4f}  # the total loop delay less half a frame and the string; total per axis: "
              + ", ".join(f"{f.axis} {f.total_delay_s * 1e3:.2f} ± {f.ci['ahrs_latency_s'] * 1e3:.2f} ms" for f in fits), ""]
    for f in fits:
        lines += [f"[servos.{f.axis}]",
                  f"natural_freq_hz = {f.natural_freq_hz:.3f}  # ± {f.ci['natural_freq_hz']:.3f}",
                  f"deadband_us = {f.deadband_us:.1f}  # in [{f.deadband_ci_us[0]:.0f}, {f.deadband_ci_us[1]:.0f}) µs (1 µs stairs)",
                  f"damping = {f.damping:.3f}  # ± {f.ci['damping']:.3f}; fit residual {f.residual_rms_deg:.3f}° RMS",
                  f"us_per_rad = {cfg['servos'][f.axis]['us_per_rad'] / f.scale:.1f}  # the servo turned {f.scale:.4f} ± "
                  f"{f.ci['scale']:.4f}× the config's {cfg['servos'][f.axis]['us_per_rad']:.1f} µs/rad said"]
        if f.slew_reached:
            lines.append(f"slew_deg_s = {f.slew_deg_s:.1f}  # ± {f.ci['slew_deg_s']:.1f}")
        else:
            lines.append(f"# slew_deg_s: not reached within the travel; the servo is at least {f.slew_deg_s:.0f} °/s "
                         "(the config's value is kept)")
        lines.append("")
    # The robust design's set around what was measured: twice each interval, at least ±5 % (the
    # intervals are optimistic, and a rig drifts with temperature and load)
    w_f = max([0.05] + [2 * f.ci["natural_freq_hz"] / f.natural_freq_hz for f in fits])
    w_s = max([0.05] + [2 * f.ci["slew_deg_s"] / f.slew_deg_s for f in fits if f.slew_reached])
    z_lo = min(f.damping - max(2 * f.ci["damping"], 0.05 * f.damping) for f in fits)
    z_hi = max(f.damping + max(2 * f.ci["damping"], 0.05 * f.damping) for f in fits)
    noise = float(np.median([f.residual_rms_deg for f in fits]))
    lines += ["[uncertainty]  # centred on the identified values: twice the intervals, at least ±5 %",
              f"servo_freq_scale = [{1 - w_f:.3f}, {1 + w_f:.3f}]",
              f"servo_damping = [{max(0.05, z_lo):.3f}, {z_hi:.3f}]",
              f"slew_scale = [{1 - w_s:.3f}, {1 + w_s:.3f}]",
              f"ahrs_latency_s = [{max(0.0, lat - 0.002):.4f}, {lat + 0.002:.4f}]",
              "servo_scale = [1.0, 1.0]  # the servos' turn per µs: the us_per_rad above are their own",
              f"# AHRS angle noise (the fits' residual RMS): {noise:.3f}° (design.noise_deg is {cfg['design']['noise_deg']:g}°)", ""]
    return "\n".join(lines)


# What a lab does next, printed after every run: the knobs in a config were tuned for its servos and
# set (a design from new servos with the old knobs tracked 0.91° and 1.08° on two rigs where the
# defaults tracked 0.70° and 0.74°; re-tuned, 0.62° and 0.72°: docs/identify.md)
NEXT_STEPS = ("next: re-tune for these values before designing, or the loop keeps knobs tuned for other servos:\n"
              "  gspd tune --config {config} --out tuned.toml         # the double loop's knobs, on the narrowed set\n"
              "  gspd tune --pid --config {config} --out pid.toml     # the PID baseline, for a fair comparison\n"
              "  merge both into the config, then gspd design; judge with gspd bench robust --config")


def applied_path(cfg_path):
    """Where `apply` writes: <name>.identified.toml beside the config, never over it."""
    from pathlib import Path

    src = Path(cfg_path)
    return src.with_name(src.stem + ".identified.toml")


def apply(cfg_path, fragment_text: str):
    """The config at `cfg_path` with the fragment's values, written beside it as <name>.identified.toml
    (never over it); the new file is checked like any config."""
    import tomllib
    from pathlib import Path

    from .config import load_config

    src = Path(cfg_path)
    base = tomllib.loads(src.read_text())
    frag = tomllib.loads(fragment_text)
    for table, vals in frag.items():
        if table == "uncertainty":
            base[table] = {**base.get(table, {}), **vals}
        elif table == "servos":
            for ax, kv in vals.items():
                base.setdefault("servos", {}).setdefault(ax, {}).update(kv)
        else:
            base.setdefault(table, {}).update(vals)
    out = applied_path(src)
    atomicfile.write_text(out, _toml(base))
    load_config(out)
    return out


def _toml(d: dict, prefix: str = "") -> str:
    scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in d.items() if isinstance(v, dict)}
    out = []
    if scalars:
        if prefix:
            out.append(f"[{prefix}]")
        for k, v in scalars.items():
            out.append(f"{k} = {_value(v)}")
        out.append("")
    for k, v in tables.items():
        out.append(_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out)


def _value(v) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        if v and isinstance(v[0], dict):
            raise IdentifyError("arrays of tables in the config are not merged here; remove them or merge by hand")
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return json.dumps(v)


SCHEMAS = {
    "command": {"title": "gspd.identify.command", "type": "object", "required": ["t", "axis", "angle"],
                "properties": {"t": {"type": "number", "description": "issue time, s from the run's start"},
                               "axis": {"type": "string"}, "angle": {"type": "number", "description": "commanded, rad"}}},
    "frame": {"title": "gspd.identify.frame", "type": "object", "required": ["t", "attitude", "t_sensor"],
              "properties": {"t": {"type": "number", "description": "arrival at the host, s from the run's start"},
                             "attitude": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
                             "t_sensor": {"type": "number", "description": "the frame's own timestamp, s (the AHRS's clock)"},
                             "gyro": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                                      "description": "the corrected gyro (x, y, z), rad/s"}}},
}


def save(rec: Record, path, rig: str = "rig") -> None:
    """The run as MCAP: JSON channels gspd/<rig>/identify/command and .../frame with their JSON
    Schemas (as `gspd record` writes its channels), for `gspd identify --from` and Foxglove."""
    import json

    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="gspd identify")
        ch = {}
        for kind, schema in SCHEMAS.items():
            sid = w.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            ch[kind] = w.register_channel(topic=f"gspd/{rig}/identify/{kind}", message_encoding="json", schema_id=sid)
        msgs = [(t, "command", {"t": float(t), "axis": AXES[rec.axis], "angle": float(a)}) for t, a in zip(rec.t_cmd, rec.u)]
        gyro = rec.gyro if rec.gyro is not None else [None] * len(rec.t_meas)
        msgs += [(t, "frame", {"t": float(t), "attitude": [float(v) for v in y], "t_sensor": float(ts)}
                  | ({} if g is None else {"gyro": [float(v) for v in g]}))
                 for t, y, ts, g in zip(rec.t_meas, rec.y, rec.t_sensor, gyro)]
        for seq, (t, kind, body) in enumerate(sorted(msgs, key=lambda m: m[0])):
            ns = int(round(t * 1e9))
            w.add_message(ch[kind], log_time=ns, data=json.dumps(body).encode(), publish_time=ns, sequence=seq)
        w.finish()


def load(path) -> Record:
    """A run saved by `save`; a file without its channels is refused, naming what is missing."""
    import json

    from .mcapfile import NotMcap, messages

    cmds, frames = [], []
    try:
        lists = {"command": cmds, "frame": frames}
        read = messages(path, lambda topic, _, data: lists[topic.rsplit("/", 1)[1]].append(json.loads(data)),
                        lambda topic: topic.endswith(("/identify/command", "/identify/frame")))
        cut, seen = read.cut, read.topics
    except NotMcap as exc:
        raise IdentifyError(f"{path}: {exc}") from None
    except (ValueError, OSError) as exc:
        raise IdentifyError(f"{path}: a corrupt recording ({type(exc).__name__}: {exc})") from None
    if cut is not None:  # the fit needs the whole excitation, its multisine's periods and steps
        raise IdentifyError(f"{path}: {cut}; the fit needs the whole excitation: identify that axis again")
    if not cmds or not frames:
        missing = [k for k, v in (("identify/command", cmds), ("identify/frame", frames)) if not v]
        raise IdentifyError(f"{path}: no gspd/<rig>/{' or '.join(missing)} channel (present: {', '.join(sorted(seen)) or 'none'}); "
                            "a gspd record recording holds the daemon's telemetry, without the AHRS frames' own timestamps: "
                            "record an identification with gspd identify")
    axes = {c["axis"] for c in cmds}
    if len(axes) != 1 or next(iter(axes)) not in AXES:
        raise IdentifyError(f"{path}: the commands name {sorted(axes)}: one axis per recording")
    return Record(AXES.index(axes.pop()), np.array([c["t"] for c in cmds]), np.array([c["angle"] for c in cmds]),
                  np.array([f["t"] for f in frames]), np.unwrap(np.array([f["attitude"] for f in frames], dtype=float), axis=0),
                  np.array([f["t_sensor"] for f in frames]),
                  gyro=np.array([f["gyro"] for f in frames], dtype=float) if all("gyro" in f for f in frames) else None)


def bode(rec: Record, fit_: Fit, cfg: Config, response: tuple[np.ndarray, np.ndarray] | None = None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measured and model frequency response of the multisine part: (f, measured H, model H);
    `response`: the fitted servo's (`fitted_response`), when the caller has it already."""
    t, th = response or fitted_response(rec, fit_, cfg)
    c0 = float(np.mean(rec.t_meas - rec.t_sensor))
    grid = np.arange(rec.t_cmd[0], rec.t_cmd[-1], 1.0 / cfg["loop"]["rate_hz"])
    sample = rec.t_sensor + c0 - fit_.ahrs_latency_s  # each frame's sample instant, host clock
    # the multisine's second period: the first one settles
    keep = (grid >= MULTISINE_S[0] + MULTISINE_PERIOD_S) & (grid < MULTISINE_S[1])
    u = np.interp(grid, rec.t_cmd, rec.u)[keep]
    y_meas = np.interp(grid, sample, rec.y[:, rec.axis])[keep]
    y_mod = np.interp(grid, t, th)[keep]
    f = np.fft.rfftfreq(len(u), grid[1] - grid[0])
    U = np.fft.rfft(u - u.mean())
    lines = np.abs(U) > 0.05 * np.abs(U).max()
    return f[lines], (np.fft.rfft(y_meas - y_meas.mean()) / U)[lines], (np.fft.rfft(y_mod - y_mod.mean()) / U)[lines]


def report(recs: list[Record], fits: list[Fit], cfg: Config, out) -> list:
    """Per axis: Bode (measured and model), the time-domain fit and its residuals (PNG)."""
    from .plots import _plt, _save

    plt = _plt()
    files = []
    for rec, f in zip(recs, fits):
        fig, ax = plt.subplots(2, 2, figsize=(12, 7))
        t, th = fitted_response(rec, f, cfg)
        fr, Hm, Hmod = bode(rec, f, cfg, (t, th))
        ax[0, 0].semilogx(fr, 20 * np.log10(np.abs(Hm)), "o", ms=3, label="measured")
        ax[0, 0].semilogx(fr, 20 * np.log10(np.abs(Hmod)), "-", label="model")
        ax[0, 0].set_ylabel("gain (dB)")
        ax[0, 0].legend()
        ax[1, 0].semilogx(fr, np.degrees(np.unwrap(np.angle(Hm))), "o", ms=3)
        ax[1, 0].semilogx(fr, np.degrees(np.unwrap(np.angle(Hmod))), "-")
        ax[1, 0].set_ylabel("phase (deg)")
        ax[1, 0].set_xlabel("Hz (servo only: the AHRS latency is taken out)")
        c0 = float(np.mean(rec.t_meas - rec.t_sensor))
        model = np.interp(rec.t_sensor + c0 - f.ahrs_latency_s, t, th)
        ax[0, 1].plot(rec.t_cmd, np.degrees(rec.u), "k:", lw=0.8, label="command")
        ax[0, 1].plot(rec.t_meas, np.degrees(rec.y[:, rec.axis]), lw=0.8, label="measured")
        ax[0, 1].plot(rec.t_meas, np.degrees(model), lw=0.8, label="model")
        ax[0, 1].set_ylabel(f"{f.axis} (deg)")
        ax[0, 1].legend(fontsize=8)
        ax[1, 1].plot(rec.t_meas, np.degrees(rec.y[:, rec.axis] - model), lw=0.6)
        ax[1, 1].set_ylabel(f"residual (deg), RMS {f.residual_rms_deg:.3f}")
        ax[1, 1].set_xlabel("t (s)")
        fig.suptitle(f"{f.axis}: ωn {f.natural_freq_hz:.2f} Hz, ζ {f.damping:.3f}, slew {f.slew_deg_s:.0f} °/s, "
                     f"total delay {f.total_delay_s * 1e3:.1f} ms")
        files.append(_save(fig, out / f"{f.axis}.png"))
    return files


class Progress:
    """One line per axis: a bar, the share done and an estimate of the time left (from the time so far)."""

    def __init__(self, axis: str, width: int = 30):
        import time

        self.axis, self.width, self.clock = axis, width, time.monotonic
        self.t0 = None

    def __call__(self, frac: float) -> None:
        now = self.clock()
        if self.t0 is None or frac == 0:
            self.t0 = now
        left = (now - self.t0) * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(round(frac * self.width))
        eta = "" if frac >= 1 or not math.isfinite(left) else f", about {left:.0f} s left"
        print(f"\r  {self.axis:5s} [{bar:{self.width}s}] {100 * frac:3.0f} %{eta}   ", end="", flush=True)


def main(args) -> int:
    from pathlib import Path

    from .cli import EXIT_CANTCREAT, UsageError, out_dir, out_file
    from .config import load_config
    from .mcapfile import holds_messages
    from sim.scenario import load_scenario

    cfg = load_config(args.config)
    if args.apply:  # before the run, not after it
        if args.config is None:
            raise UsageError("--apply needs --config: the file the identified one is written beside")
        out_file(applied_path(args.config), "--apply")
    out = out_dir(args.out, "--out")
    axes = list(AXES) if args.axis == "all" else [args.axis]
    recs, fitted = [], []  # fitted: the run's own fit (identify_axis checks and fits), None to fit here
    if args.from_:
        src = Path(args.from_)
        paths = sorted(src.glob("*.mcap")) if src.is_dir() else [src]
        if not paths or not all(p.exists() for p in paths):
            raise UsageError(f"--from {src}: no identification recordings (*.mcap) there", 66)
        recs = [load(p) for p in paths]
        recs = [r for r in recs if AXES[r.axis] in axes]
        fitted = [None] * len(recs)
        if not recs:
            raise UsageError(f"--from {src}: no record of {', '.join(axes)}", 66)
    else:
        kept = [f"{a}.mcap" for a in axes if holds_messages(out / f"{a}.mcap")]
        if kept and not args.overwrite:  # before the run, not after it: a rig's run is not to be lost
            raise UsageError(f"--out {out}: holds {', '.join(kept)} of an earlier run; give another folder, --from {out} to "
                             "refit them, or --overwrite to replace them", EXIT_CANTCREAT)
        scenario = load_scenario(args.scenario) if args.scenario else None  # None: the config's ports
        where = f"the virtual rig of {args.scenario} (simulated time)" if args.scenario else \
            f"the rig on {cfg['ahrs']['port']} and {cfg['servo']['port']}"
        print(f"identifying on {where}; the base must stay still", flush=True)
        for a in axes:
            print(f"identifying {a}: steps, a 0.2-20 Hz multisine, a 1 µs staircase (19 s of rig time)", flush=True)
            rec, f = identify_axis(cfg, scenario, AXES.index(a), progress=Progress(a))
            print()
            save(rec, out / f"{a}.mcap", cfg["rig"]["name"])
            recs.append(rec)
            fitted.append(f)
    fits = []
    for rec, f in zip(recs, fitted):
        if f is None:
            check(rec, cfg)
            f = fit(rec, cfg)
        fits.append(f)
        share, worst = late_share(rec)
        if share > LATE_WARN_SHARE:
            print(f"warning: {f.axis}: {share:.1%} of the AHRS frames reached the host over {LATE_WARN_S * 1e3:.0f} ms late "
                  f"(worst {worst * 1e3:.0f} ms): the host was stalled during the run (a loaded machine?); the numbers "
                  "below are less sure than their intervals say: run again on a quiet host", flush=True)
        print(f"{f.axis:5s} ωn {f.natural_freq_hz:6.3f} ± {f.ci['natural_freq_hz']:.3f} Hz  ζ {f.damping:5.3f} ± "
              f"{f.ci['damping']:.3f}  slew {'' if f.slew_reached else '≥ '}{f.slew_deg_s:6.1f} ± {f.ci['slew_deg_s']:.1f} °/s  total delay "
              f"{f.total_delay_s * 1e3:5.2f} ms  dead band {f.deadband_us:.1f} µs  {cfg['servos'][f.axis]['us_per_rad'] / f.scale:.1f} "
              f"µs/rad ({f.scale:.3f}× the config's turn)  residual {f.residual_rms_deg:.3f}°")
    frag = fragment(fits, cfg)
    atomicfile.write_text(out / "identified.toml", frag)
    report(recs, fits, cfg, out)
    print(f"wrote {out / 'identified.toml'} and a plot per axis in {out}")
    if args.apply:
        written = apply(args.config, frag)
        print(f"wrote {written} (checked; {args.config} is untouched)")
    else:
        written = "<config with identified.toml merged>"
    print(NEXT_STEPS.format(config=written))
    return 0
