"""Tests of the test-matrix runner and the worst-record screening."""

from __future__ import annotations

import json

import pytest

from rtho.optimizers import (
    Evaluation,
    make_optimizer,
    optimizer_from_state,
    validate_settings,
    worst_records,
)
from rtho.optimizers.grid import governing_records
from rtho.spec import OptimizerSpec

CB = {"cb": (4.55, 201.73)}  # seed study case 1 bounds, N·s/m


def test_seed_matrix_values() -> None:
    # Seed study: c_b = 37.41, 70.28, 103.1, 136.0, 168.9 N·s/m (interior sixths of the bounds).
    opt = make_optimizer(
        OptimizerSpec(name="grid", settings={"points": 5, "include_bounds": False}), CB
    )
    values = [p["cb"] for p in opt.ask()]
    assert values == pytest.approx([37.41, 70.28, 103.1, 136.0, 168.9], abs=0.04)


def test_points_include_bounds_and_product_order() -> None:
    bounds = {"eta": (0.0, 1.0), "omega_f": (1.0, 3.0)}
    opt = make_optimizer(OptimizerSpec(name="grid", settings={"points": 3}), bounds)
    batch = opt.ask()
    assert len(batch) == 9
    assert batch[0] == {"eta": 0.0, "omega_f": 1.0}
    assert batch[1] == {"eta": 0.0, "omega_f": 2.0}
    assert batch[-1] == {"eta": 1.0, "omega_f": 3.0}
    assert validate_settings("grid", {})["points"] == 5


def test_explicit_values_and_done_after_tell() -> None:
    bounds = {"eta": (0.0, 1.0), "omega_f": (1.0, 3.0)}
    settings = {"values": {"eta": [0.2, 0.272]}, "points": 2}
    opt = make_optimizer(OptimizerSpec(name="grid", settings=settings), bounds)
    batch = opt.ask()
    assert batch == [
        {"eta": 0.2, "omega_f": 1.0},
        {"eta": 0.2, "omega_f": 3.0},
        {"eta": 0.272, "omega_f": 1.0},
        {"eta": 0.272, "omega_f": 3.0},
    ]
    evs = [
        Evaluation(p, 1.0 - p["eta"] + 0.1 * p["omega_f"], p["omega_f"] > 2.0, 0.5) for p in batch
    ]
    assert not opt.done
    opt.tell(evs)
    assert opt.done and opt.stop_reason == "grid_complete" and opt.ask() == []
    # Deb's rules: the infeasible designs (omega_f = 1) have lower objectives but lose.
    assert opt.best.params == {"eta": 0.272, "omega_f": 3.0}
    clone = optimizer_from_state(json.loads(json.dumps(opt.state_dict())))
    assert clone.done and clone.best == opt.best and clone.points == opt.points
    with pytest.raises(ValueError, match="tell: expected 4"):
        make_optimizer(OptimizerSpec(name="grid", settings=settings), bounds).tell(evs[:2])


def test_bad_values_name_the_setting() -> None:
    with pytest.raises(ValueError, match=r"values\.cb: 300\.0 is outside"):
        make_optimizer(OptimizerSpec(name="grid", settings={"values": {"cb": [300.0]}}), CB)
    with pytest.raises(ValueError, match="unknown variables"):
        make_optimizer(OptimizerSpec(name="grid", settings={"values": {"cd": [30.0]}}), CB)
    with pytest.raises(ValueError, match="include_bounds"):
        validate_settings("grid", {"include_bounds": "maybe"})


def test_worst_records() -> None:
    matrix = {
        0: {"LA14": 0.9, "LA18": 0.5, "LA19": 0.6, "LA20": 1.2},
        1: {"LA14": 0.4, "LA18": 0.8, "LA19": 0.6, "LA20": 0.7},
        2: {"LA14": 0.4, "LA18": 0.8, "LA19": 0.8, "LA20": float("nan")},
    }
    worst = worst_records(matrix, 2)
    assert worst == {0: ["LA20", "LA14"], 1: ["LA18", "LA20"], 2: ["LA20", "LA18"]}
    assert worst_records(matrix, 1)[1] == ["LA18"]
    assert worst_records(matrix, 10)[0] == ["LA20", "LA14", "LA19", "LA18"]
    assert governing_records(worst) == ["LA20", "LA14", "LA18"]
    with pytest.raises(ValueError, match="k must be"):
        worst_records(matrix, 0)
