"""What the daemon says: events (journal and zenoh), telemetry records, the 1 Hz status, the
status line of `--status-lines`, and systemd's STATUS=. Never blocks: it only queues."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .. import service
from ..config import AXES
from ..telemetry import SCHEMA_VERSION, Telemetry
from .faults import fault_names


def _short(v) -> str:
    """An event field for the journal: floats to 3 significant decimals, lists element-wise."""
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_short(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ",".join(f"{k}:{_short(x)}" for k, x in v.items()) + "}"
    return str(v)


class Reporter:
    def __init__(self, telemetry: Telemetry, log: Callable[[str], None], decimation: int, status_lines: bool):
        self.telemetry = telemetry
        self.log = log
        self.decimation = decimation
        self.status_lines = status_lines
        self.seq = 0

    def event(self, t: float, mode: str, faults: int, kind: str, **fields) -> None:
        """`faults`: the latched faults once this event has happened (a fault event includes its own)."""
        payload = {"v": SCHEMA_VERSION, "t": round(t, 4), "kind": kind, "mode": mode, "faults": faults,
                   "fault_names": fault_names(faults), **fields}
        self.telemetry.submit("event", payload)
        shown = {k: v for k, v in payload.items() if k not in ("v", "kind", "faults")}
        self.log(f"gspd: {kind}: " + " ".join(f"{k}={_short(v)}" for k, v in shown.items()))

    def record(self, t: float, mode: str, faults: int, fresh: bool, angles: np.ndarray, rates: np.ndarray,
               pipeline, pulses: list[int], compute_us: float, jitter_us: float) -> None:
        """One telemetry record every `decimation`-th tick."""
        self.seq += 1
        if self.seq % self.decimation:
            return
        r = pipeline.reference_now  # what this tick controlled to (the generator has moved on to the next)
        lim = pipeline.limits
        self.telemetry.submit("telemetry", {
            "v": SCHEMA_VERSION, "t": t, "seq": self.seq, "mode": mode, "faults": faults,
            "fresh": fresh, "attitude": angles.tolist(), "rate": rates.tolist(),
            "reference": r.tolist(), "error": (angles - r).tolist(),
            "base": pipeline.base_estimate().tolist(),
            "command": [lim.realized(i) for i in range(3)], "pulse_us": list(pulses),
            "tick": {"compute_us": compute_us, "jitter_us": jitter_us},
            **_pointing(pipeline.reference),
        })

    def status(self, status: dict, angles: np.ndarray, pipeline, pulses: list[int]) -> None:
        self.telemetry.submit("status", status)
        tm = status["timing"]
        names = ",".join(status["fault_names"]) or "-"
        if self.status_lines:
            self.log(self.status_line(status, angles, pipeline, pulses))
        health = f"{status['mode']} faults={names} ahrs {status['links']['ahrs']} servo {status['links']['servo']} " \
                 f"telemetry {status['telemetry']['state']}"
        if tm:
            health += f" jitter p99 {tm['jitter_us']['p99']:.0f} us compute p99 {tm['compute_us']['p99']:.0f} us"
        service.notify(f"STATUS={health}")

    @staticmethod
    def status_line(status: dict, angles: np.ndarray, pipeline, pulses: list[int]) -> str:
        """Per axis: the base's attitude (the newest sample less the modelled servo angle), the
        platform's, and the platform's error RMS ÷ the base's over the last second (what
        stabilization leaves), so a newcomer sees the platform held while the base sways."""
        d = math.degrees
        base = pipeline.base_observed()
        axes = " ".join(f"{a[0]}: base {d(base[i]):+6.2f} plat {d(angles[i]):+6.2f}" for i, a in enumerate(AXES))
        ratio = status.get("stabilization")
        rs = " ".join(f"{a[0]} {ratio[a]:.0%}" if ratio and ratio.get(a) is not None else f"{a[0]} -" for a in AXES)
        tm = status["timing"]
        timing = f" jitter p99 {tm['jitter_us']['p99']:.0f}us overruns {tm['overruns']}" if tm else ""
        return (f"t={status['t']:7.1f}s {status['mode']:8s} faults={','.join(status['fault_names']) or '-'} "
                f"deg {axes} | error/base rms {rs} | pulses {pulses}{timing}")


class Stabilization:
    """Per axis, the RMS of the platform's error (attitude − reference, as the daemon feeds it) over
    the base's motion's over the last `n` ticks (about their means): 0 % is a platform held on its
    reference, 100 % one that moves off it as much as the base moves (what `gspd report`'s comparison
    calls the error ÷ base motion); a pointing move or a followed turn is no error. None while the
    base moves less than `min_base_deg` RMS (nothing to stabilize against)."""

    def __init__(self, n: int, min_base_deg: float = 0.2):
        self.n = n
        self.base = np.zeros((n, 3))
        self.plat = np.zeros((n, 3))
        self.k = 0
        self.min_base = math.radians(min_base_deg)

    def add(self, base: np.ndarray, platform: np.ndarray) -> None:
        i = self.k % self.n
        self.base[i] = base
        self.plat[i] = platform
        self.k += 1

    def ratios(self) -> dict[str, float | None]:
        m = min(self.k, self.n)
        if m < 2:
            return dict.fromkeys(AXES)
        b, p = self.base[:m], self.plat[:m]
        sb, sp = b.std(axis=0), p.std(axis=0)
        return {a: (float(sp[i] / sb[i]) if sb[i] >= self.min_base else None) for i, a in enumerate(AXES)}


def _pointing(reference) -> dict:
    """The reference generator's modes and commanded goals per axis (none for a fixed reference)."""
    state = getattr(reference, "state", None)
    if state is None:
        return {}
    st = state()
    return {"target": st["target"], "axis_modes": st["modes"]}
