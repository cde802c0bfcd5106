"""The rig agent's state machine: every legal transition works, every illegal one raises."""

from __future__ import annotations

import itertools
import logging
import threading

import pytest

from rig_agent.state import TRANSITIONS, AgentState, AgentStateMachine, IllegalTransition

ALL = list(AgentState)
LEGAL = [(a, b) for a in ALL for b in sorted(TRANSITIONS[a])]
ILLEGAL = [(a, b) for a, b in itertools.product(ALL, ALL) if b not in TRANSITIONS[a]]


def test_table_covers_every_state_and_names_only_states() -> None:
    assert set(TRANSITIONS) == set(ALL)
    for targets in TRANSITIONS.values():
        assert targets <= set(ALL)
    assert {s.value for s in ALL} == {
        "idle",
        "claiming",
        "preparing",
        "running",
        "safing",
        "uploading",
        "paused",
        "stopping",
        "stopped",
    }


def test_stopped_is_terminal_and_reachable_from_every_state() -> None:
    assert TRANSITIONS[AgentState.STOPPED] == frozenset()
    # every state can eventually reach stopped (running via uploading/safing)
    for start in ALL:
        seen, frontier = {start}, [start]
        while frontier:
            for nxt in TRANSITIONS[frontier.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    frontier.append(nxt)
        assert AgentState.STOPPED in seen, start


def test_running_cannot_be_left_without_safing_or_uploading() -> None:
    # a test is never abandoned: it ends as an upload or as a safe stop + interrupted report
    assert TRANSITIONS[AgentState.RUNNING] == {AgentState.UPLOADING, AgentState.SAFING}


@pytest.mark.parametrize(("current", "requested"), LEGAL, ids=[f"{a}->{b}" for a, b in LEGAL])
def test_legal_transition(current: AgentState, requested: AgentState) -> None:
    m = AgentStateMachine(initial=current)
    old = m.set(requested, "why")
    assert old is current
    assert m.state is requested
    assert m.history[-1][1:] == (current, requested, "why")


@pytest.mark.parametrize(("current", "requested"), ILLEGAL, ids=[f"{a}->{b}" for a, b in ILLEGAL])
def test_illegal_transition_raises(current: AgentState, requested: AgentState) -> None:
    m = AgentStateMachine(initial=current)
    with pytest.raises(IllegalTransition) as info:
        m.set(requested)
    assert info.value.current is current and info.value.requested is requested
    assert repr(current.value) in str(info.value) and repr(requested.value) in str(info.value)
    assert m.state is current  # unchanged
    assert m.history == []


def test_illegal_count_matches_table() -> None:
    n = len(ALL)
    assert len(ILLEGAL) + len(LEGAL) == n * n
    assert len(ILLEGAL) == n * n - sum(len(v) for v in TRANSITIONS.values())


def test_string_names_accepted_and_unknown_state_rejected() -> None:
    m = AgentStateMachine()
    m.set("claiming")
    assert m.state is AgentState.CLAIMING
    with pytest.raises(ValueError):
        m.set("dancing")


def test_a_full_test_cycle_and_logging(caplog: pytest.LogCaptureFixture) -> None:
    hooked: list[tuple[str, str]] = []
    m = AgentStateMachine(
        logging.getLogger("test.state"), hook=lambda a, b, r: hooked.append((a.value, b.value))
    )
    cycle = [
        "claiming",
        "preparing",
        "running",
        "uploading",
        "idle",
        "claiming",
        "paused",
        "idle",
        "claiming",
        "preparing",
        "running",
        "safing",
        "stopping",
        "stopped",
    ]
    with caplog.at_level(logging.INFO, logger="test.state"):
        for s in cycle:
            m.set(s)
    assert m.terminal
    assert [b for _, b in hooked] == cycle
    assert "state running -> safing" in caplog.text
    assert len(m.history) == len(cycle)


def test_concurrent_setters_keep_history_consistent() -> None:
    m = AgentStateMachine()
    errors: list[Exception] = []

    def flip() -> None:
        for _ in range(200):
            try:
                if m.state is AgentState.IDLE:
                    m.set(AgentState.PAUSED)
                else:
                    m.set(AgentState.IDLE)
            except IllegalTransition as exc:  # lost a race: the table caught it
                errors.append(exc)

    threads = [threading.Thread(target=flip) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    hist = m.history
    for (_, _, b, _), (_, c, _, _) in itertools.pairwise(hist):
        assert b is c  # each transition starts where the previous one ended
    for _, a, b, _ in hist:
        assert b in TRANSITIONS[a]
