"""`gspd monitor`: a live view of a running daemon from zenoh — mode, faults, attitude against
reference per axis, loop statistics — in the terminal, or (`--plot`) in a matplotlib window."""

from __future__ import annotations

import math
import sys
import time

from .config import AXES
from .telemetry import Subscriber


# what an event line shows, of the fields any kind has (docs/telemetry.md § event)
EVENT_FIELDS = ("from", "to", "by", "reason", "user", "key", "count", "device", "state", "axis", "advice",
                "compute_us", "jitter_us", "missed")


def sway_line(sw: dict) -> str:
    """The status's base sway (gspd.daemon.swaywatch) as one line."""
    from .sway import MIN_S

    if sw["window_s"] < MIN_S:
        return f"base sway: measuring ({sw['window_s']:.0f} of {MIN_S:g} s of base)"
    found = [f"{a} {v['frequency_hz']:.3f} Hz {v['amplitude_deg']:.2f}°"
             + (f" (modelled {v['modelled_hz']:g} Hz)" if v["modelled_hz"] else " (not modelled)")
             for a in AXES if (v := sw.get(a)) and v["dominant"]]
    return "base sway: " + (" · ".join(found) if found else "none") + f" (last {sw['window_s']:.0f} s)"


STALE_S = 3.0  # the status comes every second: three missed and the figures shown are a stopped daemon's


def render(tel: dict | None, status: dict | None, events: list[dict], rig: str, connect: str = "", alive: list[str] | None = None,
           watched: str | None = None, others: list[str] | None = None, silent_s: float | None = None) -> str:
    """`watched`: with `rig` "*", the rig shown (the first heard); `others`: the other rigs heard;
    `silent_s`: seconds since its last status (or telemetry) arrived."""
    shown = "every rig" if rig == "*" else f"rig {rig}"
    if rig == "*" and watched is not None:
        shown = f"rig {watched}" + (f" (the first heard; also heard: {', '.join(others)}; --rig NAME to watch one)" if others else "")
    lines = [f"gspd monitor — {shown}"]
    if status and silent_s is not None and silent_s > STALE_S:
        name = watched or rig
        gone = alive is not None and name not in alive
        lines.append(f"!! NOTHING FROM {name.upper()} FOR {silent_s:.0f} s: "
                     + ("its daemon is gone (no liveliness token)" if gone else "the daemon stalled or is unreachable")
                     + "; below are its last figures, not the rig's state now")
    if status:
        tm = status.get("timing", {})
        j, c = tm.get("jitter_us", {}), tm.get("compute_us", {})
        lines.append(f"mode {status['mode']:8s} faults {','.join(status.get('fault_names', [])) or '-':20s} "
                     f"links ahrs {status['links']['ahrs']} servo {status['links']['servo']}  {status.get('configuration', '')}")
        for dev, why in (status.get("link_problems") or {}).items():
            if why:
                lines.append(f"!! {dev} link down: {why}")
        if j:
            lines.append(f"loop: jitter p50 {j['p50']:.0f} p99 {j['p99']:.0f} µs, compute p50 {c['p50']:.0f} p99 {c['p99']:.0f} µs, "
                         f"overruns {tm.get('overruns', 0)}, missed {tm.get('missed_deadlines', 0)}")
        s = status.get("solver")
        if s:
            lines.append(f"mpc: {s['solves']} solves, {s['fallbacks']} fallbacks, max {s['iterations_max']} iterations")
        g = status.get("guard")
        if g:
            moving = [a for a, m in zip(AXES, g.get("moving", ())) if m]
            lines.append(f"loop guard: {g['level']:.2f} of its bound now, peak {g['peak']:.2f} (1 hands the gimbal to the fallback)"
                         + (f"; {', '.join(moving)} on the move bound" if moving else ""))
        sw = status.get("sway")
        if sw:
            lines.append(sway_line(sw))
    else:
        where = f"gspd/{rig}/status" + (f" at {connect}" if connect else "")
        lines.append(f"waiting for {where} … rigs alive: {', '.join(alive) if alive else 'none seen'}")
    if tel:
        pointing = "target" in tel  # the reference generator's mode and goal per axis
        lines.append(f"{'axis':6s} {'attitude':>9s} {'reference':>10s} {'error':>8s} {'command':>8s} {'pulse':>6s}"
                     + (f" {'mode':>7s} {'target':>7s}" if pointing else "") + "   (deg, µs)")
        for i, a in enumerate(AXES):
            d = math.degrees
            lines.append(f"{a:6s} {d(tel['attitude'][i]):9.2f} {d(tel['reference'][i]):10.2f} {d(tel['error'][i]):8.2f} "
                         f"{d(tel['command'][i]):8.2f} {tel['pulse_us'][i]:6d}"
                         + (f" {tel['axis_modes'][i]:>7s} {d(tel['target'][i]):7.2f}" if pointing else ""))
    for e in events[-3:]:
        lines.append(f"event t={e['t']:.1f}s {e['kind']}: " + ", ".join(f"{k}={e[k]}" for k in EVENT_FIELDS if k in e))
    return "\n".join(lines)


