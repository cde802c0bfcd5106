"""Channels for the tests: a job-shaped numerical test the verdict accepts, and damaged copies."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rtho.channels import Channels
from rtho.ground_motions import resampled_length


def edited(
    ch: Channels, change: Callable[[dict[str, np.ndarray]], None], dt: float | None = None
) -> Channels:
    """A copy of `ch` whose arrays (name -> writable copy) `change` edits in place; `dt` too."""
    data = {k: np.array(v) for k, v in ch.data.items()}
    change(data)
    out = Channels(dt=ch.dt if dt is None else dt)
    for name, values in data.items():
        out.add(name, values, ch.units.get(name, ""))
    return out


def fake_channels(job: Any, seed: int = 0) -> Channels:
    """Deterministic channels of a numerical case-1 test whose peaks depend on the design (for
    queue tests): every channel the verdict asks for, the job's record length at its rate."""
    get = job.get if isinstance(job, dict) else lambda key: getattr(job, key)
    record = get("record")
    rget = record.get if isinstance(record, dict) else lambda key: getattr(record, key)
    rate = int(get("rate_hz"))
    n_record = rget("n_samples") if isinstance(record, dict) else len(record.acceleration)
    n = resampled_length(int(n_record), float(rget("dt")), rate)
    value = float(sum(get("params").values()))
    t = np.arange(n) / rate
    wave = np.sin(2 * np.pi * t) * np.exp(-0.05 * t)
    ch = Channels(dt=1.0 / rate)
    ch.add("t", t, "s")
    ch.add("ground_acc", wave, "m/s^2")
    ch.add("acc_base", wave * (1.0 + value / 100.0), "m/s^2")
    ch.add("acc_floor1", wave * (2.0 + ((value - 50.0) / 50.0) ** 2), "m/s^2")
    ch.add("acc_floor2", wave * 2.5, "m/s^2")
    ch.add("disp_base", wave * 0.001 * (1 + seed % 3), "m")
    ch.add("disp_floor1", wave * 0.0011, "m")
    ch.add("disp_floor2", wave * 0.0012, "m")
    ch.add("interface_force", wave * 10.0, "N")
    return ch
