"""`python -m rig_agent.sim_target` as a child process for the UDP adapter's tests."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager


@contextmanager
def sim_target(
    kind: str = "sim-shake-table",
    drop: str = "",
    host: str = "127.0.0.1",
    port: int = 0,
    wrap: Sequence[str] = (),
) -> Iterator[int]:
    """Start the sim target (inside `wrap`, e.g. `ip netns exec NAME`); yield its UDP port."""
    cmd = [*wrap, sys.executable, "-m", "rig_agent.sim_target", "--host", host, "--port", str(port)]
    cmd += ["--kind", kind] + (["--drop", drop] if drop else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = proc.stdout.readline()
        assert line.startswith("RTHO sim target listening on"), (line, proc.stderr.read())
        yield int(line.rsplit(":", 1)[1])
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
