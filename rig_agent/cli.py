"""`rtho agent`: run a rig agent next to a lab controller (click command).

    rtho agent --server http://rtho.lab:8000 --token $RTHO_TOKEN --rig sim-shake-table
    rtho agent --rig shake-table --target 192.168.10.20:25000 --config table-1.yaml
    rtho agent --rig shake-table --target 192.168.10.20:25000 --config table-1.yaml --realtime
    rtho agent --list-rigs            # or: rtho agent --rig

The agent registers with the server, then pulls one test at a time for its rig kind, runs it in
real time and uploads the measured response. Results are kept on disk (data dir / outbox) until
the server acknowledged them. Stop it with SIGTERM or Ctrl-C (the running test finishes and is
uploaded); a second Ctrl-C stops the running test now, with the rig ramped to rest.
"""

from __future__ import annotations

import logging
import sys

import click

from rig_agent.config import HARDWARE_KINDS, ConfigError, build_config

LIST = "__list__"

#: one line per rig kind for `--list-rigs` (hardware kinds are the UDP adapter's)
KIND_HELP: dict[str, str] = {
    "numerical": "numerical model of either case, no rig (fast; for numerical studies)",
    "sim-shake-table": "case 1: simulated shake table + two-story specimen (RTHS, in-process)",
    "sim-actuator-mr": "case 2: simulated hydraulic actuator + 200-kN MR damper (RTHS)",
    "shake-table": "case 1 on hardware: real-time target over UDP (--target, limits required)",
    "actuator-mr": "case 2 on hardware: real-time target over UDP (--target, limits required)",
}


def rig_kinds() -> dict[str, str]:
    """Available rig kinds with a one-line description (ours, then rtho.rths.rigs.RIG_KINDS)."""
    from rtho.rths.rigs import RIG_KINDS

    kinds = dict(KIND_HELP)
    for kind, registered in RIG_KINDS.items():  # simulated kinds added later show up too
        kinds.setdefault(kind, registered.description)
    return kinds


def print_rig_kinds() -> None:
    """Print the rig kinds, one line each (simulated kinds with their default limits)."""
    from rtho.rths.rigs import RIG_KINDS

    kinds = rig_kinds()
    width = max(len(k) for k in kinds)
    for kind, desc in kinds.items():
        registered = RIG_KINDS.get(kind) if kind != "numerical" else None
        lim = registered.limits if registered is not None else None
        extra = (
            f" [default limits ±{lim.stroke_m:g} m, {lim.velocity_m_s:g} m/s, ±{lim.force_n:g} N]"
            if lim is not None
            else ""
        )
        click.echo(f"{kind:<{width}}  {desc}{extra}")


