"""Real-time settings for the paced loop's thread: SCHED_FIFO, a pinned CPU and locked memory.

`rtho agent --realtime` (or `realtime:` in the agent's config) runs each paced test's loop with

- SCHED_FIFO at `priority` for the loop thread only (`sched_setscheduler(0, ...)` acts on the
  calling thread on Linux; the heartbeat thread is started before and keeps SCHED_OTHER, and
  uploads run after the loop, when the policy has been restored);
- that thread pinned to `cpu` (the last CPU the process may use by default);
- `mlockall(MCL_CURRENT | MCL_FUTURE)`, so no page of the process is paged out or faulted in
  during the test (undone with `munlockall` after it);
- the interpreter's switch interval lowered to 100 µs (`SWITCH_INTERVAL_S`), so the heartbeat
  thread cannot hold the GIL against a woken loop for the default 5 ms (it still can while the
  OS has descheduled it: a limit of one interpreter for loop and heartbeat);
- and, in `rtho.rths.pacing`, the garbage collector frozen and disabled and the buffers
  pre-faulted.

Where this is not permitted (no CAP_SYS_NICE for SCHED_FIFO: checked with a trial
`sched_setscheduler`; RLIMIT_MEMLOCK too small and no CAP_IPC_LOCK) the agent refuses to start
and says why; `--realtime=best-effort` runs anyway with whatever could be applied, and each test's
`timing.realtime` says what was.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import resource
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rtho.rths.pacing import Pacing

MODES = ("off", "on", "best-effort")
DEFAULT_PRIORITY = 80  # ours, as issue 22 measured: above the kernel's threaded IRQs (50)
MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on x86, arm and most Linux architectures
CAP_IPC_LOCK = 14  # <linux/capability.h>: lock memory beyond RLIMIT_MEMLOCK
#: ours: a locked agent process needs about its resident size (≈ 270 MiB, bench/memory) and more
#: for what it maps while locked; below this RLIMIT_MEMLOCK refuses mlockall
MIN_MEMLOCK_BYTES = 1 << 30
#: ours: the interpreter's thread switch interval while the loop runs (default 5 ms). The loop
#: thread shares the GIL with the heartbeat thread; a smaller interval bounds how long a waiting
#: loop thread can be kept from the GIL by a running heartbeat to about this, not 5 ms.
SWITCH_INTERVAL_S = 100e-6

log = logging.getLogger("rig_agent.realtime")


class RealtimeRefused(RuntimeError):
    """Real-time settings that this process is not permitted to apply; the message says why."""


@dataclass(frozen=True)
class RealtimeSettings:
    """`mode` on (refuse when not permitted) or best-effort; SCHED_FIFO priority; CPU (None: last)."""

    mode: str = "on"
    priority: int = DEFAULT_PRIORITY
    cpu: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES[1:]:
            raise ValueError(f"realtime.mode must be 'on' or 'best-effort', got {self.mode!r}")
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        if not (isinstance(self.priority, int) and lo <= self.priority <= hi):
            raise ValueError(
                f"realtime.priority must be an integer {lo}..{hi}, got {self.priority!r}"
            )
        if self.cpu is not None and not (isinstance(self.cpu, int) and self.cpu >= 0):
            raise ValueError(f"realtime.cpu must be a CPU number >= 0, got {self.cpu!r}")

    @property
    def strict(self) -> bool:
        """True when a missing permission refuses instead of running without it."""
        return self.mode == "on"

    def loop_cpu(self) -> int:
        """The CPU the loop thread is pinned to: `cpu`, else the last one this process may use."""
        allowed = os.sched_getaffinity(0)
        cpu = max(allowed) if self.cpu is None else self.cpu
        if cpu not in allowed:
            raise RealtimeRefused(
                f"realtime.cpu: CPU {cpu} is not one this process may run on {sorted(allowed)}"
            )
        return cpu

    def to_dict(self) -> dict[str, Any]:
        """The settings as given (for the agent's capabilities)."""
        return {"mode": self.mode, "priority": self.priority, "cpu": self.cpu}


def parse_realtime(raw: Any, where: str = "") -> RealtimeSettings | None:
    """`realtime:` of a config file or `--realtime`: false/off, true/on, best-effort, or a
    mapping {mode, priority, cpu}; None means off."""
    if raw is None or raw is False or raw == "off":
        return None
    if raw is True:
        return RealtimeSettings()
    if isinstance(raw, str):
        if raw not in MODES:
            raise ValueError(f"{where}realtime must be one of {', '.join(MODES)}, got {raw!r}")
        return RealtimeSettings(mode=raw)
    if not isinstance(raw, dict):
        raise ValueError(f"{where}realtime must be on, best-effort, off or a mapping")
    unknown = sorted(set(raw) - {"mode", "priority", "cpu"})
    if unknown:
        raise ValueError(f"{where}realtime: unknown field(s) {unknown}; known: mode, priority, cpu")
    mode = raw.get("mode", "on")
    if mode in (False, "off"):
        return None
    try:
        return RealtimeSettings(
            mode="on" if mode is True else mode,
            priority=raw.get("priority", DEFAULT_PRIORITY),
            cpu=raw.get("cpu"),
        )
    except ValueError as exc:
        raise ValueError(f"{where}{exc}") from exc


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def effective_capabilities(status_text: str | None = None) -> int:
    """The CapEff mask of this process (from /proc/self/status, or the given text); 0 if absent."""
    text = status_text if status_text is not None else Path("/proc/self/status").read_text()
    for line in text.splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def fifo_problem(priority: int) -> str | None:
    """Why SCHED_FIFO at `priority` is not permitted (a trial on this thread), or None."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return (
            f"SCHED_FIFO priority {priority} is not permitted (needs CAP_SYS_NICE, e.g. "
            "`setcap cap_sys_nice+ep` on the Python binary, or an rtprio limit in "
            "/etc/security/limits.conf)"
        )
    except OSError as exc:
        return f"SCHED_FIFO priority {priority} failed: {exc.strerror or exc}"
    os.sched_setscheduler(0, before[0], before[1])
    return None


def memlock_problem(capabilities: int | None = None) -> str | None:
    """Why mlockall would be refused (RLIMIT_MEMLOCK too small, no CAP_IPC_LOCK), or None."""
    caps = effective_capabilities() if capabilities is None else capabilities
    if caps >> CAP_IPC_LOCK & 1:
        return None
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft == resource.RLIM_INFINITY or soft >= MIN_MEMLOCK_BYTES:
        return None
    return (
        f"mlockall is not permitted: RLIMIT_MEMLOCK is {soft // 1024} KiB (needs unlimited or "
        f">= {MIN_MEMLOCK_BYTES >> 20} MiB, e.g. `memlock unlimited` in "
        "/etc/security/limits.conf or LimitMEMLOCK=infinity in the systemd unit) and the "
        "process lacks CAP_IPC_LOCK"
    )


def problems(settings: RealtimeSettings) -> list[str]:
    """Every reason these settings cannot be applied here (empty: all permitted)."""
    found = [fifo_problem(settings.priority), memlock_problem()]
    try:
        settings.loop_cpu()
    except RealtimeRefused as exc:
        found.append(str(exc))
    return [p for p in found if p]


def check(settings: RealtimeSettings) -> list[str]:
    """Refuse (RealtimeRefused) when not permitted in strict mode; best-effort returns the
    problems it will run with."""
    found = problems(settings)
    if found and settings.strict:
        raise RealtimeRefused(
            "--realtime refused: "
            + "; ".join(found)
            + ". Fix the permissions, or run with --realtime=best-effort to test without them."
        )
    return found


@contextlib.contextmanager
def realtime_thread(settings: RealtimeSettings) -> Iterator[dict[str, Any]]:
    """Apply the settings to the calling thread for the `with` block; restore them after.

    Yields what was applied: {mode, priority, cpu, sched_fifo, mlockall, not_applied: [...]}.
    In strict mode a step that fails raises RealtimeRefused (nothing stays applied).
    """
    libc = _libc()
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    affinity = os.sched_getaffinity(0)
    switch = sys.getswitchinterval()
    applied: dict[str, Any] = {
        "mode": settings.mode,
        "priority": settings.priority,
        "cpu": None,
        "sched_fifo": False,
        "mlockall": False,
        "not_applied": [],
    }

    def failed(what: str) -> None:
        if settings.strict:
            raise RealtimeRefused(f"--realtime: {what}")
        applied["not_applied"].append(what)
        log.warning("realtime (best-effort): %s", what)

    try:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        try:
            cpu = settings.loop_cpu()
            os.sched_setaffinity(0, {cpu})
            applied["cpu"] = cpu
        except (RealtimeRefused, OSError) as exc:
            failed(f"pinning to a CPU failed: {exc}")
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            applied["mlockall"] = True
        else:
            failed(f"mlockall failed: {os.strerror(ctypes.get_errno())}")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            applied["sched_fifo"] = True
        except OSError as exc:
            failed(f"SCHED_FIFO priority {settings.priority} failed: {exc.strerror or exc}")
        yield applied
    finally:
        sys.setswitchinterval(switch)
        if applied["sched_fifo"]:
            os.sched_setscheduler(0, policy, param)
        if applied["mlockall"]:
            libc.munlockall()
        if applied["cpu"] is not None:
            os.sched_setaffinity(0, affinity)


def pacing_for(settings: RealtimeSettings | None) -> Pacing:
    """The loop's Pacing: the real-time thread settings around it when `settings` is given."""
    if settings is None:
        return Pacing()
    return Pacing(environment=lambda: realtime_thread(settings))
