"""RTHS benchmark criteria J1-J5 and timing statistics."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from rtho.rths.tracking import timing_stats, tracking_criteria, tracking_delay_ms

RATE = 1024


def _signal(n: int = 20000) -> np.ndarray:
    sos = scipy.signal.butter(4, [0.3, 5.0], btype="bandpass", fs=RATE, output="sos")
    return scipy.signal.sosfilt(sos, np.random.default_rng(1).standard_normal(n))


@pytest.mark.parametrize("delay", [0.3, 0.7, 1.2, 3.0, 10.0])
def test_j1_resolves_sub_sample_delays(delay: float) -> None:
    x = _signal()
    t = np.arange(x.size, dtype=float)
    xm = np.interp(t - delay, t, x)
    assert tracking_delay_ms(x, xm, 1.0 / RATE) == pytest.approx(
        delay / RATE * 1e3, abs=0.1e3 / RATE
    )


def test_j1_of_a_drifting_signal() -> None:
    x = _signal() + np.linspace(0.0, 5.0, 20000) * np.std(_signal())
    t = np.arange(x.size, dtype=float)
    xm = np.interp(t - 4.0, t, x)
    assert tracking_delay_ms(x, xm, 1.0 / RATE) == pytest.approx(4.0 / RATE * 1e3, abs=0.1e3 / RATE)


def test_j2_j3_j4_j5() -> None:
    x = _signal()
    crit = tracking_criteria(x, 1.1 * x, 1.0 / RATE, reference=x)
    assert crit["J1_ms"] == pytest.approx(0.0, abs=0.1)
    assert crit["J2_pct"] == pytest.approx(10.0, rel=1e-9)
    assert crit["J3_pct"] == pytest.approx(10.0, rel=1e-9)
    assert crit["J4_pct"] == pytest.approx(10.0, rel=1e-9)
    assert crit["J5_pct"] == pytest.approx(10.0, rel=1e-9)


def test_timing_stats() -> None:
    late = np.array([0.0, 1e-5, 2e-3, 1e-5])
    st = timing_stats(late, 4, 1.0 / RATE, 0.004, paced=True)
    assert st["overruns"] == 1
    assert st["max_lateness_s"] == pytest.approx(2e-3)
    assert st["x_real_time"] == pytest.approx(4 / RATE / 0.004)
    assert timing_stats(None, 10, 0.001, 0.0, paced=False)["overruns"] == 0
