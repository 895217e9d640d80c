"""The whole double loop as a linear system, per axis: estimator + MPC law (35) + inner K + servo + delays.

With no constraint active the MPC is its unconstrained optimum, a linear law (`IDMPC.law`), so the
loop the daemon runs is linear; with the outer loop every `loop.outer_every` ticks it is periodic,
and the product of one outer period's tick maps (the monodromy matrix) decides its stability:
spectral radius below one. The model mirrors `gspd.control.pipeline.Pipeline.tick` term by term
(the estimator's update with the last command, the outer plan at phase 0, the inner loop's error
against the interpolated plan, the servo with ZOH), on a plant that may differ from the config's:
servo natural frequency and damping, the transport delay (SSC-32 frame hold + serial string + AHRS
latency + any unmodelled delay, lumped at the servo's input: one loop, one delay), and the gain the
axis coupling gives the axis at the operating pitch (1/cos θ on roll, unless `controller.decouple`
takes it out). Not modelled: the slew and travel limits, the 1 µs rounding, the AHRS's own 250 Hz
sampling, the ID-MPC weights away from zero error (the law is taken at the weights for zero error).

Per axis it reports the closed loop's spectral radius, the gain margin (the plant gain factors,
down and up, at which it goes unstable), the delay margin (the extra delay it takes), and the
H∞ norm from the base attitude to the attitude error (the disturbance channel, lifted over the
outer period).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from ..config import AXES, Config
from ..control.decoupler import Decoupler
from ..control.inner import reachable_states
from ..control.mpc import servo_discrete
from ..delays import loop_delay


@dataclass(frozen=True)
class AxisPlant:
    """One axis of a rig as it really is (the loop's view of it)."""

    natural_freq_hz: float
    damping: float
    delay_s: float  # transport delay from command to measurement, excluding the loop's own ZOH
    gain: float = 1.0  # platform angle per servo angle (the coupling's diagonal at the operating pitch)
    scale: float = 1.0  # the servo's turn per commanded angle (uncertainty.servo_scale): the loop's gain is gain × scale


def nominal_plant(cfg: Config, axis: str) -> AxisPlant:
    d = loop_delay(cfg)
    s = cfg["servos"][axis]
    return AxisPlant(s["natural_freq_hz"], s["damping"], d.frame_hold + d.serial + d.ahrs)


EXOGENOUS = ("base", "angle_error", "rate_error")  # the loop's inputs each tick, rad and rad/s


def _exogenous(n: int, j: int) -> np.ndarray:
    r = np.zeros(n + len(EXOGENOUS))
    r[n + j] = 1.0
    return r


@dataclass
class Controller:
    """The linear parts of one axis's controller, taken from the objects the daemon runs."""

    dt: float
    every: int
    Ts: float
    est: object  # DelayFilter of the axis
    law: np.ndarray  # (2, 8) ∂[u_0, θ_1]/∂[θ_s, ω_s, ξ, d, ḋ, h, ḣ, u_{−1}] (h: a modelled sway)
    AK: np.ndarray
    BK: np.ndarray  # (n, 3) from [e, ė, ξ] of the axis
    CK: np.ndarray  # (1, n)
    DK: np.ndarray  # (1, 3)


def controllers(cfg: Config, artifact, id_weights: bool = True) -> list[Controller]:
    """Per axis, the estimator's filter, the MPC's law at zero error and the inner K's axis block."""
    from ..control.estimator import Estimator
    from ..control.limits import Limits
    from ..control.mpc import IDMPC

    dt = 1.0 / cfg["loop"]["rate_hz"]
    est = Estimator(cfg)
    mpc = IDMPC(cfg, Limits(cfg), id_weights=id_weights)
    if mpc.id_weights:
        mpc.refresh_weights(np.zeros(3), np.zeros(3))
    law = mpc.law()
    out = []
    for i in range(3):
        cols = [i, 3 + i, 6 + i]
        B = artifact.B[:, cols]
        keep = reachable_states(artifact.A, B)
        A = artifact.A[np.ix_(keep, keep)]
        out.append(Controller(dt, cfg["loop"]["outer_every"], mpc.Ts, est.filters[i], law[i], A, B[keep],
                              artifact.C[i:i + 1, keep], artifact.D[i:i + 1, cols]))
    return out


def _plant_discrete(p: AxisPlant, dt: float):
    """Servo with ZOH at dt and the delay τ = m·dt + δ: x⁺ = Φx + Γ0·u_{k−m} + Γ1·u_{k−m−1}."""
    m = int(math.floor(p.delay_s / dt + 1e-12))
    delta = p.delay_s - m * dt
    Phi, _ = servo_discrete(p.natural_freq_hz, p.damping, dt)
    Ph1, G0 = servo_discrete(p.natural_freq_hz, p.damping, dt - delta)  # the new input acts over the last dt − δ
    _, Gd = servo_discrete(p.natural_freq_hz, p.damping, delta)
    return Phi, G0[:, 0], (Ph1 @ Gd)[:, 0], m  # the older input over the first δ


class _Layout:
    """Index bookkeeping for the loop's state vector."""

    def __init__(self, sizes: dict[str, int]):
        self.slices, k = {}, 0
        for name, n in sizes.items():
            self.slices[name] = slice(k, k + n)
            k += n
        self.n = k

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]


