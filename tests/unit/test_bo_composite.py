"""Composite BO: one GP per component of a max-type objective finds the kink where two cross."""

from __future__ import annotations

import json

import pytest

from rtho.optimizers import make_optimizer
from rtho.optimizers.base import Evaluation
from rtho.spec import OptimizerSpec

BOUNDS = {"a": (0.0, 1.0), "b": (0.0, 1.0)}
# two smooth components whose maximum has a V-shaped valley along the line where they cross;
# the valley floor is lowest at a = b = 0.5 (value 0.5)
A_STAR = (0.5, 0.5)


def components(p: dict[str, float]) -> tuple[float, float]:
    a, b = p["a"], p["b"]
    slope = (a - b) * 2.0
    bowl = 0.5 + (a + b - 1.0) ** 2
    return (bowl + slope, bowl - slope)


def evaluate(p: dict[str, float], composite: bool) -> Evaluation:
    c = components(p)
    return Evaluation(p, max(c), True, 0.0, c if composite else ())


def run(composite: bool, seed: int) -> tuple[int, float, object]:
    settings = {"composite": composite, "max_evaluations": 40, "n_initial": 6}
    opt = make_optimizer(OptimizerSpec(name="bo", seed=seed, settings=settings), BOUNDS)
    while not opt.done:
        batch = opt.ask()
        opt.tell([evaluate(p, composite) for p in batch])
    assert opt.best is not None
    return opt.n_told, opt.best.objective, opt


@pytest.mark.parametrize("seed", [0, 1])
def test_composite_finds_the_kink_within_one_percent(seed: int) -> None:
    n, best, opt = run(True, seed)
    assert opt.stop_reason == "ei_below_tolerance"
    assert best <= 0.5 * 1.001  # measured: 0.500007 in 12 tests (seed 0), 0.50012 in 10 (seed 1)
    assert n <= 20


def test_composite_beats_one_gp_on_a_v_shaped_valley() -> None:
    n_c, best_c, _ = run(True, 0)
    n_p, best_p, _ = run(False, 0)
    # a single GP smooths the V away: measured 40 tests and 3 % above the floor (composite: 12)
    assert n_p > n_c
    assert best_p > best_c * 1.005


def test_components_survive_the_state_round_trip() -> None:
    from rtho.optimizers import optimizer_from_state

    settings = {"composite": True, "n_initial": 4}
    opt = make_optimizer(OptimizerSpec(name="bo", seed=3, settings=settings), BOUNDS)
    for _ in range(3):
        opt.tell([evaluate(p, True) for p in opt.ask()])
    state = json.loads(json.dumps(opt.state_dict()))
    assert state["observations"][0]["evaluation"]["components"]
    twin = optimizer_from_state(state)
    assert twin.ask() == opt.ask()
    evs = [evaluate(p, True) for p in opt.ask()]
    opt.tell(evs)
    twin.tell(evs)
    assert twin.ask() == opt.ask()


def test_missing_components_fall_back_to_one_gp() -> None:
    settings = {"composite": True, "n_initial": 4}
    a = make_optimizer(OptimizerSpec(name="bo", seed=2, settings=settings), BOUNDS)
    b = make_optimizer(OptimizerSpec(name="bo", seed=2, settings={"n_initial": 4}), BOUNDS)
    for _ in range(3):
        batch = a.ask()
        assert batch == b.ask()
        a.tell([evaluate(p, False) for p in batch])
        b.tell([evaluate(p, False) for p in batch])
    assert a.ask() == b.ask()
