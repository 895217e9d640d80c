"""Delay-augmented discrete H∞ filter (seed 000: E. Ateş's MSc thesis), with the Kalman filter as its γ → ∞ limit.

The target model (default: the thesis's double integrator, its eq. 2.26 with ε = 0) is observed
through a delay of h s: y_k = θ_{k−N} + v_k, N = round(h/T). The state is augmented with the
delayed samples, ξ_k = [x_k, θ_{k−1}, …, θ_{k−N}], and the a-posteriori H∞ filter comes from the
Krein-space Riccati recursion (E. Ateş, "H∞ filter based target tracking under time delayed
measurements", MSc thesis), its steady state solved offline as scipy's DARE (`_steady`). γ_min is
found by bisection on the filter's existence condition; the filter is built at γ = κ·γ_min (κ > 1 moves
it toward Kalman and away from passing AHRS noise through with gain γ/ρ).

Normalization (scale-free, as in the thesis): unit disturbance w (acceleration density) and
measurement noise ρ·v, so ρ is the noise-to-disturbance ratio in s².
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize


@dataclass(frozen=True)
class TargetModel:
    """Continuous target: ẋ = A x + B w + Bu u, measured y = C x (p outputs), u a known input."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Bu: np.ndarray | None = None

    @classmethod
    def double_integrator(cls) -> "TargetModel":
        return cls(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]))


@dataclass
class DelayFilter:
    """Steady-state gains of x̂⁺ = F x̂ + Fu u + K (y − H x̂), ẑ = L x̂ + M (y − H x̂) (physical units).

    ẑ estimates C x (estimate="output", the thesis's position estimate) or the whole current state
    x (estimate="state", what a controller needs).
    """

    h: float
    rho: np.ndarray  # measurement noise scale per output
    dt: float
    N: int
    gamma: float  # the γ the gains were built with (inf: Kalman)
    gamma_min: float | None
    F: np.ndarray
    Fu: np.ndarray
    H: np.ndarray
    L: np.ndarray
    K: np.ndarray
    M: np.ndarray
    P: np.ndarray

    def as_statespace(self):
        """The filter as a discrete system y → ẑ (known input set to zero), a control.StateSpace."""
        import control  # offline analysis only: the run path never needs python-control

        return control.ss(self.F - self.K @ self.H, self.K, self.L - self.M @ self.H, self.M, self.dt)

    def error_response(self, w: np.ndarray) -> np.ndarray:
        """|H_Q(jω)| = |W1(jω)(1 − e^{−jωh} Q(e^{jωT}))|, W1 = 1/s²: position error per unit acceleration."""
        q = self.as_statespace().frequency_response(w).complex.ravel()
        return np.abs((1.0 - np.exp(-1j * w * self.h) * q) / (1j * w) ** 2)

    def noise_gain(self, w: np.ndarray) -> np.ndarray:
        """|Q(e^{jωT})|: how measurement noise passes to the estimate."""
        return np.abs(self.as_statespace().frequency_response(w).complex.ravel())


def _augment(model: TargetModel, h: float, rho: np.ndarray, dt: float, estimate: str):
    """Delay-augmented discrete model: ξ = [x_k, y_{k−1}, …, y_{k−N}], y delayed by N = round(h/T)."""
    n, p = model.A.shape[0], model.C.shape[0]
    Bu = model.Bu if model.Bu is not None else np.zeros((n, 0))
    N = max(1, int(round(h / dt)))
    Phi = scipy.linalg.expm(model.A * dt)
    # Γ = ∫_0^T e^{Aτ} [B Bu] dτ via the block exponential.
    Bb = np.hstack([model.B, Bu])
    blk = scipy.linalg.expm(np.block([[model.A, Bb], [np.zeros((Bb.shape[1], n + Bb.shape[1]))]]) * dt)
    Gw, Gu = blk[:n, n:n + model.B.shape[1]], blk[:n, n + model.B.shape[1]:]
    m = n + p * N
    F = np.zeros((m, m))
    F[:n, :n] = Phi
    F[n:n + p, :n] = model.C  # y_{k−1} ← C x_k
    for i in range(1, N):
        F[n + p * i:n + p * (i + 1), n + p * (i - 1):n + p * i] = np.eye(p)
    G = np.zeros((m, model.B.shape[1]))
    G[:n] = Gw / math.sqrt(dt)
    Fu = np.zeros((m, Bu.shape[1]))
    Fu[:n] = Gu
    H = np.zeros((p, m))
    H[:, m - p:] = np.eye(p)
    Lx = model.C if estimate == "output" else np.eye(n)
    L = np.zeros((Lx.shape[0], m))
    L[:, :n] = Lx * math.sqrt(dt)
    R = np.diag(np.asarray(rho, dtype=float) ** 2) / dt
    return N, F, Fu, G, H, L, R


