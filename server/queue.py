"""The leased job queue: claim, heartbeat, complete, interrupt and recover tests.

Delivery is at least once, accounting exactly once:

- `claim` is one atomic statement. PostgreSQL: a CTE `SELECT ... FOR UPDATE OF tests SKIP LOCKED`
  feeding `UPDATE ... RETURNING`, so concurrent claimers never wait on or take the same row.
  SQLite: the write transaction already holds the database write lock (`BEGIN IMMEDIATE`, see
  server.db), and `UPDATE ... WHERE id = (SELECT ... LIMIT 1) RETURNING` claims one row.
  Only tests of the agent's rig kind whose study is `running` are handed out.
- Each claim issues a fresh random lease token and an expiry (`lease_seconds` from now, server
  UTC clock). `heartbeat` extends it only for the current token.
- A claim may carry the agent's claim key. Its answer can be lost on the wire after the commit
  (a cut link); the agent then repeats the claim with the same key and `reclaim` answers with
  the claim that key made (same test, same token, lease extended), so the test is neither held
  by nobody until its lease runs out nor claimed twice.
- A result is stored once, only with the current token (`store_result`, on the test row
  read by `lock_for_result` under its row lock); the same upload again (same token, same
  sha256) is answered as a success without a second copy; any other token is stale
  (`LeaseError`).
- `recover_expired` puts tests whose lease ran out back in the queue (the attempt counter was
  raised at claim time); a test that has used `max_attempts` claims becomes `failed` and the
  lifecycle scores its candidate as infeasible ("no measurement", see server.lifecycle).
- A re-queued test keeps its last lease token until someone claims it again. So an agent that
  was cut off (server down, network) and comes back before the test is re-claimed can still
  deliver its result (its token is still the current one), or revive the lease with a heartbeat
  while the study runs. Once re-claimed, the old token is stale: 409.

These functions work on a caller's Session or (hot paths) Core Connection and never commit;
server.dispatch and server.intake wrap them in one transaction together with the study
bookkeeping.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Protocol

from sqlalchemy import Connection, bindparam, insert, or_, select, update
from sqlalchemy.orm import Session

from server import statuses as st
from server.errors import LeaseError, NotFound
from server.models import Agent, AnyRow, Result, RthsTest, Study, table_of, utcnow

QUEUED, CLAIMED, COMPLETED = st.QUEUED, st.CLAIMED, st.TEST_COMPLETED
FAILED, CANCELLED, FINISHED = st.FAILED, st.CANCELLED, st.TEST_FINISHED


@dataclass(frozen=True)
class Claim:
    """A claimed test row and its lease, fresh or repeated (`reclaim`); the job fields come
    back with it."""

    test_id: int
    lease_token: str
    lease_expires_at: datetime
    attempt: int
    study_id: int
    params: dict[str, Any]
    record_id: str
    scale: float
    seed: int
    generation: int
    candidate_index: int
    record_index: int


def _claim_statement(postgres: bool) -> Any:
    """The claim as one prebuilt Core UPDATE ... RETURNING (built once: hot path)."""
    tests, studies = table_of(RthsTest), table_of(Study)
    pick = (
        select(tests.c.id)
        .join(studies, studies.c.id == tests.c.study_id)
        .where(
            tests.c.status == QUEUED,
            tests.c.rig_kind == bindparam("kind"),
            studies.c.status == st.HANDING_OUT,
        )
        .order_by(tests.c.id)
        .limit(1)
    )
    if postgres:
        candidate = pick.with_for_update(skip_locked=True, of=tests).cte("candidate")
        stmt = update(tests).where(tests.c.id == candidate.c.id)
    else:
        stmt = update(tests).where(tests.c.id == pick.scalar_subquery(), tests.c.status == QUEUED)
    # the job's fields come back with the claim: one statement, no second read of the row
    return stmt.values(
        status=CLAIMED,
        agent_id=bindparam("agent"),
        lease_token=bindparam("token"),
        claim_key=bindparam("key"),
        lease_expires_at=bindparam("expires"),
        claimed_at=bindparam("now"),
        attempts=tests.c.attempts + 1,
    ).returning(*_job_columns(tests))


def _job_columns(tests: Any) -> tuple[Any, ...]:
    """The claimed row's job fields, in `Claim`'s order after its token and expiry."""
    return (
        tests.c.id,
        tests.c.attempts,
        tests.c.study_id,
        tests.c.params,
        tests.c.record_id,
        tests.c.scale,
        tests.c.seed,
        tests.c.generation,
        tests.c.candidate_index,
        tests.c.record_index,
    )


def _reclaim_statement() -> Any:
    """The repeat of a keyed claim: extend the lease of the agent's test claimed with that key."""
    tests = table_of(RthsTest)
    return (
        update(tests)
        .where(
            tests.c.agent_id == bindparam("agent"),
            tests.c.claim_key == bindparam("key"),
            tests.c.status == CLAIMED,
        )
        .values(lease_expires_at=bindparam("expires"))
        .returning(tests.c.lease_token, *_job_columns(tests))
    )