def tick_maps(c: Controller, p: AxisPlant) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray, _Layout]:
    """Per phase of the outer period, [A_p | B_p] of s⁺ = A_p s + B_p w, and the error e = C s + D w
    (the platform's attitude error, reference zero). w this tick: [base angle, error of the measured
    angle, error of the measured rate] (`EXOGENOUS`): the base moves the platform, the measurement
    errors (AHRS noise, sampling) only what the loop sees."""
    Phi, G0, G1, m = _plant_discrete(p, c.dt)
    f = c.est
    nf, nK = f.F.shape[0], c.AK.shape[0]
    L = _Layout({"x": 2, "buf": m + 1, "dprev": 1, "xi": nf, "xK": nK, "xi_in": 1, "xi_out": 1, "plan": 5})
    n = L.n
    row = lambda: np.zeros(n + len(EXOGENOUS))  # noqa: E731

    def unit(name: str, k: int = 0) -> np.ndarray:
        r = row()
        r[L[name].start + k] = 1.0
        return r

    g = p.gain * p.scale
    th, om = unit("x", 0), unit("x", 1)
    w, na, ng = (_exogenous(n, j) for j in range(len(EXOGENOUS)))
    y = np.vstack([g * th + w + na, g * om + (w - unit("dprev")) / c.dt + ng])  # [angle, rate] rows as measured
    xi = np.zeros((nf, n + len(EXOGENOUS)))
    xi[:, L["xi"]] = np.eye(nf)
    u_prev = unit("buf", 0)
    innov = y - f.H @ xi
    xhat = f.L @ xi + f.M @ innov  # θ_s, ω_s, d, ḋ, and h, ḣ where the estimator models a sway
    h = xhat[4:6] if len(xhat) == 6 else np.zeros((2, n + len(EXOGENOUS)))
    d_all, ddot_all = xhat[2] + h[0], xhat[3] + h[1]  # the whole base, as the pipeline's x has it
    xi_next = f.F @ xi + np.outer(f.Fu[:, 0], u_prev) + f.K @ innov
    maps_A, maps_B = [], []
    for phase in range(c.every):
        nxt = np.zeros((n, n + len(EXOGENOUS)))
        nxt[L["xi"]] = xi_next
        plan = [unit("plan", j) for j in range(5)]  # u0, θp0, θp1, dp0, dp1
        xi_out = unit("xi_out")
        if phase == 0:
            xi_out = xi_out + c.Ts * (xhat[0] + d_all)
            z = np.vstack([xhat[0], xhat[1], xi_out, xhat[2], xhat[3], h[0], h[1], u_prev])
            plan = [c.law[0] @ z, xhat[0], c.law[1] @ z, d_all, ddot_all]
        nxt[L["xi_out"]] = xi_out
        nxt[L["plan"]] = np.vstack(plan)
        u0, th0, th1, d0, d1 = plan
        tau = phase * c.dt
        e_in = y[0] - (th0 + (th1 - th0) * (tau / c.Ts) + d0 + d1 * tau)
        edot_in = y[1] - ((th1 - th0) / c.Ts + d1)
        xi_in = unit("xi_in") + c.dt * e_in
        nxt[L["xi_in"]] = xi_in
        yK = np.vstack([e_in, edot_in, xi_in])
        xK = np.zeros((nK, n + len(EXOGENOUS)))
        xK[:, L["xK"]] = np.eye(nK)
        v = c.CK @ xK + c.DK @ yK
        nxt[L["xK"]] = c.AK @ xK + c.BK @ yK
        u = u0 + v[0]
        buf = [unit("buf", j) for j in range(m + 1)]
        nxt[L["buf"]] = np.vstack([u] + buf[:-1])
        u_m = u if m == 0 else buf[m - 1]
        nxt[L["x"]] = Phi @ np.vstack([th, om]) + np.outer(G0, u_m) + np.outer(G1, buf[m])
        nxt[L["dprev"]] = w
        maps_A.append(nxt[:, :n])
        maps_B.append(nxt[:, n:])
    e = g * th + w
    return maps_A, maps_B, e[None, :n], e[None, n:], L


