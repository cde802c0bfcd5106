"""docker-compose.yml and the Dockerfile use the same CLI as the README (no Docker engine here)."""

from __future__ import annotations

import shlex
from pathlib import Path

import click
import yaml

from rtho.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _rtho_invocations(command: list[str]) -> list[list[str]]:
    """Split a compose command (exec form, possibly `sh -c "a && b"`) into rtho argv lists."""
    if command[:2] == ["sh", "-c"]:
        parts = [shlex.split(p) for p in command[2].split("&&")]
    else:
        parts = [command]
    return [p[1:] for p in parts if p and p[0] == "rtho"]


def _parse(argv: list[str]) -> None:
    """Parse argv with the real click commands (validates names, options and choices)."""
    cmd: click.Command = main
    rest = list(argv)
    ctx = click.Context(main, info_name="rtho")
    while isinstance(cmd, click.Group):
        assert rest, f"missing subcommand in {argv}"
        name = rest.pop(0)
        sub = cmd.get_command(ctx, name)
        assert sub is not None, f"unknown rtho subcommand {name!r} in {argv}"
        ctx = click.Context(sub, info_name=name, parent=ctx)
        cmd = sub
    cmd.make_context(cmd.name or "rtho", rest, parent=ctx.parent)


def test_compose_services_use_valid_rtho_commands() -> None:
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"db", "server"} <= set(services)
    agents = [s for n, s in services.items() if n.startswith("agent")]
    assert agents, "compose must run at least one agent"
    server_cmds = _rtho_invocations(services["server"]["command"])
    assert server_cmds[0][:2] == ["db", "upgrade"], "the server must run migrations first"
    assert any(c[0] == "serve" for c in server_cmds)
    for service in [services["server"], *agents]:
        for argv in _rtho_invocations(service["command"]):
            _parse(argv)
    env = services["server"]["environment"]
    assert env["RTHO_DATABASE_URL"].startswith("postgresql+psycopg://")


def test_dockerfile_default_command_is_valid() -> None:
    text = (ROOT / "Dockerfile").read_text()
    cmd_line = next(line for line in text.splitlines() if line.startswith("CMD"))
    argv = yaml.safe_load(cmd_line[3:].strip())
    assert argv[0] == "rtho"
    _parse(argv[1:])
