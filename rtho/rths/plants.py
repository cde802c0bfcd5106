"""Simulated RTHS plants: the shake table with its specimen, the actuator with its isolation device.

Both plants follow the Rig protocol's timing: `exchange(command)` holds `command` over one loop
step, advances the plant from t_{k-1} to t_k and returns the sensors sampled at t_k. The compiled
kernels (`table_exchange`, `actuator_exchange`, `ideal_mr_exchange`) are what both the per-step
Rig path and the loop's fused fast path call, so the two paths compute the same numbers.

Case 1, "sim-shake-table" (physics reference §5.4, all table numbers [I], ours)
    An electrodynamic table in voltage mode with an analogue inner displacement servo, as a lab
    controller has: v = K_p (u - x_t), u the displacement command in metres. Moving mass M_a
    (armature + table + fixtures), suspension k_a, c_a, force Bl·i, coil L di/dt + R i + Bl ẋ_t =
    K_amp v. The physical 2-DOF specimen rides on the table and loads it with its base shear
    (control-structure interaction): M_s ÿ + C_s ẏ + K_s y = -M_s 1 ẍ_t with y relative to the
    table, and M_a ẍ_t = Bl i - c_a ẋ_t - k_a x_t + 1ᵀ(C_s ẏ + K_s y). The specimen has 5 %
    classical damping in both modes ("simple" artificial damping of physics reference §6:
    C_s = M_s Φ diag(2·0.05·ω_j) Φᵀ M_s, from `rtho.structures.two_story_specimen`). The plant is
    linear and is integrated exactly (zero-order hold, matrix exponential) at the loop rate.
    Sensors: table LVDT (16-bit over the stroke, noise 5 µm rms, ours), four accelerometers
    ±5 g (seed study: PCB 393B04) through a 16-bit converter with 2 mm/s² rms noise (ours), laser
    displacement of the two floors (ours, used only for the drift channels), and the drive force
    Bl·i from the amplifier's current monitor (for the force interlock).

Case 2, "sim-actuator-mr" (physics reference §5.1 form, §5.2 numbers, Merritt 1967)
    q̈ + β1 q̇ + β2 q = a1β0 (x_c - x);  ḟ_a = q - a3 f_a - a2 ẋ;  m_e ẍ = f_a - f_MR,
    the RTHS benchmark's state form of a valve-controlled actuator, with the large-scale MR
    damper of `rtho.mr_damper` as the specimen. The benchmark's own numbers describe a small
    actuator whose oil column (a2 = 4.23e6 N/m) is 40× softer than the damper's pre-yield branch
    (αA ≈ 1.65e8 N/m): every current switch pushed the piston back by centimetres and the
    clipped-optimal switching chattered (J1 6.5 ms, J2 8.7 %, +26 % on peak acceleration). The
    seed's rig is a 250-kN actuator, so the parameters here are one [C]:
    - oil column a2 = k_h = 4 β_e A² / V_t (Merritt's hydraulic spring at mid-stroke), with
      β_e = 689 MPa (Merritt's design value), A = 250 kN / 20.7 MPa and V_t = 1.2 × the swept
      volume of a ±0.25 m stroke (ours): k_h ≈ 5.5e7 N/m;
    - the third-order actuator TF identified with the large-scale damper (physics ref §5.2 [V]),
      1.6e7 / ((s + 151.7)(s² + 250.4 s + 1.061e5)), is Merritt's position servo
      K_v ω_h² / (s³ + 2ζ_h ω_h s² + ω_h² s + K_v ω_h²): ω_h = 379.6 rad/s and K_v = 111.7 1/s,
      so m_e = k_h / ω_h² ≈ 385 kg (piston, rod, damper rod, clevises and the oil's share) and
      the valve's DC gain a1β0 / β2 = k_h K_v;
    - a 100-Hz, ζ = 0.7 servo-valve (ours) and the benchmark's leakage a3 = 3.3 1/s.
    Identified from 0-10 Hz noise at 0 A, this plant shows ≈ 8.6 ms of delay (the §5.2 TF:
    8.9 ms). Integration (ours): classical RK4 on [q, q̇, f_a, x, ẋ, z] with a base substep
    h ≤ 1/2048 s (2 per step at 1024 Hz), the driver current advanced exactly with its
    first-order lag at the start of each substep (`rtho.mr_damper.current_step`; the
    current-dependent damper parameters are cached while the current is constant). Step-size
    control: the fastest state-independent linearised modes (servo-valve, oil column and damper
    pre-yield stiffness αA on m_e) stay below |λ| ≈ 900 s⁻¹ (Jacobian eigenvalue scan over
    0-2.5 A, 0-1 m/s, 0-100 % of z saturation: 763 s⁻¹); the Bouc-Wen z mode at saturation has
    |λ| ≈ |ẋ - ẏ| √(8βA) (mm/s), up to ≈ 1.1e4 s⁻¹ at 0 A and 1 m/s. Each step halves h (up to
    8 times finer) until |hλ| <= 0.7 for the velocity at the start of the step, well inside
    RK4's stability region (≈ 2.8); at the base substep 1/2048 s the fixed modes sit at
    |hλ| ≈ 0.37. Check (ours, LA02-standin × 0.2, full record, 1024 Hz) against 1/32768 s:
    passive runs agree to 1e-5 in drift (`test_actuator_substep_is_converged`); under
    clipped-optimal control the peak drift agrees within 0.2 % and the peak acceleration, set by
    the switching transients, within 1.0-2.1 % at 1/2048 s and 0.1-0.6 % at 1/8192 s (three
    designs; with the benchmark's soft actuator it scattered by ±10 % with no trend). Sensors: LVDT and load cell with the
    benchmark's noise (1.6e-5 m and 2.2 N rms) and 18-bit quantisation; command saturation at
    the stroke (the benchmark's ±3.8 V mapped onto the stroke, ours).
    ΔP stabilisation (RTHS option `dp_stabilization`, off by default): the servo controller's
    high-passed actuator-force feedback into the valve command, with its gain and the raised
    P gain from the design rule of `rtho.rths.servo_design` (a3_eff ≈ 86 1/s, P × 1.37, corner
    10 Hz). It damps the loop's 24-Hz mode against the full-current damper and with it the
    clipped-optimal 20-40 Hz force cycle (bench.case2_tracking: grid median 5.9 → 3.2 kN), at
    the price of dynamic compliance above the corner against the pre-yield branch (passive
    2.5 A: J2 2.5 → 4.7 %).

The isolation-device family (`rtho.devices`): the same actuator carries the case's device,
given to the kernels as a parameter vector (`ActuatorPlant.dev`); `device_rates` dispatches the
device force and its hysteretic state on the vector's device code (MR: the arithmetic above;
viscous F = c ẋ; friction F = f_s z, Constantinou et al. 1990). A passive device takes no
current. Its step control (ours, as above): the fixed modes from the actuator's eigenvalues with
the device linearised at its operating points (× 1.2, at least 900 s⁻¹; the base substep is
refined until that is within |hλ| <= 0.7), the friction z mode 2 √(A(β+γ)) |ẋ| / Y, halving up
to 64 times finer. Whether the servo can hold the device at all, with ΔP stabilisation or
without: `servo_abscissa` (Merritt's K_v < 2 ζ_h ω_h; the hydraulic mode is damped by the load).

Model uncertainty: `perturb=s` (s > 0; the RTHS option `perturb_plant` with `perturb_scale` s,
default 1) draws s x the benchmark's relative 1σ for case 2 (a3 ± 39 %, β1 ± 0.78 %, β2 ± 3.3 %)
and s x 2 % (ours) on each case-1 table parameter and story stiffness, from the test seed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.linalg

from rtho.devices import LAMBDA_FIXED_MR, IsolationDevice, MRDamper
from rtho.mr_damper import current_step, params_at, z_step
from rtho.rths.servo_design import DP_STAB_CORNER_HZ, dp_gain
from rtho.rths.servo_design import design as dp_design
from rtho.structures import (
    TWO_STORY_FLOOR_MASSES_KG,
    TWO_STORY_STORY_STIFFNESS_N_M,
    modal_damping_matrix,
    two_story_specimen,
)

G = 9.80665  # standard gravity, m/s²

# ---------------------------------------------------------------- case 1 table, [I] all ours
TABLE_NOMINAL: dict[str, float] = {
    "M_a": 10.0,  # kg, armature + table + fixtures (ours, physics ref §5.4 [I])
    "k_a": 10.0 * (2.0 * math.pi * 2.0) ** 2,  # N/m, suspension corner 2 Hz (§5.4: 1-3 Hz)
    "c_a": 2.0 * 0.2 * math.sqrt(10.0 * 10.0 * (2.0 * math.pi * 2.0) ** 2),  # N·s/m, ζ = 0.2
    "Bl": 50.0,  # N/A, force constant (ours)
    "R": 2.0,  # Ω, coil resistance (ours)
    "L": 2.0 / (2.0 * math.pi * 200.0),  # H, electrical corner R/L = 2π·200 Hz (§5.4)
    "K_amp": 10.0,  # V/V amplifier gain: velocity gain ≈ K_amp/Bl = 0.2 (m/s)/V (§5.4: 0.1-0.3)
    "K_p": 1000.0,  # V/m inner displacement servo gain (ours): ≈ 5 ms uncompensated delay
}
TABLE_SENSOR_NOISE = {"disp": 5e-6, "acc": 2e-3, "laser": 1e-5, "force": 0.05}  # rms, ours
TABLE_MEAS_NAMES = (  # the seed's two-story specimen; `table_meas_names(k)` for k floors
    "table_disp",
    "table_acc",
    "floor1_acc",
    "floor2_acc",
    "drive_force",
    "floor1_disp",
    "floor2_disp",
)
ACC_RANGE = 5.0 * G  # seed study: PCB 393B04 ±5 g
ADC16 = 2.0**16  # seed study: 16-bit DAQ

# ---------------------------------------------------------------- case 2 actuator
# A 250-kN servo-hydraulic actuator (seed study) in the benchmark's state form (physics ref
# §5.1). The benchmark's own numbers describe a small actuator (oil column a2 = 4.23e6 N/m),
# 40× softer than the damper's pre-yield branch, which made clipped-optimal switching chatter.
# Here the oil column is Merritt's hydraulic spring of a 250-kN actuator, and the loop gain,
# hydraulic frequency and moving mass follow from the third-order actuator TF identified with
# the large-scale MR damper (physics ref §5.2 [V]), which is exactly Merritt's valve-controlled
# position servo K_v ω_h² / (s³ + 2ζ_h ω_h s² + ω_h² s + K_v ω_h²).
HYD_BULK_MODULUS_PA = 689e6  # Merritt 1967, Hydraulic Control Systems: design value 1e5 psi
SUPPLY_PRESSURE_PA = 20.7e6  # 3000 psi, the usual servo-hydraulic supply (ours)
ACT_AREA_M2 = 250e3 / SUPPLY_PRESSURE_PA  # 250-kN rating at supply pressure [C]
ACT_HALF_STROKE_M = 0.25  # rigs.RIG_KINDS["sim-actuator-mr"].limits, ours
# trapped oil: the swept volume plus 20 % for manifold, hoses and end clearances (ours)
ACT_TRAPPED_VOLUME_M3 = 1.2 * ACT_AREA_M2 * 2.0 * ACT_HALF_STROKE_M
OIL_COLUMN_N_M = 4.0 * HYD_BULK_MODULUS_PA * ACT_AREA_M2**2 / ACT_TRAPPED_VOLUME_M3  # ≈ 5.5e7
_G_ACT_DEN = np.polymul([1.0, 151.7], [1.0, 250.4, 1.061e5])  # physics ref §5.2 [V]
HYD_OMEGA_RAD_S = math.sqrt(float(_G_ACT_DEN[2]))  # ω_h² = s¹ coefficient: 379.6 rad/s (60 Hz) [C]
LOOP_GAIN_1_S = float(_G_ACT_DEN[3] / _G_ACT_DEN[2])  # K_v = s⁰ / s¹ coefficient: 111.7 1/s [C]
VALVE_HZ, VALVE_ZETA = 100.0, 0.7  # servo-valve of a large actuator (ours, [I])
_VALVE_W2 = (2.0 * math.pi * VALVE_HZ) ** 2
ACTUATOR_NOMINAL: dict[str, float] = {
    "a1b0": _VALVE_W2 * OIL_COLUMN_N_M * LOOP_GAIN_1_S,  # unit valve DC gain: k_h K_v (N/(m·s))
    "a2": OIL_COLUMN_N_M,  # N/m
    "a3": 3.3,  # 1/s, leakage: the benchmark's (physics ref §5.1 [V])
    "beta1": 2.0 * VALVE_ZETA * 2.0 * math.pi * VALVE_HZ,
    "beta2": _VALVE_W2,
    "m_e": OIL_COLUMN_N_M / HYD_OMEGA_RAD_S**2,  # kg: ω_h² = k_h / m_e, ≈ 385 kg [C]
}
# model uncertainty: the benchmark's 1σ relative to its nominal values (physics ref §5.1:
# a3 ± 1.3 of 3.3, β1 ± 3.3 of 425, β2 ± 3.3e3 of 1e5), applied to ours
ACTUATOR_SIGMA_REL = {"a3": 1.3 / 3.3, "beta1": 3.3 / 425.0, "beta2": 3.3e3 / 1.0e5}
ACT_NOISE = {"disp": 1.6e-5, "force": 2.2}  # benchmark rms (physics ref §5.1)
ADC18 = 2.0**18  # benchmark: 18-bit quantisation
ACT_MEAS_NAMES = ("disp", "force", "current")
ACT_FORCE_RANGE_N = 250e3  # 250-kN load cell range (seed: 250-kN MTS actuator)
MAX_SUBSTEP_S = 1.0 / 8192.0  # ours: ideal transfer system (first-order z step), see docstring
RK4_MAX_SUBSTEP_S = 1.0 / 2048.0  # ours: actuator RK4 base substep, refined (see docstring)
RK4_HLAMBDA_MAX = 0.7  # ours: |h λ| bound for the actuator RK4 (stability limit ≈ 2.8)
LAMBDA_FIXED_MAX = LAMBDA_FIXED_MR  # 1/s, ours: fastest state-independent mode (eigenvalue scan)


@numba.njit(cache=True, error_model="numpy")
def quantize(value: float, step: float, full_range: float) -> float:
    """Clip to ±full_range and round to the converter step (step <= 0: no rounding)."""
    if value > full_range:
        value = full_range
    elif value < -full_range:
        value = -full_range
    if step <= 0.0:
        return value
    return step * math.floor(value / step + 0.5)


@numba.njit(cache=True, error_model="numpy", inline="always")
def table_exchange(
    x: np.ndarray,
    u: float,
    Ad: np.ndarray,
    Bd: np.ndarray,
    Cm: np.ndarray,
    Dm: np.ndarray,
    noise: np.ndarray,
    k: int,
    qstep: np.ndarray,
    qrange: np.ndarray,
    meas: np.ndarray,
    tmp: np.ndarray,
) -> None:
    """Hold u over one step (exact ZOH), then sample the sensors (noise row k, quantised).

    `tmp` is scratch of the state's size (no allocation in the hot path).
    """
    n = x.shape[0]
    for i in range(n):
        acc = Bd[i, 0] * u
        for j in range(n):
            acc += Ad[i, j] * x[j]
        tmp[i] = acc
    for i in range(n):
        x[i] = tmp[i]
    for r in range(meas.shape[0]):
        y = Dm[r, 0] * u
        for j in range(n):
            y += Cm[r, j] * x[j]
        meas[r] = quantize(y + noise[k, r], qstep[r], qrange[r])


# ---------------------------------------------------------------- the device's force
@numba.njit(cache=True, error_model="numpy", inline="always")
def device_rates(
    code: float,
    v_m_s: float,
    z: float,
    d0: float,
    d1: float,
    d2: float,
    d3: float,
    d4: float,
    d5: float,
) -> tuple[float, float]:
    """(device force N, ż) of the isolation device at velocity ẋ (m/s) and hysteretic state z,
    dispatched on the device code (`rtho.devices`); d0..d5 are `device_coefficients`.

    MR (code 0, z in mm, kN·mm·s inside): d = [α, c0, c1, β, 1/(c0+c1), A] at this current.
    Viscous (1): d0 = c. Friction (2, z dimensionless): d = [f_s, 1/Y, A, β, γ, -].
    """
    if code == 0.0:
        v = v_m_s * 1000.0
        ydot = (d0 * z + d1 * v) * d4
        f_mr = d2 * ydot * 1000.0  # N (mr_damper model, kN·mm·s inside)
        r = v - ydot
        return f_mr, -d3 * abs(r) * z * abs(z) - d3 * r * z * z + d5 * r
    if code == 1.0:
        return d0 * v_m_s, 0.0
    return d0 * z, (d2 * v_m_s - d4 * abs(v_m_s) * z * abs(z) - d3 * v_m_s * z * z) * d1


@numba.njit(cache=True, error_model="numpy", inline="always")
def device_coefficients(dev: np.ndarray, cur: float, cache: np.ndarray) -> None:
    """cache[0:6] = the device's coefficients for `device_rates` at current `cur` (A).

    MR: `rtho.mr_damper.params_at` (skipped while the current is unchanged), then cache holds
    [α, c0, c1, β, i, 1/(c0+c1)]; passive devices: their constant coefficients.
    """
    code = dev[14]
    if code == 0.0:
        params_at(dev, cur, cache)
    elif code == 1.0:
        cache[0] = dev[16]
    else:
        cache[0] = dev[16]
        cache[1] = dev[17]
        cache[2] = dev[18]
        cache[3] = dev[19]
        cache[4] = dev[20]


@numba.njit(cache=True, error_model="numpy", inline="always")
def device_measured_force(dev: np.ndarray, x_dot: float, z: float, cache: np.ndarray) -> float:
    """The load cell's device force (N) at the end of a step (cache from `device_coefficients`)."""
    code = dev[14]
    if code == 0.0:
        return (
            cache[2] * (cache[0] * z + cache[1] * x_dot * 1000.0) / (cache[1] + cache[2]) * 1000.0
        )
    if code == 1.0:
        return cache[0] * x_dot
    return cache[0] * z