def _lift(A, B, C, D, command: int):
    """The tick maps over one period: s(k+P) = Φ s(k) + Γ w̄, ē = Ψ s(k) + Δ w̄, ū = Ψu s(k) + Δu w̄
    (w̄: P ticks of every exogenous input, tick-major; ē, ū: P ticks of the error and of the
    command, the state's element `command` after each tick)."""
    P, n, q = len(A), A[0].shape[0], B[0].shape[1]
    Phi, Gam = np.eye(n), np.zeros((n, P * q))
    Pe, De, Pu, Du = np.zeros((P, n)), np.zeros((P, P * q)), np.zeros((P, n)), np.zeros((P, P * q))
    for k in range(P):
        Pe[k], De[k] = (C @ Phi)[0], (C @ Gam)[0]
        De[k, k * q:(k + 1) * q] += D[0]
        Gam = A[k] @ Gam
        Gam[:, k * q:(k + 1) * q] += B[k]
        Phi = A[k] @ Phi
        Pu[k], Du[k] = Phi[command], Gam[command]
    return Phi, Gam, Pe, De, Pu, Du


def lifted(c: Controller, p: AxisPlant):
    """The loop over one outer period from the base attitude: s(k+P) = Φ s(k) + Γ w̄, ē = Ψ s(k) + Δ w̄
    (w̄, ē: P ticks each)."""
    A, B, C, D, L = tick_maps(c, p)
    Phi, Gam, Psi, Dl, _, _ = _lift(A, B, C, D, L["buf"].start)
    q = len(EXOGENOUS)
    return Phi, Gam[:, 0::q], Psi, Dl[:, 0::q]


def spectral_radius(c: Controller, p: AxisPlant) -> float:
    """Per tick: ρ(monodromy)^(1/P); below 1 is stable."""
    Phi = lifted(c, p)[0]
    return float(np.max(np.abs(np.linalg.eigvals(Phi)))) ** (1.0 / c.every)


def radii(c: Controller, p: AxisPlant) -> tuple[float, float]:
    """Per tick, (the spectral radius, the radius over the modes that move the servo): a stable mode
    whose eigenvector's servo and command states are below 1e-3 of it is left out of the second,
    since no error shows it. The pure H∞ design does not weigh the inner error integral ξ, so its K
    all but ignores it (a DC gain of 1e-4 on ξ against the mixed design's 0.87): ξ and the K state
    that follows it hold at 1 − 5e-8 per tick, and only the second bound lets `gspd tune` tune that
    loop. One eigendecomposition; `spectral_radius` alone needs only the eigenvalues."""
    A, B, C, D, L = tick_maps(c, p)
    lam, V = np.linalg.eig(_lift(A, B, C, D, L["buf"].start)[0])
    mag = np.abs(lam) ** (1.0 / c.every)
    servo = np.r_[L["x"], L["buf"]]
    unseen = (np.linalg.norm(V[servo], axis=0) < 1e-3 * np.linalg.norm(V, axis=0)) & (mag < 1.0)
    return float(mag.max()), (float(mag[~unseen].max()) if (~unseen).any() else 0.0)


def radius_seen(c: Controller, p: AxisPlant) -> float:
    """The spectral radius over the modes that move the servo (`radii`): what `gspd tune` bounds."""
    return radii(c, p)[1]


def stable(c: Controller, p: AxisPlant, margin: float = 1e-9) -> bool:
    return spectral_radius(c, p) < 1.0 - margin


