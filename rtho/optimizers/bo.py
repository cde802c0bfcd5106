"""Bayesian optimisation with Gaussian processes and constrained expected improvement.

Everything runs in normalised coordinates [0, 1]^d. Two scikit-learn GaussianProcessRegressors
(Matern 5/2 with one length scale per variable (ARD) x a constant, + a WhiteKernel for test
noise, `normalize_y=True`) model

- the objective (all finite objectives, feasible or not: an infeasible test still measured it;
  the sentinels of failed tests are left out);
- the constraint g (only once an infeasible design was seen): g = `violation` (the relative
  excess over the drift limit, > 0) for infeasible designs and g = 0 for feasible ones. An
  Evaluation carries no margin for feasible designs, so this hinge is what the data support; it
  is continuous across the boundary, which keeps the GP's length scales sensible (a constant
  negative stand-in for feasible designs made a jump there and the fit collapse). The
  probability of feasibility is P(g(x) <= `feasibility_margin`), default 1e-3 = 0.1 % over the
  limit (ours); the best design is still chosen by the measured feasibility (Deb's rules).

The acquisition is EI(x) x P(feasible | x), constrained expected improvement (Schonlau, Welch and
Jones 1998; Gardner et al. 2014) over the best feasible objective; while no feasible design is
known it is P(feasible | x) alone. It is maximised over `n_candidates` uniform random points (d is
1-2 here, so a dense set is cheap) and the best three are polished with L-BFGS-B. A batch of
`batch_size` > 1 is built by the kriging believer (Ginsbourger et al. 2010): each chosen point is
added with its predicted mean before the next is chosen, the hyperparameters kept.

The initial design is a seeded Latin hypercube (scipy.stats.qmc) of `n_initial` points (default
2d + 2: 4 for one variable, 6 for two; ours), asked as one batch; `initial_points` replace its
first points (a model-informed start, e.g. from an OPT-SIM optimum).

Stop rules, checked after each `tell()`:

- `max_evaluations` (default 40, ours): that many designs were told;
- `ei_below_tolerance`: for `patience` (default 2) consecutive proposals, the maximum
  acquisition is below `ei_tolerance` x |best feasible objective| (default 1e-4, ours: the seed
  notes a flat optimum, and on case 1 a tolerance of 1e-3 stopped 0.2 % above the optimum that
  1e-4 reached in 18 tests) or the proposal lies within `x_tolerance` (default 1e-3 of the
  range in every coordinate, ours) of a design already tested (re-testing it would add nothing
  but noise; this also ends the boundary-hugging that constrained EI shows when the optimum
  sits on the constraint).

The state holds every observation, the pending proposal, the counters and the RNG state; the GPs
are refitted from the observations with a `random_state` derived from the seed and the number of
observations, so a JSON round-trip continues identically.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import minimize
from scipy.stats import norm, qmc
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Kernel, Matern, WhiteKernel

from rtho.optimizers.base import (
    Evaluation,
    Optimizer,
    denormalise,
    finite_or_none,
    rng_state_from_json,
    rng_state_to_json,
)
from rtho.optimizers.pso import check_initial_points

# rtho.objectives scores a failed test (non-finite metrics) with finite sentinels, objective 1e30
# and violation 1e6 per record; values beyond these thresholds are kept out of the GPs (ours), a
# sentinel would otherwise swamp the normalised targets.
SENTINEL_OBJECTIVE = 1e20
SENTINEL_VIOLATION = 1e5


class BOSettings(BaseModel):
    """Settings of the constrained Bayesian optimiser (all defaults are ours)."""

    model_config = ConfigDict(extra="forbid")
    n_initial: int | None = Field(default=None, ge=1, le=1000)  # None -> 2 d + 2
    batch_size: int = Field(default=1, ge=1, le=100)
    max_evaluations: int = Field(default=40, ge=1, le=100_000)
    ei_tolerance: float = Field(default=1e-4, ge=0.0)
    patience: int = Field(default=2, ge=1, le=100)
    n_candidates: int = Field(default=2048, ge=16, le=1_000_000)
    x_tolerance: float = Field(default=1e-3, ge=0.0, le=1.0)
    feasibility_margin: float = Field(default=1e-3, gt=0.0, le=1.0)
    initial_points: list[dict[str, float]] | None = None


def make_kernel(dim: int) -> Kernel:
    """Constant x Matern 5/2 (ARD) + white noise, on normalised inputs and normalised outputs."""
    return ConstantKernel(1.0, (1e-3, 1e3)) * Matern(
        length_scale=np.full(dim, 0.3), length_scale_bounds=(1e-2, 1e2), nu=2.5
    ) + WhiteKernel(noise_level=1e-6, noise_level_bounds=(1e-10, 1e-1))


def fit_gp(x: np.ndarray, y: np.ndarray, random_state: int) -> GaussianProcessRegressor:
    """Fit a GP with hyperparameters by maximum likelihood (deterministic for a random_state)."""
    gp = GaussianProcessRegressor(
        kernel=make_kernel(x.shape[1]),
        normalize_y=True,
        n_restarts_optimizer=1,  # ours: one random restart besides the start
        random_state=random_state,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(x, y)
    return gp


def refit_fixed(
    gp: GaussianProcessRegressor, x: np.ndarray, y: np.ndarray
) -> GaussianProcessRegressor:
    """Refit on new data keeping the fitted hyperparameters (kriging believer)."""
    out = GaussianProcessRegressor(kernel=gp.kernel_, normalize_y=True, optimizer=None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        out.fit(x, y)
    return out


def expected_improvement(mu: np.ndarray, sigma: np.ndarray, best: float) -> np.ndarray:
    """EI for minimisation below `best`."""
    sigma = np.maximum(sigma, 1e-12)
    z = (best - mu) / sigma
    return (best - mu) * norm.cdf(z) + sigma * norm.pdf(z)


class BayesianOptimizer(Optimizer):
    """GP Bayesian optimisation with constrained EI, batches by kriging believer."""

    name = "bo"
    settings_model: ClassVar[type[BOSettings]] = BOSettings

    def __init__(
        self,
        bounds: dict[str, tuple[float, float]],
        settings: dict[str, Any],
        seed: int,
        name: str | None = None,
    ) -> None:
        cfg = BOSettings.model_validate(settings)
        super().__init__(bounds, cfg.model_dump(), seed)
        self.cfg = cfg
        self.dim = len(self.bounds)
        self.rng = np.random.Generator(np.random.PCG64(self.seed))
        starts = check_initial_points(cfg.initial_points, self.bounds, "initial_points")
        n_init = cfg.n_initial if cfg.n_initial is not None else 2 * self.dim + 2
        if len(starts) > cfg.max_evaluations:
            raise ValueError(
                f"initial_points: {len(starts)} points exceed max_evaluations {cfg.max_evaluations}"
            )
        n_init = min(max(n_init, len(starts)), cfg.max_evaluations)
        design = qmc.LatinHypercube(d=self.dim, rng=self.rng).random(n_init)
        if starts:
            design[: len(starts)] = np.asarray(starts, dtype=float)
        self.pending: list[list[float]] = design.tolist()
        self.x_obs: list[list[float]] = []
        self.evaluations: list[Evaluation] = []
        self.low_count = 0
        self.last_acquisition: float | None = None

    # -- ask / tell -------------------------------------------------------------------------

    def ask(self) -> list[dict[str, float]]:
        """The pending batch (the initial design first), denormalised; idempotent until tell."""
        if self.done:
            return []
        return [denormalise(row, self.bounds) for row in self.pending]

    def tell(self, evaluations: list[Evaluation]) -> None:
        """Store the observations, then propose the next batch and apply the stop rules."""
        if len(evaluations) != len(self.pending):
            raise ValueError(
                f"tell: expected {len(self.pending)} evaluations, got {len(evaluations)}"
            )
        self.x_obs.extend(self.pending)
        self.evaluations.extend(evaluations)
        self._record(evaluations)
        self.iteration += 1
        self.pending = []
        remaining = self.cfg.max_evaluations - self.n_told
        if remaining <= 0:
            self.stop_reason = "max_evaluations"
            return
        points, acq, scale = self._propose(min(self.cfg.batch_size, remaining))
        self.last_acquisition = acq
        gap = self._nearest_distance(points[0])
        if (scale is not None and acq < self.cfg.ei_tolerance * scale) or (
            gap < self.cfg.x_tolerance
        ):
            self.low_count += 1
        else:
            self.low_count = 0
        if self.low_count >= self.cfg.patience:
            self.stop_reason = "ei_below_tolerance"
            return
        self.pending = points

    # -- acquisition --------------------------------------------------------------------------

    def _nearest_distance(self, z: list[float]) -> float:
        """Largest-coordinate distance from `z` to the nearest observation (normalised)."""
        if not self.x_obs:
            return math.inf
        diff = np.abs(np.asarray(self.x_obs, dtype=float) - np.asarray(z, dtype=float))
        return float(diff.max(axis=1).min())

    def _gp_seed(self, k: int) -> int:
        return int((self.seed * 1_000_003 + 7919 * self.n_told + k) % 2**32)

    def _propose(self, batch: int) -> tuple[list[list[float]], float, float | None]:
        """Next batch, max acquisition of its first point, and the stop-rule scale (or None)."""
        x = np.asarray(self.x_obs, dtype=float)
        obj = np.array([ev.objective for ev in self.evaluations], dtype=float)
        feas = np.array(
            [ev.feasible and math.isfinite(ev.objective) for ev in self.evaluations], dtype=bool
        )
        finite = np.isfinite(obj) & (np.abs(obj) < SENTINEL_OBJECTIVE)
        if finite.sum() < 2:
            pts = self.rng.random((batch, self.dim))
            return pts.tolist(), math.inf, None
        x_f, y_f = x[finite], obj[finite]
        gp_f = fit_gp(x_f, y_f, self._gp_seed(0))

        gp_g: GaussianProcessRegressor | None = None
        x_g = y_g = None
        if not feas.all():
            viol = np.array([ev.violation for ev in self.evaluations], dtype=float)
            bad = ~feas
            vbad = viol[bad]
            usable = np.isfinite(vbad) & (vbad > 0) & (vbad < SENTINEL_VIOLATION)
            vbad = np.where(usable, vbad, np.nan)
            # Infeasible without a usable violation (failed test): twice the worst seen.
            fill = 2.0 * np.nanmax(vbad) if usable.any() else 1.0
            vbad = np.where(np.isnan(vbad), fill, vbad)
            g = np.zeros(len(x))
            g[bad] = vbad
            x_g, y_g = x, g
            gp_g = fit_gp(x_g, y_g, self._gp_seed(1))

        best = float(obj[feas].min()) if feas.any() else None
        scale: float | None = None
        if best is not None:
            scale = abs(best) if best != 0.0 else float(np.std(y_f)) or 1.0

        points: list[list[float]] = []
        first_acq = math.inf
        for k in range(batch):

            def acquisition(z: np.ndarray, gp_f=gp_f, gp_g=gp_g, best=best) -> np.ndarray:
                z = np.atleast_2d(z)
                pof = np.ones(len(z))
                if gp_g is not None:
                    mu_g, sd_g = gp_g.predict(z, return_std=True)
                    margin = self.cfg.feasibility_margin
                    pof = norm.cdf((margin - mu_g) / np.maximum(sd_g, 1e-12))
                if best is None:
                    return pof
                mu, sd = gp_f.predict(z, return_std=True)
                return expected_improvement(mu, sd, best) * pof

            z_best, a_best = self._maximise(acquisition)
            if k == 0:
                first_acq = a_best
            points.append(z_best.tolist())
            if k + 1 < batch:
                # Kriging believer: pretend the prediction was observed, keep hyperparameters.
                z2 = z_best[None, :]
                mu_new = gp_f.predict(z2)
                x_f = np.vstack([x_f, z2])
                y_f = np.append(y_f, mu_new)
                gp_f = refit_fixed(gp_f, x_f, y_f)
                believed_feasible = True
                if gp_g is not None and x_g is not None and y_g is not None:
                    mu_g_new = gp_g.predict(z2)
                    believed_feasible = bool(mu_g_new[0] <= self.cfg.feasibility_margin)
                    x_g = np.vstack([x_g, z2])
                    y_g = np.append(y_g, mu_g_new)
                    gp_g = refit_fixed(gp_g, x_g, y_g)
                if believed_feasible:
                    best = float(mu_new[0]) if best is None else min(best, float(mu_new[0]))
        return points, float(first_acq), scale

    def _maximise(self, acquisition: Any) -> tuple[np.ndarray, float]:
        """Dense random candidates, then L-BFGS-B from the three best."""
        cand = self.rng.random((self.cfg.n_candidates, self.dim))
        values = acquisition(cand)
        order = np.argsort(-values, kind="stable")
        z_best, a_best = cand[order[0]].copy(), float(values[order[0]])
        for i in order[:3]:
            res = minimize(
                lambda z: -float(acquisition(z)[0]),
                cand[i],
                method="L-BFGS-B",
                bounds=[(0.0, 1.0)] * self.dim,
            )
            if np.all(np.isfinite(res.x)) and -float(res.fun) > a_best:
                z_best, a_best = np.clip(res.x, 0.0, 1.0), -float(res.fun)
        return z_best, a_best

    # -- state --------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        state = self._base_state()
        state.update(
            {
                "observations": [
                    {"x": list(xo), "evaluation": ev.to_dict()}
                    for xo, ev in zip(self.x_obs, self.evaluations, strict=True)
                ],
                "pending": [list(p) for p in self.pending],
                "low_count": self.low_count,
                "last_acquisition": None
                if self.last_acquisition is None
                else finite_or_none(self.last_acquisition),
                "rng_state": rng_state_to_json(self.rng.bit_generator.state),
            }
        )
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._load_base_state(state)
        self.x_obs = [[float(v) for v in o["x"]] for o in state["observations"]]
        self.evaluations = [Evaluation.from_dict(o["evaluation"]) for o in state["observations"]]
        self.pending = [[float(v) for v in p] for p in state["pending"]]
        self.low_count = int(state["low_count"])
        la = state.get("last_acquisition")
        self.last_acquisition = None if la is None else float(la)
        self.rng.bit_generator.state = rng_state_from_json(state["rng_state"])
