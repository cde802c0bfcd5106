"""Pre-test stability gate (critical interface delay) and the online divergence detector.

Gate (ours, generalising the exact SDOF crossing of rths_anchors §4): the partitioned RTHS loop
is modelled as the numerical substructure coupled to a linear model of the physical substructure
through a pure interface delay τ (Padé approximant of order 6) on the interface displacement and
velocity. The critical delay τ_cr is the smallest τ at which a closed-loop eigenvalue crosses into
the right half-plane (log-spaced scan, then bisection). The expected delay is the identified
residual delay (compensation on: measured FRF over the model's FRF; off: the identified plant's
own equivalent delay) plus one loop step for the interface (force sample-and-hold). The gate
refuses when τ_cr < margin × τ_expected (margin 2 by default, ours).

- Case 1: numerical base (m_b, c_b, k_b) and the nominal physical 2-DOF specimen (5 %); the table
  reproduces the base motion delayed by τ and the specimen's base shear acts on the base.
- Case 2: numerical five-story building; the MR damper is linearised as k_eq x + c_eq ẋ from a
  10-mm, 0.4-Hz sinusoid (ours) at 0 A and at I_max, the worse of the two is used.

Online detector: `divergence_code` flags a running test whose tracking error or numerical
interface drift exceeds its limit, or whose numbers are no longer finite; the loop then clamps,
aborts and ramps the rig down.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numba
import numpy as np

from rtho.mr_damper import I_MAX_A, simulate_sine
from rtho.structures import (
    TWO_STORY_BASE_MASS_KG,
    TWO_STORY_KB_N_M,
    five_story,
    two_story_specimen,
)

MARGIN_FACTOR = 2.0  # ours: critical delay must be >= 2 × the expected delay
PADE_ORDER = 6  # ours
TAU_SCAN_S = np.geomspace(1e-5, 0.5, 120)  # ours: scan range for the critical delay

CODE_REASONS = {
    1: "stroke limit: the command was clamped at the stroke limit",
    2: "velocity limit: the command rate was clamped at the velocity limit",
    3: "force limit: the measured force exceeded the force limit",
    4: "divergence: tracking error exceeded its limit (loop going unstable)",
    5: "divergence: the numerical interface drift exceeded its limit (loop going unstable)",
    6: "divergence: non-finite values in the loop",
}


@dataclass
class GateDecision:
    """Outcome of the pre-test gate."""

    ok: bool
    reason: str
    margin: float
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return asdict(self)


@numba.njit(cache=True)
def divergence_code(err: float, drift: float, err_max: float, drift_max: float) -> int:
    """0 when healthy; 4 tracking error, 5 drift, 6 non-finite (see CODE_REASONS)."""
    if not (math.isfinite(err) and math.isfinite(drift)):
        return 6
    if abs(err) > err_max:
        return 4
    if abs(drift) > drift_max:
        return 5
    return 0


def pade(tau: float, order: int = PADE_ORDER) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """State space (A, B, C, D) of the (order, order) Padé approximant of e^{-sτ}."""
    n = order
    c = np.array(
        [
            math.factorial(2 * n - k)
            * math.factorial(n)
            / (math.factorial(2 * n) * math.factorial(k) * math.factorial(n - k))
            for k in range(n + 1)
        ]
    )
    num = np.array([c[k] * (-tau) ** k for k in range(n + 1)])[::-1]  # highest power first
    den = np.array([c[k] * tau**k for k in range(n + 1)])[::-1]
    num, den = num / den[0], den / den[0]
    # controllable canonical form
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    d = num[0]
    C = (num[1:] - d * den[1:]).reshape(1, n)
    return A, B, C, float(d)


def _closed_loop(
    Mn: np.ndarray,
    Cn: np.ndarray,
    Kn: np.ndarray,
    phys: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    tau: float,
) -> np.ndarray:
    """Closed loop: numerical DOF 0 drives the physical part through delay τ; force onto DOF 0.

    `phys` = (Ap, Bp, Cp, Dp): states xp, inputs [x_t, ẋ_t], output F acting on DOF 0 (+u).
    """
    n = Mn.shape[0]
    Ap, Bp, Cp, Dp = phys
    npp = Ap.shape[0]
    if tau > 0.0:
        Ad, Bd, Cd, dd = pade(tau)
    else:
        Ad, Bd, Cd, dd = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0
    nd = Ad.shape[0]
    N = 2 * n + 2 * nd + npp
    A = np.zeros((N, N))
    minv = np.linalg.inv(Mn)
    A[:n, n : 2 * n] = np.eye(n)
    A[n : 2 * n, :n] = -minv @ Kn
    A[n : 2 * n, n : 2 * n] = -minv @ Cn
    i_dx, i_dv, i_p = 2 * n, 2 * n + nd, 2 * n + 2 * nd
    # delay filters on x_0 and v_0
    A[i_dx : i_dx + nd, i_dx : i_dx + nd] = Ad
    A[i_dx : i_dx + nd, 0] = Bd[:, 0]
    A[i_dv : i_dv + nd, i_dv : i_dv + nd] = Ad
    A[i_dv : i_dv + nd, n] = Bd[:, 0]
    # x_t = Cd ξx + d x0 ; ẋ_t = Cd ξv + d v0
    row_xt = np.zeros(N)
    row_xt[i_dx : i_dx + nd] = Cd[0]
    row_xt[0] += dd
    row_vt = np.zeros(N)
    row_vt[i_dv : i_dv + nd] = Cd[0]
    row_vt[n] += dd
    A[i_p:, i_p:] += Ap
    A[i_p:, :] += np.outer(Bp[:, 0], row_xt) + np.outer(Bp[:, 1], row_vt)
    f_row = np.zeros(N)
    f_row[i_p:] = Cp[0]
    f_row += Dp[0, 0] * row_xt + Dp[0, 1] * row_vt
    A[n : 2 * n, :] += np.outer(minv[:, 0], f_row)
    return A


def _max_real(A: np.ndarray) -> float:
    return float(np.max(np.linalg.eigvals(A).real))


def critical_delay(
    Mn: np.ndarray,
    Cn: np.ndarray,
    Kn: np.ndarray,
    phys: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> float:
    """Smallest delay (s) that destabilises the loop; inf if none within the scan (0.5 s)."""
    if _max_real(_closed_loop(Mn, Cn, Kn, phys, 0.0)) >= 0.0:
        return 0.0
    lo = 0.0
    for tau in TAU_SCAN_S:
        if _max_real(_closed_loop(Mn, Cn, Kn, phys, float(tau))) > 0.0:
            hi = float(tau)
            for _ in range(40):
                mid = 0.5 * (lo + hi)
                if _max_real(_closed_loop(Mn, Cn, Kn, phys, mid)) > 0.0:
                    hi = mid
                else:
                    lo = mid
            return hi
        lo = float(tau)
    return math.inf


def specimen_physical_model() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Case-1 specimen (nominal, 5 %) in absolute coordinates: inputs [x_t, ẋ_t], output shear."""
    M_s, C_s, K_s = two_story_specimen()
    minv = np.linalg.inv(M_s)
    one = np.ones(2)
    Ap = np.block([[np.zeros((2, 2)), np.eye(2)], [-minv @ K_s, -minv @ C_s]])
    Bp = np.zeros((4, 2))
    Bp[2:, 0] = minv @ K_s @ one
    Bp[2:, 1] = minv @ C_s @ one
    # force on the base = 1ᵀ(C_s (ẋ - 1ẋ_t) + K_s (x - 1x_t))
    Cp = np.concatenate([one @ K_s, one @ C_s]).reshape(1, 4)
    Dp = np.array([[-(one @ K_s @ one), -(one @ C_s @ one)]])
    return Ap, Bp, Cp, Dp