# ---------------------------------------------------------------- the actuator carrying it
@numba.njit(cache=True, error_model="numpy", inline="always")
def _act_rhs(
    s0: float,
    s1: float,
    s2: float,
    s3: float,
    s4: float,
    s5: float,
    xc: float,
    p: np.ndarray,
    code: float,
    alpha: float,
    c0: float,
    c1: float,
    beta: float,
    g: float,
    a_bw: float,
) -> tuple[float, float, float, float, float, float]:
    """Derivative of [q, q̇, f_a, x, ẋ, z] at the device coefficients of this current
    (`device_rates`: MR z in mm; the arguments are named after the MR damper's).

    The valve input is x_c - x - p[7]·f_a: the controller's ΔP stabilisation (p[7] = 0 off;
    `actuator_exchange` passes x_c + p[7]·(low-passed f_a), so the feedback is high-passed).
    Scalars in, a tuple out: the RK4 stages stay in registers (no scratch-array traffic).
    """
    a1b0, a2, a3, b1, b2, inv_me = p[0], p[1], p[2], p[3], p[4], p[6]
    f_dev, zdot = device_rates(code, s4, s5, alpha, c0, c1, beta, g, a_bw)
    return (
        s1,
        a1b0 * (xc - s3 - p[7] * s2) - b1 * s1 - b2 * s0,
        s0 - a3 * s2 - a2 * s4,
        s4,
        (s2 - f_dev) * inv_me,
        zdot,
    )


