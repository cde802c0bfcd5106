"""The validity verdict of one test: may its measurement be scored?

`assess_test(channels, expected=..., acceptance=...)` judges a test from its channels alone and
what its job said (`Expectation`), so the server never takes an agent's word for it. A verdict is
`valid` or lists every failed `Check` with its measured value, limit and unit:

- completeness: the channels the case and rig kind log are present (`rtho.rths.loop`'s channel
  lists), a completed test has the record's duration × rate samples (±1), `t` is strictly
  increasing with step 1/rate, every channel is float32 or float64;
- plausibility: every sample finite, every measured channel within its sensor's range and the
  rig's limits (`SENSOR_RANGES`, from the plant and rig definitions in `rtho.rths`), no measured
  channel flat-lined (a frozen sensor repeats its last reading exactly);
- tracking, RTHS tests only: J1 (delay), J2 (RMS tracking error) and the interface energy error
  (`rtho.rths.tracking`) against the study's `Acceptance`;
- safety: a test with a limit hit or a divergence abort is never valid.

Checks are named by data (`Check.check`): channels, samples, time, dtype, finite, range,
flat_line, J1, J2, interface_energy, safety, status. Pure: no HTTP, no database.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from rtho.channels import Channels
from rtho.rths.rig import ActuatorLimits

# The plant, rig and loop modules (numba) are imported where they are used, so that
# rtho.spec, which takes `Acceptance` from here, stays light to import.


class Acceptance(BaseModel):
    """Tracking acceptance limits of a study's RTHS tests (spec field `acceptance`)."""

    model_config = ConfigDict(extra="forbid")
    # J2 <= 5 %: "tracking error generally within 5 %", the figure the literature gives for a
    # working RTHS platform (rths_anchors §3 and §5, synapsesocial page; doi 10.1177/
    # 1077546320961622 keeps the phase within ±5° to 30 Hz)
    j2_max_pct: float = Field(default=5.0, gt=0.0, le=100.0, description="RMS tracking error, %")
    # |J1| <= 10 ms: the phase lag passivity-based adaptive compensation was shown to handle,
    # 35.6° at 10 Hz ≈ 9.9 ms (doi 10.1177/0959651820945515, rths_anchors §3); a delay beyond
    # what compensators correct (the threshold is our choice; the benchmark's uncompensated
    # actuator lags ≈ 25 ms, rths_anchors §5)
    j1_max_ms: float = Field(default=10.0, gt=0.0, le=1000.0, description="tracking delay, ms")
    # interface energy error <= 3 % (Mosqueda et al. 2007's energy error, rtho.rths.tracking;
    # the limit is ours: nominal and perturbed simulated rigs measure <= 1 %, 20 ms of extra
    # link delay in case 2 3.6-4.8 %)
    interface_energy_max_pct: float = Field(
        default=3.0, gt=0.0, le=100.0, description="interface energy error, %"
    )
    # a frozen sensor: the same reading exactly for longer than this (ours: a 16/18-bit
    # converter with sensor noise never repeats one value for half a second)
    flat_max_s: float = Field(default=0.5, gt=0.0, le=60.0, description="longest flat run, s")


class Check(BaseModel):
    """One failed check: which, on which channel, the measured value against its limit."""

    check: str
    channel: str | None = None
    value: float | None = None
    limit: float | None = None
    unit: str = ""
    message: str


class Verdict(BaseModel):
    """Whether a test may be scored, and every check it failed."""

    valid: bool
    failed: list[Check] = Field(default_factory=list)

    @property
    def reason(self) -> str:
        """The failed checks' messages in one line ("" when valid)."""
        return "; ".join(c.message for c in self.failed)


@dataclass(frozen=True)
class Expectation:
    """What the job said about a test: its case, rig, rate, length, outcome and limits."""

    case: str
    rig_kind: str
    mode: str
    rate_hz: int
    n_samples: int  # the record's duration × rate (the loop's step count)
    status: str = "completed"
    reason: str = ""
    safety_events: Sequence[dict[str, Any]] = ()
    limits: ActuatorLimits | None = None  # None: the rig kind's defaults

    @classmethod
    def for_record(
        cls, *, record_n_samples: int, record_dt: float, rate_hz: int, **fields: Any
    ) -> Expectation:
        """The expectation of a test under a record of `record_n_samples` at `record_dt` s."""
        from rtho.ground_motions import resampled_length

        n = resampled_length(int(record_n_samples), float(record_dt), float(rate_hz))
        return cls(rate_hz=int(rate_hz), n_samples=n, **fields)

    @property
    def duration_s(self) -> float:
        """Record duration at the test's rate, s."""
        return (self.n_samples - 1) / self.rate_hz


