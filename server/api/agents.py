"""Rig agents: list, register and claim the next test."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from rtho_client import wire
from rtho_client.wire import RegisterBody
from server.api.deps import AgentPrincipal, ClaimKey, DbId, State, Viewer
from server.api.responses import AUTH, WRITE, errors
from server.models import Agent

router = APIRouter(prefix="/api/agents", tags=["agents"])


@router.get("", response_model=list[wire.AgentInfo], responses=errors(*AUTH))
def list_agents(_: Viewer, state: State) -> list[dict[str, Any]]:
    """Registered agents with their rig kind and last heartbeat."""
    with state.db.read_session() as session:
        rows = session.execute(select(Agent).order_by(Agent.id)).scalars()
        return [
            {
                "id": a.id,
                "name": a.name,
                "rig_kind": a.rig_kind,
                "capabilities": a.capabilities,
                "registered_at": a.registered_at.isoformat(),
                "last_heartbeat_at": a.last_heartbeat_at.isoformat()
                if a.last_heartbeat_at
                else None,
            }
            for a in rows
        ]


@router.post("/register", response_model=wire.Registered, responses=errors(*WRITE, 409))
def register(body: RegisterBody, principal: AgentPrincipal, state: State) -> dict[str, int]:
    """Register; the same name and rig kind get the same id back."""
    agent_id = state.dispatch.register_agent(
        body.name, body.rig_kind, body.capabilities, principal.user_id
    )
    return {"agent_id": agent_id}


#: how often a waiting claim looks for work queued by another server process, s (our choice)
CLAIM_POLL_S = 0.25


@router.post(
    "/{agent_id}/claim",
    response_model=wire.ClaimedTest,
    response_model_exclude_unset=True,  # the job as the engine built it, nothing added
    responses={
        204: {"description": "No test is queued for this agent's rig kind (after `wait` s)"},
        **errors(*WRITE, 404),
    },
)
async def claim(
    request: Request,
    agent_id: DbId,
    principal: AgentPrincipal,
    state: State,
    wait: Annotated[float, Query(ge=0.0, le=10.0, description="long-poll up to this many s")] = 0,
    claim_key: ClaimKey = None,
) -> dict[str, Any] | Response:
    """The next test for this agent's rig kind (200), or 204 when there is none.

    With `wait` the answer waits up to that many seconds for a test (a new generation, a
    re-queued test, a resumed study), so idle agents start the next test at once instead of
    polling. It wakes on this process's commits and looks every 0.25 s for other processes'.

    A claim whose agent hung up before the answer is taken back at once (`release_unsent`),
    so no test is ever held by nobody until its lease runs out. An answer lost after it left
    (a cut link) is why `claim_key` exists: the agent repeats the claim with the same key and
    gets the same job back.
    """
    deadline = time.monotonic() + wait
    user = principal.user_id
    job = await run_in_threadpool(state.dispatch.claim, agent_id, user, claim_key)
    while job is None and (left := deadline - time.monotonic()) > 0:
        await state.bus.wait(min(CLAIM_POLL_S, left))
        if await request.is_disconnected():
            return Response(status_code=204)  # nobody to hand a test to
        if await run_in_threadpool(state.dispatch.has_work, agent_id):
            job = await run_in_threadpool(state.dispatch.claim, agent_id, user, claim_key)
    if job is None:
        return Response(status_code=204)
    if await request.is_disconnected():
        await run_in_threadpool(state.dispatch.release_unsent, job["test_id"], job["lease_token"])
        return Response(status_code=204)
    return job