def _steady(F, G, H, L, R, gamma: float, recursion: bool = True):
    """The steady state of `_riccati` solved directly, as scipy's DARE: the recursion's fixed point
    is the DARE's with B = [H; L] and the indefinite weight diag(R, −γ² I) (the Krein-space form;
    γ = ∞ drops L: the Kalman filter). The iteration needs thousands of steps on a model with a
    lightly damped mode (a base sway resonator, `gspd.control.estimator`): at its 20 000 it stopped
    short near γ_min and put γ_min at 1.03 where it is 0.537 (300 000 steps agree with the DARE to
    3e-5), and took 37 s; the DARE takes milliseconds (3e-7 relative to the recursion on the
    double-integrator model, γ_min the same to six digits at the config's noise; where the
    recursion differs near γ_min it is the recursion stopping short). Rows are scaled first (R^(−1/2) on the
    outputs, 1/γ on L: the same P), which keeps the DARE's Schur reordering well conditioned when
    the noise is far below the disturbance (`estimator.disturbance_accel` 5: unsolvable unscaled);
    where it still is not, the recursion (`recursion`; the bisection does without: below γ_min the
    DARE has no stabilizing solution and raises, and the recursion takes a second to say so). The
    H∞ filter exists at γ when that solution is positive semi-definite and γ² I − L P_f Lᵀ > 0
    (Hassibi, Sayed & Kailath, *Indefinite-Quadratic Estimation and Control*, the infinite-horizon
    filter). None when there is none."""
    W = np.linalg.inv(np.linalg.cholesky(R))
    hinf = math.isfinite(gamma)
    B = np.vstack([W @ H, L / gamma]) if hinf else W @ H
    S = scipy.linalg.block_diag(np.eye(R.shape[0]), -np.eye(L.shape[0])) if hinf else np.eye(R.shape[0])
    try:
        P = scipy.linalg.solve_discrete_are(F.T, B.T, G @ G.T, S)
    except (np.linalg.LinAlgError, ValueError):
        return _riccati(F, G, H, L if hinf else np.zeros((0, F.shape[0])), R, gamma) if recursion else None
    if not np.all(np.isfinite(P)):
        return None
    P = 0.5 * (P + P.T)
    if np.linalg.eigvalsh(P).min() < -1e-9 * max(1.0, np.abs(P).max()):
        return None
    if hinf:
        Pf = P - P @ H.T @ np.linalg.solve(R + H @ P @ H.T, H @ P)
        if not np.all(np.linalg.eigvalsh(gamma * gamma * np.eye(L.shape[0]) - L @ Pf @ L.T) > 0):
            return None
    return P


