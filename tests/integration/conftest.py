"""Fixtures of the server integration tests: a database per test, on SQLite and PostgreSQL.

`database_url` is parametrised over SQLite (a file in tmp_path) and, when RTHO_TEST_DATABASE_URL
is set, PostgreSQL. Each PostgreSQL test gets its own schema (selected with `search_path` in the
URL) that is dropped afterwards, so tests never touch `public` and runs can share a database.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from support.live import role_tokens, test_settings

from rtho.channels import Channels
from rtho.ground_motions import resampled_length
from server.config import Settings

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
    return test_settings(database_url, tmp_path)


@pytest.fixture
def tokens(settings: Settings) -> dict[str, str]:
    """One token per role."""
    return role_tokens(settings, "test")


def fake_channels(job: Any, seed: int = 0) -> Channels:
    """Deterministic channels of a numerical case-1 test whose peaks depend on the design (for
    queue tests): every channel the verdict asks for, the job's record length at its rate."""
    get = job.get if isinstance(job, dict) else lambda key: getattr(job, key)
    record = get("record")
    rget = record.get if isinstance(record, dict) else lambda key: getattr(record, key)
    rate = int(get("rate_hz"))
    n_record = rget("n_samples") if isinstance(record, dict) else len(record.acceleration)
    n = resampled_length(int(n_record), float(rget("dt")), rate)
    value = float(sum(get("params").values()))
    t = np.arange(n) / rate
    wave = np.sin(2 * np.pi * t) * np.exp(-0.05 * t)
    ch = Channels(dt=1.0 / rate)
    ch.add("t", t, "s")
    ch.add("ground_acc", wave, "m/s^2")
    ch.add("acc_base", wave * (1.0 + value / 100.0), "m/s^2")
    ch.add("acc_floor1", wave * (2.0 + ((value - 50.0) / 50.0) ** 2), "m/s^2")
    ch.add("acc_floor2", wave * 2.5, "m/s^2")
    ch.add("disp_base", wave * 0.001 * (1 + seed % 3), "m")
    ch.add("disp_floor1", wave * 0.0011, "m")
    ch.add("disp_floor2", wave * 0.0012, "m")
    ch.add("interface_force", wave * 10.0, "N")
    return ch


@pytest.fixture
def make_channels() -> Any:
    """The `fake_channels` helper as a fixture (test modules do not import conftest)."""
    return fake_channels
