"""`rtho rt-check`: is this PC fit to run the agent's paced loop in real time at a given rate?

It reads what the kernel says and then measures:

- the preemption model: /sys/kernel/realtime (1 on PREEMPT_RT), `uname -v` (PREEMPT_RT,
  PREEMPT_DYNAMIC, PREEMPT), /sys/kernel/debug/sched/preempt (the dynamic mode in effect, when
  debugfs is mounted), else `preempt=` on /proc/cmdline or the build's default in
  /proc/config.gz (which also says CONFIG_PREEMPT_RT);
- isolated CPUs: /sys/devices/system/cpu/isolated (isolcpus=) and .../nohz_full;
- the CPU frequency governor (.../cpu*/cpufreq/scaling_governor) and SMT (.../smt/active);
- RT throttling: /proc/sys/kernel/sched_rt_runtime_us (-1: off);
- the permissions for SCHED_FIFO (a trial on this thread) and for mlockall (RLIMIT_MEMLOCK,
  CAP_IPC_LOCK), as `rtho agent --realtime` needs them (`rig_agent.realtime`);
- a paced loop at --rate for --seconds (30) with one small numpy step per tick, run the way
  `rtho agent --realtime=best-effort` runs it (`rtho.rths.pacing`): p50 / p99 / p99.9 / max
  lateness and the steps later than 0.5 ms and 1 ms.

Ready means: a PREEMPT_RT kernel, an isolated CPU for the loop, RT throttling off, SCHED_FIFO and
mlockall permitted, and no measured step later than half a period (ours: the other half is the
step's own work). Exit status 0 ready, 1 not ready (every reason printed), 2 bad input.
"""

from __future__ import annotations

import gzip
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click
import numpy as np

from rig_agent.realtime import RealtimeSettings, fifo_problem, memlock_problem, realtime_thread
from rtho.rths.pacing import Pacing, run_paced
from rtho.rths.tracking import timing_stats

EXIT_READY, EXIT_NOT_READY = 0, 1
LATE_FRACTION = 0.5  # ours: a step may start at most half a period late


def read_text(root: Path, path: str) -> str | None:
    """The stripped text of root/path, or None when it is absent or unreadable."""
    try:
        p = root / path.lstrip("/")
        if p.suffix == ".gz":
            return gzip.decompress(p.read_bytes()).decode(errors="replace")
        return p.read_text(errors="replace").strip()
    except OSError:
        return None


def parse_cpu_list(text: str | None) -> list[int]:
    """A kernel CPU list ("0-2,5", "" for none) as sorted CPU numbers."""
    cpus: set[int] = set()
    for part in (text or "").replace("\n", ",").split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return sorted(cpus)


def dynamic_preempt_mode(
    debug_preempt: str | None, cmdline: str | None, kernel_config: str | None
) -> tuple[str | None, str]:
    """The PREEMPT_DYNAMIC mode in effect and where it was read: debugfs, `preempt=` on the
    kernel command line, else the build's default (CONFIG_PREEMPT_NONE / _VOLUNTARY / ...)."""
    if debug_preempt:  # "none voluntary (full) lazy": the parenthesised one is in effect
        chosen = [w.strip("()") for w in debug_preempt.split() if w.startswith("(")]
        if chosen:
            return chosen[0], "/sys/kernel/debug/sched/preempt"
    for word in (cmdline or "").split():
        if word.startswith("preempt="):
            return word.split("=", 1)[1], "preempt= on /proc/cmdline"
    config = set((kernel_config or "").splitlines())
    for mode in ("none", "voluntary", "lazy"):
        if f"CONFIG_PREEMPT_{mode.upper()}=y" in config:
            return mode, f"the build's default (CONFIG_PREEMPT_{mode.upper()}, /proc/config.gz)"
    if "CONFIG_PREEMPT=y" in config:
        return "full", "the build's default (CONFIG_PREEMPT, /proc/config.gz)"
    return None, "unknown (no debugfs, no preempt=, no /proc/config.gz)"


def preemption_model(
    realtime_flag: str | None,
    uname_version: str,
    debug_preempt: str | None,
    kernel_config: str | None,
    cmdline: str | None = None,
) -> dict[str, Any]:
    """The kernel's preemption model and whether it is PREEMPT_RT, with where that was read."""
    tokens = uname_version.split()
    dynamic_mode, mode_source = dynamic_preempt_mode(debug_preempt, cmdline, kernel_config)
    config_rt = kernel_config is not None and "CONFIG_PREEMPT_RT=y" in kernel_config.splitlines()
    if (realtime_flag or "").strip() == "1" or "PREEMPT_RT" in tokens or config_rt:
        model, source = "PREEMPT_RT", "/sys/kernel/realtime, uname -v or CONFIG_PREEMPT_RT"
    elif "PREEMPT_DYNAMIC" in tokens:
        model = f"PREEMPT_DYNAMIC, mode {dynamic_mode or 'unknown'}"
        source = f"uname -v; mode: {mode_source}"
    elif "PREEMPT" in tokens:
        model, source = "PREEMPT (full, not real-time)", "uname -v"
    else:
        model, source = "no forced preemption (server / voluntary)", "uname -v"
    return {"model": model, "preempt_rt": model == "PREEMPT_RT", "source": source}