@dataclass(frozen=True)
class SensorRange:
    """A measured channel's admissible range (sensor range and rig limits), SI units."""

    lower: float
    upper: float
    unit: str
    what: str


# Safety-event kinds that are a limit hit or a divergence abort: the loop's (rtho.rths.loop)
# and the hardware adapter's (rig_agent.hardware). packet_lost and safe_stop are not.
LIMIT_HIT_EVENTS = frozenset(
    {
        "stroke",
        "velocity",
        "force",
        "tracking_error",
        "drift",
        "non_finite",
        "stroke_limit",
        "velocity_limit",
        "force_limit",
        "non_finite_command",
        "link_lost",
    }
)


def _table_ranges(lim: ActuatorLimits) -> dict[str, SensorRange]:
    # case 1: ±5 g accelerometers (seed: PCB 393B04), table LVDT and command within the stroke;
    # the interface force is the specimen's base shear from its accelerometers
    from rtho.rths.plants import ACC_RANGE
    from rtho.structures import TWO_STORY_FLOOR_MASSES_KG

    shear = sum(TWO_STORY_FLOOR_MASSES_KG) * ACC_RANGE
    acc = SensorRange(-ACC_RANGE, ACC_RANGE, "m/s^2", "±5 g accelerometer")
    stroke = SensorRange(-lim.stroke_m, lim.stroke_m, "m", "table stroke")
    return {
        "acc_base": acc,
        "acc_floor1": acc,
        "acc_floor2": acc,
        "measured_disp": stroke,
        "command": stroke,
        "interface_force": SensorRange(-shear, shear, "N", "base shear of ±5 g on the specimen"),
    }


def _actuator_ranges(lim: ActuatorLimits) -> dict[str, SensorRange]:
    # case 2: LVDT and command within the stroke, load cell within its range and the rig's
    # force limit, the damper current within the driver's 0-2.5 A (physics ref §2.2)
    from rtho.mr_damper import I_MAX_A
    from rtho.rths.plants import ACT_FORCE_RANGE_N

    force = min(ACT_FORCE_RANGE_N, lim.force_n)
    stroke = SensorRange(-lim.stroke_m, lim.stroke_m, "m", "actuator stroke")
    cell = SensorRange(-force, force, "N", "load cell range and force limit")
    return {
        "measured_disp": stroke,
        "command": stroke,
        "damper_force": cell,
        "interface_force": cell,
        "damper_current": SensorRange(0.0, I_MAX_A, "A", "current driver range"),
    }


# Registered per rig kind: channel -> admissible range, from the rig's limits.
SENSOR_RANGES: dict[str, Callable[[ActuatorLimits], dict[str, SensorRange]]] = {
    "sim-shake-table": _table_ranges,
    "shake-table": _table_ranges,
    "sim-actuator-mr": _actuator_ranges,
    "actuator-mr": _actuator_ranges,
    "numerical": lambda lim: {},
}
# Channels read from a sensor (a frozen sensor flat-lines them), per rig kind.
MEASURED: dict[str, tuple[str, ...]] = {
    "sim-shake-table": ("acc_base", "acc_floor1", "acc_floor2", "measured_disp"),
    "shake-table": ("acc_base", "acc_floor1", "acc_floor2", "measured_disp"),
    "sim-actuator-mr": ("measured_disp", "damper_force"),
    "actuator-mr": ("measured_disp", "damper_force"),
    "numerical": (),
}


def required_channels(case: str, rig_kind: str) -> tuple[str, ...]:
    """The channels a test of `case` on `rig_kind` must hold: what the loop logs
    (rtho.rths.loop); for a numerical rig the response (t, ground_acc, acc_*, disp_*), which
    `rtho.numerical` gives too."""
    from rtho.cases import get_case

    spec = get_case(case).channels(rig_kind == "numerical")
    names = tuple(name for name, _ in spec)
    if rig_kind == "numerical":  # a model run: the response it is scored on
        return tuple(n for n in names if n in ("t", "ground_acc") or n[:4] in ("acc_", "disp"))
    return names