_CLAIM = {False: _claim_statement(False), True: _claim_statement(True)}
_RECLAIM = _reclaim_statement()
_TESTS, _AGENTS, _RESULTS = table_of(RthsTest), table_of(Agent), table_of(Result)
_INSERT_RESULT = insert(_RESULTS)
# The upload's row read: the test under its row lock (PostgreSQL FOR UPDATE OF tests; SQLite's
# BEGIN IMMEDIATE already holds the write lock) with the user id of its holder's agent.
_LOCK_FOR_RESULT = (
    select(
        _TESTS.c.id,
        _TESTS.c.study_id,
        _TESTS.c.status,
        _TESTS.c.lease_token,
        _TESTS.c.agent_id,
        _TESTS.c.generation,
        _TESTS.c.candidate_index,
        _TESTS.c.result_sha256,
        _AGENTS.c.user_id.label("owner"),
        # what the provenance record (server.provenance) takes from the rows, in this one read
        _TESTS.c.params,
        _TESTS.c.record_id,
        _TESTS.c.record_index,
        _TESTS.c.scale,
        _TESTS.c.seed,
        _AGENTS.c.name.label("agent_name"),
        _AGENTS.c.rig_kind.label("agent_rig_kind"),
        _AGENTS.c.capabilities.label("agent_capabilities"),
    )
    .select_from(_TESTS.outerjoin(_AGENTS, _AGENTS.c.id == _TESTS.c.agent_id))
    .where(_TESTS.c.id == bindparam("tid"))
    .with_for_update(of=_TESTS)
)
_PRIOR_TOKEN = select(_RESULTS.c.lease_token).where(_RESULTS.c.test_id == bindparam("tid"))
_MARK_COMPLETED = (
    update(_TESTS)
    .where(_TESTS.c.id == bindparam("tid"))
    .values(
        status=COMPLETED,
        result_sha256=bindparam("sha"),
        finished_at=bindparam("now"),
        lease_expires_at=None,
    )
)


def claim(
    conn: Connection,
    agent_id: int,
    rig_kind: str,
    lease_seconds: float,
    postgres: bool,
    claim_key: str | None = None,
) -> Claim | None:
    """Atomically claim the oldest queued test of `rig_kind` in a running study (or None),
    recording the agent's `claim_key` with the lease.

    The caller checked the agent (server.dispatch.Dispatch.claim also records its heartbeat).
    """
    now = utcnow()
    token = secrets.token_urlsafe(24)
    expires = now + timedelta(seconds=lease_seconds)
    params = {
        "kind": rig_kind,
        "agent": agent_id,
        "token": token,
        "key": claim_key,
        "expires": expires,
        "now": now,
    }
    row = conn.execute(_CLAIM[postgres], params).first()
    return None if row is None else _claim_of(token, expires, row)


def reclaim(conn: Connection, agent_id: int, claim_key: str, lease_seconds: float) -> Claim | None:
    """The test this agent still holds from its claim with `claim_key`, its lease extended
    (the same token), or None when that claim is no longer held (or was never made)."""
    expires = utcnow() + timedelta(seconds=lease_seconds)
    params = {"agent": agent_id, "key": claim_key, "expires": expires}
    row = conn.execute(_RECLAIM, params).first()
    return None if row is None else _claim_of(row[0], expires, row[1:])


