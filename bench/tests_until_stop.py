"""Tests spent until each optimizer stops by its own rule, and whether its answer is within 1 %.

Run `python -m bench.tests_until_stop [--quick]` from the repository root. For case 1
(two-story, LA02 stand-in at 10 %) and case 2 (five-story-mr, LA02 stand-in at 20 %), every
method runs a whole study through `rtho.campaign.run_campaign` once per seed until its own stop
rule fires; the count of tests it spent and its best design are recorded. The optimum is the best
feasible point of a dense grid of the numerical model's objective (400 values of c_b for case 1;
for case 2 a 20 x 20 grid of (eta, log omega_f) refined around its three best separate points,
see `GRID`); an answer is "within 1 %" as defined below.

Methods (settings are in `METHODS` / `BO_SETTINGS` and written to the JSON):

- `pso`: the seed study's PSO (5 particles, w = 1, c1 = c2 = 2, at most 50 iterations) with its
  documented stall rule (`rtho.optimizers.pso`: best improved by < 0.1 % for 10 iterations);
- `spso2011`: the same swarm and stall rule with the SPSO-2011 constants;
- `bo`: GP Bayesian optimisation (`rtho.optimizers.bo`) with the settings in `BO_SETTINGS`;
- `bo_seeded`: the same, with `initial_points` = the numerical (OPT-SIM) optimum of the grid.

`--verification K:R` gives every study the spec's verification phase: after its stop rule it
re-tests its K best designs R times and answers with the lowest mean (`rtho.verification`); the
K x R tests count in its tests spent.

Evaluation (`--mode`, default "rths", the mode whose figures the README reports): "rths" runs
every test of every study as a simulated RTHS test, the same request as `rtho simulate --mode
rths` and `rtho optimize` (`rtho.rths.loop.run_test`, mode rths, rig sim-shake-table for case 1
and sim-actuator-mr for case 2, the spec's RTHS options plus `perturb_plant` (RTHS_OPTIONS: the
rig varies from test to test, as a lab's does; why, in its comment), sensor noise and plant
perturbations from the per-test seed); the optimizers see only these measurements and stop by
their own rules, BO with its `noise_aware` rules and seeded BO with `local_start`
(BO_RTHS_SETTINGS, BO_SEEDED_RTHS_SETTINGS).
"numerical" runs every test on the OPT-SIM models (case 1: `rtho.numerical`, the exact linear
model; case 2: `run_test` in numerical mode, the ideal transfer system with the MR damper).
"auto" picks rths when `rtho.rths.loop.run_test` exists.

What "within 1 %" compares, in both modes: the design a study reports as its best (ranked by its
own measurements, so in rths mode by simulated RTHS) is re-scored on the numerical model with the
spec's record and scale; it counts when it is feasible there and its numerical peak acceleration
is at most 1 % above the optimum of the numerical dense grid. So in rths mode the figure shows
whether testing on the rig leads to the model's optimum, and the RTHS-vs-numerical error of the
plant (case 2 under clipped-optimal control: −5 … +12 % over the design space) enters only through the design the
study picked; the study's own measured objective is kept as `measured_objective`. Seeded BO
starts at the numerical grid optimum (the OPT-SIM answer).

In rths mode the answer is also judged against the objective the study measured: the RTHS
objective of a design is the mean of `RTHS_REPEATS` simulated RTHS tests (seeds 0 … R-1 for every
design), and the answer's is compared with the best feasible design of the same dense grid under
the same mean (`reference_optimum_<case>_rths.json`). That is "the optimum of the same
objective"; the two differ where the plant differs from the model. One test per design would not
do: a test scatters about as much as the tolerance, so the grid's minimum would be a lucky draw
that re-testing the very same design misses; `repeatability` (20 single tests of the RTHS grid's
best design, in `rths_optimum`) measures that scatter.

Issue 21's figures under simulated RTHS (rths mode): "within 2 % of RTHS best known" counts the
answers whose RTHS_REPEATS-test mean is at most 2 % above the best-known RTHS mean
(`WITHIN_RTHS`, targets in `TARGETS_RTHS`), and "interval covers mean" the answers whose
reported 95 % interval (`Optimizer.answer()`: the Student-t interval of the design's repeats, or
for BO the GP's posterior mean +- 1.96 latent sd) contains that design's RTHS_REPEATS-test mean
(target `TARGET_COVERS` of 20). The best-known RTHS mean is, with `--rths-reference grid`
(default), the lowest mean of the dense RTHS grid and of every answer; the grid costs about
15,000 tests for case 2, so `--rths-reference answers` takes the lowest mean of every answer of
every method and seed of the run instead (each answer's mean is measured anyway). That is a
weaker reference (a best known, not a grid optimum): the JSON says which was used
(`rths_reference`, `rths_reference_note`) and "of RTHS grid opt." is then not judged.

Cheap but honest: processed records are cached; a numerical test is evaluated once per design
(the model is deterministic); a simulated RTHS test is reused only for the same design, record and
per-test seed (its noise comes from that seed), which in practice never repeats inside a study; a
cached evaluation still counts as a test. Seeds run in `--workers` processes (default 2). The grid
optimum is stored in `bench/results/reference_optimum_<case>_numerical.json` under a fingerprint
of the study and of the model sources, so it is recomputed only when the model changes
(`--refresh-reference` forces it).

Writes `bench/results/tests_until_stop.json` and prints a markdown table: median tests and their
spread (min / IQR / max) over the seeds, and how many seeds ended within 1 %.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import multiprocessing as mp
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rtho.campaign import PlannedTest, run_campaign
from rtho.evaluator import LocalEvaluator
from rtho.ground_motions import GroundMotion, process
from rtho.objectives import channel_metrics, score_candidate
from rtho.optimizers.base import Evaluation, better
from rtho.spec import CASES, StudySpec

REPO = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).resolve().parent / "results"
RATE_HZ = 1024  # seed study loop rate (spec default)
WITHIN = 0.01  # "within 1 % of the optimum" (the brief's criterion)
#: issue 21's criterion for case 2 under simulated RTHS: the answer's RTHS_REPEATS-test mean
#: within 2 % of the best-known RTHS mean (a test scatters by 1.4-2.2 %, see RTHS_OPTIONS)
WITHIN_RTHS = 0.02
#: issue 21's coverage target: the answer's 95 % interval covers its design's mean in 18 of 20
TARGET_COVERS = 18
#: grid per case: `points` values per variable (bounds included; evenly spaced, or evenly in the
#: logarithm for the variables in `log`, as BO searches them), then a `refine` x `refine` grid
#: spanning +-1 coarse step around each of the `starts` best coarse points that lie at least two
#: coarse steps apart (0: no refinement). Case 1 is the brief's 400 values. Case 2 is 20 x 20
#: with omega_f (0.5-15 rad/s) log-spaced, refined by 9 x 9 around its 3 best separate points
#: (ours, for the time budget): its valley is long and nearly flat under RTHS, so one refinement
#: followed the wrong end of it (0.382 m/s^2, against 0.3766 near (0.91, 3.10) on a 31 x 31 grid
#: of the valley), and a linear omega_f grid steps by 25 % near the optimum. Use `--case2-grid 60
#: --case2-refine 0` for a plain 60 x 60 grid.
GRID: dict[str, dict[str, Any]] = {
    "two-story": {"points": 400, "refine": 0, "log": [], "starts": 1},
    "five-story-mr": {"points": 20, "refine": 9, "log": ["omega_f"], "starts": 3},
}
#: targets (median tests until stop; seeded BO in brackets) from the brief; never loosened
TARGETS = {
    "two-story": {"bo": 8, "bo_seeded": 5},
    "five-story-mr": {"bo": 20, "bo_seeded": 12},
}
TARGET_WITHIN = 19  # of 20 seeds
#: issue 21's targets under simulated RTHS (median tests until stop, with >= TARGET_WITHIN of 20
#: answers whose RTHS_REPEATS-test mean is within WITHIN_RTHS of the best-known RTHS mean)
TARGETS_RTHS = {"five-story-mr": {"bo": 25, "bo_seeded": 18}}

#: BO settings per case (ours, tuned for this bench; every value explicit so that a change of the
#: optimizer's defaults does not change the bench). Case 1: EI below 0.3 % of the best objective
#: once (patience 1) is enough for the 1 % target on its flat optimum. Case 2: its optimum is a
#: narrow, rugged, diagonal valley in (eta, omega_f). The global phase uses the case-1 rule and
#: hands over to the trust-region phase (`rtho.optimizers.bo`), whose EI tolerance is 0.03 % so
#: that the trust-region rule (shrink to 1.25 % of the range) ends the study: a global-only rule
#: (0.1 %, patience 2) stopped 1-37 % above the optimum in 9-11 of 20 seeds. omega_f (0.5-15
#: rad/s, a factor 30) is searched on a log scale, the rule for a positive frequency spanning
#: more than a decade. Case 2's valley is a kink (floor 2's peak crosses floor 5's), so its BO
#: is composite: one GP per DOF peak (numerically 27 tests, 18/20 within 1 %; one GP 37, 17/20).
#: Case 1 keeps one GP (composite: 6 tests but 18/20; one GP 7, 20/20). The other local-phase
#: values are the optimizer's defaults, written out.
#: Both cases: the GP noise is capped at 1e-2 of the normalised variance (default).
#: The optimizer's regret-bound rules stay off: on case 2 (numerical, 20 seeds) regret_tolerance
#: 0.05 with local_regret_tolerance 0.01 (beta 2) gave 24.5 tests but 14/20 within 1 %
#: (bench/results/tests_until_stop_numerical_case2_regret.json): the global bound kept seed 1 out
#: of the wrong basin, but the local GPs' bound is overconfident on the rugged valley floor and
#: stopped five seeds 1-26 % above the optimum, two of them after 8 tests.
_BO_COMMON: dict[str, Any] = {
    "ei_tolerance": 3e-3,
    "patience": 1,
    "x_tolerance": 1e-3,
    "max_evaluations": 40,
    "noise_level_max": 1e-2,
    "local_length": 0.1,
    "local_min_length": 0.0125,
    "local_failures": 2,
    "local_expand": 2.0,
}
BO_SETTINGS: dict[str, dict[str, Any]] = {
    "two-story": {**_BO_COMMON, "n_initial": 4, "local_ei_tolerance": None},
    "five-story-mr": {
        **_BO_COMMON,
        "n_initial": 6,
        "local_ei_tolerance": 3e-4,
        "log_variables": ["omega_f"],
        "composite": True,
    },
}
#: rths mode: a test scatters (see RTHS_OPTIONS), so BO uses its noise-aware rules (EI on the
#: objective's own posterior, the lowest posterior mean as incumbent and as the reported design)
#: and knows the scatter (`noise_sd`: the relative sd of 20 tests of the model's optimum, measured
#: before the studies as a lab measures its rig's repeatability; `noise_sd`)
#: The regret-bound rules (case 2's BO_SETTINGS) are off in rths mode: with a test's scatter
#: the bound cannot fall below 2 x regret_beta x the latent sd at the incumbent (about 1-2 % of
#: the objective at case 2's 2.2 % scatter), so tolerances chosen on noise-free tests would
#: never fire there; the rths figures are those of the EI and trust-region rules.
BO_RTHS_SETTINGS: dict[str, Any] = {
    "noise_aware": True,
    "regret_tolerance": None,
    "local_regret_tolerance": None,
}
#: rths mode, seeded BO on case 2: the tests go to the model's error around the model's answer
#: (the optimizer's `local_start`: the OPT-SIM optimum and 2 d = 4 more points in the trust region
#: around it, then the trust-region phase), not to a global search the model has already done;
#: local EI tolerance 1e-3 and a trust region ending at 2.5 % of the range (ours; 0.0125: 17.5
#: tests, 8/10 within 1 % of the RTHS grid; 0.025: 16.5, 9/10). Case 1 keeps the plain seeded
#: rules: its model is the rig's within 0.3 % (the seed optimum re-tested), and a local start
#: there spent 6.5 tests (3-10) for 19/20 within 1 % of the RTHS grid; the model's answer
#: gives 20/20 in 2 (2-8).
BO_SEEDED_RTHS_SETTINGS: dict[str, dict[str, Any]] = {
    "two-story": {},
    "five-story-mr": {
        "local_start": True,
        "n_initial": 5,
        "local_ei_tolerance": 1e-3,
        "x_tolerance": 1e-3,
        "local_min_length": 0.025,
    },
}
#: seeded BO (overrides on top of BO_SETTINGS; initial_points is added per run): the OPT-SIM
#: optimum is the one initial point, and a proposal within 3 % of the range of a tested design
#: counts as low (re-testing so close adds nothing but noise in RTHS; ours): it ends the global
#: phase and halves the trust region; the local EI tolerance is the global one (the start is
#: the model's optimum, the tests are spent on the model's error)
BO_SEEDED_SETTINGS: dict[str, dict[str, Any]] = {
    "two-story": {"n_initial": 1, "ei_tolerance": 3e-3, "patience": 1, "x_tolerance": 0.03},
    "five-story-mr": {
        "n_initial": 1,
        "ei_tolerance": 3e-3,
        "patience": 1,
        "x_tolerance": 0.03,
        "local_ei_tolerance": None,
    },
}
METHODS = ("pso", "spso2011", "bo", "bo_seeded")

#: model sources whose text goes into the reference fingerprint
MODEL_SOURCES = (
    "rtho/numerical.py",
    "rtho/structures.py",
    "rtho/lti.py",
    "rtho/objectives.py",
    "rtho/ground_motions.py",
    "rtho/catalog.py",
    "rtho/mr_damper.py",
    "rtho/control_laws.py",
    "rtho/rths/loop.py",
    "rtho/rths/plants.py",
    "rtho/rths/rigs.py",
    "rtho/rths/stability.py",
    "rtho/rths/compensation.py",
    "rtho/rths/identification.py",
)


#: rths mode: every simulated RTHS test also perturbs the plant (`perturb_plant`: actuator or
#: table parameters drawn from the RTHS benchmark's relative 1-sigma, from the per-test seed), as
#: a lab's rig differs slightly from test to test. Without it a simulated test is deterministic
#: (sensor noise rarely changes a result: case 2, median sd over 11 designs 0.12 %), and
#: case 2 is not a smooth function of the design: the clipped-optimal law and the actuator
#: close a relay loop that limit-cycles at about 28 Hz (+-25 kN), and the peak acceleration
#: takes that cycle's phase at the peak instant, a +-2 % jitter from one design to the next that
#: the actuator's RK4 substep changes point by point (1/8192 s: by 1.3 %, at most 2.9 %). With the
#: perturbation a test scatters (case 2 sd 1.4 %, case 1 0.7 %) around a mean that is smooth in
#: the design (its jitter along 11 designs, 0.36 %, is what 16 tests' standard errors give,
#: 0.39 %; 1.47 % without) and moves by 0.5 % (standard error 0.16 %) at a 1/8192-s substep, a
#: small bias of the default substep under the 1 % tolerance. `python -m bench.rths_scatter`.
RTHS_OPTIONS: dict[str, Any] = {"perturb_plant": True}
#: `--verification K:R`: every study re-tests its K best designs R times after its stop rule and
#: answers with the lowest mean (`rtho.verification`; those tests count); None: no such phase
VERIFICATION: dict[str, int] | None = None


def rths_available() -> bool:
    """Does `rtho.rths.loop.run_test` exist (the simulated RTHS test)?"""
    try:
        from rtho.rths.loop import run_test  # noqa: F401
    except ImportError:
        return False
    return True


def base_spec(
    case: str,
    mode: str,
    optimizer: str = "grid",
    seed: int = 0,
    settings: dict[str, Any] | None = None,
) -> StudySpec:
    """The bench's study of a case: the case's default record and scale, drift limit, bounds.

    rths mode adds `RTHS_OPTIONS` (the lab's test-to-test variation) to the spec's defaults.
    """
    return StudySpec.model_validate(
        {
            "name": f"bench {case} {optimizer} seed {seed}",
            "case": case,
            "mode": mode,
            "rate_hz": RATE_HZ,
            "optimizer": {"name": optimizer, "seed": seed, "settings": settings or {}},
            "options": RTHS_OPTIONS if mode == "rths" else {},
            "verification": VERIFICATION if optimizer != "grid" else None,
        }
    )


#: the metrics a study is scored on: the objective, the constraint and the per-DOF peaks (the
#: components of the objective that the composite BO models)
KEPT_METRICS = ("peak_abs_acc", "peak_drift", "peak_abs_acc_per_dof")


class Evaluator:
    """`evaluate(PlannedTest) -> metrics` for a case and mode, with record and numerical caches."""

    def __init__(self, case: str, mode: str) -> None:
        self.case = case
        self.mode = mode
        self.local = LocalEvaluator(base_spec(case, mode))
        self.records = self.local.records
        self.processed: dict[tuple[str, float], np.ndarray] = {}
        self.cache: dict[tuple[Any, ...], dict[str, Any]] = {}
        self.n_runs = 0  # tests actually simulated (cache misses)

    def _record(self, record_id: str) -> GroundMotion:
        return self.local.record(record_id)

    def _key(self, task: PlannedTest) -> tuple[Any, ...]:
        return (task.record_id, task.scale, *sorted(task.params.items()))

    def __call__(self, task: PlannedTest) -> dict[str, Any]:
        # numerical: deterministic, one run per design and record; rths: the plant and sensor
        # noise come from the per-test seed, so a result is reused only for the same seed
        key = self._key(task) if self.mode == "numerical" else (*self._key(task), task.seed)
        if key not in self.cache:
            self.cache[key] = self._run(task)
        return self.cache[key]

    def _run(self, task: PlannedTest) -> dict[str, Any]:
        self.n_runs += 1
        if self.case == "two-story" and self.mode == "numerical":
            from rtho.numerical import simulate_linear_case
            from rtho.structures import two_story

            pkey = (task.record_id, task.scale)
            if pkey not in self.processed:
                self.processed[pkey] = process(self._record(task.record_id), task.scale, RATE_HZ)
            ch = simulate_linear_case(two_story(task.params["cb"]), self.processed[pkey], RATE_HZ)
            m = channel_metrics(ch)
            return {k: m[k] for k in KEPT_METRICS}
        # the same request as `rtho simulate` / `rtho optimize` (rtho.evaluator.LocalEvaluator)
        result = self.local.run(task)
        m = result.metrics or {}
        if result.status != "completed":
            return {"peak_abs_acc": math.nan, "peak_drift": math.nan, "status": result.status}
        return {k: m[k] for k in KEPT_METRICS}


# --- per-process state (set before the worker pool forks) ---------------------------------------

_EVALUATORS: dict[tuple[str, str], Evaluator] = {}
_OPTIMA: dict[str, dict[str, Any]] = {}
_RTHS_OPTIMA: dict[str, dict[str, Any]] = {}  # rths mode: the dense grid of the measured objective


def _evaluator(case: str, mode: str) -> Evaluator:
    if (case, mode) not in _EVALUATORS:
        _EVALUATORS[(case, mode)] = Evaluator(case, mode)
    return _EVALUATORS[(case, mode)]


#: rths mode, "the same objective": a simulated RTHS test scatters from seed to seed (see
#: RTHS_OPTIONS; case 2 about 1.3 % as a standard deviation, see `repeatability`), more than the
#: 1 % tolerance, so one test per design makes the grid's minimum a lucky draw that re-testing
#: the same design misses. A design's RTHS
#: objective is therefore the mean test: the metrics averaged over RTHS_REPEATS tests with seeds
#: 0 … RTHS_REPEATS - 1, the same seeds for every design (common random numbers), for the grid
#: and for the answers alike (ours).
RTHS_REPEATS = 32  # standard error about 0.25 % at the case-2 scatter


def mean_metrics(tests: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The kept metrics averaged over repeated tests of one design (NaN when any test failed)."""
    out: dict[str, Any] = {}
    for k in KEPT_METRICS:
        values = [m.get(k, math.nan) for m in tests]
        shape = next((v for v in values if isinstance(v, dict)), None)
        if shape is not None:  # per-DOF metrics; a failed test's are NaN
            out[k] = {
                d: float(np.mean([v[d] if isinstance(v, dict) else math.nan for v in values]))
                for d in shape
            }
        else:
            out[k] = float(np.mean(values))
    return out


def design_metrics(case: str, mode: str, params: dict[str, float]) -> dict[str, Any]:
    """A design's metrics: one numerical test, or the mean of RTHS_REPEATS RTHS tests."""
    spec = base_spec(case, mode)
    assert spec.records is not None
    ref = spec.records[0]
    ev = _evaluator(case, mode)
    seeds = range(RTHS_REPEATS) if mode == "rths" else range(1)
    tests = [ev(PlannedTest(0, 0, 0, params, ref.id, float(ref.scale), s)) for s in seeds]
    return tests[0] if mode == "numerical" else mean_metrics(tests)


def check(case: str, params: dict[str, float], mode: str = "numerical") -> Evaluation:
    """A design scored in `mode`: what "within 1 %" is judged on.

    "numerical": the OPT-SIM model; "rths": the mean of RTHS_REPEATS simulated RTHS tests, the
    "same objective" figure.
    """
    spec = base_spec(case, mode)
    assert spec.constraint is not None
    m = design_metrics(case, mode, params)
    return score_candidate(dict(params), [m], spec.constraint.limit_m)


def repeatability(case: str, params: dict[str, float], n: int = 20) -> dict[str, Any]:
    """One design tested by simulated RTHS at seeds 0 … n-1: the scatter of a single test."""
    spec = base_spec(case, "rths")
    assert spec.records is not None and spec.constraint is not None
    ref = spec.records[0]
    ev = _evaluator(case, "rths")
    values = np.array(
        [
            score_candidate(
                dict(params),
                [ev(PlannedTest(0, 0, 0, params, ref.id, float(ref.scale), s))],
                spec.constraint.limit_m,
            ).objective
            for s in range(n)
        ]
    )
    mean = float(values.mean())
    return {
        "params": params,
        "n_tests": n,
        "mean": mean,
        "sd_pct": 100 * float(values.std(ddof=1)) / mean,
        "min": float(values.min()),
        "max": float(values.max()),
        # how often one test of this very design lands within 1 % of its own mean
        "single_within_1pct_of_mean": int(np.sum(np.abs(values / mean - 1.0) <= WITHIN)),
        # and within 1 % of its lowest test, the criterion a one-test-per-design grid implies
        "single_within_1pct_of_min": int(np.sum(values / values.min() - 1.0 <= WITHIN)),
    }


# --- the dense-grid optimum ---------------------------------------------------------------------


def _case_bounds(case: str) -> dict[str, tuple[float, float]]:
    return {k: (v.lower, v.upper) for k, v in CASES[case].variables.items()}


def _product(axes: dict[str, list[float]]) -> list[dict[str, float]]:
    designs: list[dict[str, float]] = [{}]
    for name, values in axes.items():
        designs = [{**d, name: float(v)} for d in designs for v in values]
    return designs


def _axis(case: str, name: str, lo: float, hi: float, n: int) -> list[float]:
    """n grid values from lo to hi: evenly spaced, or evenly in the log for GRID[case]["log"]."""
    if name in GRID[case]["log"]:
        return np.geomspace(lo, hi, n).tolist()
    return np.linspace(lo, hi, n).tolist()


def grid_designs(case: str) -> list[dict[str, float]]:
    """The coarse grid of a case: GRID[case]["points"] values per variable, bounds included."""
    n = GRID[case]["points"]
    return _product({k: _axis(case, k, lo, hi, n) for k, (lo, hi) in _case_bounds(case).items()})


def refine_designs(
    case: str, centre: dict[str, float], span_steps: float = 1.0
) -> list[dict[str, float]]:
    """A GRID[case]["refine"]^d grid spanning +-`span_steps` coarse steps around `centre`."""
    n, r = GRID[case]["points"], GRID[case]["refine"]
    axes = {}
    for k, (lo, hi) in _case_bounds(case).items():
        if k in GRID[case]["log"]:
            half = span_steps * math.log(hi / lo) / (n - 1)
            a = max(lo, centre[k] * math.exp(-half))
            b = min(hi, centre[k] * math.exp(half))
        else:
            half = span_steps * (hi - lo) / (n - 1)
            a, b = max(lo, centre[k] - half), min(hi, centre[k] + half)
        axes[k] = _axis(case, k, a, b, r)
    return _product(axes)


def separate_starts(case: str, ranked: list[dict[str, float]], k: int) -> list[dict[str, float]]:
    """The first k designs of `ranked` (coarse-grid points, best first) two coarse steps apart."""
    n = GRID[case]["points"]
    bounds = _case_bounds(case)

    def index(d: dict[str, float]) -> list[int]:
        out = []
        for name, (lo, hi) in bounds.items():
            if name in GRID[case]["log"]:
                u = math.log(d[name] / lo) / math.log(hi / lo)
            else:
                u = (d[name] - lo) / (hi - lo)
            out.append(round(u * (n - 1)))
        return out

    chosen: list[dict[str, float]] = []
    for d in ranked:
        i = index(d)
        if all(max(abs(a - b) for a, b in zip(i, index(c), strict=True)) >= 2 for c in chosen):
            chosen.append(d)
        if len(chosen) == k:
            break
    return chosen


def on_window_edge(case: str, best: dict[str, float], window: list[dict[str, float]]) -> bool:
    """Is `best` on the edge of a refinement window (and not on a bound of the case)?"""
    for k, (lo, hi) in _case_bounds(case).items():
        values = [d[k] for d in window]
        w_lo, w_hi = min(values), max(values)
        if (best[k] == w_lo and w_lo > lo) or (best[k] == w_hi and w_hi < hi):
            return True
    return False


#: refinement (ours): re-centre the window on the best point while it sits on the window's
#: edge (a narrow valley runs on), at most this many times, then one zoom at half the span
MAX_RECENTRES = 4


def _grid_chunk(args: tuple[str, str, list[dict[str, float]]]) -> list[dict[str, Any]]:
    case, mode, designs = args
    return [design_metrics(case, mode, params) for params in designs]


def _stored_metrics(m: dict[str, Any]) -> dict[str, Any]:
    """JSON form of a grid test's kept metrics (non-finite values as None)."""

    def num(v: Any) -> float | None:
        return None if not math.isfinite(float(v)) else float(v)

    out: dict[str, Any] = {}
    for k in KEPT_METRICS:
        if k not in m:
            continue
        v = m[k]
        out[k] = {d: num(x) for d, x in v.items()} if isinstance(v, dict) else num(v)
    return out


def fingerprint(case: str, mode: str) -> str:
    """Hash of the study, the grid and the model sources: the reference is valid while it holds."""
    spec = base_spec(case, mode)
    h = hashlib.sha256()
    h.update(
        json.dumps(
            {
                "case": case,
                "mode": mode,
                "rate": RATE_HZ,
                "grid": GRID[case],
                "recentres": MAX_RECENTRES,
                "repeats": RTHS_REPEATS if mode == "rths" else 1,
                "options": spec.options.model_dump(),
                "records": [r.model_dump() for r in spec.records or []],
                "limit": spec.constraint.limit_m if spec.constraint else None,
            },
            sort_keys=True,
        ).encode()
    )
    for rel in MODEL_SOURCES:
        p = REPO / rel
        h.update(rel.encode())
        h.update(p.read_bytes() if p.is_file() else b"<missing>")
    return h.hexdigest()


def reference_optimum(case: str, mode: str, pool: Any, refresh: bool) -> dict[str, Any]:
    """The best feasible design of the dense grid (cached on disk under its fingerprint)."""
    # one file per case and mode, so concurrent runs of other cases do not overwrite it
    path = RESULTS / f"reference_optimum_{case}_{mode}.json"
    store: dict[str, Any] = json.loads(path.read_text()) if path.is_file() else {}
    fp = fingerprint(case, mode)
    designs = grid_designs(case)
    ev = _evaluator(case, mode)
    spec = base_spec(case, mode)
    assert spec.records is not None and spec.constraint is not None
    ref_rec = spec.records[0]
    entry = store.get(fp)
    if entry is not None and not refresh:
        # refill the numerical cache so that repeats of grid designs are not re-simulated
        if mode == "numerical":
            for params, metrics in zip(entry["designs"], entry["metrics"], strict=True):
                if set(metrics) != set(KEPT_METRICS):
                    continue  # stored by an older bench: re-simulate instead
                task = PlannedTest(0, 0, 0, params, ref_rec.id, float(ref_rec.scale), 0)
                ev.cache[ev._key(task)] = {
                    k: (math.nan if v is None else v) for k, v in metrics.items()
                }
        return entry
    started = time.perf_counter()
    n_jobs = getattr(pool, "_processes", 1) or 1

    def evaluate_all(points: list[dict[str, float]]) -> list[dict[str, Any]]:
        size = max(1, math.ceil(len(points) / (4 * n_jobs)))
        chunks = [(case, mode, points[i : i + size]) for i in range(0, len(points), size)]
        return [m for part in pool.map(_grid_chunk, chunks) for m in part]

    def best_of(points: list[dict[str, float]], metrics: list[dict[str, Any]]) -> Evaluation:
        best: Evaluation | None = None
        for params, m in zip(points, metrics, strict=True):
            e = score_candidate(params, [m], spec.constraint.limit_m)  # type: ignore[union-attr]
            if better(e, best):
                best = e
        assert best is not None
        return best

    metrics = evaluate_all(designs)
    coarse = best_of(designs, metrics)
    all_designs, all_metrics = list(designs), list(metrics)
    if GRID[case]["refine"] > 0:
        scored = [
            (score_candidate(d, [m], spec.constraint.limit_m), d)  # type: ignore[union-attr]
            for d, m in zip(designs, metrics, strict=True)
        ]
        ranked = sorted(
            scored,
            key=functools.cmp_to_key(
                lambda a, b: -1 if better(a[0], b[0]) else (1 if better(b[0], a[0]) else 0)
            ),
        )
        starts = separate_starts(case, [d for _, d in ranked], int(GRID[case]["starts"]))
        for start in starts:  # one refinement chain per start, each following its own best
            chain_designs, chain_metrics = [start], [metrics[designs.index(start)]]
            best = best_of(chain_designs, chain_metrics)
            span = 1.0
            for round_ in range(MAX_RECENTRES + 2):
                window = refine_designs(case, best.params, span)
                window_metrics = evaluate_all(window)
                chain_designs += window
                chain_metrics += window_metrics
                best = best_of(chain_designs, chain_metrics)
                if span < 1.0:
                    break
                if not on_window_edge(case, best.params, window) or round_ >= MAX_RECENTRES:
                    span = 0.5
            all_designs += chain_designs[1:]
            all_metrics += chain_metrics[1:]
    best = best_of(all_designs, all_metrics)
    if mode == "numerical":
        for params, m in zip(all_designs, all_metrics, strict=True):
            task = PlannedTest(0, 0, 0, params, ref_rec.id, float(ref_rec.scale), 0)
            ev.cache[ev._key(task)] = m
    entry = {
        "case": case,
        "mode": mode,
        "grid": GRID[case],
        "n_designs": len(all_designs),
        "coarse_best_params": coarse.params,
        "coarse_best_objective": coarse.objective,
        "best_params": best.params,
        "best_objective": best.objective,
        "feasible": best.feasible,
        "wall_s": round(time.perf_counter() - started, 2),
        "designs": all_designs,
        "metrics": [_stored_metrics(m) for m in all_metrics],
    }
    store = {**dict(list(store.items())[-2:]), fp: entry}  # the last three fingerprints
    RESULTS.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(store))
    return entry