@numba.njit(cache=True, error_model="numpy", inline="always")
def actuator_exchange(
    s: np.ndarray,
    u: np.ndarray,
    p: np.ndarray,
    dev: np.ndarray,
    nsub: int,
    h: float,
    noise: np.ndarray,
    k: int,
    qstep: np.ndarray,
    qrange: np.ndarray,
    meas: np.ndarray,
    work: np.ndarray,
) -> None:
    """Hold u = [x_c (m), i_cmd (A)] over one step with nsub RK4 substeps, then sample sensors.

    s = [q, q̇, f_a, x, ẋ, z, i, f_lp]; `dev` is the device's vector (`rtho.devices`: the MR
    damper's parameters, or a passive device's, which has no current: i stays 0); f_lp is the
    ΔP stabilisation's low-passed actuator force (first order at p[8] rad/s, advanced exactly at
    the start of each substep like the current), so the valve sees -p[7]·(f_a - f_lp), a
    high-passed ΔP feedback. The command is saturated at ±qrange[0] (actuator stroke). `work`
    is (6, 6) scratch; its last row caches the device coefficients at the last current
    (`device_coefficients`), so keep it between steps. The state and the RK4 stages live in
    scalars inside the step (the same operations in the same order as the array form, so the
    same numbers, without the scratch-array loads and stores).
    """
    xc = u[0]
    if xc > qrange[0]:
        xc = qrange[0]
    elif xc < -qrange[0]:
        xc = -qrange[0]
    code = dev[14]
    semi = code == 0.0
    ic = u[1] if semi else 0.0
    cache = work[5]  # MR: [α, c0, c1, β, i, 1/(c0+c1)] (mr_damper.params_at)
    a_bw = dev[12]
    # step-size control (see the module docstring): the z mode at saturation has
    # |λ| ≈ |ẋ - ẏ| sqrt(8 β A) (mm/s) for the MR damper, 2 sqrt(A (β + γ)) |ẋ| / Y for the
    # friction device; refine h until |h λ| <= RK4_HLAMBDA_MAX.
    device_coefficients(dev, s[6], cache)
    if semi:
        lam = max(dev[15], 1000.0 * abs(s[4]) * math.sqrt(8.0 * cache[3] * a_bw))
    else:
        lam = max(dev[15], dev[21] * abs(s[4]))
    n = nsub
    hh = h
    while lam * hh > RK4_HLAMBDA_MAX and n < dev[22] * nsub:
        n *= 2
        hh *= 0.5
    decay = math.exp(-hh / dev[13])
    dp_decay = math.exp(-hh * p[8])
    s0, s1, s2, s3, s4, s5, cur, flp = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]
    xc0 = xc
    half = 0.5 * hh
    sixth = hh / 6.0
    # a passive device's coefficients are constant: [d0..d4] of `device_rates`
    al, c0, c1, be, g = cache[0], cache[1], cache[2], cache[3], cache[4]
    for _ in range(n):
        if semi:
            cur = current_step(cur, ic, decay)
            params_at(dev, cur, cache)
            al, c0, c1, be, g = cache[0], cache[1], cache[2], cache[3], cache[5]
        if p[7] != 0.0:
            flp = s2 + (flp - s2) * dp_decay
            xc = xc0 + p[7] * flp
        a0, a1, a2, a3, a4, a5 = _act_rhs(
            s0, s1, s2, s3, s4, s5, xc, p, code, al, c0, c1, be, g, a_bw
        )
        b0, b1, b2, b3, b4, b5 = _act_rhs(
            s0 + half * a0,
            s1 + half * a1,
            s2 + half * a2,
            s3 + half * a3,
            s4 + half * a4,
            s5 + half * a5,
            xc,
            p,
            code,
            al,
            c0,
            c1,
            be,
            g,
            a_bw,
        )
        c_0, c_1, c_2, c_3, c_4, c_5 = _act_rhs(
            s0 + half * b0,
            s1 + half * b1,
            s2 + half * b2,
            s3 + half * b3,
            s4 + half * b4,
            s5 + half * b5,
            xc,
            p,
            code,
            al,
            c0,
            c1,
            be,
            g,
            a_bw,
        )
        d0, d1, d2, d3, d4, d5 = _act_rhs(
            s0 + hh * c_0,
            s1 + hh * c_1,
            s2 + hh * c_2,
            s3 + hh * c_3,
            s4 + hh * c_4,
            s5 + hh * c_5,
            xc,
            p,
            code,
            al,
            c0,
            c1,
            be,
            g,
            a_bw,
        )
        s0 += sixth * (a0 + 2.0 * b0 + 2.0 * c_0 + d0)
        s1 += sixth * (a1 + 2.0 * b1 + 2.0 * c_1 + d1)
        s2 += sixth * (a2 + 2.0 * b2 + 2.0 * c_2 + d2)
        s3 += sixth * (a3 + 2.0 * b3 + 2.0 * c_3 + d3)
        s4 += sixth * (a4 + 2.0 * b4 + 2.0 * c_4 + d4)
        s5 += sixth * (a5 + 2.0 * b5 + 2.0 * c_5 + d5)
    s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7] = s0, s1, s2, s3, s4, s5, cur, flp
    device_coefficients(dev, s[6], cache)
    f = device_measured_force(dev, s[4], s[5], cache)
    meas[0] = quantize(s[3] + noise[k, 0], qstep[0], qrange[0])
    meas[1] = quantize(f + noise[k, 1], qstep[1], qrange[1])
    meas[2] = s[6]


