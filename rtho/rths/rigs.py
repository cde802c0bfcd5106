"""Rig factory: simulated shake table, simulated actuator + isolation device, numerical.

`make_rig(kind, limits=None, **config)` returns an object implementing the Rig protocol
(`rtho.rths.rig`). The simulated rigs also expose their compiled plant kernels and state
(`plant`, `ring`, `ring_index`, `step_index`) so `rtho.rths.loop` can run a whole test inside one
compiled function; `exchange` calls the very same kernels one step at a time.

Default limits:
- sim-shake-table: stroke ±0.158 m and 445 N (seed study, APS 400 as printed; physics reference
  §5.4 doubts the stroke and remembers ±79 mm, so pass `limits` for a stricter table), velocity
  0.8 m/s (ours: a conservative figure for a small long-stroke electrodynamic table).
- sim-actuator-mr: 250 kN (seed study: 250-kN MTS actuator), stroke ±0.25 m and velocity 1.0 m/s
  (ours, typical of a large servo-hydraulic actuator with servo-valve flow limits).
- numerical: nothing physical moves; very loose limits (ours) so only the divergence detector acts.

Config: `sensor_noise` (default True), `perturb_plant` (default False) and the fault options
below (a rig's standing faults, e.g. an agent's `rig_config: {transport_delay_s: 0.05}` for a
slow link), all overridable per test through `RigSetup.options`.

Fault injection (the simulated rigs; per test through `RigSetup.options` or as config, checked
by `check_faults`, `FAULT_OPTIONS` names them):
- `transport_delay_s` T: the command reaches the plant round(T·rate) steps late and the sensors
  come back round(T·rate) steps late (both directions of the link), so the loop sees 2T more;
- `sensor_dropout_s` t_d: the displacement sensor (table LVDT / actuator LVDT, the tracked
  channel) freezes at its last reading before t_d for the rest of the test;
- `gain_error` e: the plant receives (1 + e) × the displacement command (a mis-scaled servo
  or converter calibration).
A rig's identification (`rtho.rths.identification`) prepares it without per-test options, so it
sees the rig's standing faults (config) but not a test's: a fault injected per test is what the
test meets, not what the lab identified.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from rtho.devices import MRDamper
from rtho.lti import discretize
from rtho.rths.plants import (
    ACT_MEAS_NAMES,
    LAMBDA_FIXED_MAX,
    TABLE_MEAS_NAMES,
    ActuatorPlant,
    TablePlant,
    actuator_exchange,
    ideal_device_exchange,
    substeps_for,
    table_exchange,
    table_meas_names,
)
from rtho.rths.rig import ActuatorLimits, RigSetup

#: fault-injection options of the simulated rigs: name -> (default, what it is)
FAULT_OPTIONS: dict[str, tuple[float | None, str]] = {
    "transport_delay_s": (0.0, "extra link delay both ways, s (0 to 0.5)"),
    "sensor_dropout_s": (None, "the displacement sensor freezes from this time on, s (>= 0)"),
    "gain_error": (0.0, "actuator gain x (1 + e), e in (-1, 1)"),
}
MAX_TRANSPORT_DELAY_S = 0.5  # ours: the stability gate's scan range (stability.TAU_SCAN_S)

SAFE_STOP_SPEED = 0.25  # ours: ramp-down speed as a fraction of the velocity limit
SAFE_STOP_HOLD_S = 0.25  # ours: hold at rest after the ramp


@numba.njit(cache=True, error_model="numpy", inline="always")
def delay_line(ring: np.ndarray, ring_index: np.ndarray, cmd: np.ndarray, out: np.ndarray) -> None:
    """Pure command delay of ring.shape[0] steps (FIFO); no delay when the ring is empty."""
    n = ring.shape[0]
    if n == 0:
        for j in range(cmd.shape[0]):
            out[j] = cmd[j]
        return
    p = ring_index[0]
    for j in range(cmd.shape[0]):
        out[j] = ring[p, j]
        ring[p, j] = cmd[j]
    ring_index[0] = (p + 1) % n


@numba.njit(cache=True, error_model="numpy", inline="always")
def sensor_faults(
    k: int,
    raw: np.ndarray,
    fault: np.ndarray,
    mring: np.ndarray,
    mring_index: np.ndarray,
    meas: np.ndarray,
) -> None:
    """Step k's sensors as the loop receives them: dropout, then the return-link delay.

    fault = [gain, dropout step (inf: none), held reading]; raw[0] is the displacement sensor.
    """
    if k >= fault[1]:
        raw[0] = fault[2]
    else:
        fault[2] = raw[0]
    delay_line(mring, mring_index, raw, meas)


def check_faults(
    options: dict[str, Any], defaults: dict[str, Any] | None = None
) -> tuple[float, float, float]:
    """(transport delay s, dropout time s or inf, gain error) from options, else `defaults`
    (a rig's own, same names); ValueError names the option."""
    merged: dict[str, Any] = {name: default for name, (default, _) in FAULT_OPTIONS.items()}
    merged.update(defaults or {})
    merged.update({k: options[k] for k in FAULT_OPTIONS if k in options})
    delay = merged["transport_delay_s"]
    drop = merged["sensor_dropout_s"]
    gain = merged["gain_error"]
    try:
        delay, gain = float(delay), float(gain)
        drop = math.inf if drop is None else float(drop)
    except (TypeError, ValueError):
        raise ValueError(
            "transport_delay_s, sensor_dropout_s and gain_error must be numbers, got "
            f"{merged['transport_delay_s']!r}, {merged['sensor_dropout_s']!r}, "
            f"{merged['gain_error']!r}"
        ) from None
    if not (math.isfinite(delay) and 0.0 <= delay <= MAX_TRANSPORT_DELAY_S):
        raise ValueError(
            f"transport_delay_s must be in [0, {MAX_TRANSPORT_DELAY_S:g}] s, got {delay}"
        )
    if math.isnan(drop) or drop < 0.0:
        raise ValueError(f"sensor_dropout_s must be a time >= 0 s, got {drop}")
    if not (math.isfinite(gain) and -1.0 < gain < 1.0):
        raise ValueError(f"gain_error must be in (-1, 1), got {gain}")
    return delay, drop, gain


@numba.njit(cache=True, error_model="numpy", _nrt=False)  # type: ignore[call-overload]  # numba's stubs lack _nrt
def command_extremes(last: float, commands: np.ndarray) -> tuple[float, float]:
    """(max |c_k|, max |c_k - c_{k-1}|) over commands (c_{-1} = last), in one pass; NaN
    propagates as in np.max."""
    peak = 0.0
    step = 0.0
    prev = last
    for c in commands:
        a = abs(c)
        if a > peak or a != a:
            peak = a
        d = abs(c - prev)
        if d > step or d != d:
            step = d
        prev = c
    return peak, step


@numba.njit(cache=True, error_model="numpy")
def num3_step(
    s: np.ndarray, ag: float, Ad: np.ndarray, Bd: np.ndarray, Cout: np.ndarray, y: np.ndarray
) -> None:
    """Linear structure: y = outputs(s) for ground acc ag, then s ← Ad s + Bd [ag, 0]."""
    n = s.shape[0]
    for r in range(Cout.shape[0]):
        acc = 0.0
        for j in range(n):
            acc += Cout[r, j] * s[j]
        y[r] = acc
    tmp = np.empty(n)
    for i in range(n):
        acc = Bd[i, 0] * ag
        for j in range(n):
            acc += Ad[i, j] * s[j]
        tmp[i] = acc
    for i in range(n):
        s[i] = tmp[i]


class _SimRigBase:
    """Shared bookkeeping of the simulated rigs."""

    kind: str
    command_names: tuple[str, ...]
    measurement_names: tuple[str, ...]
    exchange: Callable[[np.ndarray], np.ndarray]  # each rig's step (safe_stop ramps through it)

    def __init__(
        self,
        limits: ActuatorLimits,
        sensor_noise: bool = True,
        perturb_plant: bool = False,
        transport_delay_s: float = 0.0,
        sensor_dropout_s: float | None = None,
        gain_error: float = 0.0,
    ) -> None:
        self.faults = {
            "transport_delay_s": transport_delay_s,
            "sensor_dropout_s": sensor_dropout_s,
            "gain_error": gain_error,
        }
        check_faults(self.faults)
        self.limits = limits
        self.sensor_noise = bool(sensor_noise)
        self.perturb_plant = bool(perturb_plant)
        self.setup: RigSetup | None = None
        self.step_index = 0
        self.max_abs_command = 0.0
        self.max_abs_rate = 0.0
        self.limit_violations = 0
        self._last_cmd = 0.0
        self.ring = np.zeros((0, 1))
        self.ring_index = np.zeros(1, dtype=np.int64)
        self.mring = np.zeros((0, 1))
        self.mring_index = np.zeros(1, dtype=np.int64)
        self.fault = np.array([1.0, math.inf, 0.0])
        self.closed = False

    def _options(self, setup: RigSetup) -> tuple[bool, float]:
        """(sensor noise?, perturbation scale: 0 without perturb_plant, else perturb_scale)."""
        noise = bool(setup.options.get("sensor_noise", self.sensor_noise))
        perturb = bool(setup.options.get("perturb_plant", self.perturb_plant))
        scale = float(setup.options.get("perturb_scale", 1.0))
        if not (math.isfinite(scale) and scale > 0.0):
            raise ValueError(f"perturb_scale must be a finite number > 0, got {scale}")
        return noise, scale if perturb else 0.0

    def _reset(self, setup: RigSetup, n_cmd: int, n_meas: int = 0) -> None:
        if not (isinstance(setup.rate_hz, int | np.integer) and setup.rate_hz > 0):
            raise ValueError(f"setup.rate_hz must be a positive integer, got {setup.rate_hz!r}")
        if setup.n_steps < 0:
            raise ValueError(f"setup.n_steps must be >= 0, got {setup.n_steps}")
        self.setup = setup
        self.step_index = 0
        self.max_abs_command = 0.0
        self.max_abs_rate = 0.0
        self.limit_violations = 0
        self._last_cmd = 0.0
        from rtho.spec import check_params

        check_params(setup.case, setup.params, require_all=False)
        delay, drop, gain = check_faults(setup.options, self.faults)
        nd = round(delay * setup.rate_hz)
        self.ring = np.zeros((nd, n_cmd))
        self.ring_index = np.zeros(1, dtype=np.int64)
        self.mring = np.zeros((nd if n_meas else 0, max(n_meas, 1)))
        self.mring_index = np.zeros(1, dtype=np.int64)
        drop_step = math.ceil(drop * setup.rate_hz - 1e-9) if math.isfinite(drop) else math.inf
        self.fault = np.array([1.0 + gain, float(drop_step), 0.0])
        self.closed = False

    def _guard(self, command: np.ndarray) -> np.ndarray:
        """Validate; clip to the stroke and velocity limits (counted as violations)."""
        if self.setup is None:
            raise RuntimeError(f"{self.kind}: prepare() must be called before exchange()")
        cmd = np.array(command, dtype=np.float64).reshape(-1)
        if cmd.shape != (len(self.command_names),):
            raise ValueError(
                f"{self.kind}: command must have {len(self.command_names)} values "
                f"{self.command_names}, got shape {np.shape(command)}"
            )
        if not np.all(np.isfinite(cmd)):
            raise ValueError(f"{self.kind}: command contains NaN or inf")
        dt = 1.0 / self.setup.rate_hz
        lim = self.limits
        x = float(cmd[0])
        clipped = min(max(x, -lim.stroke_m), lim.stroke_m)
        dmax = lim.velocity_m_s * dt
        clipped = min(max(clipped, self._last_cmd - dmax), self._last_cmd + dmax)
        if clipped != x:
            self.limit_violations += 1
        cmd[0] = clipped
        self.note_commands(np.array([clipped]))
        return cmd

    def note_commands(self, commands: np.ndarray) -> None:
        """Record the largest command and rate that reached the plant (fast path too)."""
        if commands.size == 0 or self.setup is None:
            return
        cmds = np.ascontiguousarray(commands, dtype=np.float64).reshape(-1)
        peak, step = command_extremes(self._last_cmd, cmds)
        self.max_abs_command = max(self.max_abs_command, float(peak))
        rate = step * self.setup.rate_hz
        self.max_abs_rate = max(self.max_abs_rate, float(rate))
        self._last_cmd = float(cmds[-1])

    def _row(self) -> int:
        rows = self._noise_rows()
        return min(self.step_index, rows - 1)

    def _noise_rows(self) -> int:
        """Rows of pre-drawn sensor noise; every simulated rig class defines its own."""
        raise NotImplementedError(f"{type(self).__name__} must define _noise_rows")

    def safe_stop(self, last_command: np.ndarray) -> None:
        """Ramp the displacement command to 0 at 25 % of the velocity limit, then hold 0.25 s."""
        if self.setup is None or self.closed:
            return
        del last_command  # the rig knows what it last sent; ramp from there
        rate = self.setup.rate_hz
        speed = SAFE_STOP_SPEED * self.limits.velocity_m_s
        n_ramp = math.ceil(abs(self._last_cmd) / (speed / rate)) + 1
        n_hold = int(SAFE_STOP_HOLD_S * rate)
        cmd = np.zeros(len(self.command_names))
        x0 = self._last_cmd
        for j in range(1, n_ramp + n_hold + self.ring.shape[0] + 1):
            cmd[0] = x0 * max(0.0, 1.0 - j / n_ramp)
            self.exchange(cmd)

    def close(self) -> None:
        """Release the plant arrays."""
        self.closed = True


class SimShakeTable(_SimRigBase):
    """Case 1: simulated table + specimen (`rtho.rths.plants`), displacement command in m."""

    kind = "sim-shake-table"
    command_names = ("table_disp_cmd",)
    measurement_names: tuple[str, ...] = TABLE_MEAS_NAMES

    def prepare(self, setup: RigSetup) -> None:
        """Build the (optionally perturbed) plant and sensor noise for this test's seed."""
        from rtho.cases.two_story import TRUTH

        # the specimen is the case's truth, not its design model (the seed's two-story
        # specimen unless the case carries another)
        truth = getattr(_case(setup), "truth", TRUTH)
        nk = len(truth.floor_masses_kg)
        self.measurement_names = TABLE_MEAS_NAMES if nk == 2 else table_meas_names(nk)
        self._reset(setup, 1, len(self.measurement_names))
        noise, perturb = self._options(setup)
        self.plant = TablePlant.build(
            int(setup.rate_hz),
            int(setup.n_steps),
            int(setup.seed),
            self.limits.stroke_m,
            noise=noise,
            perturb=perturb,
            story_k=truth.story_stiffness_n_m,
            zetas=truth.bare_zetas,
            masses=truth.floor_masses_kg,
        )
        self.meas = np.zeros(len(self.measurement_names))
        self.raw = np.zeros(len(self.measurement_names))
        self._u = np.zeros(1)
        self.work = np.zeros(self.plant.x.shape[0])

    def _noise_rows(self) -> int:
        return self.plant.noise.shape[0]

    def exchange(self, command: np.ndarray) -> np.ndarray:
        """Hold the command one step, return the sensors at the end of the step."""
        cmd = self._guard(command)
        p = self.plant
        delay_line(self.ring, self.ring_index, cmd, self._u)
        table_exchange(
            p.x,
            self._u[0] * self.fault[0],
            p.Ad,
            p.Bd,
            p.Cm,
            p.Dm,
            p.noise,
            self._row(),
            p.qstep,
            p.qrange,
            self.raw,
            self.work,
        )
        sensor_faults(
            self.step_index, self.raw, self.fault, self.mring, self.mring_index, self.meas
        )
        self.step_index += 1
        return self.meas.copy()


class SimActuatorMR(_SimRigBase):
    """The isolation-device family: a simulated actuator carrying the case's device (seed case
    2: the 200-kN MR damper); commands [displacement m, current A] (a passive device ignores the
    current). The device is the case's truth (`IsolationDeviceCase.truth_device`), built from
    `RigSetup.case` and its params at every `prepare`; `tau_s` (config) replaces an MR damper's
    driver lag."""

    kind = "sim-actuator-mr"
    command_names = ("actuator_disp_cmd", "damper_current_cmd")
    measurement_names = ACT_MEAS_NAMES

    def __init__(self, limits: ActuatorLimits, tau_s: float | None = None, **kw: Any) -> None:
        super().__init__(limits, **kw)
        self.tau_s = tau_s

    def prepare(self, setup: RigSetup) -> None:
        """Build the (optionally perturbed) plant, the case's specimen device and the sensor
        noise for this test's seed."""
        self._reset(setup, 2, len(ACT_MEAS_NAMES))
        noise, perturb = self._options(setup)
        device = _device_case(setup).truth_device(dict(setup.params))
        if self.tau_s is not None and isinstance(device, MRDamper):
            device = MRDamper((*device.params[:13], float(self.tau_s)))
        self.plant = ActuatorPlant.build(
            int(setup.rate_hz),
            int(setup.n_steps),
            int(setup.seed),
            self.limits.stroke_m,
            noise=noise,
            perturb=perturb,
            device=device,
            dp_stabilization=bool(setup.options.get("dp_stabilization", False)),
        )
        self.meas = np.zeros(3)
        self.raw = np.zeros(3)
        self._u = np.zeros(2)
        self.work = np.zeros((6, 6))

    def _noise_rows(self) -> int:
        return self.plant.noise.shape[0]

    def _guard(self, command: np.ndarray) -> np.ndarray:
        cmd = super()._guard(command)
        cmd[1] = min(max(cmd[1], 0.0), 2.5)  # current driver range 0-2.5 A (physics ref §2.2)
        return cmd

    def exchange(self, command: np.ndarray) -> np.ndarray:
        """Hold [x_c, i_cmd] one step (RK4 substeps), return [disp m, force N, current A]."""
        cmd = self._guard(command)
        p = self.plant
        delay_line(self.ring, self.ring_index, cmd, self._u)
        self._u[0] *= self.fault[0]
        actuator_exchange(
            p.s,
            self._u,
            p.p,
            p.dev,
            p.nsub,
            p.h,
            p.noise,
            self._row(),
            p.qstep,
            p.qrange,
            self.raw,
            self.work,
        )
        sensor_faults(
            self.step_index, self.raw, self.fault, self.mring, self.mring_index, self.meas
        )
        self.step_index += 1
        return self.meas.copy()


class NumericalRig(_SimRigBase):
    """The whole structure numerical, exchanged one step at a time.

    A linear case (the shake-table family): command [ground_acc m/s²], measurements acc_<dof>,
    disp_<dof>, interface_force of the exact (ZOH) linear model. The isolation-device family:
    an ideal transfer system: the case's design device (`rtho.devices`; seed case 2 the MR
    damper of `rtho.mr_damper`) moves linearly to the commanded displacement over the step;
    commands [disp m, current A], measurements [disp, force, current], no noise.
    """

    kind = "numerical"
    command_names: tuple[str, ...] = ("ground_acc",)
    measurement_names: tuple[str, ...] = ()

    def prepare(self, setup: RigSetup) -> None:
        """Build the numerical model for setup.case and setup.params."""
        rate = int(setup.rate_hz)
        case = _case(setup)
        self.linear = case.linear
        if case.linear:
            b = case.building(dict(setup.params))
            A, B, C, D = b.state_space()
            ds = discretize(A, B, C, D, 1.0 / rate, hold="zoh")
            n = b.n
            rows = [*range(2 * n, 3 * n), *range(0, n)]
            self.Ad, self.Bd = ds.Ad, ds.Bd
            cout = np.zeros((2 * n + 1, 2 * n))
            cout[: 2 * n] = C[rows]
            # the interface force: the physical floors' base shear -Σ m_i a_i
            for dof in b.physical_dofs:
                cout[2 * n] -= b.M[dof, dof] * C[2 * n + dof]
            self.Cout = cout
            self.s = np.zeros(2 * n)
            self.command_names = ("ground_acc",)
            self.measurement_names = (
                *(f"acc_{d}" for d in b.dof_names),
                *(f"disp_{d}" for d in b.dof_names),
                "interface_force",
            )
            self._reset(setup, 1)
            self.ring = np.zeros((0, 1))
            self.y = np.zeros(2 * n + 1)
        else:
            self.command_names = ("actuator_disp_cmd", "damper_current_cmd")
            self.measurement_names = ACT_MEAS_NAMES
            self._reset(setup, 2)
            self.ring = np.zeros((0, 2))
            case.building(dict(setup.params))  # validate the model builds
            device = _device_case(setup).design_device(dict(setup.params))
            self.dev = device.vector(LAMBDA_FIXED_MAX)  # λ: the actuator's, unused here
            self.nsub = substeps_for(rate)
            self.h = 1.0 / (rate * self.nsub)
            self.s = np.zeros(9)  # [x, z, i] + parameter cache (plants.ideal_device_exchange)
            self.y = np.zeros(3)

    def _noise_rows(self) -> int:
        return 1

    def exchange(self, command: np.ndarray) -> np.ndarray:
        """One step of the numerical model (see the class docstring)."""
        if self.setup is None:
            raise RuntimeError("numerical: prepare() must be called before exchange()")
        cmd = np.array(command, dtype=np.float64).reshape(-1)
        if cmd.shape != (len(self.command_names),) or not np.all(np.isfinite(cmd)):
            raise ValueError(f"numerical: command must be {len(self.command_names)} finite values")
        if self.linear:
            num3_step(self.s, float(cmd[0]), self.Ad, self.Bd, self.Cout, self.y)
        else:
            cmd = self._guard(cmd)
            cmd[1] = min(max(cmd[1], 0.0), 2.5)
            ideal_device_exchange(self.s, cmd, self.dev, self.nsub, self.h, self.y)
        self.step_index += 1
        return self.y.copy()

    def safe_stop(self, last_command: np.ndarray) -> None:
        """Nothing physical to stop; an ideal device is ramped like a real rig."""
        if self.setup is not None and not getattr(self, "linear", True):
            super().safe_stop(last_command)


def _case(setup: RigSetup) -> Any:
    """The case a rig is prepared for (`rtho.cases`)."""
    from rtho.cases import get_case

    return get_case(setup.case)


def _device_case(setup: RigSetup) -> Any:
    """The case of an actuator rig's setup; ValueError unless it is of the isolation-device
    family (the actuator carries that case's device)."""
    from rtho.cases.isolation_device import IsolationDeviceCase

    case = _case(setup)
    if not isinstance(case, IsolationDeviceCase):
        raise ValueError(
            f"case: {case.id!r} is of the {case.family} family; an actuator rig carries the "
            "device of an isolation-device case"
        )
    return case


@dataclass(frozen=True)
class RigKind:
    """A simulated rig kind: what it is, its default limits (module docstring) and its class."""

    description: str
    limits: ActuatorLimits
    rig: Callable[..., Any]  # (limits, **config) -> the rig


#: the simulated rig kinds, by name (hardware kinds are rig_agent's: `rig_agent.hardware`)
RIG_KINDS: dict[str, RigKind] = {
    "sim-shake-table": RigKind(
        "case 1: simulated electrodynamic shake table + physical 2-DOF specimen",
        ActuatorLimits(stroke_m=0.158, velocity_m_s=0.8, force_n=445.0),
        SimShakeTable,
    ),
    "sim-actuator-mr": RigKind(
        "isolation-device family (case 2): simulated 250-kN servo-hydraulic actuator + the "
        "case's device (seed: the 200-kN MR damper)",
        ActuatorLimits(stroke_m=0.25, velocity_m_s=1.0, force_n=250e3),
        SimActuatorMR,
    ),
    "numerical": RigKind(
        "every case: the whole structure numerical (ideal transfer system)",
        ActuatorLimits(stroke_m=100.0, velocity_m_s=1e3, force_n=1e12),
        NumericalRig,
    ),
}


def make_rig(kind: str, limits: ActuatorLimits | None = None, **config: Any) -> Any:
    """A rig of `kind` (see RIG_KINDS) with `limits` (default per kind) and config options."""
    if kind not in RIG_KINDS:
        raise ValueError(f"kind: unknown rig kind {kind!r}; known: {sorted(RIG_KINDS)}")
    registered = RIG_KINDS[kind]
    lim = limits if limits is not None else registered.limits
    if not isinstance(lim, ActuatorLimits):
        raise ValueError("limits must be an ActuatorLimits")
    return registered.rig(lim, **config)
