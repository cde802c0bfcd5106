"""Fault injection in the simulated rigs (transport delay, sensor dropout, gain error) and the
case bounds that run_test and every rig enforce (issue 16)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from click.testing import CliRunner
from pydantic import ValidationError

from rtho.catalog import load_record
from rtho.cli import main
from rtho.ground_motions import GroundMotion
from rtho.rths.loop import RthsTestSpec, assess_result, run_test
from rtho.rths.rig import RigSetup
from rtho.rths.rigs import make_rig
from rtho.spec import RTHSOptions

RATE = 1024
CASE_PARAMS = {
    "two-story": ({"cb": 61.4}, 0.1),
    "five-story-mr": ({"eta": 0.272, "omega_f": 4.2327}, 0.2),
}
KINDS = {"two-story": "sim-shake-table", "five-story-mr": "sim-actuator-mr"}


@pytest.fixture(scope="module")
def record() -> GroundMotion:
    gm = load_record("LA02-standin")
    return GroundMotion("LA02-standin-15s", gm.dt, gm.acc[: round(15.0 / gm.dt)])


def _run(case: str, record: GroundMotion, **options: float) -> object:
    params, scale = CASE_PARAMS[case]
    return run_test(
        RthsTestSpec(case, "rths", params, record, scale, options={"gate": False, **options})
    )


def _sine_commands(rig: object, n: int) -> list[np.ndarray]:
    t = np.arange(n) / RATE
    x = 0.2 * rig.limits.stroke_m * np.sin(2 * np.pi * 1.0 * t) * np.minimum(1.0, t / 0.5)
    return [np.array([v] + [0.0] * (len(rig.command_names) - 1)) for v in x]


def _exchange_all(kind: str, options: dict, n: int = 600) -> np.ndarray:
    rig = make_rig(kind)
    case = "two-story" if kind == "sim-shake-table" else "five-story-mr"
    rig.prepare(RigSetup(case, RATE, n, seed=3, options={"sensor_noise": False, **options}))
    return np.array([rig.exchange(c) for c in _sine_commands(rig, n)])


@pytest.mark.parametrize("kind", ["sim-shake-table", "sim-actuator-mr"])
def test_transport_delay_delays_commands_and_measurements(kind: str) -> None:
    """T both ways: the same sensors come back exactly round(2T·rate) steps later."""
    nominal = _exchange_all(kind, {})
    delayed = _exchange_all(kind, {"transport_delay_s": 0.01})
    lag = 2 * round(0.01 * RATE)
    assert np.all(delayed[:lag] == 0.0)  # nothing has come back over the link yet
    np.testing.assert_allclose(delayed[lag:], nominal[:-lag], rtol=0, atol=1e-12)


# the link delay each case's loop survives ungated: case 1's artificial-damping feedback (the
# table damps the specimen, rtho.cases.two_story) goes unstable with 10 ms each way (20 ms round
# trip: 46° of lag at its 6.4-Hz mode) and aborts at the velocity limit, so it gets 5 ms
DELAY_S = {"two-story": 0.005, "five-story-mr": 0.01}


@pytest.mark.parametrize("case", sorted(CASE_PARAMS))
def test_transport_delay_is_visible_in_j1(case: str, record: GroundMotion) -> None:
    nominal = _run(case, record)
    delayed = _run(case, record, transport_delay_s=DELAY_S[case])
    assert delayed.status == "completed"
    # J1 grows by the round trip, 2 x T (±1.5 ms: the sub-sample fit, the compensator)
    round_trip_ms = 2e3 * DELAY_S[case]
    assert delayed.tracking["J1_ms"] - nominal.tracking["J1_ms"] == pytest.approx(
        round_trip_ms, abs=1.5
    )


@pytest.mark.parametrize("kind", ["sim-shake-table", "sim-actuator-mr"])
def test_sensor_dropout_freezes_the_displacement_sensor(kind: str) -> None:
    n, t_drop = 600, 0.3
    out = _exchange_all(kind, {"sensor_dropout_s": t_drop}, n)
    nominal = _exchange_all(kind, {}, n)
    k = math.ceil(t_drop * RATE)  # the first reading at t >= t_drop (reading k is at k / rate)
    assert np.all(out[k:, 0] == out[k - 1, 0])  # frozen at the last reading before t_drop
    np.testing.assert_array_equal(out[:k], nominal[:k])  # untouched before
    assert np.ptp(nominal[k:, 0]) > 1e-3  # the real displacement kept moving
    np.testing.assert_array_equal(out[:, 1:], nominal[:, 1:])  # the other sensors still read


@pytest.mark.parametrize("case", sorted(CASE_PARAMS))
def test_sensor_dropout_flat_lines_the_channel_and_the_verdict_says_so(
    case: str, record: GroundMotion
) -> None:
    res = _run(case, record, sensor_dropout_s=5.0)
    x = res.channels["measured_disp"]
    k = round(5.0 * RATE)
    assert np.all(x[k:] == x[k - 1]) and np.ptp(x[:k]) > 0.0
    verdict = assess_result(res, case, make_rig(KINDS[case]))
    assert not verdict.valid
    # the frozen LVDT makes the tracking error grow until the divergence detector aborts
    assert res.status == "aborted" and "tracking error" in res.reason
    assert {"safety", "J2"} <= {c.check for c in verdict.failed}


def test_gain_error_scales_the_table_command_exactly() -> None:
    """The table plant is linear: (1 + e) x the command gives (1 + e) x every sensor."""
    nominal = _exchange_all("sim-shake-table", {})
    scaled = _exchange_all("sim-shake-table", {"gain_error": -0.2})
    np.testing.assert_allclose(scaled, 0.8 * nominal, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("case", sorted(CASE_PARAMS))
def test_gain_error_is_visible_in_j2(case: str, record: GroundMotion) -> None:
    nominal = _run(case, record)
    scaled = _run(case, record, gain_error=0.1)
    assert nominal.tracking["J2_pct"] < 2.0
    # measured = 1.1 x target: J2 ≈ 10 % (the nominal tracking error adds in quadrature)
    assert scaled.tracking["J2_pct"] == pytest.approx(10.0, abs=1.0)
    assert abs(scaled.tracking["J1_ms"] - nominal.tracking["J1_ms"]) < 1.0


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("transport_delay_s", -0.01),
        ("transport_delay_s", 0.6),
        ("transport_delay_s", float("nan")),
        ("sensor_dropout_s", -1.0),
        ("gain_error", -1.0),
        ("gain_error", 1.5),
        ("gain_error", "big"),
    ],
)
def test_bad_fault_options_are_refused_naming_the_option(name: str, value: object) -> None:
    rig = make_rig("sim-actuator-mr")
    with pytest.raises(ValueError, match=name):
        rig.prepare(RigSetup("five-story-mr", RATE, 10, 0, options={name: value}))
    with pytest.raises(ValidationError) as exc:
        RTHSOptions.model_validate({name: value})
    assert exc.value.errors()[0]["loc"] == (name,)


def test_spec_fault_options_reach_the_test(record: GroundMotion) -> None:
    opts = RTHSOptions.model_validate({"transport_delay_s": 0.01, "gain_error": 0.1})
    params, scale = CASE_PARAMS["two-story"]
    res = run_test(
        RthsTestSpec(
            "two-story",
            "rths",
            params,
            record,
            scale,
            options={**opts.model_dump(), "gate": False},
        )
    )
    assert res.tracking["J1_ms"] == pytest.approx(19.0, abs=1.5)
    assert res.tracking["J2_pct"] > 10.0


def test_a_rigs_standing_fault_survives_a_spec_that_sets_none(record: GroundMotion) -> None:
    """An agent's rig_config {transport_delay_s: T} holds unless the study asks otherwise."""
    opts = {**RTHSOptions().model_dump(), "compensation": False, "gate": False}
    params, scale = CASE_PARAMS["two-story"]
    delay = DELAY_S["two-story"]
    slow = make_rig("sim-shake-table", transport_delay_s=delay)
    res = run_test(RthsTestSpec("two-story", "rths", params, record, scale, options=opts), rig=slow)
    fast = run_test(RthsTestSpec("two-story", "rths", params, record, scale, options=opts))
    # uncompensated: the table's own ≈ 4.7 ms, plus 2 x T of link on the slow rig
    assert res.tracking["J1_ms"] - fast.tracking["J1_ms"] == pytest.approx(2e3 * delay, abs=1.5)
    asked = run_test(
        RthsTestSpec(
            "two-story", "rths", params, record, scale, options={**opts, "transport_delay_s": 0.0}
        ),
        rig=slow,
    )
    assert asked.tracking["J1_ms"] == pytest.approx(fast.tracking["J1_ms"], abs=0.5)


