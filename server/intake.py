"""Intake: verify an uploaded result, store it and accept it (or keep it as invalid).

`Intake.upload` is the API's path for one upload, in one worker-thread hop: `check` refuses
what could not be accepted before anything is decoded (and bounds decoding by what the test
can hold), `verify` checks the checksum and the channels file and recomputes the metrics (no
DB), and `accept` judges the channels (`rtho.validity.assess_test`) and stores a valid result
once under the test's row lock, or keeps an invalid one (`_reject`), then advances the study
if the upload finished its generation.

Validity: what the test should hold comes from its job, never from the agent. An invalid
upload (completed or aborted) is kept as an `invalid_results` row with its reason, never
scored, refused with `InvalidTest` naming the failed checks, and its test re-queued (or
`failed` on its last attempt). A test the stability gate refused is re-queued the same way but
does not count towards needs_attention. A candidate's second invalid upload whose test was
re-queued puts a running study in `needs_attention` (server.lifecycle).

An upload may also claim the uploader's next job (`claim_next`): the claim (same statement and
rules as `Dispatch.claim`) runs in the accepting transaction, or right after the study advanced
when that upload completed the generation; a duplicate upload never claims.
"""

from __future__ import annotations

import hashlib
import math
import secrets
from dataclasses import dataclass
from typing import Any

from rtho.channels import Channels, ChannelsFormatError
from rtho.objectives import channel_metrics
from rtho.rths.rig import ActuatorLimits
from rtho.validity import Expectation, Verdict, assess_test
from rtho_client.codec import encode_json, to_json
from server import queue, storage
from server import statuses as st
from server.blobs import BlobStore
from server.config import Settings
from server.db import Database
from server.dispatch import Dispatch, check_owned, check_owner
from server.errors import BadResult, DomainError, InvalidTest, LeaseError, NotFound
from server.events import EventBus, emit
from server.lifecycle import Lifecycle
from server.models import InvalidResult, utcnow
from server.provenance import ProvenanceWriter

#: most channels a test's file may hold, for the decoding bound (our choice: case 2 logs 22)
MAX_CHANNELS = 64
#: slack of that bound: samples beyond the record's duration, and bytes of meta and headers
SAMPLE_MARGIN_S, BYTE_MARGIN = 1.0, 1 << 20


@dataclass
class Upload:
    """A verified result upload, ready for the transaction."""

    meta: dict[str, Any]
    blob: bytes
    metrics: dict[str, Any]
    sha256: str | None = None  # of `blob`, computed by `verify`
    channels: Channels | None = None  # decoded by `verify`, judged by `accept`


def registered_limits(capabilities: dict[str, Any] | None) -> ActuatorLimits | None:
    """The limits an agent registered for its rig (None: the rig kind's defaults)."""
    lim = (capabilities or {}).get("limits")
    if not isinstance(lim, dict):
        return None
    try:
        return ActuatorLimits(
            float(lim["stroke_m"]), float(lim["velocity_m_s"]), float(lim["force_n"])
        )
    except (KeyError, TypeError, ValueError):
        return None


