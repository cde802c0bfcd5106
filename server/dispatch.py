"""Dispatch: agents register, claim tests under a lease, beat their hearts and give tests back.

A claim is one atomic statement (server.queue.claim) that also records the agent's heartbeat;
the job it answers with is the payload of docs/ARCHITECTURE.md, naming its record by id and
sha256 (agents fetch the samples once from GET /api/records/{id}/samples). Records and a
study's job fields are cached: neither changes once written.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Connection
from sqlalchemy.orm import Session

from rtho.validity import Acceptance
from server import queue, storage
from server import statuses as st
from server.config import Settings
from server.db import Database
from server.errors import AgentNameTaken, DomainError, LeaseError, NotFound, NotYours
from server.events import EventBus, emit
from server.lifecycle import Lifecycle, stops_tests
from server.models import Agent, RthsTest, Study, utcnow


@dataclass(frozen=True)
class RecordSamples:
    """A record as agents fetch it: header fields and its samples as little-endian float64."""

    id: str
    name: str
    dt: float
    data: bytes  # acceleration in m/s², unscaled, "<f8"
    sha256: str

    @property
    def header(self) -> dict[str, Any]:
        """What a claimed job carries instead of the samples."""
        return {
            "id": self.id,
            "name": self.name,
            "dt": self.dt,
            "n_samples": len(self.data) // 8,
            "sha256": self.sha256,
        }


def check_owner(
    test: queue.LeaseHolder, owner: int | None, user_id: int | None, lease_token: str
) -> None:
    """Refuse an agent token acting on a test another agent token holds.

    `owner` is the user id of the agent holding the test. A token that is no longer the test's
    lease (the test was re-claimed by another agent after this one's lease expired) is refused
    like any stale lease (LeaseError), so the old holder gives up its result instead of
    retrying a NotYours forever.
    """
    if user_id is None or owner in (None, user_id):
        return
    if test.lease_token != lease_token:
        raise LeaseError(f"lease token is no longer current: test {test.id} was re-claimed")
    raise NotYours(f"test {test.id} is held by another agent")


def check_owned(session: Session, test: RthsTest, user_id: int | None, lease_token: str) -> None:
    """`check_owner` for an ORM test row (looks its agent's owner up)."""
    if user_id is None or test.agent_id is None:
        return
    check_owner(test, storage.agent_owner(session, test.agent_id), user_id, lease_token)


class Dispatch:
    """Hands tests to agents and keeps their leases."""

    def __init__(
        self, db: Database, settings: Settings, bus: EventBus, lifecycle: Lifecycle
    ) -> None:
        self.db = db
        self.settings = settings
        self.bus = bus
        self.lifecycle = lifecycle
        self._records: dict[str, RecordSamples] = {}
        self._study_job_fields: dict[int, dict[str, Any]] = {}

    # -- what never changes -------------------------------------------------------------------

    def record_samples(self, record_id: str, session: Session | None = None) -> RecordSamples:
        """A record's samples and checksum (cached: records never change once stored)."""
        cached = self._records.get(record_id)
        if cached is not None:
            return cached
        if session is None:
            with self.db.read_session() as own:
                return self.record_samples(record_id, own)
        name, dt, acc = storage.load_ground_motion(session, record_id)
        data = np.ascontiguousarray(acc, dtype="<f8").tobytes()
        samples = RecordSamples(record_id, name, float(dt), data, hashlib.sha256(data).hexdigest())
        self._records[record_id] = samples
        return samples

    def job_fields(self, conn: Connection, study_id: int) -> dict[str, Any]:
        """The fields of a study's jobs that come from its (immutable) spec."""
        known = self._study_job_fields.get(study_id)
        if known is None:
            row = storage.job_fields_row(conn, study_id)
            known = {
                "case": row.case,
                "mode": row.mode,
                "rate_hz": int(row.spec.get("rate_hz", 1024)),
                # StudySpec.test_options of the stored spec: loop options + acceptance limits
                "options": {
                    **dict(row.spec.get("options") or {}),
                    "acceptance": dict(row.spec.get("acceptance") or {}),
                },
                "acceptance": Acceptance.model_validate(row.spec.get("acceptance") or {}),
                "case_definition": row.spec.get("case_definition"),  # user-defined cases
            }
            self._study_job_fields[study_id] = known
        return known

    # -- agents ---------------------------------------------------------------------------------

    def register_agent(
        self, name: str, rig_kind: str, capabilities: dict[str, Any], user_id: int | None
    ) -> int:
        """Register (or re-register) an agent; the same token, name and rig kind keep their id.

        An agent is bound to the token that registered it: another agent token naming it gets
        `AgentNameTaken`, so no token can take over another's agent id and tests.
        """
        with self.db.session() as session:
            agent = storage.find_agent(session, name, rig_kind)
            if agent is not None and user_id is not None and agent.user_id not in (None, user_id):
                raise AgentNameTaken(
                    f"agent name {name!r} ({rig_kind}) is registered by another token; "
                    "choose another name"
                )
            if agent is None:
                agent = Agent(
                    name=name,
                    rig_kind=rig_kind,
                    capabilities=capabilities,
                    user_id=user_id,
                    registered_at=utcnow(),
                )
                session.add(agent)
            else:
                agent.capabilities = capabilities
                agent.user_id = agent.user_id if user_id is None else user_id
            agent.last_heartbeat_at = utcnow()
            session.flush()
            emit(
                session,
                "agent.registered",
                None,
                {"agent_id": agent.id, "name": name, "rig_kind": rig_kind},
            )
            agent_id = agent.id
        self.bus.notify()
        return agent_id

    def has_work(self, agent_id: int) -> bool:
        """Whether a test of this agent's rig kind is queued in a running study (read only)."""
        with self.db.read_session() as session:
            rig_kind = storage.agent_rig_kind(session, agent_id)
            if rig_kind is None:
                return True  # let claim() answer NotFound
            return storage.queued_work_exists(session, rig_kind)

    # -- claims ---------------------------------------------------------------------------------

    def claim(
        self, agent_id: int, user_id: int | None = None, claim_key: str | None = None
    ) -> dict[str, Any] | None:
        """Hand the agent its next job (the payload of docs/ARCHITECTURE.md), or None.

        With `claim_key`, a repeat of a claim whose answer was lost answers with the same job
        (`claim_in`)."""
        with self.db.begin() as conn:
            if not self.db.sqlite:
                # A claim is not a measurement: if PostgreSQL crashes before this commit
                # reaches disk, the test is simply still queued and the holder's upload is
                # refused as stale, so the claim need not wait for the WAL flush.
                conn.exec_driver_sql("SET LOCAL synchronous_commit TO OFF")
            job = self.claim_in(conn, agent_id, user_id, claim_key)
        if job is not None:
            self.bus.notify()
        return job

    def claim_in(
        self,
        conn: Connection,
        agent_id: int,
        user_id: int | None,
        claim_key: str | None = None,
        new: bool = True,
    ) -> dict[str, Any] | None:
        """The claim inside the caller's transaction; NotFound / NotYours change nothing.

        With `claim_key`: the test the agent still holds from a claim with that key comes back
        as it was handed out (same token, lease extended: `queue.reclaim`); otherwise a new
        claim records the key. `new=False` only repeats (an upload answered as a duplicate)."""
        # the agent's heartbeat, its owner and rig kind in one statement (only its own agent
        # for an agent token)
        agent = storage.agent_beat(conn, agent_id, user_id, utcnow())
        if agent is None:
            if user_id is not None and storage.agent_owner(conn, agent_id) is not None:
                raise NotYours(f"agent {agent_id} belongs to another token")
            raise NotFound(f"agent {agent_id} not found; register first")
        rig_kind = agent.rig_kind
        lease_s = self.settings.lease_seconds
        claimed = None
        if claim_key is not None:
            claimed = queue.reclaim(conn, agent_id, claim_key, lease_s)
        if claimed is None and new:
            postgres = not self.db.sqlite
            claimed = queue.claim(conn, agent_id, rig_kind, lease_s, postgres, claim_key)
            if claimed is not None:
                emit(
                    conn,
                    "test.claimed",
                    claimed.study_id,
                    {
                        "test_id": claimed.test_id,
                        "agent_id": agent_id,
                        "attempt": claimed.attempt,
                    },
                )
        if claimed is None:
            return None
        fields = self.job_fields(conn, claimed.study_id)
        record = self.record_samples(claimed.record_id)  # cached; records never change
        return {
            "test_id": claimed.test_id,
            "lease_token": claimed.lease_token,
            "lease_seconds": lease_s,
            "lease_expires_at": claimed.lease_expires_at.isoformat(),
            "study_id": claimed.study_id,
            "case": fields["case"],
            "mode": fields["mode"],
            "rig_kind": rig_kind,
            "params": claimed.params,
            "record": record.header,
            "scale": claimed.scale,
            "rate_hz": fields["rate_hz"],
            "seed": claimed.seed,
            "options": dict(fields["options"]),
            "generation": claimed.generation,
            "candidate_index": claimed.candidate_index,
            "record_index": claimed.record_index,
            "attempt": claimed.attempt,
            "case_definition": fields["case_definition"],
        }

    def claim_after(
        self, agent_id: int, user_id: int | None, claim_key: str | None = None
    ) -> dict[str, Any]:
        """`claim` for an upload that asked for its next job: {"next"} (+ "claim_error")."""
        try:
            return {"next": self.claim(agent_id, user_id, claim_key)}
        except DomainError as exc:  # it changed nothing
            return {"next": None, "claim_error": str(exc)}

    # -- leases ---------------------------------------------------------------------------------

    def heartbeat(
        self, test_id: int, lease_token: str, user_id: int | None = None
    ) -> dict[str, Any]:
        """Extend a lease; command "stop" when the study's state stops its tests."""
        with self.db.session() as session:
            test = queue.get_test(session, test_id, for_update=True)
            check_owned(session, test, user_id, lease_token)
            study = session.get(Study, test.study_id)
            assert study is not None
            expires = queue.heartbeat(
                session,
                test,
                lease_token,
                self.settings.lease_seconds,
                revive=study.status == st.HANDING_OUT,
            )
            stop = stops_tests(study.status, study.pause_mode)
        return {"lease_expires_at": expires.isoformat(), "command": "stop" if stop else "continue"}

    def interrupted(
        self, test_id: int, lease_token: str, reason: str, user_id: int | None = None
    ) -> dict[str, Any]:
        """The agent stopped a test before the end: re-queue it whole (or cancel on stop)."""
        with self.db.session() as session:
            study = storage.lock_study(session, storage.study_of_test(session, test_id))
            test = queue.get_test(session, test_id, for_update=True)
            check_owned(session, test, user_id, lease_token)
            requested = study.status in (st.STOPPING, st.PAUSING) and stops_tests(
                study.status, study.pause_mode
            )
            queue.release(
                test, lease_token, refund_attempt=requested, cancel=study.status == st.STOPPING
            )
            emit(
                session,
                "test.interrupted",
                study.id,
                {"test_id": test.id, "reason": reason, "status": test.status},
            )
            self.lifecycle.settle(session, study)
            status = test.status
        self.bus.notify()
        return {"test_id": test_id, "status": status}

    def release_unsent(self, test_id: int, lease_token: str) -> None:
        """Take back a claim whose answer never reached its agent (it hung up while waiting):
        the test is queued again at once with its attempt refunded, never held by nobody."""
        with self.db.session() as session:
            study = storage.lock_study(session, storage.study_of_test(session, test_id))
            test = queue.get_test(session, test_id, for_update=True)
            if test.status != st.CLAIMED or test.lease_token != lease_token:
                return  # already moved on (re-queued, revived or finished)
            queue.release(test, lease_token, refund_attempt=True, cancel=False)
            emit(
                session,
                "test.released",
                study.id,
                {"test_id": test.id, "reason": "the agent hung up before the claim's answer"},
            )
            self.lifecycle.settle(session, study)
        self.bus.notify()
