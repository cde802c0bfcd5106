"""The Rig protocol contract over every simulated rig kind (rtho.rths.contract)."""

from __future__ import annotations

import numpy as np
import pytest

from rtho.rths.contract import check_rig_contract
from rtho.rths.rig import ActuatorLimits
from rtho.rths.rigs import RIG_KINDS, make_rig


@pytest.mark.parametrize(
    ("kind", "case"),
    [
        ("sim-shake-table", "two-story"),
        ("sim-actuator-mr", "five-story-mr"),
        ("numerical", "two-story"),
        ("numerical", "five-story-mr"),
    ],
)
def test_contract(kind: str, case: str) -> None:
    check_rig_contract(make_rig(kind), case)


def test_kinds_and_limits() -> None:
    assert set(RIG_KINDS) == {"sim-shake-table", "sim-actuator-mr", "numerical"}
    table = make_rig("sim-shake-table")
    assert table.limits.stroke_m == pytest.approx(0.158)
    assert table.limits.force_n == pytest.approx(445.0)
    strict = make_rig("sim-shake-table", limits=ActuatorLimits(0.079, 0.5, 445.0))
    assert strict.limits.stroke_m == pytest.approx(0.079)
    with pytest.raises(ValueError, match="unknown rig kind"):
        make_rig("nope")


def test_rig_clips_beyond_limits() -> None:
    from rtho.rths.rig import RigSetup

    rig = make_rig("sim-shake-table")
    rig.prepare(RigSetup("two-story", 1024, 100, 0))
    rig.exchange(np.array([1.0]))  # far beyond stroke and velocity
    assert rig.limit_violations == 1
    assert rig.max_abs_command <= rig.limits.velocity_m_s / 1024 + 1e-15