# --- one method, one seed -----------------------------------------------------------------------


def noise_sd(scatter: dict[str, Any]) -> float:
    """BO's `noise_sd` from a `repeatability` measurement: a test's relative sd."""
    return round(float(scatter["sd_pct"]) / 100.0, 4)


def method_settings(
    case: str, method: str, optimum: dict[str, Any] | None, mode: str = "numerical"
) -> tuple[str, dict]:
    """Optimizer name and settings of a method for a case (rths mode: BO is `noise_aware`)."""
    if method in ("pso", "spso2011"):
        return method, {}
    settings = dict(BO_SETTINGS[case])
    if mode == "rths":
        settings.update(BO_RTHS_SETTINGS)
        scatter = _RTHS_OPTIMA.get(case, {}).get("scatter_at_model_optimum")
        if scatter is not None:
            settings["noise_sd"] = noise_sd(scatter)
    if method == "bo_seeded":
        assert optimum is not None
        settings.update(BO_SEEDED_SETTINGS[case])
        if mode == "rths":
            settings.update(BO_SEEDED_RTHS_SETTINGS[case])
        settings["initial_points"] = [dict(optimum["best_params"])]
    return "bo", settings


def run_one(args: tuple[str, str, str, int]) -> dict[str, Any]:
    """One study: a method under a seed, until its own stop rule.

    The study runs in `mode` (every test numerical or simulated RTHS); its answer is the design
    it reports as best (ranked by its own measurements), re-scored on the numerical model and
    compared with the numerical dense-grid optimum.
    """
    case, mode, method, seed = args
    optimum = _OPTIMA[case]
    name, settings = method_settings(case, method, optimum, mode)
    spec = base_spec(case, mode, name, seed, settings)
    started = time.perf_counter()
    result = run_campaign(spec, _evaluator(case, mode))
    measured = result.best
    best = None if measured is None else check(case, measured.params)
    f_star = float(optimum["best_objective"])
    error = None if best is None else (best.objective - f_star) / abs(f_star)
    return {
        "case": case,
        "method": method,
        "seed": seed,
        "n_tests": result.n_tests,
        "n_generations": result.n_generations,
        "stop_reason": result.stop_reason,
        "best_params": None if best is None else best.params,
        "best_objective": None if best is None else best.objective,
        "feasible": None if best is None else best.feasible,
        "measured_objective": None if measured is None else measured.objective,
        "measured_feasible": None if measured is None else measured.feasible,
        "error": error,
        "within": bool(
            best is not None and best.feasible and error is not None and error <= WITHIN
        ),
        **_answer_fields(result.answer),
        **_same_objective(case, measured, result.answer, mode),
        "wall_s": round(time.perf_counter() - started, 3),
    }