@numba.njit(cache=True, error_model="numpy")
def ideal_mr_exchange(
    s: np.ndarray, u: np.ndarray, mrp: np.ndarray, nsub: int, h: float, meas: np.ndarray
) -> None:
    """Ideal transfer system (numerical model): the damper moves linearly to u[0] over the step.

    s = [x, z, i, cache(6)] (length 9; s[3:9] caches the current-dependent damper parameters,
    `rtho.mr_damper.params_at`); z and the current advance as in `rtho.mr_damper.mr_step`
    substeps (same arithmetic, decay and parameters computed once instead of per substep).
    No noise.
    """
    if s.shape[0] < 9:
        raise ValueError("ideal_mr_exchange: s needs 9 entries [x, z, i, cache(6)]")
    v = (u[0] - s[0]) / (nsub * h)
    cache = s[3:9]
    decay = math.exp(-h / mrp[13])
    a_bw = mrp[12]
    ic = u[1]
    z = s[1]
    cur = s[2]
    f = 0.0
    for _ in range(nsub):
        cur = current_step(cur, ic, decay)
        params_at(mrp, cur, cache)
        z, f = z_step(z, v, h, cache, a_bw)
    s[0] = u[0]
    s[1] = z
    s[2] = cur
    meas[0] = s[0]
    meas[1] = f
    meas[2] = s[2]