PLOTTED = 2000  # telemetry samples the live plot shows (10 s at 200 Hz)


def monitor(rig: str, connect: str, duration: float | None = None, plot: bool = False, out=sys.stdout) -> bool:
    """The live view until `duration` (or Ctrl-C); returns whether any status or telemetry came."""
    live = _LivePlot() if plot else None  # PlotUnavailable before any session
    sub = Subscriber(rig, connect=connect, keep=PLOTTED)  # a view of the newest: memory and decoding stay bounded
    seen = False
    t_end = None if not duration else time.monotonic() + duration
    tty = out.isatty()
    alive: list[str] = []
    try:
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.5)
            heard = list(sub.heard)
            watched = heard[0] if rig == "*" and heard else None  # every rig asked: one shown, never two interleaved
            one = watched if len(heard) > 1 else None
            tel = sub.latest("telemetry", PLOTTED if live is not None else 1, one)
            status = sub.latest("status", 1, one)
            seen = seen or bool(tel or status)
            ages = [a for a in (sub.age("status", one), sub.age("telemetry", one)) if a is not None]
            silent = min(ages) if ages else None
            if not status or (silent is not None and silent > STALE_S):
                alive = sub.alive_rigs(timeout=0.3)
            text = render(tel[-1] if tel else None, status[-1] if status else None, sub.latest("event", 3, one), rig, connect, alive,
                          watched, heard[1:], silent)
            out.write(("\x1b[H\x1b[J" if tty else "") + text + "\n" + ("" if tty else "\n"))
            out.flush()
            if live is not None:
                live.update(tel)
    except KeyboardInterrupt:
        pass
    finally:
        sub.close()
    return seen


NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}  # matplotlib's file-only backends


class PlotUnavailable(RuntimeError):
    """`--plot` where no window can open."""


class _LivePlot:
    """A matplotlib window refreshed twice a second: attitude and reference per axis."""

    def __init__(self):
        import matplotlib.pyplot as plt

        backend = plt.get_backend().lower()
        if backend in NON_INTERACTIVE:  # matplotlib falls back to one silently: a window that never opens
            raise PlotUnavailable(f"--plot needs a display: matplotlib has no window to draw in (backend {backend}; "
                                  "DISPLAY and WAYLAND_DISPLAY unset?); the text view works without it")
        self.plt = plt
        plt.ion()
        self.fig, self.axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))

    def update(self, tel: list[dict]) -> None:
        if not tel:
            return
        t = [m["t"] for m in tel]
        for i, (ax, a) in enumerate(zip(self.axes, AXES)):
            ax.cla()
            ax.plot(t, [math.degrees(m["reference"][i]) for m in tel], "k--", lw=1)
            ax.plot(t, [math.degrees(m["attitude"][i]) for m in tel], lw=1)
            ax.set_ylabel(f"{a} (deg)")
        self.plt.pause(0.01)