def _answer_fields(answer: dict[str, Any] | None) -> dict[str, Any]:
    """The study's reported answer (`Optimizer.answer()`): its estimate and 95 % interval."""
    if answer is None:
        return {}
    return {
        "answer_method": answer.get("method"),
        "answer_estimate": answer.get("posterior_mean", answer.get("mean")),
        "answer_interval": answer.get("interval"),
        "answer_n_repeats": answer.get("n_repeats"),
    }


def _same_objective(
    case: str, measured: Evaluation | None, answer: dict[str, Any] | None, mode: str
) -> dict[str, Any]:
    """rths mode: the answer's mean RTHS test against the RTHS dense-grid optimum, and whether
    the answer's reported interval covers that mean (the coverage figure)."""
    optimum = _RTHS_OPTIMA.get(case)
    if mode != "rths" or measured is None:
        return {}
    again = check(case, measured.params, "rths")
    out: dict[str, Any] = {"rths_objective": again.objective, "rths_feasible": again.feasible}
    interval = None if answer is None else answer.get("interval")
    out["interval_covers_rths_mean"] = (
        None
        if interval is None
        else bool(float(interval[0]) <= again.objective <= float(interval[1]))
    )
    if optimum is not None and optimum.get("best_objective") is not None:
        f_star = float(optimum["best_objective"])
        error = (again.objective - f_star) / abs(f_star)
        out.update(error_rths=error, within_rths=bool(again.feasible and error <= WITHIN))
    return out


