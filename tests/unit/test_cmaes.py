"""Tests of the CMA-ES wrapper (cmaes library)."""

from __future__ import annotations

import json

import pytest

from rtho.optimizers import (
    Evaluation,
    better,
    make_optimizer,
    optimizer_from_state,
    validate_settings,
)
from rtho.optimizers.cmaes_opt import ranked_values
from rtho.spec import OptimizerSpec

BOUNDS = {"x": (-5.0, 5.0), "y": (-5.0, 5.0)}


def sphere(p: dict[str, float]) -> float:
    return (p["x"] - 1.0) ** 2 + (p["y"] + 2.0) ** 2


def test_converges_on_sphere_and_stays_in_bounds() -> None:
    opt = make_optimizer(OptimizerSpec(name="cmaes", seed=3), BOUNDS)
    assert validate_settings("cmaes", {})["max_evaluations"] == 200
    while not opt.done:
        batch = opt.ask()
        assert len(batch) == 6  # library default 4 + floor(3 ln 2)
        assert all(-5.0 <= p[k] <= 5.0 for p in batch for k in p)
        opt.tell([Evaluation(p, sphere(p), True) for p in batch])
    assert opt.stop_reason in {"max_evaluations", "cma_should_stop"}
    assert opt.n_told <= 200
    assert opt.best.params["x"] == pytest.approx(1.0, abs=1e-2)
    assert opt.best.params["y"] == pytest.approx(-2.0, abs=1e-2)


def test_one_variable_population_size_and_max_iterations() -> None:
    opt = make_optimizer(
        OptimizerSpec(name="cmaes", seed=1, settings={"population_size": 8, "max_iterations": 5}),
        {"cb": (4.55, 201.73)},
    )
    while not opt.done:
        batch = opt.ask()
        assert len(batch) == 8
        opt.tell([Evaluation(p, abs(p["cb"] - 60.0), True) for p in batch])
    assert opt.stop_reason == "max_iterations" and opt.n_told == 40
    assert abs(opt.best.params["cb"] - 60.0) < 10.0


def test_deb_ranking_of_a_generation() -> None:
    p = {"x": 0.0}
    evs = [
        Evaluation(p, 3.0, True),
        Evaluation(p, -10.0, False, 0.5),
        Evaluation(p, 1.0, True),
        Evaluation(p, -20.0, False, 0.1),
        Evaluation(p, float("nan"), True),
    ]
    v = ranked_values(evs)
    order = sorted(range(len(evs)), key=lambda i: v[i])
    assert order[:2] == [2, 0]  # feasible first, by objective
    assert order.index(3) < order.index(1)  # infeasible by violation
    # The order agrees with Deb's rules (`better`) for every pair.
    for i, a in enumerate(evs):
        for j, b in enumerate(evs):
            if better(a, b) and a is not b:
                assert v[i] < v[j], (i, j)


@pytest.mark.parametrize("between_ask_and_tell", [False, True])
def test_state_round_trip_replays_identically(between_ask_and_tell: bool) -> None:
    opt = make_optimizer(
        OptimizerSpec(name="cmaes", seed=9, settings={"initial_mean": {"x": 3.0, "y": 3.0}}),
        BOUNDS,
    )
    for _ in range(4):
        batch = opt.ask()
        opt.tell([Evaluation(q, sphere(q), q["x"] < 2.5, max(0.0, q["x"] - 2.5)) for q in batch])
    if between_ask_and_tell:
        opt.ask()
    clone = optimizer_from_state(json.loads(json.dumps(opt.state_dict(), allow_nan=False)))
    for _ in range(5):
        a, b = opt.ask(), clone.ask()
        assert a == b
        evs = [Evaluation(q, sphere(q), q["x"] < 2.5, max(0.0, q["x"] - 2.5)) for q in a]
        opt.tell(evs)
        clone.tell(evs)
    assert opt.state_dict() == clone.state_dict()
    assert opt.cma.mean.tolist() == clone.cma.mean.tolist()