def longest_flat_run(values: np.ndarray) -> int:
    """Length (samples) of the longest run of exactly repeated values."""
    v = np.asarray(values)
    if v.size < 2:
        return int(v.size)
    change = np.flatnonzero(v[1:] != v[:-1])
    edges = np.concatenate(([-1], change, [v.size - 1]))
    return int(np.max(np.diff(edges)))


@dataclass
class _Judge:
    """Collects failed checks."""

    failed: list[Check] = field(default_factory=list)

    def fail(self, check: str, message: str, **fields: Any) -> None:
        clean = {
            k: (
                float(v)
                if isinstance(v, int | float | np.number) and k in ("value", "limit")
                else v
            )
            for k, v in fields.items()
        }
        for k in ("value", "limit"):
            if isinstance(clean.get(k), float) and not math.isfinite(clean[k]):
                clean[k] = None
        self.failed.append(Check(check=check, message=message, **clean))


def _safety(expected: Expectation, judge: _Judge) -> None:
    hits = [e for e in expected.safety_events if str(e.get("kind")) in LIMIT_HIT_EVENTS]
    if expected.status == "aborted" or hits:
        kinds = sorted({str(e.get("kind")) for e in hits}) or ["abort"]
        why = expected.reason or ", ".join(kinds)
        judge.fail(
            "safety",
            f"safety: {expected.status} test with a limit hit or divergence ({why})",
            value=float(len(hits)),
            limit=0.0,
            unit="events",
        )


def _completeness(ch: Channels, expected: Expectation, judge: _Judge) -> bool:
    """False when the channels are too incomplete to judge further."""
    missing = [n for n in required_channels(expected.case, expected.rig_kind) if n not in ch]
    if missing:
        judge.fail(
            "channels",
            f"channels: missing {', '.join(missing)} (case {expected.case}, rig {expected.rig_kind})",
            value=float(len(missing)),
            limit=0.0,
            unit="channels",
        )
    for name, values in ch.data.items():
        if values.dtype not in (np.float32, np.float64):
            judge.fail(
                "dtype",
                f"dtype: channel {name} is {values.dtype}, not float32 or float64",
                channel=name,
            )
    n = ch.n_samples
    if expected.status == "completed" and abs(n - expected.n_samples) > 1:
        judge.fail(
            "samples",
            f"samples: {n} samples, the job's {expected.duration_s:.3f} s at "
            f"{expected.rate_hz} Hz needs {expected.n_samples} (±1)",
            value=n,
            limit=expected.n_samples,
            unit="samples",
        )
    step = 1.0 / expected.rate_hz
    rate_ok = math.isclose(ch.dt, step, rel_tol=1e-6)
    if not rate_ok:
        judge.fail(
            "time",
            f"time: channels sampled every {ch.dt:.6g} s, the job's rate {expected.rate_hz} Hz "
            f"needs {step:.6g} s",
            channel="t",
            value=ch.dt,
            limit=step,
            unit="s",
        )
    if "t" in ch and n >= 2 and ch["t"].dtype.kind == "f":
        t = ch["t"]
        d = np.diff(t)
        if not np.all(d > 0.0):
            judge.fail(
                "time",
                "time: t is not strictly increasing",
                channel="t",
                value=float(np.min(d)),
                limit=0.0,
                unit="s",
            )
        elif rate_ok:
            # every step and the whole span within a quarter step of 1/rate (a float32 t
            # holds k/rate to 24 bits: ≤ 4 µs off at 60 s)
            off = max(
                float(np.max(np.abs(d - step))),
                abs(float(t[-1]) - float(t[0]) - (n - 1) * step),
            )
            if off > 0.25 * step:
                judge.fail(
                    "time",
                    f"time: t departs from a step of 1/{expected.rate_hz} s by {off:.3g} s",
                    channel="t",
                    value=off,
                    limit=0.25 * step,
                    unit="s",
                )
    return not missing and n > 0


