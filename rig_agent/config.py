"""Rig agent configuration: CLI flags over an optional YAML/JSON rig config file over defaults.

A rig config file describes one rig next to its controller, for example::

    # lab-table.yaml
    server: http://rtho.lab.example:8000
    rig: shake-table
    name: table-1
    target: 192.168.10.20:25000      # the real-time target (dSPACE / Speedgoat / LabVIEW)
    limits:                          # required for hardware kinds, SI units
      stroke_m: 0.075                # ± actuator stroke, m
      velocity_m_s: 0.40             # peak velocity, m/s
      force_n: 4500                  # ± force, N
    udp:
      step_timeout_s: 0.002          # default 2 × step period
      max_consecutive_losses: 3
    rig_config: {}                   # extra keyword arguments of rtho.rths.rigs.make_rig
    realtime: {mode: on, priority: 80, cpu: 1}   # or on / best-effort / off (rig_agent.realtime)
    data_dir: /var/lib/rtho-agent/table-1

The token comes from ``--token`` or the ``RTHO_TOKEN`` environment variable (a file may carry it,
but a token on disk is best avoided). Hardware kinds (``shake-table``, ``actuator-mr``) refuse to
start without every limit and a target: the error names the missing field. Simulated kinds use
the documented defaults of ``rtho.rths.rigs.make_rig`` unless limits are given.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rig_agent.realtime import RealtimeSettings, parse_realtime
from rtho.rths.rig import ActuatorLimits

HARDWARE_KINDS = ("shake-table", "actuator-mr")
SIMULATED_KINDS = ("numerical", "sim-shake-table", "sim-actuator-mr")
LIMIT_FIELDS = (
    ("stroke_m", "m", "± actuator stroke"),
    ("velocity_m_s", "m/s", "peak actuator velocity"),
    ("force_n", "N", "± actuator force"),
)
FILE_KEYS = {
    "server",
    "token",
    "rig",
    "name",
    "data_dir",
    "target",
    "limits",
    "udp",
    "rig_config",
    "paced",
    "heartbeat_s",
    "realtime",
}


class ConfigError(ValueError):
    """An agent configuration that cannot be used; the message names the field."""


@dataclass
class AgentConfig:
    """Everything the agent needs to run (SI units)."""

    server: str
    token: str
    rig_kind: str
    name: str
    data_dir: Path
    limits: ActuatorLimits | None = None
    target: tuple[str, int] | None = None
    paced: bool | None = None
    udp: dict[str, Any] = field(default_factory=dict)
    rig_config: dict[str, Any] = field(default_factory=dict)
    heartbeat_s: float | None = None
    realtime: RealtimeSettings | None = None

    @property
    def hardware(self) -> bool:
        """True for a hardware rig kind (UDP adapter, limits mandatory)."""
        return self.rig_kind in HARDWARE_KINDS

    def capabilities(self) -> dict[str, Any]:
        """What the agent tells the server at registration."""
        caps: dict[str, Any] = {
            "rig_kind": self.rig_kind,
            "hardware": self.hardware,
            "paced": self.paced,
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }
        if self.limits is not None:
            caps["limits"] = {
                "stroke_m": self.limits.stroke_m,
                "velocity_m_s": self.limits.velocity_m_s,
                "force_n": self.limits.force_n,
            }
        if self.target is not None:
            caps["target"] = f"{self.target[0]}:{self.target[1]}"
        if self.realtime is not None:
            caps["realtime"] = self.realtime.to_dict()
        return caps


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON rig config file into a dict, with clear errors."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"--config: cannot read {p}: {exc.strerror or exc}") from exc
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (ValueError, yaml.YAMLError) as exc:
        raise ConfigError(f"{p}: not valid YAML/JSON: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a rig config must be a mapping of keys to values")
    unknown = sorted(set(data) - FILE_KEYS)
    if unknown:
        raise ConfigError(f"{p}: unknown key(s) {unknown}; known keys: {sorted(FILE_KEYS)}")
    return data


def parse_limits(raw: Any, where: str, required: bool, rig_kind: str) -> ActuatorLimits | None:
    """Build ActuatorLimits from a mapping; for hardware every field is required."""
    if raw is None or raw == {}:
        if required:
            names = ", ".join(f"limits.{n} ({u})" for n, u, _ in LIMIT_FIELDS)
            raise ConfigError(
                f"rig kind {rig_kind!r} drives hardware: the agent refuses to start without "
                f"actuator limits. Missing: {names}. Give them in the rig config file "
                f"(limits: {{stroke_m: ..., velocity_m_s: ..., force_n: ...}}) or with "
                f"--stroke/--velocity/--force."
            )
        return None
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}limits must be a mapping with stroke_m, velocity_m_s, force_n")
    unknown = sorted(set(raw) - {n for n, _, _ in LIMIT_FIELDS})
    if unknown:
        raise ConfigError(f"{where}limits: unknown field(s) {unknown}")
    missing = [f"limits.{n} ({u}, {d})" for n, u, d in LIMIT_FIELDS if raw.get(n) is None]
    if missing:
        if required or len(missing) < len(LIMIT_FIELDS):
            raise ConfigError(
                f"rig kind {rig_kind!r}: the configuration is missing {', '.join(missing)}"
                + ("; hardware rigs do not start without every limit" if required else "")
            )
        return None
    values: dict[str, float] = {}
    for n, _, _ in LIMIT_FIELDS:
        try:
            values[n] = float(raw[n])
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{where}limits.{n} must be a number, got {raw[n]!r}") from exc
    try:
        return ActuatorLimits(**values)
    except ValueError as exc:
        raise ConfigError(f"{where}{exc}") from exc


def default_data_dir(name: str) -> Path:
    """$RTHO_AGENT_DATA_DIR/<name>, else ~/.rtho/agents/<name>."""
    base = os.environ.get("RTHO_AGENT_DATA_DIR")
    root = Path(base) if base else Path.home() / ".rtho" / "agents"
    return root / name


def build_config(
    *,
    server: str | None,
    token: str | None,
    rig: str | None,
    name: str | None = None,
    config_file: str | Path | None = None,
    data_dir: str | Path | None = None,
    target: str | None = None,
    paced: bool | None = None,
    limits: dict[str, float | None] | None = None,
    known_kinds: tuple[str, ...] | None = None,
    realtime: str | None = None,
    realtime_priority: int | None = None,
    realtime_cpu: int | None = None,
) -> AgentConfig:
    """Merge CLI values (not None) over the file over defaults and validate everything."""
    from rig_agent.hardware import parse_target

    file_data = read_config_file(config_file) if config_file else {}
    where = f"{config_file}: " if config_file else ""

    def pick(cli: Any, key: str) -> Any:
        return cli if cli is not None else file_data.get(key)

    rig_kind = pick(rig, "rig")
    if not rig_kind:
        raise ConfigError(
            "--rig is required (or 'rig:' in the config file); see `rtho agent --list-rigs`"
        )
    kinds = known_kinds or (SIMULATED_KINDS + HARDWARE_KINDS)
    if rig_kind not in kinds:
        raise ConfigError(f"--rig: unknown rig kind {rig_kind!r}; known: {', '.join(kinds)}")
    server_url = pick(server, "server") or os.environ.get("RTHO_SERVER")
    if not server_url:
        raise ConfigError("--server is required (or 'server:' in the config file, or RTHO_SERVER)")
    if not str(server_url).startswith(("http://", "https://")):
        raise ConfigError(f"--server must be an http(s) URL, got {server_url!r}")
    tok = token or os.environ.get("RTHO_TOKEN") or file_data.get("token")
    if not tok:
        raise ConfigError(
            "an agent token is required: --token TOKEN or RTHO_TOKEN "
            "(create one with `rtho token create --role agent --name NAME`)"
        )
    agent_name = pick(name, "name") or f"{socket.gethostname()}-{rig_kind}"
    hardware = rig_kind in HARDWARE_KINDS

    file_limits = file_data.get("limits") or {}
    if not isinstance(file_limits, dict):
        raise ConfigError(f"{where}limits must be a mapping with stroke_m, velocity_m_s, force_n")
    merged_limits: dict[str, Any] = dict(file_limits)
    for k, v in (limits or {}).items():
        if v is not None:
            merged_limits[k] = v
    lim = parse_limits(merged_limits, where, hardware, rig_kind)

    target_text = pick(target, "target")
    host_port: tuple[str, int] | None = None
    if target_text:
        try:
            host_port = parse_target(str(target_text))
        except ValueError as exc:
            raise ConfigError(f"--target: {exc}") from exc
    if hardware and host_port is None:
        raise ConfigError(
            f"rig kind {rig_kind!r} drives hardware: --target HOST:PORT of the "
            "real-time target is required (or 'target:' in the config file)"
        )

    udp = file_data.get("udp") or {}
    if not isinstance(udp, dict):
        raise ConfigError(f"{where}udp must be a mapping")
    bad_udp = sorted(
        set(udp)
        - {"step_timeout_s", "max_consecutive_losses", "safe_stop_timeout_s", "handshake_timeout_s"}
    )
    if bad_udp:
        raise ConfigError(f"{where}udp: unknown field(s) {bad_udp}")
    rig_config = file_data.get("rig_config") or {}
    if not isinstance(rig_config, dict):
        raise ConfigError(f"{where}rig_config must be a mapping")
    hb = file_data.get("heartbeat_s")
    if hb is not None and not (isinstance(hb, int | float) and hb > 0):
        raise ConfigError(f"{where}heartbeat_s must be a number of seconds > 0")
    rt = _realtime(file_data.get("realtime"), where, realtime, realtime_priority, realtime_cpu)
    dd = pick(data_dir, "data_dir")
    return AgentConfig(
        server=str(server_url).rstrip("/"),
        token=str(tok),
        rig_kind=str(rig_kind),
        name=str(agent_name),
        data_dir=Path(dd) if dd else default_data_dir(str(agent_name)),
        limits=lim,
        target=host_port,
        paced=pick(paced, "paced"),
        udp=dict(udp),
        rig_config=dict(rig_config),
        heartbeat_s=float(hb) if hb is not None else None,
        realtime=rt,
    )


def _realtime(
    from_file: Any, where: str, mode: str | None, priority: int | None, cpu: int | None
) -> RealtimeSettings | None:
    """`realtime:` of the file, with --realtime / --realtime-priority / --realtime-cpu over it."""
    try:
        rt = parse_realtime(from_file, where)
        if mode is not None:
            base = {"mode": mode} if rt is None else {**rt.to_dict(), "mode": mode}
            rt = parse_realtime(base, "--realtime: ")
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if rt is None:
        if priority is not None or cpu is not None:
            raise ConfigError("--realtime-priority / --realtime-cpu need --realtime")
        return None
    try:
        return RealtimeSettings(
            mode=rt.mode,
            priority=rt.priority if priority is None else priority,
            cpu=rt.cpu if cpu is None else cpu,
        )
    except ValueError as exc:
        raise ConfigError(f"--realtime: {exc}") from exc