@numba.njit(cache=True, error_model="numpy", inline="always")
def ideal_device_exchange(
    s: np.ndarray, u: np.ndarray, dev: np.ndarray, nsub: int, h: float, meas: np.ndarray
) -> None:
    """Ideal transfer system for any device (`rtho.devices` vector): the device moves linearly
    to u[0] over the step. The MR damper is `ideal_mr_exchange`; a viscous device gives c v at
    the step's velocity; the friction device's z advances with nsub linearly implicit Euler
    steps (as `rtho.mr_damper.z_step`: A-stable for the linearisation, explicit Euler where
    ∂ż/∂z > 0). s = [x, z, i, cache(6)]; a passive device's current stays 0. No noise.
    Inlined into the loop kernels (as `actuator_exchange`): no call, no reference counting.
    """
    code = dev[14]
    if code == 0.0:
        ideal_mr_exchange(s, u, dev, nsub, h, meas)
        return
    v = (u[0] - s[0]) / (nsub * h)
    z = s[1]
    f = 0.0
    if code == 1.0:
        f = dev[16] * v
    else:
        fs, inv_y, a, beta, gamma = dev[16], dev[17], dev[18], dev[19], dev[20]
        av = abs(v)
        for _ in range(nsub):
            az = abs(z)
            rate = (a * v - gamma * av * z * az - beta * v * z * z) * inv_y
            drate = (-gamma * av * 2.0 * az - beta * v * 2.0 * z) * inv_y
            den = 1.0 - h * drate
            if den < 1.0:
                den = 1.0
            z = z + h * rate / den
        f = fs * z
    s[0] = u[0]
    s[1] = z
    s[2] = 0.0
    meas[0] = s[0]
    meas[1] = f
    meas[2] = 0.0


