"""Large-scale (≈ 200 kN) Bouc–Wen MR damper with exponential current dependence and driver lag.

Model (physics reference §2.2, [V] values from the public MATLAB script attributed there to the
large-scale-MR-damper RTHS benchmark): the Spencer et al. (1997) form with k0 = k1 = x0 = 0,

    F    = c1 ẏ
    ẏ    = (α z + c0 ẋ) / (c0 + c1)
    ż    = -γ |ẋ - ẏ| z |z| - β (ẋ - ẏ) z² + A (ẋ - ẏ)          (n = 2)
    p(i) = p_b + (p_a - p_b) exp(-p_c i)   for p in {α, c0, c1, β},  γ = β,  A = 300,

internally in kN, mm, s and A. Everything outside this module is SI (m, m/s, N, A); the
conversion happens at the boundary of `mr_step`.

Current driver: a first-order lag di/dt = (i_cmd - i)/τ with τ = 15 ms by default (physics
reference §2.4 recommends 10-20 ms [I]; the value is ours). The lag is integrated exactly
(exponential decay over the step, i_cmd held), and snapped onto i_cmd once it is within
1e-12 A of it (`CURRENT_SNAP_A`, ours: 1e-7 N of force, far below any sensor resolution). The
snap keeps a decaying current out of denormal floating-point numbers (which made long
switched-off stretches ~5x slower) and lets the loops cache the current-dependent parameters
(`params_at`) while the current is constant, so the four exp() calls are skipped.

Integration scheme (ours): the z ODE is stiff near saturation (∂ż/∂z ≈ -2(β+γ)|ẋ-ẏ||z|, up to a
few thousand s⁻¹). `mr_step` advances z with one linearly implicit (Rosenbrock-)Euler step,
z⁺ = z + h f(z) / (1 - h ∂f/∂z), which is A-stable for the linearisation, so any substep h used by
the loops (≤ 1/4096 s) is stable; the force is evaluated at the updated state. Loops take
several substeps per loop step through `current_step`, `params_at` and `z_step` (the pieces of
`mr_step`) with the decay and the parameters computed once rather than per substep.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# Physics reference §2.2 [V]: (p_a at i = 0, p_b saturated, p_c 1/A), units kN, mm, s.
ALPHA_KN_MM = (0.11, 0.55, 1.0)
C0_KNS_MM = (0.080, 0.32, 1.5)
C1_KNS_MM = (3.0, 15.0, 2.0)
BETA_MM2 = (0.05, 0.0020, 5.2)  # γ = β
A_BW = 300.0  # physics reference §2.2 [V]
I_MAX_A = 2.5  # physics reference §2.2 / quick reference: 0-2.5 A [M]
TAU_DRIVER_S = 0.015  # ours, inside the 10-20 ms range of physics reference §2.4 [I]
CURRENT_SNAP_A = 1e-12  # ours: the lag is snapped onto the command within this (numerics only)

N_PARAMS = 14


def default_params(tau_s: float = TAU_DRIVER_S) -> np.ndarray:
    """Parameter vector for `mr_step`: α, c0, c1, β triples (a, b, c), A, τ (float64[14])."""
    if not (np.isfinite(tau_s) and tau_s > 0.0):
        raise ValueError(f"tau_s must be a finite number > 0, got {tau_s}")
    return np.array(
        [*ALPHA_KN_MM, *C0_KNS_MM, *C1_KNS_MM, *BETA_MM2, A_BW, tau_s], dtype=np.float64
    )


@numba.njit(cache=True)
def _p(params: np.ndarray, j: int, i: float) -> float:
    pa = params[3 * j]
    pb = params[3 * j + 1]
    pc = params[3 * j + 2]
    return pb + (pa - pb) * math.exp(-pc * i)


@numba.njit(cache=True)
def mr_force(state: np.ndarray, xdot_m_s: float, params: np.ndarray) -> float:
    """Damper force (N) for the state [z (mm), i (A)] and piston velocity ẋ (m/s)."""
    i = state[1]
    alpha = _p(params, 0, i)
    c0 = _p(params, 1, i)
    c1 = _p(params, 2, i)
    v = xdot_m_s * 1000.0
    ydot = (alpha * state[0] + c0 * v) / (c0 + c1)
    return c1 * ydot * 1000.0


@numba.njit(cache=True)
def current_step(i: float, i_cmd: float, decay: float) -> float:
    """Exact first-order lag over one substep (decay = exp(-h/τ)), snapped onto i_cmd once
    within CURRENT_SNAP_A of it (keeps the lag out of denormal numbers, enables caching)."""
    i = i_cmd + (i - i_cmd) * decay
    if abs(i - i_cmd) < CURRENT_SNAP_A:
        i = i_cmd
    return i


@numba.njit(cache=True)
def params_at(params: np.ndarray, i: float, bw: np.ndarray) -> None:
    """bw = [α, c0, c1, β, i, 1/(c0 + c1)] at current i; skipped when bw already holds i.

    A zeroed bw is an empty cache (c1 > 0 for every real current).
    """
    if bw[4] == i and bw[2] > 0.0:
        return
    for j in range(4):
        bw[j] = _p(params, j, i)
    bw[4] = i
    bw[5] = 1.0 / (bw[1] + bw[2])


@numba.njit(cache=True)
def z_step(z: float, xdot_m_s: float, h: float, bw: np.ndarray, a_bw: float) -> tuple[float, float]:
    """One linearly implicit Euler step of z (mm) with bw from `params_at`; (z⁺, F in N)."""
    alpha = bw[0]
    c0 = bw[1]
    c1 = bw[2]
    beta = bw[3]
    gamma = beta
    v = xdot_m_s * 1000.0
    r = (c1 * v - alpha * z) / (c0 + c1)  # ẋ - ẏ (mm/s)
    dr = -alpha / (c0 + c1)
    az = abs(z)
    f = -gamma * abs(r) * z * az - beta * r * z * z + a_bw * r
    sr = 1.0 if r > 0.0 else (-1.0 if r < 0.0 else 0.0)
    df = -gamma * (sr * dr * z * az + abs(r) * 2.0 * az) - beta * (dr * z * z + 2.0 * r * z)
    df += a_bw * dr
    den = 1.0 - h * df
    if den < 1.0:
        den = 1.0  # ∂f/∂z > 0 would amplify: fall back to explicit Euler for that step
    zn = z + h * f / den
    ydot = (alpha * zn + c0 * v) / (c0 + c1)
    return zn, c1 * ydot * 1000.0


@numba.njit(cache=True)
def mr_step(
    state: np.ndarray, xdot_m_s: float, i_cmd: float, h: float, params: np.ndarray
) -> float:
    """Advance [z, i] by h seconds at piston velocity ẋ (m/s) and current command; return F (N).

    Current: exact first-order lag with i_cmd held (`current_step`). z: one linearly implicit
    Euler step (`z_step`). Loops that take many substeps call those two directly with the decay
    and the current-dependent parameters cached.
    """
    state[1] = current_step(state[1], i_cmd, math.exp(-h / params[13]))
    bw = np.zeros(6)
    params_at(params, state[1], bw)
    z, force = z_step(state[0], xdot_m_s, h, bw, params[12])
    state[0] = z
    return force


def simulate_sine(
    amplitude_m: float,
    freq_hz: float,
    current_a: float,
    cycles: float = 3.0,
    rate_hz: float = 20000.0,
    params: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drive the damper with x = A sin(2π f t) at a constant current; return (t, x, F in N)."""
    p = default_params() if params is None else np.asarray(params, dtype=np.float64)
    n = round(cycles * rate_hz / freq_hz) + 1
    t = np.arange(n) / rate_hz
    w = 2.0 * np.pi * freq_hz
    x = amplitude_m * np.sin(w * t)
    state = np.array([0.0, float(current_a)])
    force = _sine_kernel(state, amplitude_m, w, float(current_a), 1.0 / rate_hz, n, p)
    return t, x, force


@numba.njit(cache=True)
def _sine_kernel(
    state: np.ndarray, amp: float, w: float, cur: float, h: float, n: int, p: np.ndarray
) -> np.ndarray:
    out = np.zeros(n)
    out[0] = mr_force(state, amp * w, p)
    for k in range(1, n):
        tm = (k - 0.5) * h  # midpoint velocity over the step
        out[k] = mr_step(state, amp * w * math.cos(w * tm), cur, h, p)
    return out
