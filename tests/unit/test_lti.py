"""Exact ZOH/FOH discretisation against scipy.signal.lsim and a closed-form SDOF response."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from rtho.lti import discretize, simulate
from rtho.structures import two_story


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.fixture
def building_ss() -> tuple[np.ndarray, ...]:
    return two_story(40.0).state_space()


@pytest.mark.parametrize(("hold", "interp"), [("zoh", False), ("foh", True)])
def test_matches_lsim(building_ss: tuple[np.ndarray, ...], hold: str, interp: bool) -> None:
    A, B, C, D = building_ss
    dt = 1.0 / 1024
    rng = np.random.default_rng(1)
    n = 3000
    t = np.arange(n) * dt
    u = np.column_stack(
        [
            scipy.signal.sosfilt(
                scipy.signal.butter(4, 15, fs=1024, output="sos"), rng.standard_normal(n)
            ),
            0.05 * np.sin(2 * np.pi * 1.3 * t),
        ]
    )
    x0 = rng.standard_normal(A.shape[0]) * 1e-3
    sys = discretize(A, B, C, D, dt, hold=hold)
    y, x = simulate(sys, u, x0=x0)
    _, y_ref, x_ref = scipy.signal.lsim((A, B, C, D), u, t, X0=x0, interp=interp)
    assert _rel_err(y, y_ref) < 1e-6
    assert _rel_err(x, x_ref) < 1e-6


def test_matches_cont2discrete(building_ss: tuple[np.ndarray, ...]) -> None:
    A, B, C, D = building_ss
    for hold, method in [("zoh", "zoh"), ("foh", "foh")]:
        sys = discretize(A, B, C, D, 0.002, hold=hold)
        ad, bd, cd, dd, _ = scipy.signal.cont2discrete((A, B, C, D), 0.002, method=method)
        np.testing.assert_allclose(sys.Ad, ad, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(sys.Bd, bd, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(sys.Cd, cd)
        np.testing.assert_allclose(sys.Dd, dd, rtol=1e-9, atol=1e-14)


def test_sdof_closed_form_step_and_free_vibration() -> None:
    m, k, zeta = 2.0, 800.0, 0.03
    wn = np.sqrt(k / m)
    c = 2 * zeta * wn * m
    wd = wn * np.sqrt(1 - zeta**2)
    A = np.array([[0.0, 1.0], [-k / m, -c / m]])
    B = np.array([[0.0], [1.0 / m]])
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 1))
    dt = 1e-3
    t = np.arange(4000) * dt
    # step force F0: u(t) = F0/k [1 - e^{-ζωt}(cos ωd t + ζ/√(1-ζ²) sin ωd t)] (exact under ZOH)
    F0 = 5.0
    y, _ = simulate(discretize(A, B, C, D, dt, "zoh"), np.full(t.size, F0))
    exact = (
        F0
        / k
        * (
            1
            - np.exp(-zeta * wn * t)
            * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
        )
    )
    assert _rel_err(y[:, 0], exact) < 1e-9
    # ramp force F = r t: exact under FOH; u = r/k (t - 2ζ/ω + e^{-ζωt}(2ζ/ω cos ωd t
    #   + (2ζ²-1)/ωd sin ωd t))
    r = 30.0
    y, _ = simulate(discretize(A, B, C, D, dt, "foh"), r * t)
    exact = (
        r
        / k
        * (
            t
            - 2 * zeta / wn
            + np.exp(-zeta * wn * t)
            * (2 * zeta / wn * np.cos(wd * t) + (2 * zeta**2 - 1) / wd * np.sin(wd * t))
        )
    )
    assert _rel_err(y[:, 0], exact) < 1e-9
    # free vibration from u0: u = u0 e^{-ζωt}(cos ωd t + ζ/√(1-ζ²) sin ωd t)
    u0 = 0.01
    y, x = simulate(discretize(A, B, C, D, dt, "foh"), np.zeros(t.size), x0=[u0, 0.0])
    exact = (
        u0
        * np.exp(-zeta * wn * t)
        * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    )
    assert _rel_err(y[:, 0], exact) < 1e-9
    np.testing.assert_allclose(x[:, 0], y[:, 0])


def test_bad_input_is_named() -> None:
    A = np.eye(2)
    with pytest.raises(ValueError, match="B has shape"):
        discretize(A, np.ones((3, 1)), np.eye(2), np.zeros((2, 1)), 0.01)
    with pytest.raises(ValueError, match="dt"):
        discretize(A, np.ones((2, 1)), np.eye(2), np.zeros((2, 1)), 0.0)
    with pytest.raises(ValueError, match="hold"):
        discretize(A, np.ones((2, 1)), np.eye(2), np.zeros((2, 1)), 0.01, hold="tustin")  # type: ignore[arg-type]
    sys = discretize(-A, np.ones((2, 1)), np.eye(2), np.zeros((2, 1)), 0.01)
    with pytest.raises(ValueError, match="u has shape"):
        simulate(sys, np.zeros((10, 2)))
    with pytest.raises(ValueError, match="x0"):
        simulate(sys, np.zeros(10), x0=[1.0])
