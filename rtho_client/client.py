"""Typed httpx client for the RTHO REST API (docs/ARCHITECTURE.md, "REST API").

Used by the rig agent, the CLI, the demo, the benchmarks and scripts. It imports only httpx,
pydantic, the standard library and this package's wire models (`rtho_client.wire`) and JSON
codec (`rtho_client.codec`), never the server. Every 4xx/5xx answer raises
`ApiError(status, detail)`; transport failures (server down, timeouts) propagate as
`httpx.TransportError` so that callers such as the agent outbox can retry.

    client = RthoClient("http://127.0.0.1:8000", token="...")
    agent_id = client.register_agent("rig-1", "numerical")
    job = client.claim(agent_id)          # ClaimedTest | None
    reply = client.heartbeat(job.test_id, job.lease_token)
    client.upload_result(job.test_id, ResultMeta(lease_token=job.lease_token, ...), npz_bytes)
    answer, job = client.upload_and_claim(test_id, meta, npz_bytes, agent_id)  # + next job
"""

from __future__ import annotations

import array
import hashlib
import json
import secrets
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import httpx

from rtho_client.codec import dumps, to_json
from rtho_client.wire import (
    ClaimedTest,
    HeartbeatReply,
    Identification,
    Interrupted,
    RecordRef,
    Registered,
    ResultAccepted,
    ResultMeta,
)


def new_claim_key() -> str:
    """A fresh claim key (22 URL-safe characters, 128 random bits): send it with a claim and
    repeat it until the claim is answered, so an answer lost on the wire is not a lost test."""
    return secrets.token_urlsafe(16)


class ApiError(Exception):
    """An HTTP error answer from the server: status code and the server's `detail`."""

    def __init__(self, status: int, detail: Any) -> None:
        self.status = status
        self.detail = detail
        super().__init__(f"HTTP {status}: {detail}")


