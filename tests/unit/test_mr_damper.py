"""Large-scale Bouc-Wen MR damper, current driver, RILD and clipped-optimal laws."""

from __future__ import annotations

import numpy as np
import pytest

from rtho.control_laws import (
    clipped_optimal,
    rild_coefficient,
    rild_frequency_response,
    rild_step,
)
from rtho.mr_damper import default_params, mr_step, simulate_sine

# physics reference §2.2 [C]: peak force (kN) at 25 mm, 1 Hz
TABLE = {0.0: 18.1, 0.5: 77.4, 1.0: 139.0, 1.5: 166.0, 2.0: 179.0, 2.5: 186.0}


@pytest.mark.parametrize(("current", "peak_kn"), sorted(TABLE.items()))
def test_peak_force_matches_reference(current: float, peak_kn: float) -> None:
    t, _, f = simulate_sine(0.025, 1.0, current)
    steady = np.abs(f[t >= 1.0])
    assert steady.max() / 1e3 == pytest.approx(peak_kn, rel=0.05)


def test_coarse_step_is_stable_and_close() -> None:
    _, _, fine = simulate_sine(0.025, 1.0, 0.0, rate_hz=20000.0)
    _, _, coarse = simulate_sine(0.025, 1.0, 0.0, rate_hz=2048.0)
    assert np.all(np.isfinite(coarse))
    assert np.abs(coarse).max() == pytest.approx(np.abs(fine).max(), rel=0.03)


def test_current_driver_lag() -> None:
    p = default_params(tau_s=0.015)
    state = np.array([0.0, 0.0])
    h = 1e-4
    for _ in range(150):  # 15 ms = one time constant
        mr_step(state, 0.0, 2.5, h, p)
    assert state[1] == pytest.approx(2.5 * (1.0 - np.exp(-1.0)), rel=1e-6)
    with pytest.raises(ValueError, match="tau_s"):
        default_params(tau_s=0.0)


def test_rild_all_pass_90_degrees_at_omega_f() -> None:
    wf, dt = 4.2327, 1.0 / 1024
    h = rild_frequency_response(np.array([wf, 0.1, 100.0]), wf, dt)
    assert np.degrees(np.angle(h[0])) == pytest.approx(90.0, abs=0.01)
    assert np.allclose(np.abs(h), 1.0)
    assert rild_coefficient(wf, dt) == pytest.approx(0.995875, abs=1e-6)  # physics ref §4
    # time-domain recursion reproduces the transfer function at ω_f
    n = 40000
    t = np.arange(n) * dt
    x = np.sin(wf * t)
    c = rild_coefficient(wf, dt)
    f = np.zeros(n)
    for k in range(1, n):
        f[k] = rild_step(f[k - 1], x[k], x[k - 1], c, 1.0)
    tail = slice(n // 2, n)
    expected = np.cos(wf * t[tail])  # +90° phase, unit gain
    assert np.max(np.abs(f[tail] - expected)) < 1e-3


def test_clipped_optimal() -> None:
    assert clipped_optimal(10.0, 5.0, 2.5) == 2.5  # need more force in the same direction
    assert clipped_optimal(2.0, 5.0, 2.5) == 0.0
    assert clipped_optimal(-10.0, 5.0, 2.5) == 0.0
    assert clipped_optimal(-10.0, -5.0, 2.5) == 2.5
    assert clipped_optimal(10.0, 0.0, 2.5) == 0.0  # H(0) = 0