def test_simulate_rig_option_prints_the_verdict() -> None:
    args = [
        "simulate", "--case", "five-story-mr", "--record", "LA02-standin", "--scale", "0.2",
        "--set", "eta=0.272", "--set", "omega_f=4.2327", "--mode", "rths", "--json",
    ]  # fmt: skip
    ok = CliRunner().invoke(main, args)
    assert ok.exit_code == 0, ok.output
    good = json.loads(ok.output)
    assert good["valid"] is True and good["failed"] == []
    bad = CliRunner().invoke(main, [*args, "--rig-option", "gain_error=0.2", "--no-gate"])
    out = json.loads(bad.output)
    assert out["rig_options"] == {"gain_error": 0.2}
    assert out["valid"] is False
    j2 = next(c for c in out["failed"] if c["check"] == "J2")
    assert j2["value"] > 15.0 and j2["limit"] == 5.0
    assert bad.exit_code == 2  # completed but invalid: not a usable measurement


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("bogus=1", "unknown rig option 'bogus'"),
        ("gain_error", "expected NAME=VALUE"),
        ("gain_error=x", "not a number"),
        ("transport_delay_s=-1", "transport_delay_s"),
    ],
)
def test_simulate_rig_option_errors_exit_2(option: str, message: str) -> None:
    args = [
        "simulate", "--case", "two-story", "--record", "LA02-standin", "--set", "cb=61.4",
        "--mode", "rths", "--rig-option", option,
    ]  # fmt: skip
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 2
    assert message in res.output


