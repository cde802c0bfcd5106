"""The Rig protocol: the one seam between the real-time loop and a physical or simulated rig.

Simulated rigs (in-process plants) and hardware adapters (for example the UDP adapter in
`rig_agent.hardware`) implement the same small protocol and pass the same contract tests
(`tests/unit/test_rig_contract.py`). Like bluesky's capability protocols, each method has one job:

- `prepare(setup)` readies the rig for one test (rate, seed, what the specimen is).
- `exchange(command)` sends one command sample and returns this step's measurement vector. It is
  called exactly once per loop step; the loop never sends a command beyond `limits`.
- `safe_stop(last_command)` brings the actuator or table to rest along a bounded ramp; it must be
  safe to call at any time, also after an error, and more than once.
- `close()` releases resources.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ActuatorLimits:
    """Hard limits of the actuator or table: stroke m, velocity m/s, force N (all > 0)."""

    stroke_m: float
    velocity_m_s: float
    force_n: float

    def __post_init__(self) -> None:
        for name in ("stroke_m", "velocity_m_s", "force_n"):
            value = getattr(self, name)
            if not (value > 0.0 and np.isfinite(value)):
                raise ValueError(f"limits.{name} must be a finite number > 0, got {value!r}")


@dataclass
class RigSetup:
    """What a rig needs to know before a test."""

    case: str
    rate_hz: int
    n_steps: int
    seed: int
    params: dict[str, float] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Rig(Protocol):
    """A physical or simulated rig driven one step at a time."""

    kind: str
    limits: ActuatorLimits
    command_names: tuple[str, ...]
    measurement_names: tuple[str, ...]

    def prepare(self, setup: RigSetup) -> None: ...

    def exchange(self, command: np.ndarray) -> np.ndarray: ...

    def safe_stop(self, last_command: np.ndarray) -> None: ...

    def close(self) -> None: ...
