"""The nonlinear T_i weights of seed 003 eqs. (26)–(28) (the NLPID shaping of its ref. [22]).

Reconstructed in control.md §3; t3 is normalized so t3(0) = 1 (the printed form peaks at
σ(0.1) − σ(−0.1) ≈ 0.05), which keeps the integral weight's scale in the user's hands.
"""

from __future__ import annotations

import math


def _sech(x: float) -> float:
    return 0.0 if abs(x) > 700 else 1.0 / math.cosh(x)


def _bump(x: float) -> float:
    return 1.0 / (1.0 + math.exp(min(700.0, x - 0.1))) - 1.0 / (1.0 + math.exp(min(700.0, x + 0.1)))


_BUMP0 = _bump(0.0)


def weights(e: float, edot: float, s: dict) -> tuple[float, float, float]:
    """(t1, t2, t3) at error e (rad) and its rate: proportional weight grows with |e|, the derivative
    weight is larger while the error grows, the integral weight fades for large |e| (anti-windup)."""
    t1 = 1.0 + s["k1p"] * (1.0 - _sech(s["k2p"] * e))
    sd = _sech(s["k2D"] * e)
    growing = 1.0 if e * edot > 0 else 0.0
    t2 = s["kD"] * (growing * (s["k0D"] - sd) + s["k1D"] * (1.0 - sd) + s["kh"] / (1.0 + (s["mu"] * e) ** 2))
    t3 = _bump(-s["alpha_beta"] * e) / _BUMP0
    return t1, max(t2, 0.0), t3