def substeps_for(rate_hz: int, max_substep_s: float | None = None) -> int:
    """Substeps per loop step so that h <= max_substep_s (default MAX_SUBSTEP_S, 1/8192 s)."""
    hmax = MAX_SUBSTEP_S if max_substep_s is None else max_substep_s
    return max(1, math.ceil(1.0 / (rate_hz * hmax) - 1e-12))


# ---------------------------------------------------------------- plant builders
def table_meas_names(stories: int) -> tuple[str, ...]:
    """The table's sensors for a specimen of `stories` floors (2: `TABLE_MEAS_NAMES`)."""
    return (
        "table_disp",
        "table_acc",
        *(f"floor{i + 1}_acc" for i in range(stories)),
        "drive_force",
        *(f"floor{i + 1}_disp" for i in range(stories)),
    )


def table_matrices(
    params: dict[str, float],
    story_k: tuple[float, ...] | None = None,
    zetas: tuple[float, ...] | None = None,
    masses: tuple[float, ...] = TWO_STORY_FLOOR_MASSES_KG,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, B, C, D) of table + specimen; state [x_t, ẋ_t, i, y (k), ẏ (k)].

    Input: displacement command u (m). Outputs in `table_meas_names(k)` order. The specimen:
    floor `masses` (default the seed's two floors), `story_k` (default the seed's), `zetas` its
    own modal damping ratios (default the design model's 5 % in every mode; a case's truth
    passes its bare damping).
    """
    nf = len(masses)
    if story_k is None and zetas is None and tuple(masses) == TWO_STORY_FLOOR_MASSES_KG:
        M_s, C_s, K_s = two_story_specimen()
    else:
        story = story_k if story_k is not None else TWO_STORY_STORY_STIFFNESS_N_M
        M_s = np.diag(masses)
        K_s = _shear(story)
        C_s = modal_damping_matrix(M_s, K_s, np.asarray(zetas if zetas else (0.05,) * nf))
    ma, ka, ca = params["M_a"], params["k_a"], params["c_a"]
    bl, r, ell, kamp, kp = params["Bl"], params["R"], params["L"], params["K_amp"], params["K_p"]
    minv = np.linalg.inv(M_s)
    one = np.ones(nf)
    ns = 3 + 2 * nf
    ys, vs = slice(3, 3 + nf), slice(3 + nf, ns)
    # rows of ẍ_t in terms of the state
    xdd = np.zeros(ns)
    xdd[0] = -ka / ma
    xdd[1] = -ca / ma
    xdd[2] = bl / ma
    xdd[ys] = (one @ K_s) / ma
    xdd[vs] = (one @ C_s) / ma
    A = np.zeros((ns, ns))
    A[0, 1] = 1.0
    A[1] = xdd
    A[2, 0] = -kamp * kp / ell
    A[2, 1] = -bl / ell
    A[2, 2] = -r / ell
    A[ys, vs] = np.eye(nf)
    rel = np.zeros((nf, ns))  # ÿ + 1 ẍ_t = -M_s⁻¹ (C_s ẏ + K_s y)
    rel[:, ys] = -minv @ K_s
    rel[:, vs] = -minv @ C_s
    A[vs] = rel - np.outer(one, xdd)
    B = np.zeros((ns, 1))
    B[2, 0] = kamp * kp / ell
    C = np.zeros((ns, ns))
    C[0, 0] = 1.0
    C[1] = xdd
    C[2 : 2 + nf] = rel
    C[2 + nf, 2] = bl
    for i in range(nf):
        C[3 + nf + i, 0] = 1.0
        C[3 + nf + i, 3 + i] = 1.0
    D = np.zeros((ns, 1))
    return A, B, C, D


def _shear(story_k: tuple[float, ...]) -> np.ndarray:
    """Fixed-base shear stiffness matrix (the same sums as `rtho.structures`)."""
    n = len(story_k)
    K = np.zeros((n, n))
    for i, k in enumerate(story_k):
        K[i, i] += k
        if i > 0:
            K[i - 1, i - 1] += k
            K[i - 1, i] -= k
            K[i, i - 1] -= k
    return K


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (matrix exponential)."""
    n, m = B.shape
    em = np.zeros((n + m, n + m))
    em[:n, :n] = A * dt
    em[:n, n:] = B * dt
    ms = scipy.linalg.expm(em)
    return ms[:n, :n].copy(), ms[:n, n:].copy()


