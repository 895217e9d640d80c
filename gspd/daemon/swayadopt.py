"""The sway the daemon measures, modelled while it runs (`estimator.sway_adopt`): what a lab does by
hand from the `sway` event's advice (write `estimator.sway_<axis>_hz`, `gspd design`, restart),
done by the daemon, and only where `gspd design` would pass it.

Once the watch (`SwayWatch`) has held a dominant line on an axis for `ADOPT_S` of base, found at the
same frequency (within `AGREE`) on two analyses of that axis in a row, and the model is off it by
more than the watch's `MOVED` (or has none), and every axis showing such a line has settled (one
proposal, one hand-over), the frequencies are proposed. A background thread has a worker
process verify the loop with them over the uncertainty set (`gspd.design.swaycheck`: the whole-loop
check, and the disturbance H∞ bound `gspd tune` keeps) and builds the double-loop pipelines with them
(an OSQP setup and the guard's bounds: too slow for a tick). The tick thread then takes the result
at the next status and switches bumplessly, as a `configuration` command does. A proposal the check
refuses is not tried again until its frequencies move by `MOVED`. Nothing is written to the config:
the adoption's event names the lines that keep it across a restart.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from ..config import AXES
from .swaywatch import MOVED

ADOPT_S = 20.0  # s of base before a line is modelled: 0.05 Hz resolution, refined to a few mHz on a clean line
AGREE = 0.01  # two analyses of an axis 3 s apart agree this well (relative) on a line worth modelling


@dataclass
class Adoption:
    """A finished proposal: the verdict, and when it held, the pipelines (and guard bounds) built with it."""

    freqs: tuple[float, float, float]
    ok: bool
    reason: str
    seconds: float
    pipelines: dict = field(default_factory=dict)
    guard_bounds: dict = field(default_factory=dict)


def _differs(a: float, b: float) -> bool:
    """Frequency `a` is a new model against `b` (0: none)."""
    return a > 0 and (b <= 0 or abs(a - b) > MOVED * a)


class SwayAdopter:
    def __init__(self, build, modelled: tuple[float, float, float]):
        """`build(freqs) -> Adoption`: verify and build (runs in the background thread)."""
        self._build = build
        self.modelled = tuple(modelled)
        self._line: list = [None, None, None]  # per axis the watch's line last looked at
        self._seen = [0.0, 0.0, 0.0]  # per axis the frequency of its previous analysis (0: not dominant)
        self._settled = [0.0, 0.0, 0.0]  # per axis a line found twice in a row within AGREE (0: none)
        self._refused: list[tuple[float, float, float]] = []
        self._thread: threading.Thread | None = None
        self._done: Adoption | None = None

    def consider(self, lines, span_s: float) -> tuple[float, float, float] | None:
        """At a status, the watch's latest line per axis (`Sway` or None) over `span_s` of base: the
        frequencies proposed (and verified in the background) when a line worth modelling has
        settled, else None."""
        settled, pending = list(self.modelled), False
        for i, s in enumerate(lines):
            if s is not self._line[i]:  # a new analysis of this axis (the watch analyses one a status)
                self._line[i] = s
                f = s.frequency_hz if s is not None and s.dominant else 0.0
                prev, self._seen[i] = self._seen[i], f
                self._settled[i] = f if span_s >= ADOPT_S and f > 0 and prev > 0 and abs(f - prev) <= AGREE * f else 0.0
            if _differs(self._settled[i], self.modelled[i]):
                settled[i] = round(self._settled[i], 3)
            elif s is not None and s.dominant and not self._settled[i] and _differs(s.frequency_hz, self.modelled[i]):
                pending = True  # a line on its way to settling: propose all of them at once (3 s at most)
        freqs = tuple(settled)
        if pending or self._thread is not None or freqs == self.modelled or any(not any(_differs(a, b) for a, b in zip(freqs, r)) for r in self._refused):
            return None
        self._thread = threading.Thread(target=self._run, args=(freqs,), name="gspd-sway-adopt", daemon=True)
        self._thread.start()
        return freqs

    def _run(self, freqs) -> None:
        try:
            self._done = self._build(freqs)
        except Exception as exc:  # a design error is a refusal with its reason, never a dead daemon
            self._done = Adoption(freqs, False, f"{type(exc).__name__}: {exc}", 0.0)

    def take(self) -> Adoption | None:
        """The finished proposal, once (tick thread)."""
        done = self._done
        if done is None:
            return None
        self._done, self._thread = None, None
        if done.ok:
            self.modelled = done.freqs
        else:
            self._refused.append(done.freqs)
        return done


def describe(freqs: tuple[float, float, float]) -> str:
    return ", ".join(f"{a} {f:.3f} Hz" for a, f in zip(AXES, freqs) if f > 0) or "none"


def config_lines(freqs: tuple[float, float, float]) -> str:
    """The config lines that model `freqs` from the start (then `gspd design`)."""
    return "[estimator] " + " ".join(f"sway_{a}_hz = {f:.3f}" for a, f in zip(AXES, freqs) if f > 0)