def _claim_of(token: str, expires: datetime, row: Any) -> Claim:
    """A Claim from the `_job_columns` of a claimed row."""
    return Claim(
        test_id=row[0],
        lease_token=token,
        lease_expires_at=expires,
        attempt=row[1],
        study_id=row[2],
        params=dict(row[3]),
        record_id=row[4],
        scale=float(row[5]),
        seed=int(row[6]),
        generation=row[7],
        candidate_index=row[8],
        record_index=row[9],
    )


def get_test(session: Session, test_id: int, for_update: bool = False) -> RthsTest:
    """The test row or NotFound."""
    stmt = select(RthsTest).where(RthsTest.id == test_id)
    if for_update:
        stmt = stmt.with_for_update()
    test = session.execute(stmt).scalar_one_or_none()
    if test is None:
        raise NotFound(f"test {test_id} not found")
    return test


class LeaseHolder(Protocol):
    """What a lease check reads of a test: an ORM RthsTest or a `lock_for_result` row."""

    id: int
    status: str
    lease_token: str | None


def check_lease(test: LeaseHolder, lease_token: str, allow_requeued: bool = False) -> None:
    """Refuse (LeaseError) a token that is not the test's current lease."""
    ok_status = test.status == CLAIMED or (allow_requeued and test.status == QUEUED)
    if not ok_status or test.lease_token is None:
        raise LeaseError(
            f"test {test.id} is {test.status}, not claimed: the lease is no longer "
            "valid (it expired and the test was re-queued, or it is finished)"
        )
    if not secrets.compare_digest(test.lease_token, lease_token):
        raise LeaseError(f"stale lease token for test {test.id}: it was re-claimed since")


def heartbeat(
    session: Session, test: RthsTest, lease_token: str, lease_seconds: float, revive: bool = False
) -> datetime:
    """Extend the lease of a claimed test held with `lease_token`; returns the new expiry.

    With `revive`, a test re-queued after its lease expired but not re-claimed since is claimed
    again by the same holder (same token).
    """
    check_lease(test, lease_token, allow_requeued=revive)
    now = utcnow()
    if test.status == QUEUED:
        test.status = CLAIMED
        test.attempts += 1
    test.lease_expires_at = now + timedelta(seconds=lease_seconds)
    if test.agent_id is not None:
        session.execute(
            update(Agent).where(Agent.id == test.agent_id).values(last_heartbeat_at=now)
        )
    return test.lease_expires_at


def release(test: RthsTest, lease_token: str, *, refund_attempt: bool, cancel: bool) -> None:
    """The agent gave the test back (interrupted): re-queue it whole, or cancel it.

    A test already re-queued by lease expiry (token still current) is simply released.
    """
    check_lease(test, lease_token, allow_requeued=True)
    if test.status == QUEUED:
        refund_attempt = False  # the expiry already put it back; its claim stays counted
    test.status = CANCELLED if cancel else QUEUED
    test.lease_token = None
    test.lease_expires_at = None
    test.agent_id = None
    if refund_attempt:
        test.attempts = max(0, test.attempts - 1)


def lock_for_result(conn: Connection, test_id: int) -> AnyRow:
    """The test row for a result upload, under its row lock (one Core statement), or NotFound.

    Fields: id, study_id, status, lease_token, agent_id, generation, candidate_index,
    result_sha256, `owner` (the user id of the agent holding it, None if none), and for the
    provenance record params, record_id, record_index, scale, seed, agent_name,
    agent_rig_kind, agent_capabilities.
    """
    row = conn.execute(_LOCK_FOR_RESULT, {"tid": test_id}).first()
    if row is None:
        raise NotFound(f"test {test_id} not found")
    return row