@dataclass
class TablePlant:
    """Discretised case-1 plant with its sensor model, ready for `table_exchange`."""

    Ad: np.ndarray
    Bd: np.ndarray
    Cm: np.ndarray
    Dm: np.ndarray
    noise: np.ndarray
    qstep: np.ndarray
    qrange: np.ndarray
    x: np.ndarray
    params: dict[str, float] = field(default_factory=dict)

    @classmethod
    def build(
        cls,
        rate_hz: int,
        n_steps: int,
        seed: int,
        stroke_m: float,
        noise: bool = True,
        perturb: float = 0.0,
        story_k: tuple[float, ...] = (2810.0, 4080.0),
        zetas: tuple[float, ...] = (0.05, 0.05),
        masses: tuple[float, ...] = TWO_STORY_FLOOR_MASSES_KG,
    ) -> TablePlant:
        """Plant at rate_hz with noise rows for n_steps (+ margin for the ramp-down).

        `perturb` scales the parameters' relative 1σ (0: the nominal plant; True counts as 1).
        `story_k`, `zetas` and the floor `masses` are the specimen's (the case's truth;
        defaults: the seed's design model).
        """
        rng = np.random.default_rng([int(seed), 1])
        p = dict(TABLE_NOMINAL)
        story = tuple(float(k) for k in story_k)
        if perturb:
            rel = 0.02 * float(perturb)  # 2 % 1σ (ours)
            for name in p:
                p[name] *= 1.0 + rel * rng.standard_normal()
            story = tuple(k * (1.0 + rel * rng.standard_normal()) for k in story)
        Ad, Bd, C, D = (
            m.copy()
            for m in _table_discrete(
                tuple(p.items()),
                story,
                int(rate_hz),
                tuple(float(z) for z in zetas),
                tuple(float(m) for m in masses),
            )
        )
        nf = len(masses)
        rows = n_steps + ramp_margin(rate_hz)
        nstd = np.array(
            [TABLE_SENSOR_NOISE["disp"]]
            + [TABLE_SENSOR_NOISE["acc"]] * (1 + nf)
            + [TABLE_SENSOR_NOISE["force"]]
            + [TABLE_SENSOR_NOISE["laser"]] * nf
        )
        nm = 3 + 2 * nf
        nz = _scaled_normal(rng, rows, nstd) if noise else np.zeros((rows, nm))
        full = np.array([stroke_m, *([ACC_RANGE] * (1 + nf)), 1e4, *([1.0] * nf)])
        step = 2.0 * full / ADC16
        if not noise:
            step = np.zeros(nm)
        for i, k in enumerate(story):
            p[f"story_k{i + 1}"] = float(k)
        return cls(Ad, Bd, C, D, nz, step, full, np.zeros(Ad.shape[0]), p)


@functools.lru_cache(maxsize=32)
def _table_discrete(
    params: tuple[tuple[str, float], ...],
    story: tuple[float, ...],
    rate_hz: int,
    zetas: tuple[float, ...] = (0.05, 0.05),
    masses: tuple[float, ...] = TWO_STORY_FLOOR_MASSES_KG,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Ad, Bd, C, D) of `table_matrices` at rate_hz (exact ZOH), cached per parameter set
    (the nominal plant is the same for every test; callers copy the arrays)."""
    A, B, C, D = table_matrices(dict(params), story, zetas, masses)
    Ad, Bd = zoh(A, B, 1.0 / rate_hz)
    return Ad, Bd, C, D


def _scaled_normal(rng: np.random.Generator, rows: int, std: np.ndarray) -> np.ndarray:
    """rng.standard_normal((rows, len(std))) * std: the same numbers, drawn in compiled code.

    numba's np.random.Generator.standard_normal runs numpy's ziggurat on the generator's own
    bit generator (its state advances as numpy's would) and returns the same values as
    numpy's, ≈ 3× faster here because the per-value calls are inlined (tests/unit pin the
    equality).
    """
    out = np.empty((rows, std.size))
    _fill_scaled_normal(rng, np.ascontiguousarray(std, dtype=np.float64), out)
    return out


@numba.njit(cache=True)
def _fill_scaled_normal(rng: np.random.Generator, std: np.ndarray, out: np.ndarray) -> None:
    """out[i, j] = rng.standard_normal() · std[j], row by row (numpy's C order of draws)."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = rng.standard_normal() * std[j]


def ramp_margin(rate_hz: int) -> int:
    """Extra noise rows reserved for a safe-stop ramp (4 s, ours)."""
    return 4 * int(rate_hz)


@dataclass
class ActuatorPlant:
    """The actuator carrying the isolation device, with its sensor model, ready for
    `actuator_exchange`; `dev` is the device's vector (`rtho.devices`)."""

    p: np.ndarray
    dev: np.ndarray
    nsub: int
    h: float
    noise: np.ndarray
    qstep: np.ndarray
    qrange: np.ndarray
    s: np.ndarray
    params: dict[str, float] = field(default_factory=dict)

    @classmethod
    def build(
        cls,
        rate_hz: int,
        n_steps: int,
        seed: int,
        stroke_m: float,
        noise: bool = True,
        perturb: float = 0.0,
        tau_s: float | None = None,
        device: IsolationDevice | None = None,
        dp_stabilization: bool = False,
    ) -> ActuatorPlant:
        """Plant at rate_hz with noise rows for n_steps (+ ramp margin).

        `perturb` scales the benchmark's relative 1σ (0: the nominal plant; True counts as 1).
        `device`: the specimen (default the seed's MR damper with driver lag `tau_s`).
        `dp_stabilization`: the servo controller's ΔP stabilisation is on, with the gains of
        `rtho.rths.servo_design.design` (ΔP gain and raised P gain).
        """
        rng = np.random.default_rng([int(seed), 2])
        p = dict(ACTUATOR_NOMINAL)
        if perturb:
            for name, rel in ACTUATOR_SIGMA_REL.items():
                p[name] = p[name] * (1.0 + float(perturb) * rel * rng.standard_normal())
            p["a3"] = max(p["a3"], 0.1)
        vec = np.array([p[n] for n in ("a1b0", "a2", "a3", "beta1", "beta2", "m_e")])
        kdp = 0.0
        if dp_stabilization:  # gains from the nominal plant (rtho.rths.servo_design)
            a3_eff, p_gain = dp_design(tuple(ACTUATOR_NOMINAL.items()))
            vec[0] *= p_gain
            # the ΔP gain is the rule's own, not scaled by the raised P gain: the valve input
            # is gain·(x_c - x) - k_dp·HP(f_a) as `servo_design.open_loop` designs it
            kdp = dp_gain(ACTUATOR_NOMINAL, a3_eff) / p_gain
        # p[6] = 1/m_e for the derivative kernel; p[7], p[8]: ΔP stabilisation gain and corner
        vec = np.append(vec, [1.0 / p["m_e"], kdp, 2.0 * math.pi * DP_STAB_CORNER_HZ])
        nsub = substeps_for(rate_hz, RK4_MAX_SUBSTEP_S)
        if device is None:
            device = MRDamper.seed(tau_s)
        if device.semi_active:
            dev = device.vector(LAMBDA_FIXED_MAX)
        else:
            lam = passive_lambda_fixed(p, device)
            dev = device.vector(lam)
            nsub = max(nsub, math.ceil(lam / (RK4_HLAMBDA_MAX * rate_hz) - 1e-12))
        rows = n_steps + ramp_margin(rate_hz)
        nstd = np.array([ACT_NOISE["disp"], ACT_NOISE["force"]])
        nz = _scaled_normal(rng, rows, nstd) if noise else np.zeros((rows, 2))
        full = np.array([stroke_m, ACT_FORCE_RANGE_N])
        step = 2.0 * full / ADC18 if noise else np.zeros(2)
        return cls(vec, dev, nsub, 1.0 / (rate_hz * nsub), nz, step, full, np.zeros(8), p)


def _servo_jacobian(
    p: dict[str, float], k: float, c: float, dp: tuple[float, float] | None = None
) -> np.ndarray:
    """The actuator's state matrix on [q, q̇, f_a, x, ẋ] carrying a load k x + c ẋ, its
    position servo closed (x_c = 0). `dp` = (P-gain factor, k_dp m/N): the ΔP stabilisation as
    `actuator_exchange` applies it, the valve input x_c - x - k_dp (f_a - f_lp) with f_lp the
    force low-passed at DP_STAB_CORNER_HZ, and the state gains f_lp."""
    a1b0, a2, a3, b1, b2, me = (p[n] for n in ("a1b0", "a2", "a3", "beta1", "beta2", "m_e"))
    jac = np.array(
        [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [-b2, -b1, 0.0, -a1b0, 0.0],
            [1.0, 0.0, -a3, 0.0, -a2],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 1.0 / me, -k / me, -c / me],
        ]
    )
    if dp is None:
        return jac
    gain, kdp = dp
    corner = 2.0 * math.pi * DP_STAB_CORNER_HZ
    out = np.zeros((6, 6))
    out[:5, :5] = jac
    out[1, 3] = -gain * a1b0
    out[1, 2], out[1, 5] = -a1b0 * kdp, a1b0 * kdp
    out[5, 2], out[5, 5] = corner, -corner
    return out