class RthoClient:
    """Synchronous client for every RTHO endpoint. Use as a context manager or call close()."""

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        timeout: float = 30.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(
            base_url=self.base_url, headers=headers, timeout=timeout, transport=transport
        )
        self._records: dict[tuple[str, str], RecordRef] = {}  # (id, sha256) → record

    # -- plumbing -------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the underlying connection pool."""
        self._http.close()

    def __enter__(self) -> RthoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(method, path, **kwargs)
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except (ValueError, AttributeError):
                detail = response.text
            raise ApiError(response.status_code, detail)
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._request(method, path, **kwargs).json()

    # -- service --------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """GET /api/health: {"status": "ok", "version"}."""
        return self._json("GET", "/api/health")

    def me(self) -> dict[str, Any]:
        """GET /api/me: the caller's {"name", "role"}."""
        return self._json("GET", "/api/me")

    def create_token(self, name: str, role: str) -> dict[str, Any]:
        """POST /api/tokens (admin): {"token", "name", "role"}; the token is shown only once."""
        return self._json("POST", "/api/tokens", json={"name": name, "role": role})

    def list_tokens(self) -> list[dict[str, Any]]:
        """GET /api/tokens (admin): names, roles and creation times (never the tokens)."""
        return self._json("GET", "/api/tokens")

    # -- studies --------------------------------------------------------------------------------

    def create_study(self, spec: dict[str, Any]) -> dict[str, Any]:
        """POST /api/studies (operator): validate the StudySpec and start the study."""
        return self._json("POST", "/api/studies", json=spec)

    def list_studies(self) -> list[dict[str, Any]]:
        """GET /api/studies."""
        return self._json("GET", "/api/studies")

    def get_study(self, study_id: int) -> dict[str, Any]:
        """GET /api/studies/{id}: status, spec, generation, best, progress."""
        return self._json("GET", f"/api/studies/{study_id}")

    def candidates(self, study_id: int) -> list[dict[str, Any]]:
        """GET /api/studies/{id}/candidates."""
        return self._json("GET", f"/api/studies/{study_id}/candidates")

    def tests(self, study_id: int) -> list[dict[str, Any]]:
        """GET /api/studies/{id}/tests."""
        return self._json("GET", f"/api/studies/{study_id}/tests")

    def history(self, study_id: int) -> list[dict[str, Any]]:
        """GET /api/studies/{id}/history: per generation positions, objectives, best so far."""
        return self._json("GET", f"/api/studies/{study_id}/history")

    def pause(
        self, study_id: int, mode: Literal["deferred", "immediate"] = "deferred"
    ) -> dict[str, Any]:
        """POST /api/studies/{id}/pause; 409 (ApiError) if the study cannot pause now."""
        return self._json("POST", f"/api/studies/{study_id}/pause", json={"mode": mode})

    def resume(self, study_id: int) -> dict[str, Any]:
        """POST /api/studies/{id}/resume."""
        return self._json("POST", f"/api/studies/{study_id}/resume")

    def skip(self, study_id: int) -> dict[str, Any]:
        """POST /api/studies/{id}/skip: give up the candidate a needs_attention study waits on."""
        return self._json("POST", f"/api/studies/{study_id}/skip")

    def stop(self, study_id: int) -> dict[str, Any]:
        """POST /api/studies/{id}/stop."""
        return self._json("POST", f"/api/studies/{study_id}/stop")

    # -- tests ----------------------------------------------------------------------------------

    def get_test(self, test_id: int) -> dict[str, Any]:
        """GET /api/tests/{id}: the test and its result."""
        return self._json("GET", f"/api/tests/{test_id}")

    def channels(
        self,
        test_id: int,
        format: Literal["npz", "csv", "json"] = "npz",
        max_points: int | None = None,
    ) -> bytes | str | dict[str, Any]:
        """GET /api/tests/{id}/channels: NPZ bytes, CSV text or a JSON dict."""
        params: dict[str, Any] = {"format": format}
        if max_points is not None:
            params["max_points"] = max_points
        response = self._request("GET", f"/api/tests/{test_id}/channels", params=params)
        if format == "npz":
            return response.content
        if format == "csv":
            return response.text
        return response.json()

    # -- records --------------------------------------------------------------------------------

    def list_records(self) -> list[dict[str, Any]]:
        """GET /api/records: catalog and uploaded ground motions."""
        return self._json("GET", "/api/records")

    def get_record(self, record_id: str, preview: bool = False) -> dict[str, Any]:
        """GET /api/records/{id} (with `preview` the acceleration, decimated)."""
        params = {"preview": 1} if preview else {}
        return self._json("GET", f"/api/records/{record_id}", params=params)

    def upload_record(
        self, file: str | Path | tuple[str, bytes], name: str | None = None
    ) -> dict[str, Any]:
        """POST /api/records (operator): an AT2 or two-column CSV file, path or (filename, bytes)."""
        if isinstance(file, tuple):
            filename, content = file
        else:
            filename, content = Path(file).name, Path(file).read_bytes()
        data = {"name": name} if name else {}
        return self._json("POST", "/api/records", files={"file": (filename, content)}, data=data)

    # -- agents ---------------------------------------------------------------------------------

    def list_agents(self) -> list[dict[str, Any]]:
        """GET /api/agents."""
        return self._json("GET", "/api/agents")

    def register_agent(
        self, name: str, rig_kind: str, capabilities: dict[str, Any] | None = None
    ) -> int:
        """POST /api/agents/register (agent): returns the agent id (same name → same id)."""
        body = {"name": name, "rig_kind": rig_kind, "capabilities": to_json(capabilities or {})}
        answer = self._json("POST", "/api/agents/register", json=body)
        return Registered.model_validate(answer).agent_id

    def claim(
        self, agent_id: int, wait_s: float = 0.0, claim_key: str | None = None
    ) -> ClaimedTest | None:
        """POST /api/agents/{id}/claim: the next job for this agent's rig kind, or None (204).

        With `wait_s` the server holds the answer up to that long until a test is queued. With
        `claim_key` (`new_claim_key`), a repeat after an answer lost on the wire gets the job
        that claim handed out instead of another.
        """
        params: dict[str, Any] = {"wait": wait_s} if wait_s > 0 else {}
        if claim_key is not None:
            params["claim_key"] = claim_key
        response = self._request("POST", f"/api/agents/{agent_id}/claim", params=params)
        if response.status_code == 204:
            return None
        return self._job(response.json())

    def _job(self, job: dict[str, Any]) -> ClaimedTest:
        """A claimed job's payload as a ClaimedTest, its record's samples filled (fetched once)."""
        if not job["record"].get("acceleration"):
            header = job["record"]
            record = self.record_samples(header["id"], header["sha256"])
            job["record"] = record.model_copy(update={"name": header.get("name", record.name)})
        return ClaimedTest.model_validate(job)

    def record_samples(self, record_id: str, sha256: str) -> RecordRef:
        """GET /api/records/{id}/samples, verified against `sha256` and kept for later claims."""
        key = (record_id, sha256)
        cached = self._records.get(key)
        if cached is not None:
            return cached
        response = self._request("GET", f"/api/records/{record_id}/samples")
        body = response.content
        digest = hashlib.sha256(body).hexdigest()
        if digest != sha256 or len(body) % 8:
            raise ApiError(
                502, f"record {record_id}: samples sha256 {digest} differ from the job's {sha256}"
            )
        values = array.array("d")
        values.frombytes(body)
        if sys.byteorder == "big":
            values.byteswap()  # the wire format is little-endian
        record = RecordRef(
            id=record_id,
            name=response.headers.get("x-rtho-name", record_id),
            dt=float(response.headers["x-rtho-dt"]),
            n_samples=len(values),
            sha256=sha256,
            acceleration=values.tolist(),
        )
        self._records[key] = record
        return record

    def heartbeat(
        self, test_id: int, lease_token: str, progress: dict[str, Any] | None = None
    ) -> HeartbeatReply:
        """POST /api/tests/{id}/heartbeat: extend the lease (and report the running test's live
        `progress`, rig_agent.progress); 409 if the lease was lost."""
        body: dict[str, Any] = {"lease_token": lease_token}
        if progress is not None:
            body["progress"] = progress
        return HeartbeatReply.model_validate(
            self._json("POST", f"/api/tests/{test_id}/heartbeat", json=body)
        )

    def upload_result(
        self, test_id: int, meta: ResultMeta | dict[str, Any], npz_bytes: bytes
    ) -> dict[str, Any]:
        """POST /api/tests/{id}/result: multipart `meta` JSON + `channels` NPZ.

        Fills `channels_sha256` when missing. A repeated identical upload answers 200 with
        `"duplicate": true`; a stale lease token raises ApiError(409).
        """
        return self._upload(test_id, meta, npz_bytes, None, None)

    def upload_and_claim(
        self,
        test_id: int,
        meta: ResultMeta | dict[str, Any],
        npz_bytes: bytes,
        agent_id: int,
        claim_key: str | None = None,
    ) -> tuple[dict[str, Any], ClaimedTest | None]:
        """POST /api/tests/{id}/result?claim_next={agent_id}: deliver a result and, in the same
        round trip, claim the agent's next job (claim's rules) → (answer, ClaimedTest or None).

        None: no test is queued for the agent now, the upload was a duplicate, or the claim
        was refused (`answer["claim_error"]`); claim normally then. A repeat with the same
        `claim_key` (the answer was lost) answers with the job the first upload claimed.
        """
        answer = self._upload(test_id, meta, npz_bytes, agent_id, claim_key)
        job = answer.pop("next", None)
        return answer, (self._job(job) if job else None)

    def _upload(
        self,
        test_id: int,
        meta: ResultMeta | dict[str, Any],
        npz_bytes: bytes,
        claim_next: int | None,
        claim_key: str | None,
    ) -> dict[str, Any]:
        data = to_json(meta.model_dump() if isinstance(meta, ResultMeta) else dict(meta))
        if not data.get("channels_sha256"):
            data["channels_sha256"] = hashlib.sha256(npz_bytes).hexdigest()
        files = {"channels": ("channels.npz", npz_bytes, "application/octet-stream")}
        params: dict[str, Any] = {}
        if claim_next is not None:
            params["claim_next"] = claim_next
            if claim_key is not None:
                params["claim_key"] = claim_key
        answer = self._json(
            "POST",
            f"/api/tests/{test_id}/result",
            data={"meta": dumps(data)},
            files=files,
            params=params,
        )
        ResultAccepted.model_validate(answer)  # the contract: a mismatch raises here
        return answer

    def report_interrupted(self, test_id: int, lease_token: str, reason: str) -> dict[str, Any]:
        """POST /api/tests/{id}/interrupted: the test is re-queued whole."""
        body = {"lease_token": lease_token, "reason": reason}
        answer = self._json("POST", f"/api/tests/{test_id}/interrupted", json=body)
        return Interrupted.model_validate(answer).model_dump()

    # -- identifications ------------------------------------------------------------------------

    def latest_identification(
        self, rig_kind: str, case: str | None = None, case_sha256: str | None = None
    ) -> dict[str, Any] | None:
        """GET /api/identifications?rig_kind=&case=&case_sha256=&latest=1: the newest
        {id, rig_kind, case, case_sha256, model, created_at} of the rig kind with that specimen
        (any specimen when `case` is None)."""
        params: dict[str, Any] = {"rig_kind": rig_kind, "latest": 1}
        if case is not None:
            params["case"] = case
        if case_sha256 is not None:
            params["case_sha256"] = case_sha256
        rows = self._json("GET", "/api/identifications", params=params)
        return Identification.model_validate(rows[0]).model_dump() if rows else None

    def list_identifications(self, rig_kind: str | None = None) -> list[dict[str, Any]]:
        """GET /api/identifications (newest first)."""
        params = {"rig_kind": rig_kind} if rig_kind else {}
        return self._json("GET", "/api/identifications", params=params)

    def upload_identification(
        self,
        rig_kind: str,
        model: dict[str, Any],
        case: str | None = None,
        case_sha256: str | None = None,
    ) -> dict[str, Any]:
        """POST /api/identifications (agent or operator): store a plant identification of the
        rig kind with the specimen `case` (id) / `case_sha256` (its definition's fingerprint)."""
        body = {
            "rig_kind": rig_kind,
            "model": to_json(model),
            "case": case,
            "case_sha256": case_sha256,
        }
        answer = self._json("POST", "/api/identifications", json=body)
        return Identification.model_validate(answer).model_dump()

    # -- events ---------------------------------------------------------------------------------

    def events(self, study_id: int | None = None) -> Iterator[dict[str, Any]]:
        """GET /api/events (SSE): yield {"id", "event", "data"} dicts until the stream closes."""
        params = {"study_id": study_id} if study_id is not None else {}
        with self._http.stream("GET", "/api/events", params=params, timeout=None) as response:
            if response.status_code >= 400:
                response.read()
                raise ApiError(response.status_code, response.text)
            current: dict[str, Any] = {}
            for line in response.iter_lines():
                if not line:
                    if "data" in current:
                        yield current
                    current = {}
                elif line.startswith(":"):
                    continue
                else:
                    key, _, value = line.partition(":")
                    value = value.lstrip(" ")
                    current[key] = json.loads(value) if key == "data" else value
