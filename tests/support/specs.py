"""A small numerical PSO study spec, shared by the server's integration and fault tests."""

from __future__ import annotations

from typing import Any

RATE_HZ = 256  # our choice: the lowest rate the spec allows, to keep the suite fast


def small_pso_spec(
    name: str,
    seed: int,
    swarm: int = 3,
    iterations: int = 3,
    record: tuple[str, float] = ("LA02-standin", 0.1),
    rate_hz: int = RATE_HZ,
    pso: dict[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Case 1, numerical, one record (id, scale), a `swarm` × `iterations` PSO (+ `pso`)."""
    return {
        "name": name,
        "case": "two-story",
        "mode": "numerical",
        "rate_hz": rate_hz,
        "records": [{"id": record[0], "scale": record[1]}],
        "optimizer": {
            "name": "pso",
            "seed": seed,
            "settings": {"swarm_size": swarm, "max_iterations": iterations, **(pso or {})},
        },
        **extra,
    }
