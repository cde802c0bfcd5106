"""Shear buildings with a base-isolation layer: mass, damping and stiffness, modes, state space.

DOFs are horizontal displacements relative to the ground, ordered [base, floor1, floor2, ...].
The equation of motion is

    M ü + C u̇ + K u = -M 1 ẍ_g + e_base f

where f is an extra force acting on the base mass, positive in the +u direction (an MR-damper
resisting force f_MR enters as f = -f_MR; an RTHS interface force enters with its own sign).
Absolute accelerations are ü + 1 ẍ_g.

Case 1 (`two_story`): the seed study's two-story specimen (physical in RTHS) on a numerical base
isolation whose viscous damping c_b is the design variable.

Case 2 (`five_story`): a five-story isolated building built with the physics reference's §1.2
"Option A" recipe (Kelly-type mass and stiffness distribution, stiffness scaled to a 1.85 Hz
fixed-base first mode, 2 % modal damping in every fixed-base mode, k_b for a 0.40 Hz isolated
first mode, c_b for 4 % first complex-mode damping). The solves run numerically on first use and
are cached.

Mass scale λ (`FIVE_STORY_MASS_SCALE = 30`): THIS CHOICE IS OURS, NOT THE PAPER'S. Scaling every
mass, stiffness and damping by λ leaves frequencies and damping ratios unchanged, so λ is fixed by
the physical 200-kN MR damper (physics reference §1.3). The RILD desired force is about
η k_b |x_b|; with the seed's optimum η = 0.272 and k_b = 30 × 237.1 kN/m = 7.11 MN/m, it is about
97 kN at 5 cm and 193 kN at the 10-cm drift limit: inside the damper's 0-200 kN range and well
above its passive-off force (≈ 18 kN), so the optimisation is meaningful. The total mass is then
30 × 36 285 kg ≈ 1089 t, in the ≈ 1000 t range that §1.3 recommends.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import brentq

# --- Case 1 (seed study, physics reference §0) -------------------------------------------------
TWO_STORY_FLOOR_MASSES_KG = (6.36, 6.40)  # seed study: floor masses of the specimen
TWO_STORY_STORY_STIFFNESS_N_M = (2810.0, 4080.0)  # seed study: identified story stiffnesses
TWO_STORY_SPECIMEN_ZETA = 0.05  # seed study: apparent 5 % in both modes (physics ref §0, §6)
TWO_STORY_BASE_MASS_KG = 0.5 * (6.36 + 6.40)  # seed study: mean of the two floor masses
TWO_STORY_KB_N_M = 610.0  # seed study: isolation stiffness 0.61 kN/m
TWO_STORY_CB_BOUNDS = (4.55, 201.73)  # seed study: c_b bounds, N·s/m (ζ1 = 2 % .. 100 %)

# --- Case 2 (physics reference §1.1-§1.3) ------------------------------------------------------
# Kelly, Leitmann & Soldatos (1987) as recalled in physics ref §1.1 [M]: base and floor masses and
# the story-stiffness shape (kN/m), which Option A rescales.
FIVE_STORY_BASE_MASS_KG = 6800.0
FIVE_STORY_FLOOR_MASSES_KG = (5897.0, 5897.0, 5897.0, 5897.0, 5897.0)
FIVE_STORY_STIFFNESS_SHAPE_N_M = (33732e3, 29093e3, 28621e3, 24954e3, 19059e3)
FIVE_STORY_FIXED_BASE_F1_HZ = 1.85  # seed study: superstructure first frequency
FIVE_STORY_SUPER_ZETA = 0.02  # seed study: 2 % (applied to every fixed-base mode, §1.2 step 2)
FIVE_STORY_ISOLATED_F1_HZ = 0.40  # seed study: isolated structure first frequency
FIVE_STORY_ISOLATED_ZETA1 = 0.04  # seed study: 4 % first-mode damping of the isolated structure
FIVE_STORY_MASS_SCALE = 30.0  # OUR choice (not the paper's), see the module docstring

FIVE_STORY_OPTION_A_STIFFNESS_N_M = (11.28e6, 9.730e6, 9.572e6, 8.346e6, 6.374e6)  # phys. ref §1.2
FIVE_STORY_OPTION_A_KB_N_M = 237.1e3  # physics ref §1.2 (λ = 1)
FIVE_STORY_OPTION_A_CB_NS_M = 7.78e3  # physics ref §1.2 (λ = 1)


@dataclass(frozen=True)
class ModalProperties:
    """Complex-mode frequencies (Hz, ascending) and damping ratios, and undamped frequencies."""

    frequencies_hz: np.ndarray
    damping_ratios: np.ndarray
    frequencies_hz_undamped: np.ndarray


def _shear_stiffness(story_k: np.ndarray) -> np.ndarray:
    """Fixed-base shear-building matrix from the element values below each floor."""
    n = len(story_k)
    mat = np.zeros((n, n))
    for i, k in enumerate(story_k):
        mat[i, i] += k
        if i > 0:
            mat[i - 1, i - 1] += k
            mat[i - 1, i] -= k
            mat[i, i - 1] -= k
    return mat


def _undamped_frequencies_hz(M: np.ndarray, K: np.ndarray) -> np.ndarray:
    w2 = scipy.linalg.eigh(K, M, eigvals_only=True)
    return np.sqrt(np.clip(w2, 0.0, None)) / (2.0 * np.pi)


def complex_modes(M: np.ndarray, C: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Natural frequencies (Hz, ascending) and damping ratios of the complex (state-space) modes.

    An underdamped pair λ, λ̄ gives ω = |λ|, ζ = -Re λ / |λ|. Overdamped modes give two real
    eigenvalues; they are paired in ascending order of magnitude and give ω = sqrt(λa λb),
    ζ = -(λa + λb) / (2 ω) >= 1.
    """
    n = M.shape[0]
    minv = np.linalg.inv(M)
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ K, -minv @ C]])
    lam = np.linalg.eigvals(a)
    scale = np.max(np.abs(lam)) if lam.size else 1.0
    is_real = np.abs(lam.imag) <= 1e-9 * scale
    cplx = lam[(~is_real) & (lam.imag > 0)]
    omegas = list(np.abs(cplx))
    zetas = list(-cplx.real / np.abs(cplx))
    real = lam[is_real].real
    real = real[np.argsort(np.abs(real))]
    for i in range(0, len(real) - 1, 2):
        la, lb = real[i], real[i + 1]
        w = float(np.sqrt(la * lb))
        omegas.append(w)
        zetas.append(-(la + lb) / (2.0 * w))
    order = np.argsort(omegas)
    return np.asarray(omegas)[order] / (2.0 * np.pi), np.asarray(zetas)[order]


