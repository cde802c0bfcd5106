"""The shake-table family generalised to k physical stories (`rtho.cases.shake_table`): the
artificial-damping gains for any k, the hybrid split of a file case, the seed case's numerical
substructure unchanged, and a file case's simulated RTHS against its numerical model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtho.cases import get_case, resolve_case
from rtho.cases.shake_table import (
    ShakeTableTruth,
    artificial_damping_gains,
    closed_loop_modes,
    specimen_physical_model,
)
from rtho.cases.shake_table_loop import c1_base, numerical_zoh
from rtho.catalog import load_record
from rtho.ground_motions import GroundMotion
from rtho.rths.loop import RthsTestSpec, run_test
from rtho.rths.stability import case1_critical_delay
from rtho.rths.stability import specimen_physical_model as seed_model
from rtho.structures import two_story_specimen

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "examples" / "three-story-iso.yaml"


@pytest.mark.parametrize(
    "masses,stiffness,bare",
    [
        ((6.40,), (2810.0,), (0.01,)),
        ((6.40, 6.36, 6.40), (4080.0, 4080.0, 2810.0), (0.0095, 0.0023, 0.003)),
    ],
)
def test_artificial_damping_reaches_the_apparent_ratio_for_any_k(
    masses: tuple[float, ...], stiffness: tuple[float, ...], bare: tuple[float, ...]
) -> None:
    truth = ShakeTableTruth(masses, stiffness, bare, 0.05, 10.0)
    g = artificial_damping_gains(truth)
    assert g.shape == (len(masses),)
    _, z = closed_loop_modes(truth, g)
    assert z[: len(masses)] == pytest.approx(0.05, abs=1e-6)
    # without feedback the modes keep the bare damping
    _, z0 = closed_loop_modes(truth, np.zeros(len(masses)))
    assert z0[: len(masses)] == pytest.approx(np.asarray(bare), rel=1e-6)


def test_a_self_damped_truth_has_no_feedback() -> None:
    truth = ShakeTableTruth((6.4,), (2810.0,), (0.05,), None, 10.0)
    assert np.all(artificial_damping_gains(truth) == 0.0)


def test_the_seed_case_numerical_base_and_gate_are_unchanged() -> None:
    """j = 1: the general numerical part is the seed's base (same ZOH arrays, same gate)."""
    case = get_case("two-story")
    m, C, K = case.numerical_part({"cb": 61.4})
    Ad, Bd = numerical_zoh((float(m[0]),), ((float(C[0, 0]),),), ((float(K[0, 0]),),), 1024)
    Ad1, Bd1 = c1_base(case.base_mass_kg, case.kb_n_m, 61.4, 1024)
    assert np.array_equal(Ad, Ad1) and np.array_equal(Bd, Bd1)
    for a, b in zip(specimen_physical_model(*two_story_specimen()), seed_model(), strict=True):
        assert np.array_equal(a, b)
    assert case.shake_table_gate({"cb": 20.0}) == pytest.approx(case1_critical_delay(20.0))


def test_the_file_case_split_adds_up_to_the_design_stiffness() -> None:
    """Numerical part (base, floors 1-2) + the physical top story = the design's M and K."""
    case = get_case(resolve_case(str(EXAMPLE)))
    params = {"cb": 60.0}
    b = case.building(params)
    m, Cn, Kn = case.numerical_part(params)
    Ms, _, Ks = case.design_specimen()
    assert case.interface_channel == "disp_floor2"

    def whole(num: np.ndarray, phys: np.ndarray) -> np.ndarray:
        out = np.zeros((4, 4))
        out[:3, :3] = num
        L = np.array([[0.0, 0.0, -1.0, 1.0]])  # the top story's drift over the interface DOF
        return out + L.T @ phys @ L

    assert np.allclose(whole(np.diag(m), np.zeros((1, 1))) + np.diag([0, 0, 0, Ms[0, 0]]), b.M)
    assert np.allclose(whole(Kn, Ks), b.K, rtol=1e-12, atol=1e-9)
    # each part is damped by itself: 5 % in the specimen's own mode
    assert case.truth.bare_zetas == pytest.approx((0.05,))
    assert np.all(np.linalg.eigvals(Cn) > 0.0)


def test_the_file_case_rths_follows_its_numerical_model() -> None:
    """Simulated RTHS of the three-story example (top story on the table): identification,
    compensation and the gate run, and the hybrid tracks the whole-structure model."""
    case = get_case(resolve_case(str(EXAMPLE)))
    gm = load_record("LA02-standin")
    rec = GroundMotion("short", gm.dt, gm.acc[: int(20.0 / gm.dt)])
    res = run_test(RthsTestSpec(case.id, "rths", {"cb": 60.0}, rec, 0.1, seed=2))
    assert res.status == "completed", res.reason
    assert res.gate["ok"] and res.gate["details"]["model_enforced"]
    ref = run_test(RthsTestSpec(case.id, "numerical", {"cb": 60.0}, rec, 0.1))
    n = min(res.channels.n_samples, ref.channels.n_samples)
    for ch in ("disp_base", "disp_floor2", "disp_floor3"):
        a, b = res.channels[ch][:n], ref.channels[ch][:n]
        nrmse = np.sqrt(np.mean((a - b) ** 2)) / np.max(np.abs(b))
        assert nrmse < 0.05, (ch, nrmse)
    # the table follows the interface floor's absolute motion
    err = res.channels["target_disp"][:n] - res.channels["measured_disp"][:n]
    assert np.sqrt(np.mean(err**2)) / np.max(np.abs(res.channels["target_disp"][:n])) < 0.02


