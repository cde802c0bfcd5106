"""Semi-active control laws for case 2: causal RILD all-pass law and clipped-optimal switching.

RILD (Keivan, Phillips & Ikago 2017; physics reference §4): desired resisting force
F(ω) = k η (iω - ω_f)/(iω + ω_f) X_b(ω), k = isolation stiffness k_b, x_b = isolation drift.
Discrete (Tustin) form, exactly all-pass: F[k] = c F[k-1] + k η (c x_b[k] - x_b[k-1]) with
c = (2/T - ω_f)/(2/T + ω_f). Its phase is 90° at ω = ω_f (physics reference §4 [C]).

Clipped-optimal (Dyke, Spencer, Sain & Carlson 1996; physics reference §3 [M]): for a
current-driven damper, i_cmd = I_max H((f_c - f) f), H the Heaviside step with H(0) = 0, where f is
the measured damper force and f_c the desired force (both positive when resisting positive drift).
"""

from __future__ import annotations

import numba
import numpy as np

from rtho.mr_damper import I_MAX_A


def rild_coefficient(omega_f: float, dt: float) -> float:
    """Tustin all-pass coefficient c = (2/T - ω_f)/(2/T + ω_f) (physics reference §4)."""
    if not (np.isfinite(omega_f) and omega_f > 0.0):
        raise ValueError(f"omega_f must be a finite number > 0 rad/s, got {omega_f}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite number > 0 s, got {dt}")
    return (2.0 / dt - omega_f) / (2.0 / dt + omega_f)


@numba.njit(cache=True)
def rild_step(f_prev: float, xb: float, xb_prev: float, c: float, k_eta: float) -> float:
    """One RILD step: F[k] = c F[k-1] + kη (c x_b[k] - x_b[k-1]) (N)."""
    return c * f_prev + k_eta * (c * xb - xb_prev)


@numba.njit(cache=True)
def clipped_optimal(f_desired: float, f_measured: float, i_max: float) -> float:
    """Current command i_max · H((f_c - f) f), H(0) = 0 (A)."""
    return i_max if (f_desired - f_measured) * f_measured > 0.0 else 0.0


def rild_frequency_response(omega: np.ndarray, omega_f: float, dt: float) -> np.ndarray:
    """Discrete RILD transfer H(e^{iωT}) = (c - z⁻¹)/(1 - c z⁻¹) (per unit kη)."""
    c = rild_coefficient(omega_f, dt)
    zi = np.exp(-1j * np.asarray(omega, dtype=float) * dt)
    return (c - zi) / (1.0 - c * zi)


DEFAULT_I_MAX_A = I_MAX_A