def modal_damping_matrix(M: np.ndarray, K: np.ndarray, zetas: float | np.ndarray) -> np.ndarray:
    """Classical damping with ratio ζ_j in mode j: C = M Φ diag(2 ζ_j ω_j) Φᵀ M (Φᵀ M Φ = I)."""
    w2, phi = scipy.linalg.eigh(K, M)
    omega = np.sqrt(np.clip(w2, 0.0, None))
    z = np.broadcast_to(np.asarray(zetas, dtype=float), omega.shape)
    c = M @ phi @ np.diag(2.0 * z * omega) @ phi.T @ M
    return 0.5 * (c + c.T)


def _isolated(
    m_b: float, m_s: np.ndarray, C_s: np.ndarray, K_s: np.ndarray, k_b: float, c_b: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Assemble the isolated model: K = Lᵀ K_s L + k_b e1 e1ᵀ with L = [-1 | I] (physics ref §1.2)."""
    n_s = len(m_s)
    L = np.hstack([-np.ones((n_s, 1)), np.eye(n_s)])
    M = np.diag(np.concatenate([[m_b], m_s]))
    K = L.T @ K_s @ L
    C = L.T @ C_s @ L
    K[0, 0] += k_b
    C[0, 0] += c_b
    return M, C, K


@dataclass(frozen=True)
class ShearBuilding:
    """A base-isolated shear building, DOFs relative to the ground: [base, floor1, ...]."""

    dof_names: tuple[str, ...]
    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    physical_dofs: tuple[int, ...]
    description: str

    @property
    def n(self) -> int:
        """Number of DOFs."""
        return len(self.dof_names)

    def modal(self) -> ModalProperties:
        """Complex modes of the (non-classically damped) model and the undamped frequencies."""
        f, z = complex_modes(self.M, self.C, self.K)
        return ModalProperties(
            frequencies_hz=f,
            damping_ratios=z,
            frequencies_hz_undamped=_undamped_frequencies_hz(self.M, self.K),
        )

    def state_space(
        self, force_dofs: tuple[int, ...] = (0,)
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Continuous state space (A, B, Cout, D) with state x = [u; u̇] (2n).

        Inputs (columns of B and D): [ground_acc (m/s²), force on DOF force_dofs[0] (N), ...];
        with the default `force_dofs=(0,)` that is [ground_acc, force on base (N, positive in +u)].
        Outputs (rows of Cout and D): displacement per DOF (m, relative), velocity per DOF (m/s,
        relative), absolute acceleration per DOF (m/s²), each block in `dof_names` order.
        """
        n = self.n
        minv = np.linalg.inv(self.M)
        n_in = 1 + len(force_dofs)
        e = np.zeros((n, n_in))
        e[:, 0] = -1.0  # -M^-1 M 1 ẍ_g
        for j, dof in enumerate(force_dofs):
            if not 0 <= dof < n:
                raise ValueError(f"force_dofs: DOF {dof} out of range 0..{n - 1}")
            e[:, 1 + j] = minv[:, dof]
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ self.K, -minv @ self.C]])
        B = np.vstack([np.zeros((n, n_in)), e])
        # absolute acceleration ü + 1 ẍ_g = M^-1 (-K u - C u̇ + forces): ground term cancels
        acc_rows = np.hstack([-minv @ self.K, -minv @ self.C])
        cout = np.vstack(
            [
                np.hstack([np.eye(n), np.zeros((n, n))]),
                np.hstack([np.zeros((n, n)), np.eye(n)]),
                acc_rows,
            ]
        )
        d_acc = e.copy()
        d_acc[:, 0] = 0.0
        D = np.vstack([np.zeros((2 * n, n_in)), d_acc])
        return A, B, cout, D