def summarise(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Median, quartiles and range of the tests until stop; count within 1 %."""
    tests = sorted(r["n_tests"] for r in runs)
    errors = [r["error"] for r in runs if r["error"] is not None]
    gaps = [
        r["measured_objective"] / r["best_objective"] - 1.0
        for r in runs
        if r.get("measured_objective") is not None and r.get("best_objective")
    ]
    q = np.percentile(tests, [25, 75]).tolist() if tests else [None, None]
    return {
        "n_seeds": len(runs),
        "tests_median": statistics.median(tests) if tests else None,
        "tests_q1": q[0],
        "tests_q3": q[1],
        "tests_min": tests[0] if tests else None,
        "tests_max": tests[-1] if tests else None,
        "within_1pct": sum(r["within"] for r in runs),
        "within_1pct_best_known": sum(bool(r.get("within_best_known")) for r in runs),
        "within_1pct_rths": (
            sum(bool(r.get("within_rths")) for r in runs)
            if any("within_rths" in r for r in runs)
            else None
        ),
        "within_1pct_rths_best_known": (
            sum(bool(r.get("within_rths_best_known")) for r in runs)
            if any("within_rths_best_known" in r for r in runs)
            else None
        ),
        # the answer's 95 % interval covers its design's RTHS_REPEATS-test mean (rths mode)
        "interval_covers": (
            sum(bool(r.get("interval_covers_rths_mean")) for r in runs)
            if any("interval_covers_rths_mean" in r for r in runs)
            else None
        ),
        "interval_reported": sum(r.get("answer_interval") is not None for r in runs),
        "within_2pct_rths_best_known": (
            sum(bool(r.get("within2_rths_best_known")) for r in runs)
            if any("within2_rths_best_known" in r for r in runs)
            else None
        ),
        "error_median_pct": 100 * statistics.median(errors) if errors else None,
        "error_rths_median_pct": (
            100 * statistics.median(r["error_rths"] for r in runs if "error_rths" in r)
            if any("error_rths" in r for r in runs)
            else None
        ),
        # the study's own measurement of its answer against that answer's numerical score
        # (0 in numerical mode; the plant's RTHS-vs-numerical difference in rths mode)
        "measured_vs_numerical_median_pct": 100 * statistics.median(gaps) if gaps else None,
        "error_max_pct": 100 * max(errors) if errors else None,
        "stop_reasons": {
            s: sum(r["stop_reason"] == s for r in runs)
            for s in sorted({r["stop_reason"] for r in runs})
        },
    }


def markdown_table(summary: dict[str, dict[str, dict[str, Any]]], mode: str) -> str:
    """The figure that matters, as a markdown table.

    "within 1 % of grid opt." re-scores each answer on the numerical model against the numerical
    dense grid; in rths mode "of RTHS grid opt." compares its mean RTHS test with the dense
    grid of the simulated RTHS objective (the objective the study measured), and "of RTHS best
    known" with the lowest mean RTHS objective of that grid and of every answer. The target verdict
    is given against each.
    """
    rths = mode == "rths"
    lines = [
        f"Mode: {mode}. Tests until the method's own stop rule (median, [min, IQR, max]); "
        "within 1 % of the dense-grid optimum.",
        "",
        "| case | method | median tests | min | IQR | max | within 1 % of grid opt. "
        + (
            "| of RTHS grid opt. | of RTHS best known | within 2 % of RTHS best known "
            "| interval covers mean "
            if rths
            else ""
        )
        + "| within 1 % of best known | max error % | target |",
        "|---|---|---|---|---|---|---|" + ("---|---|---|---|" if rths else "") + "---|---|---|",
    ]

    def verdict(s: dict[str, Any], within: int | None, target: int) -> str:
        ok = within is not None and within >= math.ceil(TARGET_WITHIN * s["n_seeds"] / 20)
        return "met" if s["tests_median"] <= target and ok else "MISSED"

    for case, per_method in summary.items():
        for method, s in per_method.items():
            target = TARGETS.get(case, {}).get(method)
            tgt = ""
            if target is not None:
                tgt = f"≤ {target} tests, ≥ {TARGET_WITHIN}/20: " + verdict(
                    s, s["within_1pct"], target
                )
                if rths:
                    tgt += " (RTHS grid: " + verdict(s, s.get("within_1pct_rths"), target) + ")"
            target_rths = TARGETS_RTHS.get(case, {}).get(method)
            if rths and target_rths is not None:
                tgt += f"; RTHS ≤ {target_rths} tests, ≥ {TARGET_WITHIN}/20 within 2 %: " + verdict(
                    s, s.get("within_2pct_rths_best_known"), target_rths
                )
            if rths and s.get("interval_covers") is not None:
                ok = s["interval_covers"] >= math.ceil(TARGET_COVERS * s["n_seeds"] / 20)
                tgt += f"; covers ≥ {TARGET_COVERS}/20: " + ("met" if ok else "MISSED")
            rths_cell = (
                f"{s.get('within_1pct_rths')}/{s['n_seeds']} | "
                f"{s.get('within_1pct_rths_best_known')}/{s['n_seeds']} | "
                f"{s.get('within_2pct_rths_best_known')}/{s['n_seeds']} | "
                f"{s.get('interval_covers')}/{s['interval_reported']} | "
                if rths
                else ""
            )
            lines.append(
                f"| {case} | {method} | {s['tests_median']:g} | {s['tests_min']} | "
                f"{s['tests_q1']:g}–{s['tests_q3']:g} | {s['tests_max']} | "
                f"{s['within_1pct']}/{s['n_seeds']} | {rths_cell}"
                f"{s.get('within_1pct_best_known', '—')}/{s['n_seeds']} | "
                f"{s['error_max_pct']:.2f} | {tgt} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench, write the JSON, print the table."""
    global RTHS_REPEATS  # --repeats; read by design_metrics in the forked workers
    global VERIFICATION  # --verification; read by base_spec in the forked workers
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 seeds instead of 20 (smoke run)")
    parser.add_argument("--seeds", type=int, default=None, help="number of seeds (default 20)")
    parser.add_argument("--seed-offset", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--mode", choices=["auto", "numerical", "rths"], default="rths")
    parser.add_argument("--cases", default="two-story,five-story-mr")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--refresh-reference", action="store_true")
    parser.add_argument("--out", type=Path, default=RESULTS / "tests_until_stop.json")
    parser.add_argument("--case2-grid", type=int, default=GRID["five-story-mr"]["points"])
    parser.add_argument("--case2-refine", type=int, default=GRID["five-story-mr"]["refine"])
    parser.add_argument(
        "--reference-only", action="store_true", help="compute the grid optima and stop"
    )
    parser.add_argument("--note", default=None, help="free text stored in the JSON")
    parser.add_argument(
        "--rths-reference",
        choices=["grid", "answers"],
        default="grid",
        help="rths mode: the best-known RTHS mean from the dense RTHS grid plus every answer "
        "(default), or from the answers alone (no grid: 'of RTHS grid opt.' is then not judged)",
    )
    parser.add_argument(
        "--perturb-scale",
        type=float,
        default=1.0,
        help="rths mode: x the plant's relative 1-sigma per test (RTHS option perturb_scale; "
        "default 1, the benchmark's)",
    )
    parser.add_argument(
        "--verification",
        default=None,
        metavar="K:R",
        help="every study re-tests its K best designs R times after its stop rule and answers "
        "with the lowest mean (the spec's `verification`; counted in the tests)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=RTHS_REPEATS,
        help=f"rths mode: RTHS tests per design for the mean objective (default {RTHS_REPEATS})",
    )
    args = parser.parse_args(argv)
    if args.verification is not None:
        try:
            top_k, repeats = (int(v) for v in args.verification.split(":"))
        except ValueError:
            parser.error("--verification must be K:R, two integers (e.g. 2:3)")
        if not (1 <= top_k <= 20 and 2 <= repeats <= 64):
            parser.error("--verification: K in 1..20, R in 2..64")
        VERIFICATION = {"top_k": top_k, "repeats": repeats}
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    RTHS_REPEATS = args.repeats
    if not (0.0 < args.perturb_scale <= 4.0):
        parser.error("--perturb-scale must be in (0, 4]")
    if args.perturb_scale != 1.0:  # read by base_spec in the forked workers
        RTHS_OPTIONS["perturb_scale"] = args.perturb_scale

    GRID["five-story-mr"].update(points=args.case2_grid, refine=args.case2_refine)
    n_seeds = args.seeds if args.seeds is not None else (5 if args.quick else 20)
    mode = args.mode
    if mode == "auto":
        mode = "rths" if rths_available() else "numerical"
    if mode == "rths" and not rths_available():
        parser.error("--mode rths needs rtho.rths.loop.run_test")
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for c in cases:
        if c not in CASES:
            parser.error(f"--cases: unknown case {c!r}")
    for m in methods:
        if m not in METHODS:
            parser.error(f"--methods: unknown method {m!r}")
    started = time.perf_counter()

    # warm up (numba compilation) before forking, so the workers inherit compiled code
    for case in cases:
        if case == "five-story-mr" and not rths_available():
            raise SystemExit("case five-story-mr needs rtho.rths.loop.run_test (its model)")
        spec = base_spec(case, mode)
        assert spec.records is not None
        ref = spec.records[0]
        lo = {k: v.lower for k, v in CASES[case].variables.items()}
        for m in {mode, "numerical"}:
            Evaluator(case, m)(PlannedTest(0, 0, 0, lo, ref.id, float(ref.scale), 0))

    ctx = mp.get_context("fork")
    optima: dict[str, Any] = {}
    with ctx.Pool(args.workers) as pool:
        for case in cases:
            # the optimum is always the numerical model's (OPT-SIM) dense grid
            optima[case] = reference_optimum(case, "numerical", pool, args.refresh_reference)
    _OPTIMA.update(optima)
    rths_optima: dict[str, Any] = {}
    if mode == "rths":
        with ctx.Pool(args.workers) as pool:
            for case in cases:
                if args.rths_reference == "grid":
                    # the same objective as the studies': the dense grid tested by simulated RTHS
                    rths_optima[case] = reference_optimum(
                        case, "rths", pool, args.refresh_reference
                    )
                    rths_optima[case]["repeatability"] = repeatability(
                        case, rths_optima[case]["best_params"]
                    )
                else:  # "answers": the best-known mean is the best of the answers' means
                    rths_optima[case] = {"reference": "answers", "best_objective": None}
                # what a lab measures before its campaign: the scatter at the model's optimum
                scatter = repeatability(case, optima[case]["best_params"])
                rths_optima[case]["scatter_at_model_optimum"] = scatter
        _RTHS_OPTIMA.update(rths_optima)
    t_ref = time.perf_counter() - started
    if args.reference_only:
        for case, opt in optima.items():
            print(f"{case} ({mode}): optimum {opt['best_params']} -> {opt['best_objective']:.6g}")
        return 0

    seeds = range(args.seed_offset, args.seed_offset + n_seeds)
    jobs = [(c, mode, m, s) for c in cases for s in seeds for m in methods]
    # expensive jobs first (case 2 PSO), so the pool stays busy to the end
    jobs.sort(key=lambda j: (j[0] != "five-story-mr", j[2] not in ("pso", "spso2011")))
    with ctx.Pool(args.workers) as pool:
        runs = pool.map(run_one, jobs, chunksize=1)
    wall = time.perf_counter() - started

    # the grid's optimum is not the true one: check against the best known value too (the
    # best numerical objective of any reported answer)
    for case in cases:
        found = [r["best_objective"] for r in runs if r["case"] == case and r["feasible"]]
        best_known = min([float(optima[case]["best_objective"]), *found])
        optima[case] = {**optima[case], "best_known_objective": best_known}
        for r in runs:
            if r["case"] == case and r["best_objective"] is not None:
                r["error_best_known"] = (r["best_objective"] - best_known) / abs(best_known)
                r["within_best_known"] = bool(r["feasible"] and r["error_best_known"] <= WITHIN)
        if case in rths_optima:  # the same for the mean RTHS objective
            found = [r["rths_objective"] for r in runs if r["case"] == case and r["rths_feasible"]]
            grid_best = rths_optima[case].get("best_objective")
            best_known = min([*([] if grid_best is None else [float(grid_best)]), *found])
            rths_optima[case] = {**rths_optima[case], "best_known_objective": best_known}
            for r in runs:
                if r["case"] == case and "rths_objective" in r:
                    err = (r["rths_objective"] - best_known) / abs(best_known)
                    r["error_rths_best_known"] = err
                    r["within_rths_best_known"] = bool(r["rths_feasible"] and err <= WITHIN)
                    r["within2_rths_best_known"] = bool(r["rths_feasible"] and err <= WITHIN_RTHS)
    summary: dict[str, dict[str, dict[str, Any]]] = {}
    for case in cases:
        summary[case] = {}
        for m in methods:
            summary[case][m] = summarise(
                [r for r in runs if r["case"] == case and r["method"] == m]
            )
    out = {
        "bench": "tests_until_stop",
        "mode": mode,
        "mode_note": (
            "every test of every study is a simulated RTHS test (rtho.rths.loop.run_test, mode "
            "rths, rig sim-shake-table / sim-actuator-mr, the spec's RTHS options with "
            "rths_options, sensor noise and plant perturbation from the per-test seed); the "
            "optimizers rank designs by these measurements"
            if mode == "rths"
            else "every test numerical (case 1: rtho.numerical; case 2: run_test numerical)"
        ),
        "within_note": (
            "within 1 %: the design each study reports as best (chosen by its own, "
            f"{mode}, measurements) is re-scored on the numerical model (OPT-SIM, the "
            "spec's record and scale); it counts when that design is feasible there and "
            "its numerical peak acceleration is at most 1 % above the numerical dense-grid "
            "optimum ('optimum'). 'best_objective' / 'error' in 'runs' are these numerical "
            "figures; 'measured_objective' is what the study itself measured."
        ),
        "n_seeds": n_seeds,
        "rths_reference": args.rths_reference if mode == "rths" else None,
        "rths_reference_note": (
            (
                "best-known RTHS mean: the lowest RTHS_REPEATS-test mean of the dense RTHS grid "
                "and of every answer"
                if args.rths_reference == "grid"
                else "best-known RTHS mean: the lowest RTHS_REPEATS-test mean of every answer "
                "of every method and seed of this run (no RTHS grid: 'within_1pct_rths' is "
                "not judged)"
            )
            if mode == "rths"
            else None
        ),
        "note": args.note,
        "rths_options": RTHS_OPTIONS if mode == "rths" else None,
        "rths_repeats": RTHS_REPEATS if mode == "rths" else None,
        "verification": VERIFICATION,
        "workers": args.workers,
        "rate_hz": RATE_HZ,
        "within": WITHIN,
        "targets": TARGETS,
        "settings": {
            case: {
                m: {
                    "optimizer": method_settings(case, m, optima[case], mode)[0],
                    "settings": method_settings(case, m, optima[case], mode)[1],
                }
                for m in methods
            }
            for case in cases
        },
        "optimum": {
            c: {k: v for k, v in optima[c].items() if k not in ("metrics", "designs")}
            for c in cases
        },
        "rths_optimum": {
            c: {k: v for k, v in o.items() if k not in ("metrics", "designs")}
            for c, o in rths_optima.items()
        },
        "summary": summary,
        "runs": runs,
        "wall_s": {"reference": round(t_ref, 2), "total": round(wall, 2)},
        "python": sys.version.split()[0],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(markdown_table(summary, mode))
    print(
        f"\nwall time {wall:.1f} s (reference {t_ref:.1f} s), {args.workers} workers; "
        f"wrote {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
