"""`rtho screen` runs the seed's record screening end to end on the far-field suite."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from rtho.catalog import FAR_FIELD_SET
from rtho.cli import main


def test_screen_far_field_suite_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "screen.json"
    result = CliRunner().invoke(main, ["screen", "--case", "two-story", "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    governing = data["screening"]["governing"]
    assert 2 <= len(governing) <= 10 and set(governing) <= set(FAR_FIELD_SET)
    n = data["n_tests"]
    assert n["matrix"] == 5 * len(FAR_FIELD_SET)  # the seed's five designs x every record
    assert n["verification"] == len(FAR_FIELD_SET)
    assert n["total"] == n["matrix"] + n["optimization"] + n["verification"]
    lo, hi = 4.55, 201.73
    assert lo <= data["best_params"]["cb"] <= hi
    # the verification reran the optimum on every record and its worst one governs
    verification = data["verification"]
    assert data["governed"] is verification["governed"]
    assert data["feasible"] is True
    assert "governed" in result.output
