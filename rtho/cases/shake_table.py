"""The shake-table family (seed case 1 and file cases with `physical: {kind: shake-table}`).

The upper k stories of a base-isolated shear building ride a shake table; the isolation and the
lower stories are numerical. `ShakeTableCase` is what every case of the family shares: the
hybrid split (`numerical_part`, `design_specimen`), the table's truth specimen
(`ShakeTableTruth`, with the artificial-damping feedback that raises a lightly damped specimen
to an apparent damping, `rtho.cases.two_story`), the channels, the stability gate's loop model
and the loop binding (`rtho.cases.shake_table_loop`).

The numerical part's DOFs are [base, floor 1, ..., floor n-k]; the last one is the interface
the table reproduces. Its equation gets the specimen's base shear as the interface force.
"""

from __future__ import annotations

import functools
import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize

from rtho.cases.base import Case, GateModel
from rtho.structures import modal_damping_matrix


@functools.lru_cache(maxsize=256)
def _loop_critical_delay(key: tuple[tuple[tuple[int, ...], bytes], ...]) -> float:
    """`critical_delay` of (Mn, Cn, Kn, specimen A, B, C, D) given as (shape, float64 bytes):
    a test of the same design on the same case asks again (the gate runs before and after the
    pre-test, and an optimizer revisits designs), so the eigenproblems run once per loop model."""
    from rtho.rths.stability import critical_delay

    Mn, Cn, Kn, *phys = (
        np.frombuffer(data, dtype="<f8").reshape(shape).copy() for shape, data in key
    )
    return critical_delay(Mn, Cn, Kn, (phys[0], phys[1], phys[2], phys[3]))


def shear_stiffness(story_k: tuple[float, ...] | list[float]) -> np.ndarray:
    """Fixed-base shear-building stiffness matrix from the story stiffnesses, bottom to top."""
    n = len(story_k)
    K = np.zeros((n, n))
    for i, ki in enumerate(story_k):
        K[i, i] += ki
        if i > 0:
            K[i - 1, i - 1] += ki
            K[i - 1, i] -= ki
            K[i, i - 1] -= ki
    return K


@dataclass(frozen=True)
class ShakeTableTruth:
    """The physical specimen a simulated table carries (not the design model).

    `apparent_zeta` None: the specimen is damped by itself (no artificial-damping feedback).
    """

    floor_masses_kg: tuple[float, ...]
    story_stiffness_n_m: tuple[float, ...]
    bare_zetas: tuple[float, ...]
    apparent_zeta: float | None  # what the artificial-damping feedback aims for in every mode
    filter_hz: float  # low-pass corner of the relative displacements the feedback uses

    @property
    def stories(self) -> int:
        """Number of physical floors k."""
        return len(self.floor_masses_kg)

    def specimen(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M_s, C_bare, K_s) of the bare specimen, fixed base."""
        M = np.diag(self.floor_masses_kg)
        K = shear_stiffness(self.story_stiffness_n_m)
        return M, modal_damping_matrix(M, K, np.asarray(self.bare_zetas)), K


def closed_loop_matrix(truth: ShakeTableTruth, gains: np.ndarray) -> np.ndarray:
    """State matrix of the specimen under the artificial-damping feedback, fixed base.

    State [y (k), ẏ (k), y_f (k)]: M ÿ + C_bare ẏ + K y = -M 1 Δa, Δa = gᵀ ẏ_f,
    ẏ_f = ω_c (y - y_f).
    """
    M, C, K = truth.specimen()
    n = truth.stories
    wc = 2.0 * math.pi * truth.filter_hz
    minv = np.linalg.inv(M)
    coupling = np.outer(np.ones(n), np.asarray(gains, dtype=float)) * wc
    A = np.zeros((3 * n, 3 * n))
    A[0:n, n : 2 * n] = np.eye(n)
    A[n : 2 * n, 0:n] = -minv @ K - coupling
    A[n : 2 * n, n : 2 * n] = -minv @ C
    A[n : 2 * n, 2 * n : 3 * n] = coupling
    A[2 * n : 3 * n, 0:n] = wc * np.eye(n)
    A[2 * n : 3 * n, 2 * n : 3 * n] = -wc * np.eye(n)
    return A


def closed_loop_modes(truth: ShakeTableTruth, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frequencies (Hz) and damping ratios of the k oscillatory closed-loop specimen modes."""
    lam = np.linalg.eigvals(closed_loop_matrix(truth, gains))
    osc = lam[lam.imag > 1e-9]
    osc = osc[np.argsort(np.abs(osc))]
    return np.abs(osc) / (2.0 * math.pi), -osc.real / np.abs(osc)