@click.command(
    "agent", context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.option(
    "--server",
    metavar="URL",
    envvar="RTHO_SERVER",
    help="RTHO server, e.g. http://rtho.lab:8000 [env RTHO_SERVER].",
)
@click.option(
    "--token",
    metavar="TOKEN",
    envvar="RTHO_TOKEN",
    help="Agent token (`rtho token create --role agent`) [env RTHO_TOKEN].",
)
@click.option(
    "--rig",
    "rig",
    metavar="KIND",
    is_flag=False,
    flag_value=LIST,
    default=None,
    help="Rig kind this agent drives; `--rig` alone lists the kinds.",
)
@click.option("--list-rigs", is_flag=True, help="List the rig kinds, one line each, and exit.")
@click.option(
    "--name", metavar="NAME", help="Agent name shown on the dashboard [default: <host>-<rig kind>]."
)
@click.option(
    "--config",
    "config_file",
    metavar="FILE",
    type=click.Path(dir_okay=False),
    help="Rig config file (YAML/JSON): target, limits, UDP timing, data dir.",
)
@click.option(
    "--data-dir",
    metavar="DIR",
    type=click.Path(file_okay=False),
    help="Where the outbox lives [default: ~/.rtho/agents/<name>].",
)
@click.option(
    "--target",
    metavar="HOST:PORT",
    help="Real-time target of a hardware rig (dSPACE / Speedgoat / LabVIEW, UDP).",
)
@click.option(
    "--stroke",
    "stroke_m",
    type=float,
    metavar="M",
    help="Actuator stroke limit, ± m (overrides the config file).",
)
@click.option(
    "--velocity",
    "velocity_m_s",
    type=float,
    metavar="M/S",
    help="Actuator velocity limit, m/s (overrides the config file).",
)
@click.option(
    "--force",
    "force_n",
    type=float,
    metavar="N",
    help="Actuator force limit, ± N (overrides the config file).",
)
@click.option(
    "--paced/--unpaced",
    default=None,
    help="Pace the loop to the wall clock (real time) or run as fast as possible "
    "[default: paced for hardware kinds, else what the study asks for].",
)
@click.option(
    "--realtime",
    type=click.Choice(["on", "best-effort", "off"]),
    is_flag=False,
    flag_value="on",
    default=None,
    help="Paced tests: SCHED_FIFO for the loop thread, pinned to a CPU, memory locked, gc "
    "frozen; refuses to start where not permitted, unless --realtime=best-effort "
    "[default: the config's realtime:, else off].",
)
@click.option(
    "--realtime-priority",
    type=int,
    metavar="N",
    help="SCHED_FIFO priority of the loop thread (1-99) [default: 80].",
)
@click.option(
    "--realtime-cpu",
    type=click.IntRange(min=0),
    metavar="CPU",
    help="CPU the loop thread is pinned to [default: the last one].",
)
@click.option("--once", is_flag=True, help="Run one test, then exit.")
@click.option("--max-tests", type=click.IntRange(min=1), metavar="N", help="Exit after N tests.")
@click.option(
    "--exit-when-idle",
    type=click.FloatRange(min=0.0),
    metavar="SECONDS",
    help="Exit when no test could be claimed for SECONDS (and the outbox is empty).",
)
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
def agent(
    server: str | None,
    token: str | None,
    rig: str | None,
    list_rigs: bool,
    name: str | None,
    config_file: str | None,
    data_dir: str | None,
    target: str | None,
    stroke_m: float | None,
    velocity_m_s: float | None,
    force_n: float | None,
    paced: bool | None,
    realtime: str | None,
    realtime_priority: int | None,
    realtime_cpu: int | None,
    once: bool,
    max_tests: int | None,
    exit_when_idle: float | None,
    verbose: bool,
) -> None:
    """Run a rig agent: pull RTHS tests from the server, run them on this rig, upload results.

    Simulated kinds (numerical, sim-shake-table, sim-actuator-mr) run in this process. Hardware
    kinds (shake-table, actuator-mr) talk to the real-time target over UDP and refuse to start
    without --target and all three limits (stroke, velocity, force). SIGTERM or Ctrl-C finish
    the running test first; a second Ctrl-C stops it now, ramping the rig to rest.
    """
    if list_rigs or rig == LIST:
        print_rig_kinds()
        return
    from rig_agent.agent import Agent
    from rig_agent.logs import setup_logging

    try:
        cfg = build_config(
            server=server,
            token=token,
            rig=rig,
            name=name,
            config_file=config_file,
            data_dir=data_dir,
            target=target,
            paced=paced,
            limits={"stroke_m": stroke_m, "velocity_m_s": velocity_m_s, "force_n": force_n},
            known_kinds=tuple(rig_kinds()),
            realtime=realtime,
            realtime_priority=realtime_priority,
            realtime_cpu=realtime_cpu,
        )
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from exc
    ctx = setup_logging(cfg.name, logging.DEBUG if verbose else logging.INFO)
    log = logging.getLogger("rig_agent.cli")
    log.info(
        "agent %s starting: rig %s%s, server %s, data dir %s",
        cfg.name,
        cfg.rig_kind,
        f" at {cfg.target[0]}:{cfg.target[1]}" if cfg.target else "",
        cfg.server,
        cfg.data_dir,
    )
    if cfg.rig_kind in HARDWARE_KINDS and cfg.limits is not None:
        log.info(
            "hardware limits: stroke ±%g m, velocity %g m/s, force ±%g N",
            cfg.limits.stroke_m,
            cfg.limits.velocity_m_s,
            cfg.limits.force_n,
        )
    runner = Agent(
        cfg, max_tests=1 if once else max_tests, exit_when_idle_s=exit_when_idle, log_context=ctx
    )
    runner.install_signal_handlers()
    sys.exit(runner.run())


if __name__ == "__main__":
    agent()