def store_result(
    conn: Connection,
    test: AnyRow,
    meta: dict[str, Any],
    blob: bytes,
    store_blob: Any,
    metrics: dict[str, Any],
    digest: str | None = None,
    failed: list[dict[str, Any]] | None = None,
) -> bool:
    """Record the result of `test` (a `lock_for_result` row, held with meta["lease_token"])
    exactly once; True if it was already there (an identical repeat: nothing written).

    `store_blob(bytes, sha256) -> sha256` writes the channels; `metrics` are the server's own,
    recomputed from the channels; `digest` is the blob's sha256 when the caller already
    computed it from these very bytes; `failed` the checks its verdict failed (a refused
    test's; a result with failed checks is stored as not valid). Prebuilt Core statements only
    (hot path).
    """
    token = str(meta.get("lease_token") or "")
    digest = digest or hashlib.sha256(blob).hexdigest()
    if test.status == COMPLETED:
        prior = conn.execute(_PRIOR_TOKEN, {"tid": test.id}).scalar_one()
        if prior == token and test.result_sha256 == digest:
            return True
        raise LeaseError(
            f"test {test.id} already has a result (from another lease or with different channels)"
        )
    check_lease(test, token, allow_requeued=True)
    sha = store_blob(blob, digest)
    now = utcnow()
    conn.execute(
        _INSERT_RESULT,
        {
            "test_id": test.id,
            "lease_token": token,
            "status": str(meta.get("status") or "completed"),
            "reason": meta.get("reason"),
            "metrics": metrics,
            "agent_metrics": dict(meta.get("metrics") or {}),
            "tracking": dict(meta.get("tracking") or {}),
            "timing": dict(meta.get("timing") or {}),
            "safety_events": list(meta.get("safety_events") or []),
            "blob_sha256": sha,
            "bytes": len(blob),
            "created_at": now,
            "valid": not failed,
            "failed": list(failed or []),
        },
    )
    conn.execute(_MARK_COMPLETED, {"tid": test.id, "sha": sha, "now": now})
    return False


def extend_live_leases(conn: Connection, until: datetime) -> int:
    """Give every claimed test a lease until at least `until` (the start-up grace); returns
    how many leases were extended.

    A server that was down could not take heartbeats or results, so the holders' leases ran
    out through no fault of theirs; their agents retry from their outboxes within a lease
    period, and re-queuing at once would hand those tests to other agents first.
    """
    result = conn.execute(
        update(_TESTS)
        .where(
            _TESTS.c.status == CLAIMED,
            or_(_TESTS.c.lease_expires_at.is_(None), _TESTS.c.lease_expires_at < until),
        )
        .values(lease_expires_at=until)
    )
    return int(result.rowcount or 0)


def expired_study_ids(session: Session, now: datetime | None = None) -> list[int]:
    """Studies that have at least one claimed test whose lease ran out."""
    now = now or utcnow()
    rows = session.execute(
        select(RthsTest.study_id)
        .where(RthsTest.status == CLAIMED, RthsTest.lease_expires_at < now)
        .distinct()
    ).scalars()
    return sorted(rows)


def recover_expired(
    session: Session, study_id: int, max_attempts: int, now: datetime | None = None
) -> list[tuple[int, str]]:
    """Re-queue (or fail, after `max_attempts` claims) the expired tests of one study.

    Returns (test_id, new_status) pairs. The caller holds the study lock.
    """
    now = now or utcnow()
    tests = (
        session.execute(
            select(RthsTest)
            .where(
                RthsTest.study_id == study_id,
                RthsTest.status == CLAIMED,
                RthsTest.lease_expires_at < now,
            )
            .with_for_update()
        )
        .scalars()
        .all()
    )
    changed: list[tuple[int, str]] = []
    for test in tests:
        if test.attempts >= max_attempts:
            test.status = FAILED
            test.fail_reason = (
                f"lease expired on each of {test.attempts} attempts "
                f"(max_attempts={max_attempts}); last agent {test.agent_id}"
            )
            test.finished_at = now
            test.lease_token = None
        else:
            test.status = QUEUED  # keeps lease_token and agent_id until re-claimed
        test.lease_expires_at = None
        changed.append((test.id, test.status))
    return changed