def _bisect(ok, lo: float, hi: float, tol: float) -> float:
    """The largest x in [lo, hi] with ok(x), given ok(lo); hi if ok(hi)."""
    if ok(hi):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def gain_margin(c: Controller, p: AxisPlant, limit: float = 10.0) -> tuple[float, float]:
    """(down, up): the plant gain may be divided by `down` or multiplied by `up` and stay stable."""
    if not stable(c, p):
        return 0.0, 0.0
    up = _bisect(lambda k: stable(c, replace(p, gain=p.gain * k)), 1.0, limit, 1e-3)
    down = _bisect(lambda k: stable(c, replace(p, gain=p.gain / k)), 1.0, limit, 1e-3)
    return down, up


def delay_margin(c: Controller, p: AxisPlant, limit: float = 0.1) -> float:
    """The extra transport delay (s) the loop takes before it goes unstable (limit when it takes more)."""
    if not stable(c, p):
        return 0.0
    return _bisect(lambda x: stable(c, replace(p, delay_s=p.delay_s + x)), 0.0, limit, 2e-4)


def disturbance_hinf(c: Controller, p: AxisPlant) -> float:
    """H∞ from the base attitude to the attitude error (lifted over the outer period; inf if unstable)."""
    import warnings

    import control

    from .verify import hinf_norm

    Phi, Gam, Psi, Dl = lifted(c, p)
    with warnings.catch_warnings():  # the sweep's last point is Nyquist itself, which python-control flags
        warnings.filterwarnings("ignore", message=".*above Nyquist")
        return hinf_norm(control.ss(Phi, Gam, Psi, Dl, c.Ts))


@dataclass
class AxisReport:
    axis: str
    plant: AxisPlant
    spectral_radius: float
    stable: bool
    gain_margin: tuple[float, float] | None = None
    delay_margin_s: float | None = None
    disturbance_hinf: float | None = None


def analyse(c: Controller, p: AxisPlant, axis: str, full: bool = True) -> AxisReport:
    rho = spectral_radius(c, p)
    rep = AxisReport(axis, p, rho, rho < 1 - 1e-9)
    if full and rep.stable:
        rep.gain_margin = gain_margin(c, p)
        rep.delay_margin_s = delay_margin(c, p)
        rep.disturbance_hinf = disturbance_hinf(c, p)
    return rep


def vertex_plants(cfg: Config, axis: str) -> list[AxisPlant]:
    """The uncertainty set's vertices for one axis: servo frequency and damping, the transport delay
    (the config's frame hold and serial plus the AHRS latency and extra delay ranges), and the gain of
    the operating pitch's range (1 at level, 1/cos θ on roll at the widest pitch), and the servo's
    turn per µs (`servo_scale`: one where its interval is a point)."""
    unc = cfg["uncertainty"]
    d = loop_delay(cfg)
    s = cfg["servos"][axis]
    fixed = d.frame_hold + d.serial
    lat, ext = unc["ahrs_latency_s"], unc["extra_delay_s"]
    pitch = max(abs(x) for x in unc["operating_pitch_deg"])
    coupled = axis == "roll" and pitch > 0 and not cfg["controller"]["decouple"]
    gains = (1.0, 1.0 / math.cos(math.radians(pitch))) if coupled else (1.0,)
    out = []
    for fs in unc["servo_freq_scale"]:
        for z in unc["servo_damping"]:
            for delay in (fixed + lat[0] + ext[0], fixed + lat[1] + ext[1]):
                for g in gains:
                    for k in sorted(set(unc["servo_scale"])):
                        out.append(AxisPlant(s["natural_freq_hz"] * fs, z, delay, g, k))
    return out


def sampled_plants(cfg: Config, axis: str, n: int, seed: int) -> list[AxisPlant]:
    """`n` plants of one axis from the set, by the campaign's own Latin hypercube (`gspd.robust`)."""
    from ..robust import sample_rigs

    d = loop_delay(cfg)
    s = cfg["servos"][axis]
    out = []
    for rig in sample_rigs(cfg, n, seed):
        pitch = math.radians(rig["operating_pitch_deg"])
        g = 1.0 / math.cos(pitch) if axis == "roll" and not cfg["controller"]["decouple"] else 1.0
        out.append(AxisPlant(s["natural_freq_hz"] * rig["servo_freq_scale"][axis], rig["servo_damping"][axis],
                             d.frame_hold + d.serial + rig["ahrs_latency_s"] + rig["extra_delay_s"], g,
                             rig["servo_scale"][axis]))
    return out



