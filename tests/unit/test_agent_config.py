"""Agent configuration: hardware kinds refuse to start without limits; clear, named errors."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from rig_agent.cli import agent
from rig_agent.config import ConfigError, build_config

BASE = {"server": "http://127.0.0.1:8000", "token": "tok"}


def test_simulated_kind_needs_no_limits(tmp_path: Path) -> None:
    cfg = build_config(**BASE, rig="sim-shake-table", name="t1", data_dir=tmp_path)
    assert cfg.limits is None and not cfg.hardware
    assert cfg.data_dir == tmp_path and cfg.name == "t1"


@pytest.mark.parametrize("missing", ["stroke_m", "velocity_m_s", "force_n"])
def test_hardware_refuses_a_missing_limit_and_names_it(tmp_path: Path, missing: str) -> None:
    limits = {"stroke_m": 0.07, "velocity_m_s": 0.4, "force_n": 4000.0}
    limits.pop(missing)
    cfg_file = tmp_path / "rig.yaml"
    body = "\n".join(f"  {k}: {v}" for k, v in limits.items())
    cfg_file.write_text(f"target: 127.0.0.1:25000\nlimits:\n{body}\n")
    with pytest.raises(ConfigError, match=f"limits.{missing}"):
        build_config(**BASE, rig="shake-table", config_file=cfg_file)


def test_hardware_refuses_no_limits_at_all() -> None:
    with pytest.raises(ConfigError, match=r"refuses to start.*limits\.stroke_m"):
        build_config(**BASE, rig="actuator-mr", target="10.0.0.2:25000")


def test_hardware_needs_a_target() -> None:
    limits = {"stroke_m": 0.07, "velocity_m_s": 0.4, "force_n": 4000.0}
    with pytest.raises(ConfigError, match="--target"):
        build_config(**BASE, rig="shake-table", limits=limits)


def test_file_then_flags_precedence(tmp_path: Path) -> None:
    cfg_file = tmp_path / "rig.json"
    cfg_file.write_text(
        '{"rig": "shake-table", "name": "table-1", "target": "10.0.0.5:25000",'
        ' "limits": {"stroke_m": 0.07, "velocity_m_s": 0.4, "force_n": 4000},'
        ' "udp": {"step_timeout_s": 0.004}}'
    )
    cfg = build_config(**BASE, rig=None, config_file=cfg_file, limits={"force_n": 3000.0})
    assert cfg.rig_kind == "shake-table" and cfg.name == "table-1"
    assert cfg.target == ("10.0.0.5", 25000)
    assert (cfg.limits.stroke_m, cfg.limits.force_n) == (0.07, 3000.0)  # type: ignore[union-attr]
    assert cfg.udp == {"step_timeout_s": 0.004}
    assert cfg.capabilities()["limits"]["force_n"] == 3000.0


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("limits: [1, 2]\n", "mapping"),
        ("limits: {stroke_m: -1, velocity_m_s: 1, force_n: 1}\ntarget: h:1\n", "stroke_m"),
        ("limits: {stroke: 1}\n", "unknown field"),
        ("colour: blue\n", "unknown key"),
        (
            "udp: {timeout: 1}\ntarget: h:1\nlimits: {stroke_m: 1, velocity_m_s: 1, force_n: 1}\n",
            "udp",
        ),
        ("- a\n- b\n", "mapping"),
    ],
)
def test_bad_files_name_the_field(tmp_path: Path, text: str, match: str) -> None:
    cfg_file = tmp_path / "rig.yaml"
    cfg_file.write_text(text)
    with pytest.raises(ConfigError, match=match):
        build_config(**BASE, rig="shake-table", config_file=cfg_file)


def test_token_from_env_and_missing_token(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RTHO_TOKEN", "from-env")
    cfg = build_config(server="http://x:1", token=None, rig="numerical")
    assert cfg.token == "from-env"
    monkeypatch.delenv("RTHO_TOKEN")
    with pytest.raises(ConfigError, match="token"):
        build_config(server="http://x:1", token=None, rig="numerical")


def test_unknown_rig_kind_and_bad_server() -> None:
    with pytest.raises(ConfigError, match="unknown rig kind"):
        build_config(**BASE, rig="wind-tunnel")
    with pytest.raises(ConfigError, match="http"):
        build_config(server="127.0.0.1:8000", token="t", rig="numerical")


def test_cli_lists_rigs_and_refuses_hardware_without_limits() -> None:
    runner = CliRunner()
    for args in (["--list-rigs"], ["--rig"]):
        out = runner.invoke(agent, args)
        assert out.exit_code == 0, out.output
        lines = out.output.strip().splitlines()
        kinds = [ln.split()[0] for ln in lines]
        assert {
            "numerical",
            "sim-shake-table",
            "sim-actuator-mr",
            "shake-table",
            "actuator-mr",
        } <= set(kinds)
    out = runner.invoke(
        agent,
        [
            "--server",
            "http://127.0.0.1:1",
            "--token",
            "t",
            "--rig",
            "shake-table",
            "--target",
            "127.0.0.1:25000",
        ],
    )
    assert out.exit_code == 2
    assert "limits.stroke_m" in out.output and "refuses to start" in out.output
