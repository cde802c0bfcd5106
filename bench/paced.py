"""Paced-loop timing: lateness of each step against its wall-clock deadline at 1024 Hz.

Run `python -m bench.paced [--quick] [--seconds S] [--case two-story]` from the repository root.
One simulated RTHS test (`run_test(..., paced=True)`, the sim-shake-table rig of case 1 by
default, or the sim-actuator-mr rig of case 2) runs for 60 s (`--quick`: 10 s) of LA02-standin,
zero-padded when the record is shorter. The loop records, per step, how late it started against
its absolute `time.perf_counter` deadline; this bench reads `TestResult.timing` (p50 / p99 / max
lateness, overruns = steps later than one period) and, from the full per-step data, the count of
steps later than 1 ms (the target's overrun). A warm-up run first compiles the loop and
identifies the plant. The per-step lateness array is read from the same run by wrapping
`rtho.rths.loop.timing_stats` in this process (`_LatenessTap`). Writes
`bench/results/paced.json`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.common import Row, report

RATE_HZ = 1024
TARGET_P99_US = 100.0  # the brief: p99 lateness < 100 µs
OVERRUN_S = 1e-3  # the brief: no step more than 1 ms late
CASES = {
    "two-story": ({"cb": 50.0}, 0.1),
    "five-story-mr": ({"eta": 0.272, "omega_f": 4.2327}, 0.2),
}


def padded_record(seconds: float) -> Any:
    """LA02-standin, cut or zero-padded to `seconds` (the loop runs the whole record)."""
    from rtho.catalog import load_record
    from rtho.ground_motions import GroundMotion

    rec = load_record("LA02-standin")
    n = round(seconds / rec.dt) + 1
    acc = np.zeros(n)
    m = min(n, rec.acc.size)
    acc[:m] = rec.acc[:m]
    return GroundMotion(f"LA02-standin ({seconds:g} s)", rec.dt, acc, rec.source, rec.description)


class _LatenessTap:
    """Wraps `rtho.rths.loop.timing_stats` in this process to keep the per-step lateness array.

    `TestResult.timing` only has the summary (p50 / p99 / max, overruns > one period); the
    target counts steps later than 1 ms, so the bench keeps the array the loop passes to
    `timing_stats` (same run, same numbers; the loop itself is not changed).
    """

    def __init__(self) -> None:
        self.last: np.ndarray | None = None

    def __enter__(self) -> _LatenessTap:
        import rtho.rths.loop as loop

        self._loop = loop
        self._orig = loop.timing_stats

        def tapped(lateness_s: Any, *args: Any, **kwargs: Any) -> dict[str, Any]:
            self.last = None if lateness_s is None else np.array(lateness_s, dtype=np.float64)
            return self._orig(lateness_s, *args, **kwargs)

        loop.timing_stats = tapped
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.timing_stats = self._orig


def run_paced(case: str, seconds: float) -> dict[str, Any]:
    """Warm-up (unpaced, short), then one paced test; timing figures."""
    from rtho.rths.loop import TestRequest, run_test

    params, scale = CASES[case]
    warm = run_test(TestRequest(case, "rths", params, padded_record(2.0), scale, RATE_HZ))
    warm_p = run_test(
        TestRequest(case, "rths", params, padded_record(1.0), scale, RATE_HZ, paced=True)
    )
    request = TestRequest(case, "rths", params, padded_record(seconds), scale, RATE_HZ, paced=True)
    with _LatenessTap() as tap:
        t0 = time.perf_counter()
        res = run_test(request)
        wall = time.perf_counter() - t0
    timing = dict(res.timing)
    late = tap.last
    late_over_1ms = None
    extra: dict[str, Any] = {}
    if late is not None and late.size:
        late_over_1ms = int(np.count_nonzero(late > OVERRUN_S))
        extra = {
            "p999_lateness_s": float(np.percentile(late, 99.9)),
            "steps_over_100us": int(np.count_nonzero(late > 100e-6)),
            "worst_steps": [
                {"step": int(k), "lateness_s": float(late[k])} for k in np.argsort(late)[-5:][::-1]
            ],
        }
    return {
        "case": case,
        "status": res.status,
        "reason": res.reason,
        "warm_status": [warm.status, warm_p.status],
        "seconds": seconds,
        "wall_s": wall,
        "timing": {k: v for k, v in timing.items() if k != "lateness_s"},
        "steps_over_1ms": late_over_1ms,
        **extra,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="10 s instead of 60 s")
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--case", choices=sorted(CASES), default="two-story")
    args = parser.parse_args(argv)
    seconds = args.seconds or (10.0 if args.quick else 60.0)
    r = run_paced(args.case, seconds)
    t = r["timing"]
    period = 1.0 / RATE_HZ
    max_late = float(t.get("max_lateness_s", float("nan")))
    overruns_1ms = r["steps_over_1ms"]
    if overruns_1ms is None:
        # without per-step data: zero is certain only if even the worst step was < 1 ms late
        overruns_1ms = 0 if max_late <= OVERRUN_S else None
    rows = [
        Row("test status", None, note=f"{r['status']}: {r['reason']}"),
        Row("steps", float(t.get("steps", 0)), fmt="{:.0f}", note=f"{seconds:g} s at {RATE_HZ} Hz"),
        Row("p50 lateness", 1e6 * float(t.get("p50_lateness_s", float("nan"))), "µs", fmt="{:.1f}"),
        Row(
            "p99 lateness",
            1e6 * float(t.get("p99_lateness_s", float("nan"))),
            "µs",
            TARGET_P99_US,
            "lower",
            "{:.1f}",
        ),
        Row("max lateness", 1e6 * max_late, "µs", 1e6 * OVERRUN_S, "at_most", "{:.1f}"),
        Row(
            f"steps later than one period ({1e6 * period:.0f} µs)",
            float(t.get("overruns", 0)),
            fmt="{:.0f}",
            note="TestResult.timing['overruns']",
        ),
        Row(
            "steps later than 1 ms",
            None if overruns_1ms is None else float(overruns_1ms),
            target=1.0,
            better="lower",
            fmt="{:.0f}",
            note=(
                "from the per-step lateness of the same run"
                if r["steps_over_1ms"] is not None
                else "no per-step data: known only when max < 1 ms"
            ),
        ),
        Row("wall time of the paced test", r["wall_s"], "s", fmt="{:.2f}"),
    ]
    report("paced", f"Paced loop at {RATE_HZ} Hz for {seconds:g} s ({args.case}, rths)", rows, r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