def check(cfg: Config, K, samples: int = 50, seed: int = 0) -> dict:
    """The designed K in the whole loop, per axis: at the config's nominal plant (spectral radius,
    margins, disturbance H∞), on every vertex of `[uncertainty]` and on `samples` plants drawn from
    it. Axes with the same servo share their numbers."""
    out: dict = {"axes": {}, "samples": samples, "seed": seed}
    cs = controllers(cfg, K, id_weights=cfg["mpc"]["id_weights"])
    for axis, c in zip(AXES, cs):
        rep = analyse(c, nominal_plant(cfg, axis), axis)
        verts = vertex_plants(cfg, axis)
        vr, seen = zip(*(radii(c, p) for p in verts))
        sr = [spectral_radius(c, p) for p in sampled_plants(cfg, axis, samples, seed)] if samples else []
        # the worst vertex: an unstable one, else the one that passes the most base motion (the
        # spectral radius is the estimator's slow mode on every vertex, and says nothing of the edge)
        hs = [disturbance_hinf(c, p) if r < 1 - 1e-9 else math.inf for p, r in zip(verts, vr)]
        worst = int(np.argmax(hs))
        w = verts[worst]
        out["axes"][axis] = {
            "nominal": {"spectral_radius": rep.spectral_radius, "radius_seen": radius_seen(c, rep.plant), "stable": rep.stable,
                        "gain_margin": rep.gain_margin, "delay_margin_s": rep.delay_margin_s, "disturbance_hinf": rep.disturbance_hinf},
            "vertices": len(verts), "vertices_stable": int(sum(r < 1 - 1e-9 for r in vr)),
            "worst_vertex": {**w.__dict__, "spectral_radius": vr[worst], "radius_seen": seen[worst],
                             "disturbance_hinf": hs[worst] if math.isfinite(hs[worst]) else None,
                             "delay_margin_s": delay_margin(c, w) if math.isfinite(hs[worst]) else 0.0},
            "sampled_stable": int(sum(r < 1 - 1e-9 for r in sr)),
        }
    out["nominal_stable"] = all(a["nominal"]["stable"] for a in out["axes"].values())
    out["set_stable"] = all(a["vertices_stable"] == a["vertices"] and a["sampled_stable"] == samples for a in out["axes"].values())
    return out


def describe(chk: dict) -> list[str]:
    """The check as the lines `gspd design` prints."""
    lines = []
    for axis, a in chk["axes"].items():
        n = a["nominal"]
        if n["stable"]:
            gd, gu = n["gain_margin"]
            lines.append(f"{axis:5s} whole loop, nominal: spectral radius {n['radius_seen']:.5f}{_unseen(n)}, gain margin ÷{gd:.2f} / "
                         f"×{gu:.2f}, delay margin {1e3 * n['delay_margin_s']:.1f} ms, disturbance H-inf {n['disturbance_hinf']:.3g}")
        else:
            lines.append(f"{axis:5s} whole loop, nominal: UNSTABLE (spectral radius {n['spectral_radius']:.5f})")
        w = a["worst_vertex"]
        at = (f"servo {w['natural_freq_hz']:.2f} Hz ζ {w['damping']:.2f}, delay {1e3 * w['delay_s']:.1f} ms, gain {w['gain']:.2f}"
              + (f", turn ×{w['scale']:.2f} per µs" if w.get("scale", 1.0) != 1.0 else ""))
        edge = (f"worst vertex {at}: disturbance H-inf {w['disturbance_hinf']:.3g}, delay margin {1e3 * w['delay_margin_s']:.1f} ms"
                if w.get("disturbance_hinf") is not None else f"worst vertex {at}: UNSTABLE (spectral radius {w['spectral_radius']:.5f})")
        lines.append(f"{'':5s} uncertainty set: {a['vertices_stable']}/{a['vertices']} vertices and {a['sampled_stable']}/{chk['samples']} "
                     f"sampled rigs stable; {edge}")
    return lines


def _unseen(r: dict) -> str:
    """What the printed radius (the modes that move the servo, `radius_seen`) leaves out, if slower."""
    gap = 1.0 - r["spectral_radius"]
    return "" if r["spectral_radius"] <= r["radius_seen"] + 1e-12 else f" (an integral the servo never sees: 1 − {gap:.0e})"


@dataclass
class PIDController:
    """The PID baseline's linear law (`gspd.control.baselines.PID` without its anti-windup)."""

    dt: float
    kp: float
    ki: float
    kd: float
    d_filter_hz: float
    every: int = 1


