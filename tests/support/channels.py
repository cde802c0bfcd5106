"""Damaged copies of measured channels, for the validity tests."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rtho.channels import Channels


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
