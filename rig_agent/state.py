"""The rig agent's state machine: a literal transition table, logged transitions under a lock.

Modelled on bluesky's ``RunEngineStateMachine`` (a literal "from: [valid to]" table, every change
logged under a lock, an error for anything not in the table). The agent has one instance and every
part of it that changes what the agent is doing goes through `AgentStateMachine.set`.

States (what the agent is doing):

``idle``       between tests, ready to claim (also right after start and registration)
``claiming``   asking the server for one test
``preparing``  has a job: fetching the identification, building the request, readying the rig
``running``    the fixed-step real-time loop is running (main thread)
``safing``     the test was stopped (server "stop", lease lost, second SIGINT, fault): the rig is
               being brought to rest and the test reported as interrupted
``uploading``  delivering finished results from the durable outbox to the server
``paused``     backing off: no test to run, or the server unreachable; polls again later
``stopping``   leaving: closing the rig and the client after SIGTERM/SIGINT or ``--once``
``stopped``    terminal; nothing leaves it
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from enum import StrEnum


class AgentState(StrEnum):
    """What the agent is doing (see the module docstring)."""

    IDLE = "idle"
    CLAIMING = "claiming"
    PREPARING = "preparing"
    RUNNING = "running"
    SAFING = "safing"
    UPLOADING = "uploading"
    PAUSED = "paused"
    STOPPING = "stopping"
    STOPPED = "stopped"


S = AgentState

#: The literal transition table: from state -> states it may move to. Anything else is illegal.
TRANSITIONS: dict[AgentState, frozenset[AgentState]] = {
    S.IDLE: frozenset({S.CLAIMING, S.UPLOADING, S.PAUSED, S.STOPPING}),
    S.CLAIMING: frozenset({S.PREPARING, S.PAUSED, S.IDLE, S.STOPPING}),
    S.PREPARING: frozenset({S.RUNNING, S.SAFING, S.IDLE, S.STOPPING}),
    S.RUNNING: frozenset({S.UPLOADING, S.SAFING}),
    S.SAFING: frozenset({S.IDLE, S.STOPPING}),
    S.UPLOADING: frozenset({S.IDLE, S.PAUSED, S.STOPPING}),
    S.PAUSED: frozenset({S.CLAIMING, S.UPLOADING, S.IDLE, S.STOPPING}),
    S.STOPPING: frozenset({S.STOPPED}),
    S.STOPPED: frozenset(),
}


#: Transitions of the idle polling cycle, logged at DEBUG so a waiting agent does not flood the
#: lab log (every other transition is logged at INFO).
QUIET: frozenset[tuple[AgentState, AgentState]] = frozenset(
    {(S.IDLE, S.CLAIMING), (S.CLAIMING, S.PAUSED), (S.PAUSED, S.IDLE), (S.CLAIMING, S.IDLE)}
)


class IllegalTransition(RuntimeError):
    """A state change that the transition table does not allow."""

    def __init__(self, current: AgentState, requested: AgentState) -> None:
        allowed = ", ".join(sorted(s.value for s in TRANSITIONS[current])) or "nothing (terminal)"
        super().__init__(
            f"illegal agent state transition {current.value!r} -> {requested.value!r}; "
            f"from {current.value!r} the agent may go to: {allowed}"
        )
        self.current = current
        self.requested = requested


StateHook = Callable[[AgentState, AgentState, str], None]


class AgentStateMachine:
    """Holds the agent's state; `set` checks the table, logs the change and keeps a history.

    Thread safety: `set`, `state` and `history` take one lock, so the heartbeat thread and signal
    handlers may read the state while the main thread changes it.
    """

    def __init__(
        self,
        logger: logging.Logger | None = None,
        hook: StateHook | None = None,
        initial: AgentState = AgentState.IDLE,
    ) -> None:
        self._state = AgentState(initial)
        self._lock = threading.RLock()
        self._log = logger or logging.getLogger("rig_agent.state")
        self._hook = hook
        self._history: list[tuple[float, AgentState, AgentState, str]] = []

    @property
    def state(self) -> AgentState:
        """The current state."""
        with self._lock:
            return self._state

    @property
    def history(self) -> list[tuple[float, AgentState, AgentState, str]]:
        """(unix time s, from, to, reason) of every transition so far."""
        with self._lock:
            return list(self._history)

    def can(self, new: AgentState | str) -> bool:
        """Whether moving to `new` is allowed from the current state."""
        with self._lock:
            return AgentState(new) in TRANSITIONS[self._state]

    def set(self, new: AgentState | str, reason: str = "") -> AgentState:
        """Move to `new` (raise IllegalTransition if the table forbids it); return the old state."""
        target = AgentState(new)
        with self._lock:
            old = self._state
            if target not in TRANSITIONS[old]:
                raise IllegalTransition(old, target)
            self._state = target
            self._history.append((time.time(), old, target, reason))
            suffix = f" ({reason})" if reason else ""
            level = logging.DEBUG if (old, target) in QUIET else logging.INFO
            self._log.log(level, "state %s -> %s%s", old.value, target.value, suffix)
            if self._hook is not None:
                self._hook(old, target, reason)
            return old

    @property
    def terminal(self) -> bool:
        """True once the agent is stopped."""
        return self.state is AgentState.STOPPED