def two_story_specimen() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-base 2-DOF specimen (M_s, C_s, K_s), 5 % classical damping in both modes."""
    M_s = np.diag(TWO_STORY_FLOOR_MASSES_KG)
    K_s = _shear_stiffness(np.asarray(TWO_STORY_STORY_STIFFNESS_N_M))
    C_s = modal_damping_matrix(M_s, K_s, TWO_STORY_SPECIMEN_ZETA)
    return M_s, C_s, K_s


def two_story(cb: float) -> ShearBuilding:
    """Seed case 1: two-story specimen on a numerical isolation layer with viscous damping cb."""
    if not np.isfinite(cb) or cb < 0.0:
        raise ValueError(f"cb must be a finite number >= 0, got {cb}")
    M_s, C_s, K_s = two_story_specimen()
    M, C, K = _isolated(TWO_STORY_BASE_MASS_KG, np.diag(M_s), C_s, K_s, TWO_STORY_KB_N_M, float(cb))
    return ShearBuilding(
        dof_names=("base", "floor1", "floor2"),
        M=M,
        C=C,
        K=K,
        physical_dofs=(1, 2),
        description=(
            f"Seed case 1: two-story specimen (6.36/6.40 kg, 2810/4080 N/m, 5 % classical) on a "
            f"6.38-kg base, k_b = 610 N/m, c_b = {cb:.6g} N·s/m"
        ),
    )


@dataclass(frozen=True)
class _FiveStoryDesign:
    """Option A design at λ = 1 (solved numerically)."""

    stiffness_scale: float
    story_k: tuple[float, ...]
    k_b: float
    c_b: float


def _five_story_parts(
    story_k: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m_s = np.asarray(FIVE_STORY_FLOOR_MASSES_KG)
    M_s = np.diag(m_s)
    K_s = _shear_stiffness(story_k)
    C_s = modal_damping_matrix(M_s, K_s, FIVE_STORY_SUPER_ZETA)
    return m_s, C_s, K_s


@functools.lru_cache(maxsize=1)
def five_story_design() -> _FiveStoryDesign:
    """Solve the physics-reference §1.2 recipe at λ = 1 (cached): stiffness scale, k_b, c_b."""
    shape = np.asarray(FIVE_STORY_STIFFNESS_SHAPE_N_M)
    M_s = np.diag(FIVE_STORY_FLOOR_MASSES_KG)

    def f1_fixed(s: float) -> float:
        return float(_undamped_frequencies_hz(M_s, _shear_stiffness(s * shape))[0])

    s = brentq(lambda s: f1_fixed(s) - FIVE_STORY_FIXED_BASE_F1_HZ, 1e-4, 10.0, xtol=1e-14)
    story_k = s * shape
    m_s, C_s, K_s = _five_story_parts(story_k)

    def f1_iso(k_b: float) -> float:
        M, _, K = _isolated(FIVE_STORY_BASE_MASS_KG, m_s, C_s, K_s, k_b, 0.0)
        return float(_undamped_frequencies_hz(M, K)[0])

    k_b = brentq(lambda k: f1_iso(k) - FIVE_STORY_ISOLATED_F1_HZ, 1.0, 1e8, xtol=1e-8)

    def zeta1(c_b: float) -> float:
        M, C, K = _isolated(FIVE_STORY_BASE_MASS_KG, m_s, C_s, K_s, k_b, c_b)
        return float(complex_modes(M, C, K)[1][0])

    c_b = brentq(lambda c: zeta1(c) - FIVE_STORY_ISOLATED_ZETA1, 0.0, 1e6, xtol=1e-8)
    return _FiveStoryDesign(float(s), tuple(float(k) for k in story_k), float(k_b), float(c_b))


def five_story(cb_extra: float = 0.0, mass_scale: float = FIVE_STORY_MASS_SCALE) -> ShearBuilding:
    """Seed case 2: five-story isolated building (Option A recipe) scaled by λ = mass_scale.

    `cb_extra` (N·s/m, already at the scaled size) is added to the base-to-ground damping, e.g. a
    passive viscous part of the isolation beyond the 4 % design value. The MR damper is the
    physical substructure, so `physical_dofs` is empty; its force enters through `state_space`.
    """
    if not np.isfinite(mass_scale) or mass_scale <= 0.0:
        raise ValueError(f"mass_scale must be a finite number > 0, got {mass_scale}")
    if not np.isfinite(cb_extra) or cb_extra < 0.0:
        raise ValueError(f"cb_extra must be a finite number >= 0, got {cb_extra}")
    d = five_story_design()
    m_s, C_s, K_s = _five_story_parts(np.asarray(d.story_k))
    M, C, K = _isolated(FIVE_STORY_BASE_MASS_KG, m_s, C_s, K_s, d.k_b, d.c_b)
    lam = float(mass_scale)
    C = lam * C
    C[0, 0] += float(cb_extra)
    return ShearBuilding(
        dof_names=("base", "floor1", "floor2", "floor3", "floor4", "floor5"),
        M=lam * M,
        C=C,
        K=lam * K,
        physical_dofs=(),
        description=(
            f"Seed case 2: five-story isolated building, physics-ref Option A scaled by "
            f"λ = {lam:g} (our choice): total mass {lam * np.trace(M) / 1e3:.1f} t, "
            f"k_b = {lam * d.k_b / 1e3:.1f} kN/m, c_b = {lam * d.c_b / 1e3:.2f} kN·s/m "
            f"+ {cb_extra:g} N·s/m; 1.85 Hz / 2 % fixed base, 0.40 Hz / 4 % isolated"
        ),
    )