def pid_controller(cfg: Config) -> PIDController:
    p = cfg["pid"]
    return PIDController(1.0 / cfg["loop"]["rate_hz"], p["kp"], p["ki"], p["kd"], p["d_filter_hz"])


def pid_tick_maps(c: PIDController, p: AxisPlant):
    """The PID loop's one tick, as `tick_maps` gives the double loop's: ([A], [B], C, D, layout)."""
    Phi, G0, G1, m = _plant_discrete(p, c.dt)
    L = _Layout({"x": 2, "buf": m + 1, "dprev": 1, "xi": 1, "edot": 1})
    n = L.n
    a = math.exp(-2 * math.pi * c.d_filter_hz * c.dt)

    def unit(name: str, k: int = 0) -> np.ndarray:
        r = np.zeros(n + len(EXOGENOUS))
        r[L[name].start + k] = 1.0
        return r

    th, om = unit("x", 0), unit("x", 1)
    w, na, ng = (_exogenous(n, j) for j in range(len(EXOGENOUS)))
    g = p.gain * p.scale
    e = g * th + w  # the true error; the PID acts on the measured one
    e_m = e + na
    rate = g * om + (w - unit("dprev")) / c.dt + ng
    edot = a * unit("edot") + (1 - a) * rate
    xi = unit("xi") + c.dt * e_m
    u = -(c.kp * e_m + c.ki * xi + c.kd * edot)
    buf = [unit("buf", j) for j in range(m + 1)]
    u_m = u if m == 0 else buf[m - 1]
    nxt = np.zeros((n, n + len(EXOGENOUS)))
    nxt[L["x"]] = Phi @ np.vstack([th, om]) + np.outer(G0, u_m) + np.outer(G1, buf[m])
    nxt[L["buf"]] = np.vstack([u] + buf[:-1])
    nxt[L["dprev"]] = w
    nxt[L["xi"]] = xi
    nxt[L["edot"]] = edot
    return [nxt[:, :n]], [nxt[:, n:]], e[None, :n], e[None, n:], L


def _maps(c, p: AxisPlant):
    return pid_tick_maps(c, p) if isinstance(c, PIDController) else tick_maps(c, p)


def pid_spectral_radius(c: PIDController, p: AxisPlant) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(pid_tick_maps(c, p)[0][0]))))