@functools.lru_cache(maxsize=8)
def _gains(truth: ShakeTableTruth) -> tuple[float, ...]:
    n = truth.stories
    if truth.apparent_zeta is None:
        return (0.0,) * n
    M, C, K = truth.specimen()
    target = modal_damping_matrix(M, K, truth.apparent_zeta)
    m1 = M @ np.ones(n)
    if n == 2:
        # start: least squares of M 1 gᵀ ≈ C_target - C_bare (first column), second gain from
        # the top floor's diagonal term
        g0 = np.linalg.lstsq(np.outer(m1, [1.0, 0.0])[:, :1], (target - C)[:, 0], rcond=None)[0]
        start = np.array([float(g0[0]), float((target - C)[1, 1] / m1[1])])
    else:
        start = np.diag(target - C) / m1

    def residual(g: np.ndarray) -> np.ndarray:
        _, z = closed_loop_modes(truth, g)
        return z[:n] - truth.apparent_zeta

    sol = scipy.optimize.fsolve(residual, start, full_output=True, xtol=1e-12)
    g = sol[0]
    if sol[2] != 1 or np.max(np.abs(residual(g))) > 1e-6:
        raise RuntimeError(f"artificial damping: no gains reach {truth.apparent_zeta:.1%}")
    return tuple(float(x) for x in g)


def artificial_damping_gains(truth: ShakeTableTruth) -> np.ndarray:
    """The gains g (1/s) that give every closed-loop specimen mode `apparent_zeta` (zeros when
    the specimen is damped by itself)."""
    return np.array(_gains(truth))


def specimen_physical_model(
    M_s: np.ndarray, C_s: np.ndarray, K_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A fixed-base specimen in absolute coordinates: inputs [x_t, ẋ_t], output its base shear
    (the gate's physical substructure, `rtho.rths.stability.critical_delay`)."""
    n = M_s.shape[0]
    minv = np.linalg.inv(M_s)
    one = np.ones(n)
    Ap = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ K_s, -minv @ C_s]])
    Bp = np.zeros((2 * n, 2))
    Bp[n:, 0] = minv @ K_s @ one
    Bp[n:, 1] = minv @ C_s @ one
    Cp = np.concatenate([one @ K_s, one @ C_s]).reshape(1, 2 * n)
    Dp = np.array([[-(one @ K_s @ one), -(one @ C_s @ one)]])
    return Ap, Bp, Cp, Dp


def structure_channels(dof_names: tuple[str, ...], loop: bool) -> tuple[tuple[str, str], ...]:
    """(name, unit) of t, ground_acc, acc_<dof>, disp_<dof>, with `loop` also target_disp,
    measured_disp and command, then interface_force (the numerical rig logs loop=False)."""
    extra = (("target_disp", "m"), ("measured_disp", "m"), ("command", "m")) if loop else ()
    return (
        ("t", "s"),
        ("ground_acc", "m/s^2"),
        *((f"acc_{d}", "m/s^2") for d in dof_names),
        *((f"disp_{d}", "m") for d in dof_names),
        *extra,
        ("interface_force", "N"),
    )


class ShakeTableCase(Case):
    """What the shake-table family shares; a member sets `truth` and implements
    `numerical_part` and `design_specimen`."""

    family = "shake-table"
    truth: ShakeTableTruth

    @abstractmethod
    def numerical_part(self, params: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(masses (j,), C_n, K_n) of the numerical DOFs [base, floor1..]; the last is the
        interface."""

    @abstractmethod
    def design_specimen(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M_s, C_s, K_s) of the physical stories in the design model (the gate's specimen)."""

    def physical_description(self) -> str:
        """The upper k stories on a shake table."""
        k = self.truth.stories
        return f"the upper {k} stor{'y' if k == 1 else 'ies'} on a shake table"

    def artificial_damping_gains(self) -> np.ndarray:
        """The loop's artificial-damping gains for this case's truth specimen (1/s)."""
        return artificial_damping_gains(self.truth)

    def channels(self, numerical: bool) -> tuple[tuple[str, str], ...]:
        """`structure_channels` of the case's DOFs, with the loop's channels unless numerical."""
        return structure_channels(self.dof_names, loop=not numerical)

    def shake_table_gate(self, params: dict[str, float]) -> float:
        """Critical delay (s) of the loop: the numerical part (interface first) and the design
        specimen (`rtho.rths.stability.critical_delay`), cached on exactly those matrices."""
        m, Cn, Kn = self.numerical_part(params)
        order = [len(m) - 1, *range(len(m) - 1)]  # the gate injects the force on DOF 0
        arrays = (
            np.diag(m[order]),
            Cn[np.ix_(order, order)],
            Kn[np.ix_(order, order)],
            *specimen_physical_model(*self.design_specimen()),
        )
        key = tuple((a.shape, np.ascontiguousarray(a, dtype="<f8").tobytes()) for a in arrays)
        return _loop_critical_delay(key)

    def gate_model(self, params: dict[str, float]) -> GateModel:
        """Critical delay of the shake-table loop for the design, enforced."""
        desc = ", ".join(f"{n} = {params.get(n)}" for n in self.variables)
        return GateModel(
            self.shake_table_gate(params),
            desc,
            "change the design, turn compensation on or re-identify the table",
            True,
        )

    def interface_reference(self, ref_disp_base: np.ndarray, ag: np.ndarray, dt: float) -> Any:
        """The table reproduces the absolute motion of the interface DOF, x_g + x_interface;
        `ref_disp_base` is the reference's base drift, or every DOF's drift (rows)."""
        from rtho.rths.stepping import ground_kinematics

        _, xg = ground_kinematics(ag, dt)
        ref = np.asarray(ref_disp_base)
        n = ref.shape[-1]
        return xg[:n] + ref