def rt_throttling(runtime_us: str | None, period_us: str | None) -> dict[str, Any]:
    """RT throttling from sched_rt_runtime_us / sched_rt_period_us (-1 runtime: off)."""
    if runtime_us is None:
        return {"on": None, "detail": "unknown (/proc/sys/kernel/sched_rt_runtime_us unreadable)"}
    runtime = int(runtime_us)
    if runtime < 0:
        return {"on": False, "runtime_us": runtime, "detail": "off (sched_rt_runtime_us = -1)"}
    period = int(period_us) if period_us else 1_000_000
    return {
        "on": True,
        "runtime_us": runtime,
        "period_us": period,
        "detail": f"on: real-time tasks get at most {runtime} of every {period} µs",
    }


def governors(root: Path) -> dict[int, str]:
    """scaling_governor per CPU (empty when cpufreq is not exposed, e.g. in a virtual machine)."""
    out: dict[int, str] = {}
    for p in sorted((root / "sys/devices/system/cpu").glob("cpu[0-9]*/cpufreq/scaling_governor")):
        text = read_text(root, str(p.relative_to(root)))
        if text:
            out[int(p.parent.parent.name[3:])] = text
    return out


@dataclass
class Findings:
    """What rt-check found: facts, reasons it is not ready, and warnings."""

    facts: dict[str, Any] = field(default_factory=dict)
    reasons: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ready(self) -> bool:
        """True when nothing stands against real-time use at the rate checked."""
        return not self.reasons


def inspect_system(
    root: Path = Path("/"),
    uname_version: str | None = None,
    loop_cpu: int | None = None,
    permission_checks: tuple[Callable[[], str | None], ...] | None = None,
) -> Findings:
    """Everything rt-check reads from the kernel (under `root`, for tests) and the permissions."""
    f = Findings()
    version = uname_version if uname_version is not None else os.uname().version
    pre = preemption_model(
        read_text(root, "sys/kernel/realtime"),
        version,
        read_text(root, "sys/kernel/debug/sched/preempt"),
        read_text(root, "proc/config.gz"),
        read_text(root, "proc/cmdline"),
    )
    f.facts["kernel"] = {"uname_v": version, **pre}
    if not pre["preempt_rt"]:
        f.reasons.append(
            f"kernel is not PREEMPT_RT ({pre['model']}): a non-preemptible kernel section "
            "can delay the loop by milliseconds"
        )
    isolated = parse_cpu_list(read_text(root, "sys/devices/system/cpu/isolated"))
    nohz = parse_cpu_list(read_text(root, "sys/devices/system/cpu/nohz_full"))
    cpu = loop_cpu if loop_cpu is not None else max(os.sched_getaffinity(0))
    f.facts["cpus"] = {"loop_cpu": cpu, "isolated": isolated, "nohz_full": nohz}
    if not isolated and not nohz:
        f.reasons.append("no isolated CPU (boot with isolcpus=/nohz_full= and pin the loop there)")
    elif cpu not in set(isolated) | set(nohz):
        f.reasons.append(f"the loop CPU {cpu} is not isolated (isolated: {isolated or nohz})")
    gov = governors(root)
    f.facts["governor"] = gov or "not exposed (no cpufreq)"
    slow = sorted({g for g in gov.values() if g != "performance"})
    if slow:
        f.warnings.append(f"CPU frequency governor {', '.join(slow)}: prefer 'performance'")
    smt_active = read_text(root, "sys/devices/system/cpu/smt/active")
    f.facts["smt"] = {
        "active": smt_active == "1" if smt_active is not None else None,
        "control": read_text(root, "sys/devices/system/cpu/smt/control"),
    }
    if smt_active == "1":
        f.warnings.append("SMT is on: the loop CPU's sibling shares its core")
    throttle = rt_throttling(
        read_text(root, "proc/sys/kernel/sched_rt_runtime_us"),
        read_text(root, "proc/sys/kernel/sched_rt_period_us"),
    )
    f.facts["rt_throttling"] = throttle
    if throttle["on"]:
        f.reasons.append(
            f"RT throttling is {throttle['detail']} (echo -1 > /proc/sys/kernel/sched_rt_runtime_us)"
        )
    checks = permission_checks or (
        lambda: fifo_problem(RealtimeSettings().priority),
        memlock_problem,
    )
    problems = [p for p in (c() for c in checks) if p]
    f.facts["permissions"] = {"ok": not problems, "problems": problems}
    f.reasons.extend(problems)
    return f