# ---------------------------------------------------------------------------- bounds
@pytest.mark.parametrize(
    ("case", "params", "field"),
    [
        ("five-story-mr", {"eta": 20.0, "omega_f": 50.0}, "params.eta"),
        ("five-story-mr", {"eta": 0.272, "omega_f": 50.0}, "params.omega_f"),
        ("two-story", {"cb": 1.0}, "params.cb"),
        ("two-story", {"cb": float("inf")}, "params.cb"),
        ("two-story", {"cb": 61.4, "eta": 0.3}, "unknown variable"),
        ("two-story", {}, "params.cb"),
    ],
)
@pytest.mark.parametrize("mode", ["numerical", "rths"])
def test_run_test_refuses_designs_outside_the_case_bounds(
    case: str, params: dict, field: str, mode: str, record: GroundMotion
) -> None:
    with pytest.raises(ValueError, match=re.escape(field)):
        run_test(RthsTestSpec(case, mode, params, record, 0.1))


@pytest.mark.parametrize(
    ("kind", "case", "params"),
    [
        ("sim-shake-table", "two-story", {"cb": 500.0}),
        ("sim-actuator-mr", "five-story-mr", {"eta": 20.0, "omega_f": 4.0}),
        ("numerical", "two-story", {"cb": 1.0}),
        ("numerical", "five-story-mr", {"eta": 0.3, "omega_f": 50.0}),
    ],
)
def test_every_simulated_rig_refuses_designs_outside_the_bounds(
    kind: str, case: str, params: dict
) -> None:
    rig = make_rig(kind)
    with pytest.raises(ValueError, match="outside the case bounds"):
        rig.prepare(RigSetup(case, RATE, 10, 0, params=params))


def test_the_hardware_rig_refuses_designs_outside_the_bounds() -> None:
    from rig_agent.hardware import make_hardware_rig
    from rtho.rths.rigs import RIG_KINDS

    rig = make_hardware_rig(
        "actuator-mr", "127.0.0.1:9", RIG_KINDS["sim-actuator-mr"].limits, step_timeout_s=0.1
    )
    try:
        with pytest.raises(ValueError, match=r"params\.eta"):
            rig.prepare(RigSetup("five-story-mr", RATE, 10, 0, params={"eta": 20.0}))
    finally:
        rig.close()