def damper_equivalent(
    current_a: float, amplitude_m: float = 0.01, freq_hz: float = 0.4
) -> tuple[float, float]:
    """(k_eq N/m, c_eq N·s/m) least-squares fit of the damper force over a steady sine (ours)."""
    t, x, f = simulate_sine(amplitude_m, freq_hz, current_a, cycles=3.0, rate_hz=2000.0)
    keep = t >= 1.0 / freq_hz
    w = 2.0 * math.pi * freq_hz
    v = amplitude_m * w * np.cos(w * t)
    coef, *_ = np.linalg.lstsq(np.column_stack([x[keep], v[keep]]), f[keep], rcond=None)
    return float(coef[0]), float(coef[1])


def expected_delay_s(
    identification: dict[str, Any] | None, rate_hz: int, compensation: bool
) -> tuple[float, str]:
    """Residual actuator delay (s) from the identification plus one loop step."""
    step = 1.0 / rate_hz
    if identification is None:
        return math.inf, "no identification"
    fit = identification.get("fit", {})
    if compensation:
        tau = abs(float(fit.get("residual_delay_max_ms", math.inf))) * 1e-3
        what = "identified residual delay after compensation"
    else:
        tau = float(fit.get("delay_max_ms", math.inf)) * 1e-3
        what = "identified uncompensated plant delay"
    return tau + step, what