def measure_loop(rate_hz: int, seconds: float, realtime: bool) -> dict[str, Any]:
    """A paced loop with one small numpy step per tick; its lateness figures."""
    dt = 1.0 / rate_hz
    n = max(1, round(seconds * rate_hz))
    rng = np.random.default_rng(0)
    a = rng.standard_normal((6, 6)) * 0.1
    x = np.ones(6)

    def advance(k0: int, k1: int) -> int:
        np.dot(a, x, out=x)  # the kind of work a step does: a small state update
        x[0] += 1.0
        return 0

    settings = RealtimeSettings(mode="best-effort")
    pacing = Pacing(environment=(lambda: realtime_thread(settings)) if realtime else None)
    run = run_paced(advance, n, dt, n, None, None, pacing)
    t = timing_stats(run.lateness_s, run.done, dt, run.done * dt, True)
    keys = ("steps", "p50_lateness_s", "p99_lateness_s", "p999_lateness_s", "max_lateness_s")
    return {
        **{k: t[k] for k in keys},
        "late_over_500us": t["late_over_500us"],
        "late_over_1ms": t["late_over_1ms"],
        "overruns": t["overruns"],
        "realtime": run.realtime,
    }


def judge_loop(f: Findings, loop: dict[str, Any], rate_hz: int) -> None:
    """Add a reason when a step started more than half a period late."""
    limit = LATE_FRACTION / rate_hz
    if loop["max_lateness_s"] > limit:
        f.reasons.append(
            f"the paced loop at {rate_hz} Hz started a step {1e3 * loop['max_lateness_s']:.2f} ms "
            f"late (limit {1e6 * limit:.0f} µs, half a period): {loop['late_over_500us']} steps "
            f"> 0.5 ms, {loop['late_over_1ms']} > 1 ms in {loop['steps']} steps"
        )


def _us(seconds: float) -> str:
    return f"{1e6 * seconds:.1f} µs"


def render(f: Findings, rate_hz: int) -> str:
    """The human-readable report."""
    k, c, t = f.facts["kernel"], f.facts["cpus"], f.facts["rt_throttling"]
    lines = [
        f"kernel preemption: {k['model']}  (uname -v: {k['uname_v']}; {k['source']})",
        f"isolated CPUs: {c['isolated'] or 'none'}; nohz_full: {c['nohz_full'] or 'none'}; "
        f"loop CPU {c['loop_cpu']}",
        f"CPU governor: {f.facts['governor']}",
        f"SMT: {f.facts['smt']}",
        f"RT throttling: {t['detail']}",
        "permissions: "
        + ("SCHED_FIFO and mlockall permitted" if f.facts["permissions"]["ok"] else "missing"),
    ]
    loop = f.facts.get("loop")
    if loop:
        applied = loop["realtime"] or {"realtime": "off"}
        lines.append(
            f"paced loop {loop['steps']} steps at {rate_hz} Hz ({applied}): p50 "
            f"{_us(loop['p50_lateness_s'])}, p99 {_us(loop['p99_lateness_s'])}, p99.9 "
            f"{_us(loop['p999_lateness_s'])}, max {_us(loop['max_lateness_s'])}; "
            f"{loop['late_over_500us']} steps > 0.5 ms late, {loop['late_over_1ms']} > 1 ms"
        )
    lines += [f"warning: {w}" for w in f.warnings]
    if f.ready:
        lines.append(f"READY for a {rate_hz}-Hz paced loop")
    else:
        lines.append(f"NOT READY for a {rate_hz}-Hz paced loop, because:")
        lines += [f"  - {r}" for r in f.reasons]
    return "\n".join(lines)


@click.command("rt-check", context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "--rate",
    type=click.IntRange(min=1, max=100_000),
    default=1024,
    show_default=True,
    help="Loop rate the PC must hold, Hz.",
)
@click.option(
    "--seconds",
    type=click.FloatRange(min=0.0, min_open=True, max=3600.0),
    default=30.0,
    show_default=True,
    help="Duration of the measured paced loop, s.",
)
@click.option(
    "--realtime/--no-realtime",
    default=True,
    show_default=True,
    help="Run the measured loop as `rtho agent --realtime=best-effort` does.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the findings as JSON.")
def rt_check(rate: int, seconds: float, realtime: bool, as_json: bool) -> None:
    """Check whether this PC can run the agent's paced loop in real time at --rate.

    Reports the kernel's preemption model, isolated CPUs, CPU governor, SMT, RT throttling and
    the SCHED_FIFO / mlockall permissions, then runs a paced loop for --seconds and reports its
    lateness. Exit status 0: ready; 1: not ready (the reasons are printed); 2: bad input.
    """
    findings = inspect_system()
    loop = measure_loop(rate, seconds, realtime)
    findings.facts["loop"] = loop
    judge_loop(findings, loop, rate)
    if as_json:
        click.echo(
            json.dumps(
                {
                    "rate_hz": rate,
                    "ready": findings.ready,
                    "reasons": findings.reasons,
                    "warnings": findings.warnings,
                    **findings.facts,
                },
                indent=2,
            )
        )
    else:
        click.echo(render(findings, rate))
    sys.exit(EXIT_READY if findings.ready else EXIT_NOT_READY)
