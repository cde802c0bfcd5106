"""Known answers of the LTI functions now built on python-control.

Every expected value here was computed with the hand-written code these functions replaced
(augmented-matrix expm discretisation, the Padé realisation and Hamiltonian crossing search of
the gate, numpy frequency responses and scipy lfilter in the identification), before the change,
and is kept literally: the python-control versions must give the same numbers within the stated
tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from rtho.lti import discretize
from rtho.rths import stability as st
from rtho.rths.compensation import Compensator, compensate, plant_model
from rtho.rths.identification import _model_frf, fit_identification
from rtho.structures import two_story

#: the old results agree with python-control's to rounding (same matrix exponential); 1e-12
#: relative leaves room for a different BLAS
RTOL_MATRIX = 1e-12
#: critical delays: the crossing frequencies come from another root finder, then both are
#: polished by the same Newton steps; the old and new results agree to ~1e-13 relative
RTOL_DELAY = 1e-9

# two_story(40.0).state_space() at 1/1024 s: selected entries and sums (old expm code)
DISCRETE = {
    "zoh": {
        "Ad00": 0.9997452920616944,
        "Ad13": 9.441788612911463e-07,
        "Bd30": -0.0009735670962229022,
        "Bd21": 2.4425245692903396e-11,
        "Dd00": 0.0,
        "sumAd": 5.903647674393413,
        "sumBd": -0.002775447211790707,
        "sumDd": 0.1567398119122257,
        "sumoff": 0.0,
    },
    "foh": {
        "Ad00": 0.9997452920616944,
        "Ad13": 9.441788612911463e-07,
        "Bd30": -0.0009705632965367954,
        "Bd21": 8.5357738619162e-11,
        "Dd00": -1.5870214029994487e-07,
        "sumAd": 5.903647674393413,
        "sumBd": -0.002774260186781601,
        "sumDd": 0.15794160340783733,
        "sumoff": -0.0013879200041344224,
    },
}


@pytest.mark.parametrize("hold", ["zoh", "foh"])
def test_discretize_known_answer(hold: str) -> None:
    A, B, C, D = two_story(40.0).state_space()
    s = discretize(A, B, C, D, 1.0 / 1024, hold=hold)  # type: ignore[arg-type]
    got = {
        "Ad00": s.Ad[0, 0],
        "Ad13": s.Ad[1, 3],
        "Bd30": s.Bd[3, 0],
        "Bd21": s.Bd[2, 1],
        "Dd00": s.Dd[0, 0],
        "sumAd": s.Ad.sum(),
        "sumBd": s.Bd.sum(),
        "sumDd": s.Dd.sum(),
        "sumoff": s.state_offset.sum(),
    }
    for key, expected in DISCRETE[hold].items():
        assert got[key] == pytest.approx(expected, rel=RTOL_MATRIX, abs=1e-20), key


# case 1's critical delay (s) at c_b (N·s/m), and case 2's (old Hamiltonian crossing search)
CASE1_TAU_CR = {
    0.5: 0.012174362843608347,
    4.55: 0.013495556947906717,
    61.4: 0.032152124580661044,
    201.73: 0.07405473654293973,
}
CASE2_TAU_CR = 0.028344734349983698


@pytest.mark.parametrize(("cb", "expected"), sorted(CASE1_TAU_CR.items()))
def test_case1_critical_delay_known_answer(cb: float, expected: float) -> None:
    st.case1_critical_delay.cache_clear()
    assert st.case1_critical_delay(cb) == pytest.approx(expected, rel=RTOL_DELAY)


def test_case2_critical_delay_known_answer() -> None:
    st.case2_critical_delay.cache_clear()
    assert st.case2_critical_delay()[0] == pytest.approx(CASE2_TAU_CR, rel=RTOL_DELAY)


def test_pade_known_answer() -> None:
    """The order-6 Padé approximant of e^{-0.01 s} at 10, 100, 300 rad/s (old realisation)."""
    expected = [
        0.9950041652780257 - 0.09983341664682818j,
        0.5403023058682832 - 0.8414709848078045j,
        -0.989992463900045 - 0.14112023746125085j,
    ]
    Ap, Bp, Cp, Dp = st.pade(0.01)
    eye = np.eye(Ap.shape[0])
    for w, h in zip((10.0, 100.0, 300.0), expected, strict=True):
        got = complex((Cp @ np.linalg.solve(1j * w * eye - Ap, Bp)).item() + Dp)
        assert abs(got - h) <= 1e-11 * abs(h)


def test_fit_identification_known_answer() -> None:
    """A 3rd-order plant with a 3-sample lag under band-limited noise (old fit report)."""
    rate, n = 1024, 20 * 1024
    rng = np.random.default_rng(3)
    sos = scipy.signal.butter(4, 10, fs=rate, output="sos")
    u = scipy.signal.sosfilt(sos, rng.standard_normal(n)) * 0.005
    num, den = [2.0e6], [1.0, 300.0, 4.0e4, 2.0e6]
    sysd = scipy.signal.cont2discrete((num, den), 1.0 / rate, method="zoh")
    y = scipy.signal.lfilter(np.ravel(sysd[0]), np.ravel(sysd[1]), u)
    y = np.concatenate([y[3:], y[-3:]]) + 1e-6 * rng.standard_normal(n)
    out = fit_identification(u, y, rate, (0.0, 10.0), "sim", 0.005)
    model, fit = out["model"], out["fit"]
    # the optimiser is unchanged; the reported responses come from python-control. Its
    # converged parameters move by ~1e-8 relative between CPUs (BLAS kernels, FMA), so 1e-6
    # (any real change of the fit or of the responses is far larger)
    rel = 1e-6
    assert model["num"][0] == pytest.approx(5356387.345252474, rel=rel)
    assert model["den"] == pytest.approx(
        [1.0, 572.1466736389865, 94017.84420239653, 5360528.534870108], rel=rel
    )
    assert fit["frf_nrmse_pct"] == pytest.approx(0.4990037790328325, rel=rel)
    assert fit["vaf_pct"] == pytest.approx(99.95943245762045, rel=rel)
    assert fit["dc_gain"] == pytest.approx(0.9992274661741477, rel=rel)
    delays = {"1": 17.53444309740267, "2": 17.52091098979503, "5": 17.42149801649096}
    delays["8"] = 17.219705174635255
    assert fit["delay_ms"] == pytest.approx(delays, rel=rel)
    assert fit["delay_max_ms"] == pytest.approx(17.53444309740267, rel=rel)
    resid = {"1": 0.44101266914805215, "2": 0.21077517920563182, "5": 0.09615100904506084}
    resid["8"] = 0.045449597128422906
    assert fit["residual_delay_ms"] == pytest.approx(resid, rel=1e-7)
    assert fit["residual_delay_max_ms"] == pytest.approx(0.00011667356780070939, rel=1e-6)


def _identified(lead_s: float) -> Compensator:
    ident = {"model": {"num": [5356387.345252474], "den": [1.0, 572.15, 94017.8, 5360528.5]}}
    return Compensator.from_identification(ident, lead_s=lead_s)


@pytest.mark.parametrize("lead_s", [0.0, 0.004])
def test_compensate_kernel_matches_the_feedforward_model(lead_s: float) -> None:
    """The compiled kernel (hand-written, per step) against `feedforward()` on a sinusoid:
    target x = X sin(ωt) with exact derivatives, steady state, to 1e-9 of the amplitude."""
    comp = _identified(lead_s)
    coef = comp.coefficients()
    ff = comp.feedforward()
    for w in (2.0, 20.0, 60.0):
        h = complex(ff(1j * w))
        amp = 0.01
        for t in np.linspace(0.0, 1.0, 7):
            x, v = amp * np.sin(w * t), amp * w * np.cos(w * t)
            a, j = -amp * w**2 * np.sin(w * t), -amp * w**3 * np.cos(w * t)
            u = compensate(coef, x, v, a, j, 0.0, 0.0)
            expected = (h * amp * np.exp(1j * w * t)).imag
            assert u == pytest.approx(expected, abs=1e-9 * abs(h) * amp)


def test_plant_model_is_the_fit_model_and_the_feedforward_inverts_it() -> None:
    """`plant_model` against the fit's own numpy response (the old hand-written FRF), and
    G(iω)·U(iω) = 1 without lead."""
    b0, den = 5356387.345252474, [1.0, 572.1466736389865, 94017.84420239653, 5360528.534870108]
    w = np.array([1.0, 10.0, 60.0])
    theta = np.log([b0, *den[1:]])
    hand = _model_frf(theta, w)
    got = np.array([complex(plant_model([b0], den)(1j * x)) for x in w])
    np.testing.assert_allclose(got, hand, rtol=1e-12)
    comp = _identified(0.0)
    for x in w:
        loop = complex(comp.plant()(1j * x)) * complex(comp.feedforward()(1j * x))
        assert abs(loop - 1.0) < 1e-12
    assert complex(Compensator.off().feedforward()(1j)) == 1.0
