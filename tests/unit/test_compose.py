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
    ctx = main.make_context("rtho", list(argv), resilient_parsing=False)
    cmd: click.Command = main
    args = ctx.protected_args + ctx.args
    while isinstance(cmd, click.Group) and args:
        sub = cmd.get_command(ctx, args[0])
        assert sub is not None, f"unknown rtho subcommand {args[0]!r} in {argv}"
        ctx = sub.make_context(args[0], list(args[1:]), parent=ctx)
        cmd = sub
        args = (ctx.protected_args + ctx.args) if isinstance(sub, click.Group) else []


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
