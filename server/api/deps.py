"""Shared FastAPI dependencies: app state, bearer-token authentication (and the middleware that
authenticates writes before their body is read), roles, rate limit."""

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
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.requests import cookie_parser
from starlette.types import ASGIApp, Receive, Scope, Send

from server.auth import Principal, allows, authenticate
from server.blobs import BlobStore
from server.config import Settings
from server.db import Database
from server.dispatch import Dispatch
from server.events import EventBus
from server.intake import Intake
from server.lifecycle import Lifecycle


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
    lifecycle: Lifecycle
    dispatch: Dispatch
    intake: Intake
    limiter: RateLimiter
    auth_cache: AuthCache = field(default_factory=lambda: AuthCache(0.0))
    extra: dict[str, Any] = field(default_factory=dict)


async def get_state(request: Request) -> AppState:
    """The AppState of the app serving this request (async: no worker-thread hop)."""
    return request.app.state.rtho


def _lookup(state: AppState, token: str) -> Principal | None:
    with state.db.read_session() as session:
        return authenticate(session, token)


#: the dashboard's sign-in cookie (POST /api/session): EventSource and plain links cannot set
#: headers, and a token in a URL ends up in access logs and browser history
SESSION_COOKIE = "rtho_session"
_READ_METHODS = ("GET", "HEAD")


def token_of(headers: Headers, method: str) -> str | None:
    """The bearer token of a request; reads (GET, HEAD) also take the session cookie.

    The cookie never authorises a write, so a page on another site cannot act with it (and it
    is SameSite=Strict besides). No token is ever read from the URL.
    """
    header = headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip()
    if method in _READ_METHODS:
        return cookie_parser(headers.get("cookie", "")).get(SESSION_COOKIE) or None
    return None


async def resolve(state: AppState, token: str) -> Principal | None:
    """The principal of `token` (cached; a lookup runs in the thread pool), or None."""
    principal = state.auth_cache.get(token)
    if principal is None:
        principal = await run_in_threadpool(_lookup, state, token)
        if principal is not None:
            state.auth_cache.put(token, principal)
    return principal


def _unauthorized(token: str | None) -> HTTPException:
    why = "invalid or revoked token" if token else "missing bearer token"
    return HTTPException(
        401, f"{why} (Authorization: Bearer <token>)", headers={"WWW-Authenticate": "Bearer"}
    )


class AuthBeforeBodyMiddleware:
    """Authenticate API writes before their body is read: a write without a valid token is
    answered 401 at once, however large its body (the principal is kept for `require`)."""

    def __init__(self, app: ASGIApp, state: AppState) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        method = scope.get("method", "")
        if (
            scope["type"] != "http"
            or method in (*_READ_METHODS, "OPTIONS")
            or not scope.get("path", "").startswith("/api/")
        ):
            await self.app(scope, receive, send)
            return
        token = token_of(Headers(scope=scope), method)
        principal = await resolve(self.state, token) if token else None
        if principal is None:
            exc = _unauthorized(token)
            response = JSONResponse({"detail": exc.detail}, 401, headers=exc.headers)
            await response(scope, receive, send)
            return
        scope.setdefault("state", {})[_PRINCIPAL] = principal
        await self.app(scope, receive, send)


_PRINCIPAL = "rtho_principal"


def require(role: str) -> Callable[..., Awaitable[Principal]]:
    """Dependency: an authenticated caller allowed to act as `role` (401 / 403 / 429)."""

    async def dependency(
        request: Request, state: Annotated[AppState, Depends(get_state)]
    ) -> Principal:
        # async: a cached token costs no worker-thread hop; a lookup runs in the thread pool
        principal = request.scope.get("state", {}).get(_PRINCIPAL)  # a write: checked already
        if principal is None:
            token = token_of(request.headers, request.method)
            principal = await resolve(state, token) if token else None
            if principal is None:
                raise _unauthorized(token)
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
#: the agent's key of one claim (it repeats a claim whose answer it never got with the same key,
#: and gets the same job back: server.queue.reclaim); 16-64 URL-safe characters
ClaimKey = Annotated[
    str | None,
    Query(
        min_length=16,
        max_length=64,
        pattern=r"^[A-Za-z0-9_-]+$",
        description="the agent's key of this claim: a repeat with the same key answers with "
        "the job that claim handed out (same test, same lease token) instead of another",
    ),
]

State = Annotated[AppState, Depends(get_state)]
Viewer = Annotated[Principal, Depends(require("viewer"))]
Operator = Annotated[Principal, Depends(require("operator"))]
Admin = Annotated[Principal, Depends(require("admin"))]
AgentPrincipal = Annotated[Principal, Depends(require("agent"))]
AgentOrOperator = Annotated[Principal, Depends(require("agent_or_operator"))]
ViewerOrAgent = Annotated[Principal, Depends(require("viewer_or_agent"))]
