"""Shared FastAPI dependencies: app state, bearer-token authentication, roles, rate limit."""

from __future__ import annotations

import hashlib
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from server.auth import Principal, allows, authenticate
from server.blobs import BlobStore
from server.config import Settings
from server.db import Database
from server.engine import Engine
from server.events import EventBus


class RateLimiter:
    """Sliding one-minute window of request times per token (in-process)."""

    def __init__(self, per_minute: int) -> None:
        self.per_minute = per_minute
        self._lock = threading.Lock()
        self._hits: dict[int, deque[float]] = {}

    def check(self, key: int) -> float | None:
        """Record a request; return seconds to wait if over the limit, else None."""
        if self.per_minute <= 0:
            return None
        now = time.monotonic()
        with self._lock:
            hits = self._hits.setdefault(key, deque())
            while hits and now - hits[0] > 60.0:
                hits.popleft()
            if len(hits) >= self.per_minute:
                return max(0.0, 60.0 - (now - hits[0]))
            hits.append(now)
        return None


class AuthCache:
    """Verified tokens for `ttl_seconds` (in-process), so hot agent requests skip the lookup.

    Keyed by the token's sha256, never the token itself. Only successful lookups are kept;
    `clear()` (on revocation through this process) drops them at once, and other server
    processes stop accepting a revoked token within `ttl_seconds`.
    """

    def __init__(self, ttl_seconds: float) -> None:
        self.ttl = ttl_seconds
        self._lock = threading.Lock()
        self._known: dict[str, tuple[float, Principal]] = {}

    @staticmethod
    def _key(token: str) -> str:
        return hashlib.sha256(token.encode()).hexdigest()

    def get(self, token: str) -> Principal | None:
        """The cached principal of `token`, if verified less than `ttl` ago."""
        if self.ttl <= 0:
            return None
        hit = self._known.get(self._key(token))
        if hit is None or time.monotonic() - hit[0] > self.ttl:
            return None
        return hit[1]

    def put(self, token: str, principal: Principal) -> None:
        """Remember a verified token."""
        if self.ttl <= 0:
            return
        now = time.monotonic()
        with self._lock:
            if len(self._known) > 10_000:  # bounded: drop the expired ones
                self._known = {k: v for k, v in self._known.items() if now - v[0] <= self.ttl}
            self._known[self._key(token)] = (now, principal)

    def clear(self) -> None:
        """Forget every cached token (after a revocation)."""
        with self._lock:
            self._known.clear()


@dataclass
class AppState:
    """Everything a request needs; one per app (no module-level globals)."""

    settings: Settings
    db: Database
    blobs: BlobStore
    bus: EventBus
    engine: Engine
    limiter: RateLimiter
    auth_cache: AuthCache = field(default_factory=lambda: AuthCache(0.0))
    extra: dict[str, Any] = field(default_factory=dict)


async def get_state(request: Request) -> AppState:
    """The AppState of the app serving this request (async: no worker-thread hop)."""
    return request.app.state.rtho


def _lookup(state: AppState, token: str) -> Principal | None:
    with state.db.read_session() as session:
        return authenticate(session, token)


def _token_of(request: Request) -> str | None:
    header = request.headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    if request.method == "GET":
        # EventSource and plain download links cannot set headers.
        return request.query_params.get("token")
    return None


def require(role: str) -> Callable[..., Awaitable[Principal]]:
    """Dependency: an authenticated caller allowed to act as `role` (401 / 403 / 429)."""

    async def dependency(
        request: Request, state: Annotated[AppState, Depends(get_state)]
    ) -> Principal:
        # async: a cached token costs no worker-thread hop; a lookup runs in the thread pool
        token = _token_of(request)
        if not token:
            raise HTTPException(
                401,
                "missing bearer token (Authorization: Bearer <token>)",
                headers={"WWW-Authenticate": "Bearer"},
            )
        principal = state.auth_cache.get(token)
        if principal is None:
            principal = await run_in_threadpool(_lookup, state, token)
            if principal is not None:
                state.auth_cache.put(token, principal)
        if principal is None:
            raise HTTPException(
                401, "invalid or revoked token", headers={"WWW-Authenticate": "Bearer"}
            )
        wait = state.limiter.check(principal.token_id)
        if wait is not None:
            raise HTTPException(
                429,
                f"rate limit of {state.limiter.per_minute} requests per minute exceeded",
                headers={"Retry-After": str(int(wait) + 1)},
            )
        if not allows(principal.role, role):
            raise HTTPException(403, f"role {principal.role!r} may not do this ({role} needed)")
        return principal

    return dependency


def validation_error(
    exc: ValidationError, prefix: tuple[str | int, ...] = ("body",)
) -> RequestValidationError:
    """A pydantic error as FastAPI's 422, with `loc` prefixed (JSON-safe: no input/ctx)."""
    errors = [
        {"type": e["type"], "loc": [*prefix, *e["loc"]], "msg": e["msg"]}
        for e in exc.errors(include_url=False, include_context=False, include_input=False)
    ]
    return RequestValidationError(errors)


def field_error(
    loc: list[str | int], msg: str, kind: str = "value_error"
) -> RequestValidationError:
    """A single 422 error naming a field."""
    return RequestValidationError([{"type": kind, "loc": loc, "msg": msg}])


# Ids are int32 in the schema (PostgreSQL INTEGER); a larger one is a 422, not a driver error.
MAX_ID = 2**31 - 1
DbId = Annotated[int, PathParam(ge=1, le=MAX_ID)]
DbIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID)]

State = Annotated[AppState, Depends(get_state)]
Viewer = Annotated[Principal, Depends(require("viewer"))]
Operator = Annotated[Principal, Depends(require("operator"))]
Admin = Annotated[Principal, Depends(require("admin"))]
AgentPrincipal = Annotated[Principal, Depends(require("agent"))]
AgentOrOperator = Annotated[Principal, Depends(require("agent_or_operator"))]
ViewerOrAgent = Annotated[Principal, Depends(require("viewer_or_agent"))]
