"""Tests (jobs): inspect, download channels, and the agent's heartbeat / result / interrupted."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, HTTPException, Query, UploadFile
from fastapi.responses import PlainTextResponse, Response
from pydantic import ValidationError
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from rtho.channels import Channels
from rtho_client import wire
from rtho_client.codec import decode_json, to_json
from rtho_client.wire import HeartbeatBody, InterruptedBody, ResultMeta
from server import live
from server.api.checks import check_json
from server.api.deps import (
    MAX_ID,
    AgentPrincipal,
    AppState,
    ClaimKey,
    DbId,
    State,
    Viewer,
    field_error,
    validation_error,
)
from server.api.responses import AUTH, WRITE, errors
from server.api.studies import verdict_of
from server.models import InvalidResult, Result, RthsTest
from server.provenance import provenance_of

router = APIRouter(prefix="/api/tests", tags=["tests"])


def _result(state: AppState, test_id: int) -> tuple[RthsTest, Result | None, list[InvalidResult]]:
    with state.db.read_session() as session:
        test = session.get(RthsTest, test_id)
        if test is None:
            raise HTTPException(404, f"test {test_id} not found")
        result = session.execute(
            select(Result).where(Result.test_id == test_id)
        ).scalar_one_or_none()
        invalid = list(
            session.execute(
                select(InvalidResult)
                .where(InvalidResult.test_id == test_id)
                .order_by(InvalidResult.id)
            ).scalars()
        )
        return test, result, invalid


def _provenance(state: AppState, test_id: int) -> dict[str, Any] | None:
    with state.db.begin_read() as conn:
        return provenance_of(conn, test_id)


@router.get("/{test_id}", response_model=wire.RthsTestDetail, responses=errors(*AUTH, 404))
def get_test(test_id: DbId, _: Viewer, state: State) -> dict[str, Any]:
    """The test, its result (server metrics, tracking, timing, safety events) and verdict, and
    every upload the verdict refused (`invalid_results`, oldest first)."""
    test, result, invalid = _result(state, test_id)
    out: dict[str, Any] = {
        "id": test.id,
        "study_id": test.study_id,
        "candidate_id": test.candidate_id,
        "generation": test.generation,
        "candidate_index": test.candidate_index,
        "record_index": test.record_index,
        "record_id": test.record_id,
        "scale": test.scale,
        "seed": test.seed,
        "params": test.params,
        "rig_kind": test.rig_kind,
        "status": test.status,
        "attempts": test.attempts,
        "agent_id": test.agent_id,
        "lease_expires_at": test.lease_expires_at.isoformat() if test.lease_expires_at else None,
        "fail_reason": test.fail_reason,
        **verdict_of(result, (len(invalid), invalid[-1]) if invalid else None),
        "result": None,
        "invalid_results": [
            {
                "attempt": row.attempt,
                "status": row.status,
                "reason": row.reason,
                "failed": decode_json(row.failed),
                "metrics": decode_json(row.metrics),
                "safety_events": decode_json(row.safety_events),
                "channels_sha256": row.blob_sha256,
                "bytes": row.bytes,
                "created_at": row.created_at.isoformat(),
            }
            for row in invalid
        ],
        # how it was run (server.provenance); null until its result is accepted
        "provenance": _provenance(state, test_id),
    }
    if result is not None:
        out["result"] = {
            "status": result.status,
            "reason": result.reason,
            "metrics": result.metrics,
            "agent_metrics": result.agent_metrics,
            "tracking": result.tracking,
            "timing": result.timing,
            "safety_events": result.safety_events,
            "channels_sha256": result.blob_sha256,
            "bytes": result.bytes,
            "created_at": result.created_at.isoformat(),
            "valid": bool(result.valid),
            "failed": result.failed or [],
        }
    return out


@router.get(
    "/{test_id}/channels",
    response_model=wire.ChannelsJson,
    responses={
        200: {
            "description": "JSON (format=json), CSV (format=csv, header `name [unit]`) or the "
            "lossless NPZ (format=npz, numpy.load opens it)",
            "content": {
                "text/csv": {"schema": {"type": "string"}},
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            },
        },
        **errors(*AUTH, 404),
    },
)
def channels(
    test_id: DbId,
    *,
    format: Literal["csv", "npz", "json"] = "json",
    max_points: Annotated[int | None, Query(ge=2, le=1_000_000)] = None,
    _: Viewer,
    state: State,
) -> Response | dict[str, Any]:
    """Measured channels as CSV, the lossless NPZ, or JSON (decimated with max_points): the
    accepted result's, or while there is none the latest invalid upload's."""
    test, result, invalid = _result(state, test_id)
    if result is None and not invalid:
        raise HTTPException(404, f"test {test_id} has no result yet (status {test.status})")
    blob = state.blobs.get(result.blob_sha256 if result is not None else invalid[-1].blob_sha256)
    filename = f"test-{test_id}-channels"
    if format == "npz":
        return Response(
            Channels.plain_npz(blob),  # stored byte-shuffled; downloads open with numpy.load
            media_type="application/octet-stream",
            headers={"Content-Disposition": f'attachment; filename="{filename}.npz"'},
        )
    data = Channels.from_npz_bytes(blob)
    if format == "csv":
        return PlainTextResponse(
            data.to_csv(),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{filename}.csv"'},
        )
    return to_json(data.to_json_dict(max_points=max_points))


#: what an agent's call on a claimed test can answer besides its result
_LEASE = errors(*WRITE, 404, 409)


@router.post("/{test_id}/heartbeat", response_model=wire.HeartbeatReply, responses=_LEASE)
def heartbeat(
    test_id: DbId, body: HeartbeatBody, principal: AgentPrincipal, state: State
) -> dict[str, Any]:
    """Extend the lease; answers command "stop" on an immediate pause or stop. The test's
    `progress`, when sent, is kept for the live view once the lease is confirmed."""
    reply = state.dispatch.heartbeat(test_id, body.lease_token, principal.user_id)
    if body.progress is not None:
        live.store(state.db, test_id, body.progress)
    return reply


@router.post("/{test_id}/interrupted", response_model=wire.Interrupted, responses=_LEASE)
def interrupted(
    test_id: DbId, body: InterruptedBody, principal: AgentPrincipal, state: State
) -> dict[str, Any]:
    """The agent stopped the test safely before its end: it is re-queued whole."""
    return state.dispatch.interrupted(test_id, body.lease_token, body.reason, principal.user_id)


@router.post(
    "/{test_id}/result",
    response_model=wire.ResultAccepted,
    response_model_exclude_unset=True,  # `next` / `claim_error` only with claim_next
    responses=errors(*WRITE, 404, 409),
)
async def result(
    test_id: DbId,
    meta: Annotated[str, Form(description="ResultMeta as JSON")],
    channels: Annotated[UploadFile, File(description="Channels NPZ")],
    principal: AgentPrincipal,
    state: State,
    claim_next: Annotated[
        int | None,
        Query(
            ge=1, le=MAX_ID, description="an agent id: a newly accepted result claims its next job"
        ),
    ] = None,
    claim_key: ClaimKey = None,
) -> dict[str, Any]:
    """Upload a result: checksum verified, metrics recomputed, accepted once per lease.

    With `claim_next=<agent id>` the answer also carries `next`: that agent's next job (the
    claim endpoint's payload and rules) or null, so one round trip delivers a result and
    hands out the next test. A duplicate upload never claims; with the `claim_key` of the
    upload whose answer was lost it answers with the job that upload claimed.
    """
    try:
        raw_meta = json.loads(meta)
    except json.JSONDecodeError as exc:
        raise field_error(["body", "meta"], f"meta is not valid JSON: {exc}") from exc
    check_json(raw_meta, ("body", "meta"))
    try:
        parsed = ResultMeta.model_validate(raw_meta)
    except ValidationError as exc:
        raise validation_error(exc, ("body", "meta")) from exc
    blob = await channels.read()
    return await run_in_threadpool(
        state.intake.upload,
        test_id,
        parsed.model_dump(),
        blob,
        principal.user_id,
        claim_next,
        claim_key,
    )
