"""The delay-augmented H∞ filter against the thesis (seed 000): h = 1, ρ = 0.25."""

import math

import numpy as np
import pytest

from gspd.design.delay_filter import TargetModel, hinf_delay_filter, thesis_gamma_opt

pytestmark = pytest.mark.design  # LMI syntheses or closed loops on designed controllers

H, RHO, DT = 1.0, 0.25, 0.02


@pytest.fixture(scope="module")
def filters():
    return hinf_delay_filter(H, RHO, DT, kappa=1.001), hinf_delay_filter(H, RHO, DT, gamma=math.inf)


def test_thesis_gamma_recomputed():
    """The thesis prints γ_opt = 0.1441; its own root x = 0.2882 gives γ_opt = ρ/x = 0.8674 (control.md §5)."""
    x, g = thesis_gamma_opt(H, RHO)
    assert x == pytest.approx(0.2882, abs=1e-4) and g == pytest.approx(0.8674, abs=1e-4)


def test_discrete_gamma_min_matches_the_continuous_optimum(filters):
    hinf, kalman = filters
    assert hinf.gamma_min == pytest.approx(0.8674, rel=0.005)
    assert hinf.N == 50 and hinf.gamma == pytest.approx(1.001 * hinf.gamma_min)
    assert kalman.gamma == math.inf and kalman.gamma_min is None
    with pytest.raises(ValueError, match="below"):
        hinf_delay_filter(H, RHO, DT, gamma=0.8)


def test_h2_versus_hinf_claims(filters):
    hinf, kalman = filters
    low = np.array([0.01])
    ratio = kalman.error_response(low)[0] / hinf.error_response(low)[0]
    assert ratio == pytest.approx(1.75, abs=0.05)  # "H2 is 1.75 times worse at low frequency"
    high = np.array([4.0, 6.0, 10.0])
    assert np.all(hinf.error_response(high) > kalman.error_response(high))  # "H∞ worse above 2.5 rad/s"
    w = np.linspace(1.5, 4.0, 251)
    cross = w[np.argmax(hinf.error_response(w) > kalman.error_response(w))]
    assert cross == pytest.approx(2.55, abs=0.15)
    # the H∞ filter passes measurement noise through with gain ≈ γ/ρ; Kalman rolls it off
    n = np.array([50.0])
    assert hinf.noise_gain(n)[0] == pytest.approx(hinf.gamma / RHO, rel=0.05)
    assert kalman.noise_gain(n)[0] < 0.2


def test_filters_are_stable_and_kappa_moves_toward_kalman(filters):
    hinf, _ = filters
    assert np.max(np.abs(np.linalg.eigvals(hinf.F - hinf.K @ hinf.H))) < 1
    soft = hinf_delay_filter(H, RHO, DT, kappa=2.0)
    assert soft.noise_gain(np.array([50.0]))[0] < hinf.noise_gain(np.array([50.0]))[0]


def test_time_scaling_gimbal_case():
    """h = 20 ms, ρ = 1e-4 is the thesis case with time scaled by 0.02: γ_min/ρ ≈ 3.47."""
    f = hinf_delay_filter(0.02, 1e-4, 0.001)
    assert f.gamma_min / 1e-4 == pytest.approx(3.47, rel=0.01)


def test_custom_model_and_bad_input():
    lag = TargetModel(np.array([[0.0, 1.0], [0.0, -2.0]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]))
    f = hinf_delay_filter(0.5, 0.25, 0.05, lag)
    assert f.gamma_min < thesis_gamma_opt(0.5, 0.25)[1] * 1.01  # damping only makes the target easier
    with pytest.raises(ValueError):
        hinf_delay_filter(0.001, 0.25, 0.01)


def test_gamma_min_of_a_lightly_damped_model_is_the_recursions_own():
    """A base-sway resonator (gspd.control.estimator) makes the Krein-space recursion converge in
    tens of thousands of steps; the filter's DARE solution is its fixed point: the recursion, run
    long, converges just above the bisected γ_min to the same P and fails just below it."""
    from gspd.control.estimator import axis_model
    from gspd.design.delay_filter import _augment, _riccati

    model, rho = axis_model(9.0, 0.8, 1.2, 0.05), np.array([0.33, 0.53])
    f = hinf_delay_filter(0.0129, rho, 0.005, model, kappa=1.05, estimate="state")
    _, F, _, G, Hm, L, R = _augment(model, 0.0129, rho, 0.005, "state")
    P = _riccati(F, G, Hm, L, R, f.gamma, max_iter=400_000)
    assert P is not None and np.abs(P - f.P).max() <= 1e-4 * np.abs(P).max()
    assert _riccati(F, G, Hm, L, R, 0.97 * f.gamma_min, max_iter=400_000) is None