def response(c, p: AxisPlant, w_of: np.ndarray, started: bool = False, angle_error=None,
             rate_error=None) -> tuple[np.ndarray, np.ndarray]:
    """The loop's (a double loop's `Controller` or a `PIDController`) attitude error and servo
    command (rad, one value a tick, platform coordinates) for the base-angle sequence `w_of` and
    the errors of the measured angle and rate (rad, rad/s a tick; none by default), from rest, or
    (`started`) as the daemon starts a double loop: its estimator from the first sample, the
    base's angle then read as base attitude (`gspd.control.estimator.axis_start`). Simulated one
    outer period at a time (the tick maps lifted, as `lifted` does)."""
    A, B, C, D, L = _maps(c, p)
    P, n, q = len(A), A[0].shape[0], B[0].shape[1]
    Phi, Gam, Pe, De, Pu, Du = _lift(A, B, C, D, L["buf"].start)  # buf[0]: the command this tick sent
    m = len(w_of)
    X = np.zeros((-(-m // P) * P, q))
    X[:m, 0] = w_of
    for j, seq in ((1, angle_error), (2, rate_error)):
        if seq is not None:
            X[:m, j] = seq
    W = X.reshape(-1, P * q)
    S = np.empty((len(W), n))  # the state at the start of each period
    s = np.zeros(n)
    if started and isinstance(c, Controller) and m:
        from ..control.estimator import axis_start

        axis_start(s[L["xi"]], float(w_of[0]), 0.0, n=c.est.L.shape[0])  # a view: fills s in place
        s[L["dprev"]] = w_of[0]
    GW = W @ Gam.T  # the inputs' share of every period at once: only Φ s is sequential
    for j, gw in enumerate(GW):
        S[j] = s
        s = Phi @ s + gw
    E = S @ Pe.T + W @ De.T
    U = S @ Pu.T + W @ Du.T
    return E.ravel()[:m], U.ravel()[:m]


@dataclass(frozen=True)
class Sensing:
    """What the AHRS adds to what the loop sees, per tick: white angle and gyro noise (σ per filter
    sample, seed 003 Table 3 as the virtual AHRS draws them, sim/devices.py) and the sampling (the
    newest filter sample, `ahrs.filter_rate_hz`, read every tick is 0 to one filter period old: the
    platform's motion over that spread, taken at the ticks, is a measurement error)."""

    angle: float  # rad
    gyro: float  # rad/s
    period: float  # s, one filter sample

    @classmethod
    def of(cls, cfg: Config, ahrs: dict, noise_scale: float = 1.0) -> "Sensing":
        """The noise of a scenario's `[ahrs]` table (× `noise_scale`), sampled at the config's filter rate."""
        return cls(noise_scale * math.radians(ahrs["euler_noise_deg"]),
                   noise_scale * math.radians(ahrs["gyro_noise_dps_rthz"]) * math.sqrt(ahrs["filter_rate_hz"] / 2.0),
                   1.0 / cfg["ahrs"]["filter_rate_hz"])


def sensed_response(c, p: AxisPlant, w_of: np.ndarray, ref: np.ndarray, sensing: Sensing,
                    draws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`response` started as the daemon starts (a double loop), with the AHRS's noise (`draws`: two
    standard normal sequences, angle and gyro) and its sampling spread on the platform's motion
    (`ref` the reference under the base motion `w_of` = base − reference, rad a tick). Two passes:
    the noise-free platform motion gives the sampling error."""
    dt = c.dt
    spread = (dt * np.arange(len(w_of))) % sensing.period - sensing.period / 2  # about its mean: the loop's delay has the mean
    e, _ = response(c, p, w_of, started=True)
    moving = np.gradient(e + ref, dt)
    na = sensing.angle * draws[0] - spread * moving
    ng = sensing.gyro * draws[1] - spread * np.gradient(moving, dt)
    return response(c, p, w_of, started=True, angle_error=na, rate_error=ng)


def pitched(base: np.ndarray, ref: np.ndarray, offset_deg: float) -> np.ndarray:
    """The base's motion (ticks × axes, rad) in the platform's Euler angles with the camera held
    `offset_deg` of pitch beyond `ref`'s: a base roll is a roll servo move, and reads tan P on yaw
    and 1/cos P on roll at platform pitch P (the decoupler's map, `Decoupler.to_platform`; the
    decoupled loops are the level ones, their disturbance is not). Level it is `base`."""
    dec = Decoupler(True)
    P = ref[:, 0] + math.radians(offset_deg)
    out = np.empty_like(base)
    for k in range(len(base)):
        dec.to_platform(base[k], float(P[k]), out[k])
    return out


def scenario_motion(scenario, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A scenario's base attitude and reference (rad, ticks × axes, `dt` apart, over its duration;
    the base's noise from the scenario's seed)."""
    from sim.plant import BaseMotion

    n = int(round(scenario["duration"] / dt))
    base = BaseMotion(scenario["base"], np.random.default_rng(scenario.seed))
    ref = BaseMotion({**scenario["reference"], "noise": []}, np.random.default_rng(0))
    b, r = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(n):
        base.step(dt)
        b[k], r[k] = base.state(k * dt)[0], ref.state(k * dt)[0]
    return b, r


def response_error(c, p: AxisPlant, w_of: np.ndarray, skip: int = 0) -> float:
    """RMS attitude error (rad) of the loop for the base-angle sequence `w_of` (`response`); the
    first `skip` ticks do not count."""
    e = response(c, p, w_of)[0][skip:]
    return math.sqrt(float(e @ e) / max(1, len(w_of) - skip))


def sinusoid_error(c, p: AxisPlant, freq_hz: float, amplitude: float, secs: float = 5.0) -> float:
    """Steady-state RMS error for base sway amplitude·sin(2π f t) (the second half of `secs` counts)."""
    n = int(round(secs / c.dt))
    return response_error(c, p, amplitude * np.sin(2 * math.pi * freq_hz * c.dt * np.arange(n)), skip=n // 2)


def step_error(c, p: AxisPlant, amplitude: float, rise_s: float, secs: float = 2.0) -> float:
    """RMS error over `secs` after a base bump of `amplitude` with a raised-cosine rise (the
    scenario's `[[base.step]]` shape): how fast the loop takes a new base attitude out."""
    t = c.dt * np.arange(int(round(secs / c.dt)))
    x = np.clip(t / rise_s, 0.0, 1.0)
    return response_error(c, p, amplitude * 0.5 * (1.0 - np.cos(np.pi * x)))
