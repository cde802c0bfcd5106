"""Bad input to `rtho` is one `Error:` line with exit status 2, never a traceback; an error
nobody anticipated is one line (exit 1) and shows its traceback only with `rtho --debug`."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from rtho.cli import main

SIM = ["simulate", "--case", "two-story", "--set", "cb=61.4", "--record"]


def _files(tmp: Path) -> dict[str, Path]:
    contents: dict[str, bytes] = {
        "empty.AT2": b"",
        "malformed.yaml": b"name: x\ncase: two-story\nvariables: [{name: cb\n" + b"# pad\n" * 60,
        "empty.yaml": b"",
        "list.yaml": b"- name: x\n- case: two-story\n",
        "binary.yaml": b"\xff\xfe\x00name",
        "bounds.yaml": b"name: x\ncase: two-story\nvariables: [{name: cb, lower: 9, upper: 1}]\n",
        "hardware.yaml": b"name: x\ncase: two-story\nmode: hardware\n",
    }
    out = {}
    for name, data in contents.items():
        out[name] = tmp / name
        out[name].write_bytes(data)
    return out


CASES = {
    "missing record file": ([*SIM, "missing.AT2"], "neither a catalog id"),
    "unknown record id": ([*SIM, "FF99z"], "neither a catalog id"),
    "record is a directory": ([*SIM, "{tmp}"], "neither a catalog id"),
    "empty record file": ([*SIM, "{tmp}/empty.AT2"], "the file is empty"),
    "malformed YAML": (["optimize", "--spec", "{tmp}/malformed.yaml"], "not valid YAML: line"),
    "empty spec": (["optimize", "--spec", "{tmp}/empty.yaml"], "must be a mapping"),
    "spec is a list": (["optimize", "--spec", "{tmp}/list.yaml"], "must be a mapping"),
    "spec not UTF-8": (["optimize", "--spec", "{tmp}/binary.yaml"], "not UTF-8"),
    "lower above upper": (["optimize", "--spec", "{tmp}/bounds.yaml"], "variables.0: "),
    "hardware in-process": (["optimize", "--spec", "{tmp}/hardware.yaml"], "mode: hardware"),
    "setting not JSON": (["optimize", "--case", "two-story", "--setting", "a=["], "is not JSON"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input_is_one_line_and_exit_2(name: str, tmp_path: Path) -> None:
    _files(tmp_path)
    args, expected = CASES[name]
    result = CliRunner().invoke(main, [a.format(tmp=tmp_path) for a in args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.output
    assert expected in lines[0]
    assert "Traceback" not in result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


def test_unexpected_error_is_one_line_and_debug_shows_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import rtho.campaign

    def broken(*_: object, **__: object) -> None:
        raise RuntimeError("optimizer state\ncorrupted")

    monkeypatch.setattr(rtho.campaign, "run_campaign", broken)
    args = ["optimize", "--case", "two-story"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        "Error: RuntimeError: optimizer state corrupted (rtho --debug shows where)"
    ]
    debug = CliRunner().invoke(main, ["--debug", *args])
    assert isinstance(debug.exception, RuntimeError)  # propagated: the traceback is shown