def check_stability(
    case: str,
    params: dict[str, float],
    identification: dict[str, Any] | None,
    rate_hz: int,
    compensation: bool = True,
    margin_factor: float = MARGIN_FACTOR,
) -> GateDecision:
    """Predict whether the RTHS loop of this candidate is stable with margin."""
    tau_exp, what = expected_delay_s(identification, rate_hz, compensation)
    if case == "two-story":
        if "cb" not in params:
            return GateDecision(False, "params: case 'two-story' needs 'cb' (N·s/m)", 0.0, {})
        cb = float(params["cb"])
        Mn = np.array([[TWO_STORY_BASE_MASS_KG]])
        Cn = np.array([[cb]])
        Kn = np.array([[TWO_STORY_KB_N_M]])
        tau_cr = critical_delay(Mn, Cn, Kn, specimen_physical_model())
        design = f"c_b = {cb:g} N·s/m"
        advice = "raise c_b, turn compensation on or re-identify the table"
    elif case == "five-story-mr":
        b = five_story()
        worst = math.inf
        eq: dict[str, list[float]] = {}
        for cur in (0.0, I_MAX_A):
            k_eq, c_eq = damper_equivalent(cur)
            eq[f"{cur:g}A"] = [k_eq, c_eq]
            phys = (
                np.zeros((0, 0)),
                np.zeros((0, 2)),
                np.zeros((1, 0)),
                np.array([[-k_eq, -c_eq]]),
            )
            worst = min(worst, critical_delay(b.M, b.C, b.K, phys))
        tau_cr = worst
        design = f"eta = {params.get('eta')}, omega_f = {params.get('omega_f')}"
        advice = "turn compensation on or re-identify the actuator"
    else:
        return GateDecision(False, f"case: unknown case {case!r}", 0.0, {})
    margin = tau_cr / tau_exp if tau_exp > 0 else math.inf
    details = {
        "critical_delay_ms": tau_cr * 1e3 if math.isfinite(tau_cr) else None,
        "expected_delay_ms": tau_exp * 1e3 if math.isfinite(tau_exp) else None,
        "margin_factor": margin_factor,
        "compensation": compensation,
        "delay_source": what,
    }
    if not math.isfinite(tau_exp):
        return GateDecision(
            False,
            "refused: no usable plant identification to predict the "
            "interface delay; run an identification first",
            0.0,
            details,
        )
    if tau_cr >= margin_factor * tau_exp:
        reason = (
            f"stable with margin: critical delay "
            f"{'> 500' if not math.isfinite(tau_cr) else f'{tau_cr * 1e3:.2f}'} ms "
            f">= {margin_factor:g} x expected {tau_exp * 1e3:.2f} ms ({design})"
        )
        return GateDecision(True, reason, float(min(margin, 1e9)), details)
    reason = (
        f"refused: with {design} the hybrid loop goes unstable at an interface delay of "
        f"{tau_cr * 1e3:.2f} ms, but {tau_exp * 1e3:.2f} ms is expected ({what} plus one "
        f"loop step) and {margin_factor:g} x that is required; {advice}"
    )
    return GateDecision(False, reason, float(margin), details)
