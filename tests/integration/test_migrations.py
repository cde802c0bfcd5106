"""Alembic upgrade from an empty database gives exactly the ORM schema, on both databases."""

from __future__ import annotations

from typing import Any

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import text

from server.db import (
    SchemaError,
    check_schema,
    downgrade,
    head_revision,
    make_engine,
    upgrade,
)
from server.models import Base


def test_empty_database_is_refused_with_the_fix(database_url: str) -> None:
    engine = make_engine(database_url)
    try:
        with pytest.raises(SchemaError, match="rtho db upgrade"):
            check_schema(engine, database_url)
    finally:
        engine.dispose()


def test_upgrade_matches_models(database_url: str) -> None:
    upgrade(database_url)
    upgrade(database_url)  # idempotent
    engine = make_engine(database_url)
    try:
        with engine.connect() as conn:
            context = MigrationContext.configure(conn, opts={"compare_type": True})
            assert context.get_current_revision() == head_revision() == "0009_claim_key"
            diffs = compare_metadata(context, Base.metadata)
        assert diffs == []
        check_schema(engine, database_url)
    finally:
        engine.dispose()


def _statuses(url: str) -> tuple[list[str], list[str]]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            tests = conn.execute(text("SELECT status FROM tests ORDER BY id")).scalars().all()
            cands = conn.execute(text("SELECT status FROM candidates ORDER BY id")).scalars().all()
        return list(tests), list(cands)
    finally:
        engine.dispose()


def test_0005_renames_statuses_up_and_down(database_url: str) -> None:
    """done -> completed (tests) and scored -> completed (candidates), and back; other values
    are left alone."""
    upgrade(database_url, "0004_provenance")
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    'INSERT INTO studies (id, name, "case", mode, rig_kind, spec, status, '
                    "generation, tests_total, created_at, updated_at) VALUES (1, 's', "
                    "'two-story', 'numerical', 'numerical', '{}', 'completed', 0, 3, "
                    "CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)"
                )
            )
            for cid, status in ((1, "scored"), (2, "failed"), (3, "pending")):
                conn.execute(
                    text(
                        'INSERT INTO candidates (id, study_id, generation, "index", params, '
                        "status) VALUES (:id, 1, 0, :id, '{}', :status)"
                    ),
                    {"id": cid, "status": status},
                )
            for tid, status in ((1, "done"), (2, "failed"), (3, "queued")):
                conn.execute(
                    text(
                        "INSERT INTO tests (id, study_id, candidate_id, generation, "
                        "candidate_index, record_index, record_id, scale, seed, params, "
                        "rig_kind, status, attempts, created_at) VALUES (:id, 1, :id, 0, :id, "
                        "0, 'LA02-standin', 0.1, 0, '{}', 'numerical', :status, 1, "
                        "CURRENT_TIMESTAMP)"
                    ),
                    {"id": tid, "status": status},
                )
    finally:
        engine.dispose()
    before = (["done", "failed", "queued"], ["scored", "failed", "pending"])
    assert _statuses(database_url) == before
    upgrade(database_url)
    assert _statuses(database_url) == (
        ["completed", "failed", "queued"],
        ["completed", "failed", "pending"],
    )
    downgrade(database_url, "0004_provenance")
    assert _statuses(database_url) == before
    upgrade(database_url)  # and up again: the head the server checks for
    engine = make_engine(database_url)
    try:
        check_schema(engine, database_url)
    finally:
        engine.dispose()


def _identifications(url: str) -> list[tuple[Any, ...]]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT * FROM identifications ORDER BY id")).mappings()
            return [tuple(sorted(r.items())) for r in rows]
    finally:
        engine.dispose()


def test_0008_adds_the_specimen_of_identifications_up_and_down(database_url: str) -> None:
    """Up: an identification stored before keeps its model, with no specimen (NULL case and
    case_sha256: the rig kind's built-in case); a named one keeps both. Down drops the columns
    and keeps every row; up again."""
    upgrade(database_url, "0007_verification")
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO identifications (id, rig_kind, model, created_by, created_at) "
                    "VALUES (1, 'sim-shake-table', '{\"rate_hz\": 1024}', 'agent', "
                    "CURRENT_TIMESTAMP)"
                )
            )
    finally:
        engine.dispose()
    upgrade(database_url)
    (old,) = (dict(r) for r in _identifications(database_url))
    assert (
        old["case"] is None and old["case_sha256"] is None and old["rig_kind"] == "sim-shake-table"
    )
    engine = make_engine(database_url)
    try:
        with engine.begin() as conn:
            conn.execute(
                text(
                    'INSERT INTO identifications (id, rig_kind, "case", case_sha256, model, '
                    "created_by, created_at) VALUES (2, 'sim-shake-table', 'three-story-iso', "
                    ":sha, '{}', 'agent', CURRENT_TIMESTAMP)"
                ),
                {"sha": "ab" * 32},
            )
    finally:
        engine.dispose()
    downgrade(database_url, "0007_verification")
    rows = [dict(r) for r in _identifications(database_url)]
    assert [r["id"] for r in rows] == [1, 2] and all("case" not in r for r in rows)
    upgrade(database_url)
    engine = make_engine(database_url)
    try:
        check_schema(engine, database_url)
    finally:
        engine.dispose()