def test_rtho_optimize_runs_the_file_case_in_rths(tmp_path: Path) -> None:
    """`rtho optimize` of the three-story example in RTHS mode, from a spec that carries the
    case only as its embedded definition (as a stored server spec does)."""
    import json

    import yaml
    from click.testing import CliRunner

    from rtho.cli import main
    from rtho.spec import StudySpec

    stored = StudySpec.model_validate(
        {
            "name": "file-rths",
            "case": str(EXAMPLE),
            "mode": "rths",
            "records": [{"id": "LA02-standin", "scale": 0.1}],
            "optimizer": {
                "name": "pso",
                "seed": 2,
                "settings": {"swarm_size": 2, "max_iterations": 2},
            },
        }
    ).model_dump(mode="json")
    assert stored["case"] == "three-story-iso" and "case_definition" in stored
    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump(stored))
    out = tmp_path / "result.json"
    result = CliRunner().invoke(main, ["optimize", "--spec", str(spec_file), "--out", str(out)])
    assert result.exit_code == 0, result.output
    full = json.loads(out.read_text())
    assert full["case"] == "three-story-iso" and full["mode"] == "rths" and full["feasible"]
    assert full["n_tests"] == 4
    assert 4.55 <= full["best_params"]["cb"] <= 201.73


def test_a_file_case_truth_gives_the_table_specimen_and_its_feedback() -> None:
    """`truth.specimen`: the physical story as built (seed case 1's way: lightly damped, raised
    to an apparent ratio by the artificial-damping feedback), on the simulated table only."""
    import yaml

    data = yaml.safe_load(EXAMPLE.read_text())
    data["id"] = "three-story-iso-truth"
    data["truth"] = {
        "specimen": {
            "stiffness_n_m": [2900.0],
            "bare_damping_ratios": [0.0095],
            "artificial_damping": {"apparent_ratio": 0.05},
        }
    }
    case = get_case(resolve_case(data))
    plain = get_case(resolve_case(str(EXAMPLE)))
    assert case.truth.story_stiffness_n_m == (2900.0,) and case.truth.bare_zetas == (0.0095,)
    _, z = closed_loop_modes(case.truth, case.artificial_damping_gains())
    assert z[0] == pytest.approx(0.05, abs=1e-6)
    assert np.all(plain.artificial_damping_gains() == 0.0)
    # the design model (OPT-SIM, the gate) is the file's stories
    assert (
        case.gate_model({"cb": 60.0}).critical_delay_s
        == plain.gate_model({"cb": 60.0}).critical_delay_s
    )
    gm = load_record("LA02-standin")
    rec = GroundMotion("short", gm.dt, gm.acc[:1500])
    res = run_test(RthsTestSpec(case.id, "rths", {"cb": 60.0}, rec, 0.1))
    assert res.status == "completed", res.reason
    bad = dict(data, id="three-story-iso-bad")
    bad["truth"] = {"specimen": {"bare_damping_ratios": [0.01, 0.02]}}
    with pytest.raises(ValueError, match=r"truth.specimen.bare_damping_ratios: needs 1 or 1"):
        resolve_case(bad)
    bad["truth"] = {"specimen": {"artificial_damping": {"apparent_ratio": 1.5}}}
    with pytest.raises(ValueError, match=r"case.truth.specimen.artificial_damping.apparent_ratio"):
        resolve_case(bad)


def test_the_file_case_gate_is_computed_once_per_design() -> None:
    """The gate of a file case is the uncached critical delay of its loop model, and a second
    ask for the same design (the gate runs before and after the pre-test) hits the cache."""
    from rtho.cases import shake_table
    from rtho.rths.stability import critical_delay

    case = get_case(resolve_case(str(EXAMPLE)))
    shake_table._loop_critical_delay.cache_clear()
    tau = case.shake_table_gate({"cb": 45.0})
    m, C, K = case.numerical_part({"cb": 45.0})
    order = [len(m) - 1, *range(len(m) - 1)]
    direct = critical_delay(
        np.diag(m[order]),
        C[np.ix_(order, order)],
        K[np.ix_(order, order)],
        shake_table.specimen_physical_model(*case.design_specimen()),
    )
    assert tau == direct
    assert case.shake_table_gate({"cb": 45.0}) == tau
    assert case.shake_table_gate({"cb": 90.0}) != tau  # another design, another loop
    info = shake_table._loop_critical_delay.cache_info()
    assert (info.hits, info.misses) == (1, 2)