def _plausibility(
    ch: Channels, expected: Expectation, acceptance: Acceptance, judge: _Judge
) -> None:
    for name, values in ch.data.items():
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            bad = int(np.count_nonzero(~np.isfinite(values)))
            judge.fail(
                "finite",
                f"finite: channel {name} has {bad} non-finite samples",
                channel=name,
                value=bad,
                limit=0,
                unit="samples",
            )
    from rtho.rths.rigs import RIG_KINDS

    registered = RIG_KINDS.get(expected.rig_kind)
    limits = expected.limits or (registered.limits if registered is not None else None)
    ranges = SENSOR_RANGES[expected.rig_kind](limits) if limits is not None else {}
    for name, rng in ranges.items():
        if name not in ch or ch[name].size == 0:
            continue
        v = ch[name]
        lo, hi = float(np.min(v)), float(np.max(v))  # NaN: the finite check reports it
        if lo < rng.lower or hi > rng.upper:
            value, limit = (hi, rng.upper) if hi > rng.upper else (lo, rng.lower)
            judge.fail(
                "range",
                f"range: {name} reaches {value:.4g} {rng.unit}, outside {rng.what} "
                f"[{rng.lower:.4g}, {rng.upper:.4g}]",
                channel=name,
                value=value,
                limit=limit,
                unit=rng.unit,
            )
    max_run = max(2, math.ceil(acceptance.flat_max_s * expected.rate_hz))
    for name in MEASURED.get(expected.rig_kind, ()):
        if name not in ch:
            continue
        run = longest_flat_run(ch[name])
        if run > max_run:
            judge.fail(
                "flat_line",
                f"flat_line: {name} holds one value for {run / expected.rate_hz:.3f} s "
                f"(limit {acceptance.flat_max_s} s): a frozen sensor",
                channel=name,
                value=run / expected.rate_hz,
                limit=acceptance.flat_max_s,
                unit="s",
            )


def tracking_of(ch: Channels) -> dict[str, float]:
    """J1_ms, J2_pct (and J1_signed_ms, J3_pct) and interface_energy_pct of an RTHS test."""
    from rtho.rths.tracking import interface_energy_error_pct, tracking_criteria

    xt, xm = ch["target_disp"], ch["measured_disp"]
    out = tracking_criteria(xt, xm, ch.dt)
    out["interface_energy_pct"] = interface_energy_error_pct(xt, xm, ch["interface_force"], ch.dt)
    return out


def _tracking(ch: Channels, acceptance: Acceptance, judge: _Judge) -> None:
    crit = tracking_of(ch)
    rows = (
        ("J1", abs(crit["J1_signed_ms"]), acceptance.j1_max_ms, "ms", "tracking delay |J1|"),
        ("J2", crit["J2_pct"], acceptance.j2_max_pct, "%", "RMS tracking error J2"),
        (
            "interface_energy",
            crit["interface_energy_pct"],
            acceptance.interface_energy_max_pct,
            "%",
            "interface energy error",
        ),
    )
    for check, value, limit, unit, what in rows:
        if not (math.isfinite(value) and value <= limit):
            judge.fail(
                check,
                f"{check}: {what} {value:.3g} {unit} over its limit {limit:g} {unit}",
                value=value,
                limit=limit,
                unit=unit,
            )


def assess_test(
    channels: Channels | None,
    *,
    expected: Expectation,
    acceptance: Acceptance | None = None,
) -> Verdict:
    """The verdict of one test from its channels and its job (see the module docstring)."""
    acceptance = acceptance or Acceptance()
    judge = _Judge()
    if expected.status == "refused":
        judge.fail("status", f"status: refused, no measurement ({expected.reason or 'no reason'})")
        return Verdict(valid=False, failed=judge.failed)
    _safety(expected, judge)
    if channels is None or channels.n_samples == 0:
        judge.fail(
            "samples",
            "samples: the upload holds no samples",
            value=0,
            limit=expected.n_samples,
            unit="samples",
        )
        return Verdict(valid=False, failed=judge.failed)
    complete = _completeness(channels, expected, judge)
    _plausibility(channels, expected, acceptance, judge)
    finite = not any(c.check == "finite" for c in judge.failed)
    rths = expected.mode != "numerical" and expected.rig_kind != "numerical"
    if rths and complete and finite and channels.n_samples > 60:
        # J1's correlation is 51 dot products of the whole record: on a busy machine OpenBLAS's
        # threads spin-wait for each (a case-2 verdict took 28 ms of CPU instead of ~3 ms), so it
        # runs on one BLAS thread, as the loop does (its per-process controller)
        from rtho.rths.loop import _blas_controller

        with _blas_controller().limit(limits=1, user_api="blas"):
            _tracking(channels, acceptance, judge)
    return Verdict(valid=not judge.failed, failed=judge.failed)
