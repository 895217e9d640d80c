"""A posteriori verification of a closed loop: poles, actual H∞ and H2 norms, in its own time domain.

H∞ of a continuous system: Hamiltonian bisection (`control.norm(..., 'inf', method='scipy')`). H∞ of a
discrete system: the bilinear (Tustin) map to continuous time first, which preserves the H∞ norm
exactly and removes the poles at z = 0 that delay states put there (python-control's scipy path
does not handle those). Both are cross-checked against a dense frequency sweep. H2: Lyapunov.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import control
import numpy as np


def tustin_to_continuous(sys: control.StateSpace) -> control.StateSpace:
    """The bilinear map z = (1 + sT/2)/(1 − sT/2) applied to a discrete system (needs no pole at z = −1)."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (sys.A, sys.B, sys.C, sys.D))
    n = A.shape[0]
    alpha = 2.0 / float(sys.dt)
    M = np.linalg.inv(np.eye(n) + A)
    return control.ss(alpha * M @ (A - np.eye(n)), np.sqrt(2 * alpha) * M @ B, np.sqrt(2 * alpha) * C @ M, D - C @ M @ B)


def is_discrete(sys: control.StateSpace) -> bool:
    return bool(sys.dt) and sys.dt is not None


def sweep_peak(sys: control.StateSpace, n: int = 400) -> float:
    """max σ̄(G(jω)) on a log grid up to Nyquist (discrete) or 1e5 rad/s (continuous): a lower bound."""
    if is_discrete(sys):
        w = np.concatenate([np.logspace(-4, np.log10(np.pi / sys.dt), n), [np.pi / sys.dt]])
    else:
        w = np.logspace(-4, 5, n)
    resp = sys.frequency_response(w)
    F = np.asarray(resp.frdata)  # (outputs, inputs, freqs)
    return float(max(np.linalg.svd(F[:, :, k], compute_uv=False)[0] for k in range(F.shape[2])))


def _sigma_max(A, B, C, D, w: float) -> float:
    n = A.shape[0]
    G = C @ np.linalg.solve(1j * w * np.eye(n) - A, B) + D
    return float(np.linalg.svd(G, compute_uv=False)[0])


def _hinf_continuous(A, B, C, D, lower: float, tol: float) -> float:
    """Boyd–Balakrishnan / Bruinsma–Steinbuch: γ is exceeded iff the Hamiltonian H(γ) has imaginary
    eigenvalues; the midpoints between them raise the lower bound (quadratic convergence)."""
    lb = max(lower, float(np.linalg.svd(D, compute_uv=False)[0]) if D.size else 0.0, 1e-300)
    for _ in range(100):
        g = lb * (1 + 2 * tol)
        R = g * g * np.eye(D.shape[1]) - D.T @ D
        Ri = np.linalg.inv(R)
        Ah = A + B @ Ri @ D.T @ C
        H = np.block([[Ah, B @ Ri @ B.T], [-C.T @ (np.eye(D.shape[0]) + D @ Ri @ D.T) @ C, -Ah.T]])
        eig = np.linalg.eigvals(H)
        scale = 1.0 + np.abs(eig)
        w = np.sort(eig[(np.abs(eig.real) < 1e-8 * scale) & (eig.imag >= 0)].imag)
        if w.size == 0:
            return g
        mids = (w[:-1] + w[1:]) / 2 if w.size > 1 else w
        new = max(_sigma_max(A, B, C, D, m) for m in mids)
        if new <= lb * (1 + tol / 10):
            return g
        lb = new
    return lb


def hinf_norm(sys: control.StateSpace, tol: float = 1e-7) -> float:
    """‖G‖∞ of a stable system (inf if unstable); discrete systems through the Tustin map."""
    if not is_stable(sys):
        return float("inf")
    peak = sweep_peak(sys)
    cont = tustin_to_continuous(sys) if is_discrete(sys) else sys
    A, B, C, D = (np.asarray(M, dtype=float) for M in (cont.A, cont.B, cont.C, cont.D))
    if A.shape[0] == 0:
        return float(np.linalg.svd(D, compute_uv=False)[0])
    return max(_hinf_continuous(A, B, C, D, peak, tol), peak)


def h2_norm(sys: control.StateSpace) -> float:
    """‖G‖₂ (inf if unstable, or continuous with feedthrough)."""
    if not is_stable(sys):
        return float("inf")
    A, B, C, D = (np.asarray(M, dtype=float) for M in (sys.A, sys.B, sys.C, sys.D))
    if is_discrete(sys):
        W = control.dlyap(A, B @ B.T)
        return float(np.sqrt(max(np.trace(C @ W @ C.T + D @ D.T), 0.0)))
    if np.any(np.abs(D) > 1e-12):
        return float("inf")
    W = control.lyap(A, B @ B.T)
    return float(np.sqrt(max(np.trace(C @ W @ C.T), 0.0)))


def abscissa(sys: control.StateSpace) -> float:
    """max Re(p) (continuous) or max |p| (discrete)."""
    p = np.linalg.eigvals(np.asarray(sys.A, dtype=float)) if sys.nstates else np.array([-1.0])
    return float(np.max(np.abs(p)) if is_discrete(sys) else np.max(p.real))


def is_stable(sys: control.StateSpace, margin: float = 1e-9) -> bool:
    a = abscissa(sys)
    return a < 1 - margin if is_discrete(sys) else a < -margin


def channel(sys: control.StateSpace, zi: Sequence[int], wi: Sequence[int]) -> control.StateSpace:
    zi, wi = list(zi), list(wi)
    return control.ss(sys.A, np.asarray(sys.B)[:, wi], np.asarray(sys.C)[zi, :], np.asarray(sys.D)[np.ix_(zi, wi)], sys.dt)


@dataclass
class Verification:
    poles: np.ndarray
    stable: bool
    abscissa: float
    hinf: float | None
    h2: float | None

    def problems(self, *, gamma_bound: float | None, h2_bound: float | None, rtol: float = 1e-4) -> list[str]:
        out = []
        if not self.stable:
            out.append(f"closed loop unstable (abscissa {self.abscissa:.6g})")
        if gamma_bound is not None and not self.hinf <= gamma_bound * (1 + rtol):
            out.append(f"actual H-inf {self.hinf:.6g} exceeds its bound {gamma_bound:.6g}")
        if h2_bound is not None and not self.h2 <= h2_bound * (1 + rtol):
            out.append(f"actual H2 {self.h2:.6g} exceeds its bound {h2_bound:.6g}")
        return out


def verify_closed_loop(P, K, nmeas, ncon, *, z_inf=None, w_inf=None, z_2=None, w_2=None) -> Verification:
    cl = P.lft(K, nu=ncon, ny=nmeas)  # python-control: nu = controls, ny = measurements
    poles = np.linalg.eigvals(np.asarray(cl.A, dtype=float)) if cl.nstates else np.array([])
    stable = is_stable(cl)
    hinf = hinf_norm(channel(cl, z_inf, w_inf)) if z_inf is not None else None
    h2 = h2_norm(channel(cl, z_2, w_2)) if z_2 is not None else None
    return Verification(poles, stable, abscissa(cl), hinf, h2)
