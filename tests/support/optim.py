"""Shared check of the optimizer tests: a state round-trip continues exactly like the original."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def assert_continues_identically(opt: Any, clone: Any, evaluate: Callable, steps: int) -> None:
    """Ask both, tell both the same evaluations, `steps` times (or until done); same state."""
    for _ in range(steps):
        if opt.done:
            break
        a, b = opt.ask(), clone.ask()
        assert a == b
        evs = [evaluate(p) for p in a]
        opt.tell(evs)
        clone.tell(evs)
    assert opt.state_dict() == clone.state_dict()
