"""A real network path for the UDP adapter's tests: a network namespace behind a veth pair.

`NetPath` creates a namespace named uniquely per test run (`rtho-<pid>-<random>`), a veth pair
whose one end stays in this namespace and whose other end goes into the new one, and a /30 of
198.18.0.0/15 (RFC 2544's benchmarking range, never routed) between them: this end .1, the
namespace's end .2. Nothing outside the two ends is addressed. Impairments are applied inside the
namespace only: `tc ... netem` (delay, jitter, loss) on its end of the veth, and a blackhole route
that drops the namespace's replies to this end (what a cut link does to the measurements).
Everything is deleted on exit, also after a failure. `unavailable()` and `netem_unavailable()`
give the reason to skip where namespaces or netem are not permitted or not built into the kernel.
"""

from __future__ import annotations

import os
import random
import secrets
import shutil
import subprocess
from collections.abc import Sequence
from typing import Any

IP = shutil.which("ip")
TC = shutil.which("tc")


def _run(args: Sequence[str], check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=30, check=check)


def unavailable() -> str | None:
    """Why network namespaces cannot be used here (None: they can)."""
    if IP is None:
        return "iproute2's `ip` is not installed (apt-get install -y iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root (CAP_NET_ADMIN and CAP_SYS_ADMIN)"
    probe = f"rtho-probe-{os.getpid()}-{secrets.token_hex(3)}"
    made = _run([IP, "netns", "add", probe], check=False)
    if made.returncode != 0:
        return f"`ip netns add` is not permitted here: {made.stderr.strip()}"
    _run([IP, "netns", "del", probe], check=False)
    return None


def netem_unavailable() -> str | None:
    """Why `tc qdisc ... netem` cannot be used here (None: it can)."""
    why = unavailable()
    if why:
        return why
    if TC is None:
        return "iproute2's `tc` is not installed (apt-get install -y iproute2)"
    with NetPath() as path:
        done = path.ns_run([TC, "qdisc", "add", "dev", path.ns_if, "root", "netem", "delay", "1ms"])
        if done.returncode != 0:
            return f"the kernel has no netem qdisc (CONFIG_NET_SCH_NETEM): {done.stderr.strip()}"
    return None


class NetPath:
    """A namespace behind a veth pair (see the module docstring); use as a context manager."""

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.name = f"rtho-{os.getpid()}-{tag}"
        self.host_if, self.ns_if = f"rh{tag}", f"rn{tag}"  # interface names: at most 15 chars
        net = random.Random().randrange(0, 1 << 15) * 4  # a /30 inside 198.18.0.0/15
        base = (198 << 24) | (18 << 16) | net
        self.host_ip = ".".join(str((base + 1) >> s & 255) for s in (24, 16, 8, 0))
        self.ns_ip = ".".join(str((base + 2) >> s & 255) for s in (24, 16, 8, 0))
        self._made: list[str] = []

    def __enter__(self) -> NetPath:
        assert IP is not None
        try:
            _run([IP, "netns", "add", self.name])
            self._made.append("netns")
            _run([IP, "link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if])
            self._made.append("link")
            _run([IP, "link", "set", self.ns_if, "netns", self.name])
            _run([IP, "addr", "add", f"{self.host_ip}/30", "dev", self.host_if])
            _run([IP, "link", "set", self.host_if, "up"])
            for args in (
                ["addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if],
                ["link", "set", self.ns_if, "up"],
                ["link", "set", "lo", "up"],
            ):
                self.ns_run([IP, *args], check=True)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Delete the veth pair (both ends) and the namespace; safe to call twice."""
        if "link" in self._made:
            _run([IP or "ip", "link", "del", self.host_if], check=False)
        if "netns" in self._made:
            _run([IP or "ip", "netns", "del", self.name], check=False)
        self._made.clear()

    def ns_cmd(self, args: Sequence[str]) -> list[str]:
        """`args` run inside the namespace."""
        return [IP or "ip", "netns", "exec", self.name, *args]

    def ns_run(self, args: Sequence[str], check: bool = False) -> subprocess.CompletedProcess[str]:
        """Run `args` inside the namespace and wait."""
        return _run(self.ns_cmd(args), check=check)

    def popen(self, args: Sequence[str], **kwargs: Any) -> subprocess.Popen[str]:
        """Start `args` inside the namespace."""
        return subprocess.Popen(self.ns_cmd(args), text=True, **kwargs)

    def netem(self, *spec: str) -> None:
        """Shape what the namespace sends (the target's replies): `netem <spec>`."""
        self.ns_run(
            [TC or "tc", "qdisc", "replace", "dev", self.ns_if, "root", "netem", *spec], True
        )

    def cut_replies(self, cut: bool) -> None:
        """Drop (True) or pass again (False) every packet the namespace sends to this end."""
        verb = "add" if cut else "del"
        self.ns_run([IP or "ip", "route", verb, "blackhole", f"{self.host_ip}/32"], True)