def passive_lambda_fixed(p: dict[str, float], device: IsolationDevice) -> float:
    """The fastest state-independent mode (1/s) of the actuator carrying a passive device
    linearised at its operating points (`IsolationDevice.operating_points`), × 1.2 (ours, the
    margin of the MR damper's 900 over its scanned 763 1/s), at least LAMBDA_FIXED_MAX."""
    lam = max(
        float(np.max(np.abs(np.linalg.eigvals(_servo_jacobian(p, k, c)))))
        for k, c in device.operating_points().values()
    )
    return max(LAMBDA_FIXED_MAX, 1.2 * lam)


def servo_abscissa(
    device: IsolationDevice, p: dict[str, float] | None = None, dp_stabilization: bool = False
) -> float:
    """The largest real part (1/s) of the actuator's closed position servo carrying `device`
    linearised at its operating points (default: the nominal actuator). Positive: the servo
    cannot hold the device. The valve-controlled servo needs K_v < 2 ζ_h ω_h (Merritt 1967);
    here the hydraulic mode's damping comes almost only from the load (the leakage a3 gives
    ζ_h ≈ 0.004), so the device must damp the piston by more than ≈ K_v m_e = 43 kN·s/m
    (Merritt's bound; with this servo-valve and leakage the crossing is at 36 kN·s/m): the MR
    damper does at every current (its c0 alone), a viscous device only above that, a friction
    device neither sticking nor sliding.

    `dp_stabilization`: with the servo controller's ΔP stabilisation on (the gains of
    `rtho.rths.servo_design.design`, as `ActuatorPlant.build` sets them). Above its 10-Hz
    corner it bleeds valve flow like a leakage a3_eff ≈ 86 1/s, against the raised loop gain
    K_v × 1.37 ≈ 153 1/s: Merritt's criterion with the leakage alone is still missed, so a load
    with no damping (a friction device sliding) stays unstable (+28 1/s instead of +42); the
    viscous crossing falls from 36.4 to 22.7 kN·s/m and a sticking friction device (10-60 kN)
    is stable."""
    q = dict(ACTUATOR_NOMINAL) if p is None else p
    dp = None
    if dp_stabilization:
        a3_eff, p_gain = dp_design(tuple(ACTUATOR_NOMINAL.items()))
        dp = (p_gain, dp_gain(ACTUATOR_NOMINAL, a3_eff))
    return max(
        float(np.max(np.linalg.eigvals(_servo_jacobian(q, k, c, dp)).real))
        for k, c in device.operating_points().values()
    )


__all__ = [
    "ACTUATOR_NOMINAL",
    "ACT_MEAS_NAMES",
    "TABLE_MEAS_NAMES",
    "TABLE_NOMINAL",
    "TWO_STORY_FLOOR_MASSES_KG",
    "ActuatorPlant",
    "TablePlant",
    "actuator_exchange",
    "device_rates",
    "ideal_device_exchange",
    "ideal_mr_exchange",
    "quantize",
    "servo_abscissa",
    "substeps_for",
    "table_exchange",
    "table_matrices",
    "table_meas_names",
    "zoh",
]
