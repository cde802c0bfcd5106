"""CMA-ES via the `cmaes` library (CyberAgent; the sampler Optuna uses), for comparison with PSO.

The search runs in normalised coordinates [0, 1]^d with the library's box bounds (it resamples
candidates outside the box). One generation is `population_size` candidates (default: the
library's 4 + floor(3 ln d), Hansen's default). Constraints: CMA-ES is rank-based, so each
generation is ranked by Deb's rules before it is told: feasible designs keep their objective,
infeasible ones get (worst feasible objective of the generation, or 0) + 1 + violation, which puts
every infeasible design behind every feasible one and orders infeasible designs by violation.

Stop rules, checked after each `tell()`: `max_evaluations` (default 200, ours; the next generation
would exceed it), optional `max_iterations`, and the library's own `should_stop()` (tolfun, tolx,
divergence, no-effect axis/coordinate, covariance condition number), reason "cma_should_stop".

State round-trip: the library's CMA object is not JSON-serialisable, so the state stores every
told generation (normalised candidates and the values told) plus the pending batch; loading
rebuilds CMA with the same seed and replays the asks and tells, which reproduces its internal
state and RNG (numpy RandomState) exactly, so the continuation is identical.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from cmaes import CMA
from pydantic import BaseModel, ConfigDict, Field

from rtho.optimizers.base import Evaluation, Optimizer, denormalise
from rtho.optimizers.pso import check_initial_points

# Penalty base for designs that are infeasible or have no finite objective (ours).
NONFINITE_VIOLATION = 1e12


class CMAESSettings(BaseModel):
    """Settings of CMA-ES (defaults are ours unless noted)."""

    model_config = ConfigDict(extra="forbid")
    population_size: int | None = Field(default=None, ge=2, le=10_000)  # None: 4 + 3 ln d
    # Initial step size, normalised: about a third of the range (Hansen's tutorial: sigma0 ~
    # 0.3 of the interval when the optimum can be anywhere in it).
    sigma0: float = Field(default=0.3, gt=0.0, le=1.0)
    initial_mean: dict[str, float] | None = None  # default: the centre of the bounds
    max_evaluations: int = Field(default=200, ge=1, le=1_000_000)
    max_iterations: int | None = Field(default=None, ge=1)


def ranked_values(evaluations: list[Evaluation]) -> list[float]:
    """Scalar values whose order is Deb's order within one generation."""
    ok = [ev.feasible and math.isfinite(ev.objective) for ev in evaluations]
    feasible_obj = [ev.objective for ev, good in zip(evaluations, ok, strict=True) if good]
    base = max(feasible_obj) if feasible_obj else 0.0
    out: list[float] = []
    for ev, good in zip(evaluations, ok, strict=True):
        if good:
            out.append(float(ev.objective))
        else:
            v = ev.violation if math.isfinite(ev.violation) else NONFINITE_VIOLATION
            out.append(float(base + 1.0 + max(v, 0.0)))
    return out


class CMAES(Optimizer):
    """CMA-ES (cmaes.CMA) with Deb-ranked generations and replayable state."""

    name = "cmaes"
    settings_model: ClassVar[type[CMAESSettings]] = CMAESSettings

    def __init__(
        self,
        bounds: dict[str, tuple[float, float]],
        settings: dict[str, Any],
        seed: int,
        name: str | None = None,
    ) -> None:
        cfg = CMAESSettings.model_validate(settings)
        super().__init__(bounds, cfg.model_dump(), seed)
        self.cfg = cfg
        self.dim = len(self.bounds)
        if cfg.initial_mean is not None:
            mean = check_initial_points([cfg.initial_mean], self.bounds, "initial_mean")[0]
        else:
            mean = [0.5] * self.dim
        self.mean0 = np.asarray(mean, dtype=float)
        self.cma = self._new_cma()
        self.generations: list[dict[str, Any]] = []
        self.pending: list[list[float]] | None = None

    def _new_cma(self) -> CMA:
        return CMA(
            mean=self.mean0.copy(),
            sigma=self.cfg.sigma0,
            bounds=np.array([[0.0, 1.0]] * self.dim),
            seed=self.seed,
            population_size=self.cfg.population_size,
        )

    @property
    def population_size(self) -> int:
        """Candidates per generation."""
        return int(self.cma.population_size)

    def _sample(self) -> list[list[float]]:
        return [self.cma.ask().tolist() for _ in range(self.population_size)]

    def ask(self) -> list[dict[str, float]]:
        """One generation (idempotent until tell)."""
        if self.done:
            return []
        if self.pending is None:
            self.pending = self._sample()
        return [denormalise(row, self.bounds) for row in self.pending]

    def tell(self, evaluations: list[Evaluation]) -> None:
        """Rank the generation by Deb's rules, tell CMA, apply the stop rules."""
        if self.pending is None:
            raise ValueError("tell: no batch was asked")
        if len(evaluations) != len(self.pending):
            raise ValueError(
                f"tell: expected {len(self.pending)} evaluations, got {len(evaluations)}"
            )
        values = ranked_values(evaluations)
        self.cma.tell(
            [(np.asarray(x, dtype=float), v) for x, v in zip(self.pending, values, strict=True)]
        )
        self.generations.append({"x": self.pending, "values": values})
        self.pending = None
        self._record(evaluations)
        self.iteration += 1
        cfg = self.cfg
        if self.n_told + self.population_size > cfg.max_evaluations:
            self.stop_reason = "max_evaluations"
        elif cfg.max_iterations is not None and self.iteration >= cfg.max_iterations:
            self.stop_reason = "max_iterations"
        elif self.cma.should_stop():
            self.stop_reason = "cma_should_stop"

    def state_dict(self) -> dict[str, Any]:
        state = self._base_state()
        state["generations"] = [
            {"x": [list(r) for r in g["x"]], "values": list(g["values"])} for g in self.generations
        ]
        state["pending"] = None if self.pending is None else [list(r) for r in self.pending]
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Rebuild CMA and replay the told generations (see the module docstring)."""
        self._load_base_state(state)
        self.cma = self._new_cma()
        self.generations = []
        for g in state["generations"]:
            self._sample()  # advance the library's RNG exactly as the original asks did
            xs = [[float(v) for v in r] for r in g["x"]]
            values = [float(v) for v in g["values"]]
            self.cma.tell([(np.asarray(x), v) for x, v in zip(xs, values, strict=True)])
            self.generations.append({"x": xs, "values": values})
        pending = state.get("pending")
        if pending is None:
            self.pending = None
        else:
            self.pending = self._sample()
            stored = [[float(v) for v in r] for r in pending]
            if self.pending != stored:
                raise ValueError("cmaes state: replay did not reproduce the pending batch")