def _riccati(F, G, H, L, R, gamma: float, tol: float = 1e-9, max_iter: int = 20000):
    """Steady-state P of the a-posteriori H∞ recursion; None when γ² I − L P_f Lᵀ > 0 fails at a step."""
    m = F.shape[0]
    P = np.zeros((m, m))
    HL = np.vstack([H, L]) if math.isfinite(gamma) else H
    for _ in range(max_iter):
        S = R + H @ P @ H.T
        Pf = P - P @ H.T @ np.linalg.solve(S, H @ P)
        if math.isfinite(gamma) and not np.all(np.linalg.eigvalsh(gamma * gamma * np.eye(L.shape[0]) - L @ Pf @ L.T) > 0):
            return None
        Re = HL @ P @ HL.T
        Re[: R.shape[0], : R.shape[0]] += R
        if math.isfinite(gamma):
            Re[R.shape[0]:, R.shape[0]:] -= gamma * gamma * np.eye(L.shape[0])
        Pn = F @ P @ F.T + G @ G.T - F @ P @ HL.T @ np.linalg.solve(Re, HL @ P @ F.T)
        Pn = 0.5 * (Pn + Pn.T)
        if not np.all(np.isfinite(Pn)) or np.max(np.abs(Pn)) > 1e12:
            return None
        if np.max(np.abs(Pn - P)) <= tol * max(1.0, np.max(np.abs(Pn))):
            return Pn
        P = Pn
    return None


def hinf_delay_filter(h: float, rho, dt: float, model: TargetModel | None = None, *, gamma: float | None = None,
                      kappa: float = 1.05, rtol: float = 1e-3, estimate: str = "output") -> DelayFilter:
    """H∞ filter for a target seen through delay h; gamma=None bisects γ_min and uses κ·γ_min,
    gamma=math.inf gives the Kalman (H2) filter from the same recursion. `rho`: noise scale, one
    per measured output (a scalar for one output)."""
    model = model or TargetModel.double_integrator()
    rho = np.atleast_1d(np.asarray(rho, dtype=float))
    if not (h > 0 and dt > 0 and h >= dt and np.all(rho > 0) and rho.size == model.C.shape[0]):
        raise ValueError(f"need h >= dt > 0 and one rho > 0 per output, got h={h}, rho={rho}, dt={dt}")
    N, F, Fu, G, H, L, R = _augment(model, h, rho, dt, estimate)
    gamma_min = None
    if gamma is None:
        lo, hi = 0.0, max(float(rho.max()), 1e-12)
        while _steady(F, G, H, L, R, hi, recursion=False) is None:
            lo, hi = hi, hi * 2.0
            if hi > 1e12:
                raise ValueError("no finite γ admits a filter: the delay-augmented model is not detectable")
        while hi - lo > rtol * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if _steady(F, G, H, L, R, mid, recursion=False) is not None else (mid, hi)
        gamma_min = hi
        gamma = kappa * gamma_min
    P = _steady(F, G, H, L, R, gamma)
    if P is None:
        raise ValueError(f"γ = {gamma:.6g} is below γ_min: no H∞ filter exists")
    S = R + H @ P @ H.T
    K = F @ P @ H.T @ np.linalg.inv(S)
    M = L @ P @ H.T @ np.linalg.inv(S)
    s = math.sqrt(dt)
    return DelayFilter(h, rho, dt, N, float(gamma), gamma_min, F, Fu, H, L / s, K, M / s, P)


def thesis_gamma_opt(h: float, rho: float) -> tuple[float, float]:
    """The thesis's closed form for its scalar equation, as an oracle: (x*, γ_opt = ρ/x*)."""
    hr = h / math.sqrt(rho)

    def f(x: float, sign: int) -> float:
        c = math.sqrt(1 - x * x)
        r = math.exp(-hr * math.sqrt(x)) / (x + c + math.sqrt(2 * x * c))
        theta = -hr * math.sqrt(x) - np.angle(x - c - 1j * math.sqrt(2 * x * c))
        return (1 - r) / (1 + r) - sign * math.tan(theta / 2)

    xs = np.linspace(1e-4, 1 - 1e-4, 20000)
    roots = []
    for sign in (1, -1):
        vals = np.array([f(x, sign) for x in xs])
        for i in np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0]:
            if abs(vals[i]) < 1 and abs(vals[i + 1]) < 1:  # a sign change, not a tan() pole
                roots.append(scipy.optimize.brentq(f, xs[i], xs[i + 1], args=(sign,)))
    x = min(roots)
    return x, rho / x

