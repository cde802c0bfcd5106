"""Case 2: simulated actuator + MR damper RTHS with RILD / clipped-optimal control."""

from __future__ import annotations

import numpy as np
import pytest

from rtho.catalog import load_record
from rtho.ground_motions import GroundMotion
from rtho.rths.loop import TestRequest, run_test
from rtho.rths.rigs import make_rig

PARAMS = {"eta": 0.272, "omega_f": 4.2327}  # seed study optimum


@pytest.fixture(scope="module")
def record() -> GroundMotion:
    gm = load_record("LA02-standin")
    return GroundMotion("LA02-standin-20s", gm.dt, gm.acc[:2000])


def _run(record: GroundMotion, mode: str, **options: object):
    return run_test(TestRequest("five-story-mr", mode, PARAMS, record, 0.2, options=options))


def test_numerical_semi_active(record: GroundMotion) -> None:
    res = _run(record, "numerical")
    assert res.status == "completed"
    ch = res.channels
    for name in (
        "damper_force",
        "damper_force_desired",
        "damper_current",
        "acc_floor5",
        "disp_base",
    ):
        assert name in ch and np.all(np.isfinite(ch[name]))
    assert set(np.unique(np.round(ch["damper_current"], 6))) != {0.0}  # it switches
    assert ch["damper_current"].min() >= 0.0 and ch["damper_current"].max() <= 2.5
    assert np.max(np.abs(ch["damper_force"])) < 200e3  # a 200-kN damper
    assert res.metrics["peak_drift"] < 0.10  # seed: isolation drift < 10 cm
    passive = _run(record, "numerical", control="passive-off")
    assert res.metrics["peak_drift"] < passive.metrics["peak_drift"]  # control reduces drift


def test_rths_passive_matches_numerical(record: GroundMotion) -> None:
    num = _run(record, "numerical", control="passive-off")
    rths = _run(record, "rths", control="passive-off")
    assert rths.status == "completed", rths.reason
    assert rths.metrics["peak_abs_acc"] == pytest.approx(num.metrics["peak_abs_acc"], rel=0.03)
    assert rths.metrics["peak_drift"] == pytest.approx(num.metrics["peak_drift"], rel=0.03)
    assert rths.tracking["J1_ms"] < 1.0
    off = _run(record, "rths", control="passive-off", compensation=False, gate=False)
    assert off.tracking["J1_ms"] > 10.0  # uncompensated servo-hydraulic lag ≈ 20 ms
    assert off.tracking["J2_pct"] > 2.0 * rths.tracking["J2_pct"]


def test_rths_semi_active_runs_within_limits(record: GroundMotion) -> None:
    rig = make_rig("sim-actuator-mr")
    res = run_test(TestRequest("five-story-mr", "rths", PARAMS, record, 0.2, seed=5), rig=rig)
    assert res.status == "completed", res.reason
    assert res.gate["ok"]
    num = _run(record, "numerical")
    assert res.metrics["peak_drift"] == pytest.approx(num.metrics["peak_drift"], rel=0.10)
    assert np.max(np.abs(res.channels["command"])) <= rig.limits.stroke_m
    assert rig.max_abs_rate <= rig.limits.velocity_m_s * (1.0 + 1e-9)


def test_perturbed_plant_is_seeded(record: GroundMotion) -> None:
    short = GroundMotion("short", record.dt, record.acc[:500])
    req = dict(
        case="five-story-mr",
        mode="rths",
        params=PARAMS,
        record=short,
        scale=0.2,
        options={"perturb_plant": True},
    )
    a = run_test(TestRequest(**req, seed=1))
    b = run_test(TestRequest(**req, seed=1))
    c = run_test(TestRequest(**req, seed=2))
    assert np.array_equal(a.channels["measured_disp"], b.channels["measured_disp"])
    assert not np.array_equal(a.channels["measured_disp"], c.channels["measured_disp"])