class Intake:
    """Takes results in: verifies, stores and accepts them."""

    def __init__(
        self,
        db: Database,
        blobs: BlobStore,
        settings: Settings,
        bus: EventBus,
        lifecycle: Lifecycle,
        dispatch: Dispatch,
    ) -> None:
        self.db = db
        self.blobs = blobs
        self.settings = settings
        self.bus = bus
        self.lifecycle = lifecycle
        self.dispatch = dispatch
        self.provenance = ProvenanceWriter(
            lambda record_id: dispatch.record_samples(record_id).header
        )

    def upload(
        self,
        test_id: int,
        meta: dict[str, Any],
        blob: bytes,
        user_id: int | None = None,
        claim_next: int | None = None,
        claim_key: str | None = None,
    ) -> dict[str, Any]:
        """`check`, `verify` then `accept` (the API's path: one worker-thread hop)."""
        budget = self.check(test_id, str(meta.get("lease_token") or ""), user_id)
        upload = self.verify(meta, blob, budget)
        return self.accept(test_id, upload, user_id, claim_next, claim_key)

    def check(self, test_id: int, lease_token: str, user_id: int | None) -> int:
        """Refuse an upload that could not be accepted (NotFound / NotYours / LeaseError) before
        anything is decoded; returns the most bytes the test's channels may inflate to.

        That bound is the record's duration at the study's rate (plus `SAMPLE_MARGIN_S`) times
        `MAX_CHANNELS` float64 channels, plus `BYTE_MARGIN`. `accept` checks the lease again
        under the test's row lock.
        """
        with self.db.begin_read() as conn:
            row = storage.upload_check_row(conn, test_id)
            if row is None:
                raise NotFound(f"test {test_id} not found")
            check_owner(row, row.owner, user_id, lease_token)
            if row.status == st.TEST_COMPLETED:
                if row.result_token is None or not secrets.compare_digest(
                    row.result_token, lease_token
                ):
                    raise LeaseError(f"test {test_id} already has a result (another lease)")
            else:
                try:
                    queue.check_lease(row, lease_token, allow_requeued=True)
                except LeaseError:
                    # a repeat of an upload judged invalid: `_reject` answers it the same way
                    if not storage.invalid_of_lease(conn, test_id, lease_token):
                        raise
            rate_hz = self.dispatch.job_fields(conn, row.study_id)["rate_hz"]
        record = self.dispatch.record_samples(row.record_id)
        samples = math.ceil((record.header["n_samples"] * record.dt + SAMPLE_MARGIN_S) * rate_hz)
        return samples * MAX_CHANNELS * 8 + BYTE_MARGIN

    def verify(self, meta: dict[str, Any], blob: bytes, max_bytes: int | None = None) -> Upload:
        """Check the checksum and the channels file and recompute the metrics (no DB).

        Every result but an interruption must carry a readable channels file (an aborted
        test's partial record is kept and served like any other); `max_bytes` bounds what it
        may inflate to (`check`)."""
        digest = hashlib.sha256(blob).hexdigest()
        claimed = meta.get("channels_sha256")
        if not claimed:
            raise BadResult("meta.channels_sha256 is required")
        if str(claimed).lower() != digest:
            raise BadResult(
                f"meta.channels_sha256 {claimed} does not match the uploaded channels ({digest})"
            )
        if not meta.get("lease_token"):
            raise BadResult("meta.lease_token is required")
        status = str(meta.get("status") or st.RUN_COMPLETED)
        if status not in (*st.RUN_OUTCOMES, st.INTERRUPTED):
            raise BadResult("meta.status must be completed, aborted, refused or interrupted")
        metrics: dict[str, Any] = {}
        if status == st.INTERRUPTED:
            return Upload(meta=meta, blob=blob, metrics=metrics, sha256=digest)
        try:
            channels = Channels.from_npz_bytes(blob, max_bytes)
        except ChannelsFormatError as exc:
            raise BadResult(f"channels: {exc}") from exc
        # the verdict (`accept`) judges samples, finiteness and the rest; metrics of what it
        # will refuse are kept with the invalid result
        if status in (st.RUN_COMPLETED, st.ABORTED) and channels.n_samples > 1:
            try:
                metrics = to_json(channel_metrics(channels, compiled=False))
            except (ValueError, KeyError):
                metrics = {}
        return Upload(meta=meta, blob=blob, metrics=metrics, sha256=digest, channels=channels)

    def judge(self, test_id: int, upload: Upload) -> tuple[Any, Verdict]:
        """The test's row (`storage.judge_row`) and the verdict on its upload (rtho.validity).

        What the test should hold comes from its job, never from the agent: the study's case,
        mode, rate and acceptance, the record's length, the rig kind and the limits its agent
        registered (the kind's defaults otherwise); only the outcome (status, reason, safety
        events) is the agent's report, and it can only make a test invalid.
        """
        with self.db.begin_read() as conn:
            row = storage.judge_row(conn, test_id)
            if row is None:
                raise NotFound(f"test {test_id} not found")
            fields = self.dispatch.job_fields(conn, row.study_id)
        record = self.dispatch.record_samples(row.record_id)
        meta = upload.meta
        expected = Expectation.for_record(
            record_n_samples=len(record.data) // 8,
            record_dt=record.dt,
            rate_hz=fields["rate_hz"],
            case=fields["case"],
            rig_kind=row.rig_kind,
            mode=fields["mode"],
            status=str(meta.get("status") or st.RUN_COMPLETED),
            reason=str(meta.get("reason") or ""),
            safety_events=list(meta.get("safety_events") or []),
            limits=registered_limits(row.capabilities),
        )
        verdict = assess_test(upload.channels, expected=expected, acceptance=fields["acceptance"])
        return row, verdict

    def _store_blob_early(self, row: Any, token: str, blob: bytes, digest: str) -> None:
        """Write the channels before the transaction when the lease looks current.

        So no row lock (and on SQLite not the database write lock) is held across the blob's
        fsync. The transaction checks the lease again and finds the blob already stored; a
        blob whose upload is then refused stays unreferenced on disk (content-addressed, so it
        is harmless and never served).
        """
        current = (
            row.status in (st.CLAIMED, st.QUEUED)
            and row.lease_token is not None
            and secrets.compare_digest(row.lease_token, token)
        )
        if current:
            self.blobs.put(blob, digest, verified=True)

    def accept(
        self,
        test_id: int,
        upload: Upload,
        user_id: int | None = None,
        claim_next: int | None = None,
        claim_key: str | None = None,
    ) -> dict[str, Any]:
        """Accept a verified upload once, then advance the study if it finished the generation.

        The result is stored under the test's row lock only, so uploads of one study do not
        queue on one lock; after that commit the study lock is taken only when the generation
        is settled (or the study is pausing / stopping), and scoring, `tell`, the optimizer
        state and the next generation commit together under it.

        `claim_next` (an agent id): a newly accepted result also claims that agent's next job,
        with `Dispatch.claim`'s rules, in the same transaction (or, when this upload completed
        the generation, right after the study advanced); the answer then carries `next` (the
        job or None), with `claim_key` recorded (`Dispatch.claim_in`). A duplicate never claims
        a new test, but with the `claim_key` of the first upload it answers with the job that
        upload claimed (its answer was lost). A refused claim (another token's or an unknown
        agent) leaves the accepted result as it is: `next` is None and `claim_error` says why.
        """
        token = str(upload.meta.get("lease_token") or "")
        dispatch = self.dispatch
        if upload.meta.get("status") == st.INTERRUPTED:
            reason = str(upload.meta.get("reason") or st.INTERRUPTED)
            out: dict[str, Any] = {
                **dispatch.interrupted(test_id, token, reason, user_id),
                "duplicate": False,
            }
            if claim_next is not None:
                out.update(dispatch.claim_after(claim_next, user_id, claim_key))
            return out
        row, verdict = self.judge(test_id, upload)
        if upload.sha256 is not None:
            self._store_blob_early(row, token, upload.blob, upload.sha256)
        failed = [c.model_dump() for c in verdict.failed]
        if not verdict.valid:
            self._reject(test_id, upload, failed, user_id)  # raises InvalidTest
        job: dict[str, Any] | None = None
        claim_error: str | None = None
        with self.db.begin() as conn:
            test = queue.lock_for_result(conn, test_id)
            check_owner(test, test.owner, user_id, token)
            verified = upload.sha256 is not None
            duplicate = queue.store_result(
                conn,
                test,
                upload.meta,
                upload.blob,
                lambda data, sha: self.blobs.put(data, sha, verified=verified),
                upload.metrics,
                digest=upload.sha256,
                failed=failed,
            )
            if not duplicate:
                self.provenance.write(
                    conn,
                    test,
                    to_json(upload.meta.get("agent")),
                    upload.sha256 or hashlib.sha256(upload.blob).hexdigest(),
                )
                emit(
                    conn,
                    "test.completed",
                    test.study_id,
                    {
                        "test_id": test.id,
                        "generation": test.generation,
                        "candidate_index": test.candidate_index,
                        "status": upload.meta.get("status"),
                        "valid": verdict.valid,
                        "failed": failed,
                        "metrics": {
                            k: upload.metrics.get(k)
                            for k in ("peak_abs_acc", "peak_abs_acc_raw", "peak_drift")
                        },
                        # safety events travel with the result so the dashboard can show them
                        "safety_events": list(upload.meta.get("safety_events") or [])[:20],
                    },
                )
            if claim_next is not None and (claim_key is not None or not duplicate):
                try:
                    job = dispatch.claim_in(conn, claim_next, user_id, claim_key, new=not duplicate)
                except DomainError as exc:  # it changed nothing
                    claim_error = str(exc)
            # SQLite serialises writers, so this transaction sees every other finished test
            # and can tell whether the generation is complete; PostgreSQL looks after commit
            due = self.lifecycle.due(conn, test.study_id) if self.db.sqlite else None
        out = {
            "test_id": test_id,
            "status": st.TEST_COMPLETED,
            "duplicate": duplicate,
            "channels_sha256": test.result_sha256 if duplicate else upload.sha256,
        }
        # also on a duplicate: the first may have died before advancing
        advanced = due is not False and self.lifecycle.reconcile_if_due(test.study_id)
        self.bus.notify()
        if claim_next is not None:
            if job is None and claim_error is None and advanced and not duplicate:
                # the new generation
                return {**out, **dispatch.claim_after(claim_next, user_id, claim_key)}
            out["next"] = job
            if claim_error is not None:
                out["claim_error"] = claim_error
        return out

    def _reject(
        self, test_id: int, upload: Upload, failed: list[dict[str, Any]], user_id: int | None
    ) -> None:
        """Keep an invalid upload (never scored), re-queue its test, raise InvalidTest.

        On the test's last attempt the test is `failed` (its candidate scored infeasible, with
        the verdict as reason). A candidate's second invalid upload whose test was re-queued
        puts a running study in `needs_attention`. A test the stability gate refused is
        re-queued too (another rig may run it; a faulty one says nothing of the design) but
        never calls for attention: refused on every attempt it fails and is scored infeasible.
        An identical repeat of an invalid upload changes nothing and is refused the same way.
        """
        token = str(upload.meta.get("lease_token") or "")
        sha = upload.sha256 or hashlib.sha256(upload.blob).hexdigest()
        reason = "; ".join(str(c["message"]) for c in failed)
        lifecycle = self.lifecycle
        with self.db.session() as session:
            study = storage.lock_study(session, storage.study_of_test(session, test_id))
            test = queue.get_test(session, test_id, for_update=True)
            check_owned(session, test, user_id, token)
            if storage.invalid_repeat(session, test_id, token, sha):
                raise InvalidTest(test_id, test.status, failed)
            queue.check_lease(test, token, allow_requeued=True)
            self.blobs.put(upload.blob, sha, verified=upload.sha256 is not None)
            session.add(
                InvalidResult(
                    test_id=test.id,
                    candidate_id=test.candidate_id,
                    lease_token=token,
                    attempt=test.attempts,
                    status=str(upload.meta.get("status") or st.RUN_COMPLETED),
                    reason=reason,
                    failed=encode_json(failed),
                    metrics=encode_json(upload.metrics),
                    tracking=encode_json(dict(upload.meta.get("tracking") or {})),
                    safety_events=encode_json(list(upload.meta.get("safety_events") or [])),
                    blob_sha256=sha,
                    bytes=len(upload.blob),
                    created_at=utcnow(),
                )
            )
            last = test.attempts >= self.settings.max_attempts
            test.lease_token = None
            test.lease_expires_at = None
            if last:
                test.status = st.FAILED
                test.finished_at = utcnow()
                test.fail_reason = f"invalid on its last attempt ({test.attempts}): {reason}"
            else:
                test.status = st.QUEUED
                test.agent_id = None
            session.flush()
            emit(
                session,
                "test.invalid",
                study.id,
                {
                    "test_id": test.id,
                    "generation": test.generation,
                    "candidate_index": test.candidate_index,
                    "attempt": test.attempts,
                    "status": test.status,
                    "reason": reason,
                    "failed": failed,
                },
            )
            times = storage.count_failed_acceptance(session, test.candidate_id)
            refused = upload.meta.get("status") == st.REFUSED
            if not last and not refused and times >= 2 and study.status == st.RUNNING:
                lifecycle.transition(
                    session,
                    study,
                    st.NEEDS_ATTENTION,
                    f"candidate {test.candidate_index} of generation {test.generation} failed "
                    f"acceptance {times} times (test {test.id}): {reason}",
                )
            lifecycle.reconcile_locked(session, study)
            status = test.status
        self.bus.notify()
        raise InvalidTest(test_id, status, failed)
