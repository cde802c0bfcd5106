"""The agent's piggybacked claim (`claim_next` on a result upload) against a fake server.

Only the outbox's last result asks for the next job; a job in the answer runs without a claim
request; an answer without one sends the agent back to claiming; a job it got while shutting
down is given back (reported interrupted), never left to its lease expiry.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from support.agents import idle_server, mock_agent, tiny_npz

from rig_agent.agent import Agent
from rig_agent.delivery import Backoff


def _job(test_id: int) -> dict[str, Any]:
    """A claimed job of the two-story numerical case on a short record (fast to run)."""
    t = np.arange(64) * 0.01
    return {
        "test_id": test_id,
        "lease_token": f"lease-{test_id}",
        "lease_seconds": 30.0,
        "study_id": 1,
        "case": "two-story",
        "mode": "numerical",
        "rig_kind": "numerical",
        "params": {"cb": 61.4},
        "record": {
            "id": "r",
            "name": "r",
            "dt": 0.01,
            "acceleration": (0.5 * np.sin(2 * np.pi * 2.0 * t)).tolist(),
        },
        "scale": 1.0,
        "rate_hz": 256,
        "seed": test_id,
    }


def _claim_next(request: httpx.Request) -> str | None:
    return request.url.params.get("claim_next")


def test_only_the_last_pending_result_asks_for_the_next_job(tmp_path: Path) -> None:
    asked: dict[str, str | None] = {}

    def handler(request: httpx.Request) -> httpx.Response:
        asked[request.url.path] = _claim_next(request)
        return httpx.Response(
            200, json={"test_id": 9, "status": "completed", "duplicate": False, "next": None}
        )

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None)
    agent.agent_id = 4
    agent.outbox.put_result(7, "lease-7", {"status": "completed"}, tiny_npz())
    agent.outbox.put_result(8, "lease-8", {"status": "completed"}, tiny_npz())
    assert agent.flush_outbox() is True
    assert asked == {"/api/tests/7/result": None, "/api/tests/8/result": "4"}
    # shutting down: no next job is asked for
    agent.shutdown.set()
    agent.outbox.put_result(9, "lease-9", {"status": "completed"}, tiny_npz())
    assert agent.flush_outbox() is True
    assert asked["/api/tests/9/result"] is None


def test_the_job_in_the_answer_runs_without_a_claim(tmp_path: Path) -> None:
    calls: list[tuple[str, str | None]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        path = request.url.path
        calls.append((path, _claim_next(request)))
        if path == "/api/agents/register":
            return httpx.Response(200, json={"agent_id": 4})
        if path == "/api/agents/4/claim":
            return httpx.Response(200, json=_job(9))
        if path == "/api/tests/9/result":
            meta = json.loads(dict(_form(request))["meta"])
            assert meta["lease_token"] == "lease-9"
            return httpx.Response(
                200,
                json={"test_id": 9, "status": "completed", "duplicate": False, "next": _job(10)},
            )
        return httpx.Response(200, json={"test_id": 9, "status": "completed", "duplicate": False})

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None, max_tests=2)
    assert agent.run() == 0
    assert agent.tests_run == 2
    assert [c for c in calls if c[0] != "/api/tests/9/heartbeat"] == [
        ("/api/agents/register", None),
        ("/api/agents/4/claim", None),  # the only claim request
        ("/api/tests/9/result", "4"),  # delivers 9, claims 10
        ("/api/tests/10/result", None),  # the last test (--max-tests): nothing more to claim
    ]
    assert agent.outbox.pending() == []


def test_no_job_in_the_answer_goes_back_to_claiming(tmp_path: Path) -> None:
    paths: list[str] = []
    handler = idle_server(
        paths, {"test_id": 9, "status": "completed", "duplicate": True, "next": None}
    )

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None, exit_when_idle_s=0.3)
    agent.idle_backoff = Backoff(base_s=0.05, max_s=0.1)
    agent.outbox.put_result(9, "lease-9", {"status": "completed"}, tiny_npz())
    assert agent.run() == 0
    assert paths[:3] == ["/api/agents/register", "/api/tests/9/result", "/api/agents/4/claim"]


def test_a_job_got_while_shutting_down_is_given_back(tmp_path: Path) -> None:
    calls: list[str] = []
    agent: Agent

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.url.path)
        if request.url.path == "/api/agents/register":
            return httpx.Response(200, json={"agent_id": 4})
        if request.url.path == "/api/tests/9/result":
            agent.shutdown.set()  # SIGTERM arrives while the upload is in flight
            return httpx.Response(
                200,
                json={"test_id": 9, "status": "completed", "duplicate": False, "next": _job(10)},
            )
        if request.url.path == "/api/tests/10/interrupted":
            body = json.loads(request.content)
            assert body["lease_token"] == "lease-10" and "not started" in body["reason"]
            return httpx.Response(200, json={"test_id": 10, "status": "queued"})
        return httpx.Response(500)

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None)
    agent.outbox.put_result(9, "lease-9", {"status": "completed"}, tiny_npz())
    assert agent.run() == 0
    assert calls == ["/api/agents/register", "/api/tests/9/result", "/api/tests/10/interrupted"]
    assert agent.tests_run == 0 and agent.outbox.pending() == []


def _form(request: httpx.Request) -> list[tuple[str, str]]:
    """The text fields of a multipart request (enough for `meta`)."""
    boundary = request.headers["content-type"].split("boundary=")[1].encode()
    out: list[tuple[str, str]] = []
    for part in request.content.split(b"--" + boundary):
        head, _, body = part.partition(b"\r\n\r\n")
        if b'name="meta"' in head:
            out.append(("meta", body.rstrip(b"\r\n").decode()))
    return out


def test_a_claim_whose_answer_was_lost_is_repeated_with_its_key(tmp_path: Path) -> None:
    """The link drops the first claim's answer: the retry carries the same key; the next claim
    (after an answer) a fresh one."""
    keys: list[str | None] = []

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/api/agents/register":
            return httpx.Response(200, json={"agent_id": 4})
        keys.append(request.url.params.get("claim_key"))
        if len(keys) == 1:
            raise httpx.ReadError("connection reset while the answer was on the wire")
        return httpx.Response(204)

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None, exit_when_idle_s=0.4)
    agent.idle_backoff = Backoff(base_s=0.05, max_s=0.1)
    agent.error_backoff = Backoff(base_s=0.05, max_s=0.1)
    assert agent.run() == 0
    assert len(keys) >= 3 and all(k is not None and len(k) >= 16 for k in keys)
    assert keys[1] == keys[0]  # the repeat of the unanswered claim
    assert keys[2] != keys[1]  # answered (204): the next claim is a new one


def test_an_upload_and_claim_whose_answer_was_lost_repeats_its_key(tmp_path: Path) -> None:
    keys: list[tuple[str | None, str | None]] = []

    def handler(request: httpx.Request) -> httpx.Response:
        keys.append((_claim_next(request), request.url.params.get("claim_key")))
        if len(keys) == 1:
            raise httpx.ReadError("connection reset while the answer was on the wire")
        return httpx.Response(
            200, json={"test_id": 7, "status": "completed", "duplicate": True, "next": _job(8)}
        )

    agent = mock_agent(tmp_path, handler, rig_factory=lambda _: None)
    agent.agent_id = 4
    agent.outbox.put_result(7, "lease-7", {"status": "completed"}, tiny_npz())
    assert agent.flush_outbox() is False  # kept in the outbox
    assert agent.flush_outbox() is True
    assert keys[0] == keys[1] and keys[0][0] == "4" and keys[0][1] is not None
    assert agent._next_job is not None and agent._next_job.test_id == 8
    assert agent._claim_key is None  # answered: the next claim gets a fresh key
