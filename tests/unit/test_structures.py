"""Known answers for the case-1 and case-2 shear buildings (seed study, physics reference §0, §1.2)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from rtho.structures import (
    FIVE_STORY_FLOOR_MASSES_KG,
    FIVE_STORY_MASS_SCALE,
    FIVE_STORY_OPTION_A_CB_NS_M,
    FIVE_STORY_OPTION_A_KB_N_M,
    FIVE_STORY_OPTION_A_STIFFNESS_N_M,
    TWO_STORY_CB_BOUNDS,
    _shear_stiffness,
    complex_modes,
    five_story,
    five_story_design,
    modal_damping_matrix,
    two_story,
    two_story_specimen,
)


def _fixed_base_hz(M: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.sqrt(scipy.linalg.eigh(K, M, eigvals_only=True)) / (2 * np.pi)


def test_specimen_fixed_base_frequencies_and_damping() -> None:
    M_s, C_s, K_s = two_story_specimen()
    np.testing.assert_allclose(np.diag(M_s), [6.36, 6.40])
    np.testing.assert_allclose(_fixed_base_hz(M_s, K_s), [2.15, 6.24], atol=0.01)
    _, z = complex_modes(M_s, C_s, K_s)
    np.testing.assert_allclose(z, [0.05, 0.05], atol=1e-9)


def test_two_story_isolated_frequencies() -> None:
    b = two_story(0.0)
    assert b.dof_names == ("base", "floor1", "floor2")
    assert b.physical_dofs == (1, 2)
    assert b.n == 3
    assert b.M[0, 0] == pytest.approx(6.38)
    np.testing.assert_allclose(b.modal().frequencies_hz_undamped, [0.849, 3.80, 6.48], atol=0.005)


def test_two_story_cb_bounds_give_2_and_100_percent() -> None:
    lo, hi = TWO_STORY_CB_BOUNDS
    assert two_story(lo).modal().damping_ratios[0] == pytest.approx(0.020, abs=0.0005)
    assert 0.997 <= two_story(hi).modal().damping_ratios[0] <= 1.0
    # c_b enters only the base-to-ground element
    diff = two_story(hi).C - two_story(lo).C
    expected = np.zeros((3, 3))
    expected[0, 0] = hi - lo
    np.testing.assert_allclose(diff, expected, atol=1e-9)


def test_modal_damping_matrix_gives_requested_ratios() -> None:
    M = np.diag([2.0, 1.0, 3.0])
    K = np.array([[300.0, -100.0, 0.0], [-100.0, 250.0, -150.0], [0.0, -150.0, 150.0]])
    zetas = np.array([0.01, 0.03, 0.07])
    C = modal_damping_matrix(M, K, zetas)
    np.testing.assert_allclose(C, C.T)
    f, z = complex_modes(M, C, K)
    np.testing.assert_allclose(z, zetas, rtol=1e-8)
    # classical damping: |λ| of each complex mode is the undamped frequency
    np.testing.assert_allclose(f, _fixed_base_hz(M, K), rtol=1e-8)


def test_overdamped_sdof_pairs_real_roots() -> None:
    m, k = 1.0, 100.0
    c = 2 * 1.5 * np.sqrt(k * m)  # ζ = 1.5
    f, z = complex_modes(np.array([[m]]), np.array([[c]]), np.array([[k]]))
    assert f[0] == pytest.approx(10 / (2 * np.pi))
    assert z[0] == pytest.approx(1.5)


def test_five_story_option_a_at_unit_scale() -> None:
    d = five_story_design()
    np.testing.assert_allclose(d.story_k, FIVE_STORY_OPTION_A_STIFFNESS_N_M, rtol=1e-3)
    assert d.stiffness_scale == pytest.approx(0.3344, abs=1e-4)
    assert d.k_b == pytest.approx(FIVE_STORY_OPTION_A_KB_N_M, rel=1e-3)
    assert d.c_b == pytest.approx(FIVE_STORY_OPTION_A_CB_NS_M, rel=2e-3)
    b = five_story(mass_scale=1.0)
    assert b.physical_dofs == ()
    assert b.dof_names[0] == "base" and b.n == 6
    assert np.trace(b.M) == pytest.approx(36285.0)
    modal = b.modal()
    assert modal.frequencies_hz_undamped[0] == pytest.approx(0.40, abs=1e-6)
    assert modal.damping_ratios[0] == pytest.approx(0.04, abs=1e-6)
    np.testing.assert_allclose(
        modal.frequencies_hz_undamped, [0.400, 3.19, 5.96, 8.52, 10.64, 12.33], atol=0.01
    )
    np.testing.assert_allclose(
        modal.damping_ratios, [0.040, 0.039, 0.030, 0.025, 0.024, 0.022], atol=0.0015
    )


def test_five_story_superstructure_targets() -> None:
    d = five_story_design()
    M_s = np.diag(FIVE_STORY_FLOOR_MASSES_KG)
    K_s = _shear_stiffness(np.asarray(d.story_k))
    f = _fixed_base_hz(M_s, K_s)
    np.testing.assert_allclose(f, [1.850, 5.04, 7.88, 10.18, 12.09], atol=0.01)
    C_s = modal_damping_matrix(M_s, K_s, 0.02)
    np.testing.assert_allclose(complex_modes(M_s, C_s, K_s)[1], 0.02, atol=1e-9)


def test_mass_scale_keeps_modes_and_scales_matrices() -> None:
    b1 = five_story(mass_scale=1.0)
    b = five_story()
    assert FIVE_STORY_MASS_SCALE == 30.0
    np.testing.assert_allclose(b.M, FIVE_STORY_MASS_SCALE * b1.M)
    np.testing.assert_allclose(b.K, FIVE_STORY_MASS_SCALE * b1.K)
    np.testing.assert_allclose(b.modal().frequencies_hz, b1.modal().frequencies_hz, rtol=1e-9)
    np.testing.assert_allclose(b.modal().damping_ratios, b1.modal().damping_ratios, rtol=1e-7)
    extra = five_story(cb_extra=5000.0)
    assert extra.C[0, 0] - b.C[0, 0] == pytest.approx(5000.0)
    assert extra.modal().damping_ratios[0] > b.modal().damping_ratios[0]


def test_state_space_static_and_force_input() -> None:
    b = two_story(50.0)
    A, B, C, D = b.state_space()
    n = b.n
    assert A.shape == (2 * n, 2 * n) and B.shape == (2 * n, 2) and C.shape == (3 * n, 2 * n)
    assert D.shape == (3 * n, 2)
    # static response to a constant base force F: K u = e_base F, absolute acc = 0
    F = 3.0
    x_ss = -np.linalg.solve(A, B @ np.array([0.0, F]))
    np.testing.assert_allclose(x_ss[:n], np.linalg.solve(b.K, [F, 0.0, 0.0]), rtol=1e-10)
    y = C @ x_ss + D @ np.array([0.0, F])
    np.testing.assert_allclose(y[2 * n :], 0.0, atol=1e-9)
    # constant ground acceleration ag: K u = -M 1 ag; absolute acceleration = ag everywhere
    ag = 0.7
    x_ss = -np.linalg.solve(A, B @ np.array([ag, 0.0]))
    np.testing.assert_allclose(x_ss[:n], np.linalg.solve(b.K, -b.M @ np.ones(n) * ag))
    y = C @ x_ss + D @ np.array([ag, 0.0])
    np.testing.assert_allclose(y[2 * n :], ag, rtol=1e-9)
    # eigenvalues of A are the complex modes
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag > 0]
    np.testing.assert_allclose(np.sort(np.abs(lam)) / (2 * np.pi), b.modal().frequencies_hz)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="cb"):
        two_story(-1.0)
    with pytest.raises(ValueError, match="mass_scale"):
        five_story(mass_scale=0.0)
    with pytest.raises(ValueError, match="force_dofs"):
        two_story(10.0).state_space(force_dofs=(5,))
