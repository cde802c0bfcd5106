"""Fixtures of the server integration tests: a database per test, on SQLite and PostgreSQL.

`database_url` is parametrised over SQLite (a file in tmp_path) and, when RTHO_TEST_DATABASE_URL
is set, PostgreSQL. Each PostgreSQL test gets its own schema (selected with `search_path` in the
URL) that is dropped afterwards, so tests never touch `public` and runs can share a database.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from rtho.channels import Channels
from server.auth import create_token
from server.config import Settings
from server.db import Database, upgrade

PG_URL = os.environ.get("RTHO_TEST_DATABASE_URL")
_BACKENDS = [pytest.param("sqlite", id="sqlite")]
if PG_URL:
    _BACKENDS.append(pytest.param("postgresql", id="postgresql", marks=pytest.mark.postgres))


@pytest.fixture(params=_BACKENDS)
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh, empty database URL (SQLite file or a private PostgreSQL schema)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'rtho.db'}"
        return
    assert PG_URL is not None
    schema = f"rtho_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_URL)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    url = make_url(PG_URL).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


@pytest.fixture
def settings(database_url: str, tmp_path: Path) -> Settings:
    """Settings for a migrated test database (no rate limit, quick lease recovery)."""
    upgrade(database_url)
    return Settings(
        data_dir=tmp_path / "data",
        database_url=database_url,
        rate_limit_per_min=0,
        recover_seconds=0.2,
        sse_heartbeat_seconds=0.5,
        sse_poll_seconds=0.1,
        frontend_dir=tmp_path / "frontend",
    )


@pytest.fixture
def tokens(settings: Settings) -> dict[str, str]:
    """One token per role."""
    db = Database(settings.url)
    try:
        with db.session() as session:
            return {
                role: create_token(session, f"test-{role}", role)
                for role in ("viewer", "operator", "admin", "agent")
            }
    finally:
        db.dispose()


def fake_channels(params: dict[str, float], seed: int = 0, n: int = 64) -> Channels:
    """Small deterministic channels whose peaks depend on the design (for queue tests)."""
    value = float(sum(params.values()))
    t = np.arange(n) * 0.01
    ch = Channels(dt=0.01)
    ch.add("t", t, "s")
    ch.add("acc_base", np.sin(2 * np.pi * t) * (1.0 + value / 100.0), "m/s^2")
    ch.add("acc_floor1", np.sin(2 * np.pi * t) * (2.0 + ((value - 50.0) / 50.0) ** 2), "m/s^2")
    ch.add("disp_base", np.sin(2 * np.pi * t) * 0.001 * (1 + seed % 3), "m")
    return ch


class LiveServer:
    """A real uvicorn server in a thread (start / stop; a new app may reuse the port)."""

    def __init__(self, app: Any) -> None:
        import uvicorn

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            self.port = sock.getsockname()[1]
        config = uvicorn.Config(
            app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=20)


@pytest.fixture
def make_channels() -> Any:
    """The `fake_channels` helper as a fixture (test modules do not import conftest)."""
    return fake_channels
