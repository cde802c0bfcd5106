"""Claim keys: a claim repeated with its key (its answer was lost) gets the same job back.

On SQLite and PostgreSQL: the repeat answers the same test, lease token and attempt, extends the
lease and claims nothing else; another key, another agent or a claim no longer held claims anew;
a duplicate upload with the first upload's key answers with the job that upload claimed; the
key is validated on the wire.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from datetime import datetime
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update
from support.specs import small_pso_spec

from rtho.channels import Channels
from rtho.spec import StudySpec
from rtho_client import new_claim_key
from server import errors, queue
from server.app import create_app
from server.blobs import BlobStore
from server.config import Settings
from server.db import Database
from server.models import Event, RthsTest
from server.services import Services


@pytest.fixture
def engine(settings: Settings) -> Iterator[Services]:
    eng = Services.build(Database(settings.url), BlobStore(settings.data_dir / "blobs"), settings)
    spec = StudySpec.model_validate(
        small_pso_spec("claim keys", 5, 6, 3), context={"allow_files": False}
    )
    eng.lifecycle.create_study(spec)
    yield eng
    eng.db.dispose()


def _held(eng: Services) -> list[tuple[int, int | None, int]]:
    """(test id, agent id, attempts) of every claimed test."""
    with eng.db.read_session() as session:
        stmt = select(RthsTest).where(RthsTest.status == queue.CLAIMED).order_by(RthsTest.id)
        return [(t.id, t.agent_id, t.attempts) for t in session.execute(stmt).scalars()]


def _claims_logged(eng: Services) -> int:
    with eng.db.read_session() as session:
        stmt = select(func.count()).select_from(Event).where(Event.kind == "test.claimed")
        return int(session.execute(stmt).scalar_one())


def _upload(
    eng: Services, make_channels: Any, job: dict[str, Any], agent: int, key: str | None
) -> dict[str, Any]:
    blob = make_channels(job).to_npz_bytes()
    meta = {
        "lease_token": job["lease_token"],
        "status": "completed",
        "channels_sha256": hashlib.sha256(blob).hexdigest(),
    }
    return eng.intake.upload(job["test_id"], meta, blob, None, agent, key)


def test_a_repeated_key_gets_the_same_job_and_claims_nothing_else(engine: Services) -> None:
    agent = engine.dispatch.register_agent("rig", "numerical", {}, None)
    key = new_claim_key()
    first = engine.dispatch.claim(agent, None, key)
    assert first is not None
    again = engine.dispatch.claim(agent, None, key)
    assert again is not None
    assert {k: v for k, v in again.items() if k != "lease_expires_at"} == {
        k: v for k, v in first.items() if k != "lease_expires_at"
    }
    expires = (datetime.fromisoformat(j["lease_expires_at"]) for j in (first, again))
    assert next(expires) <= next(expires)  # the repeat extends the lease
    assert _held(engine) == [(first["test_id"], agent, 1)]  # one claim, one attempt
    assert _claims_logged(engine) == 1
    # the lease it answered is the test's: a heartbeat holds with it
    assert engine.dispatch.heartbeat(first["test_id"], again["lease_token"])["command"]


def test_another_key_or_agent_or_a_claim_no_longer_held_claims_anew(
    engine: Services, make_channels: Any
) -> None:
    agent = engine.dispatch.register_agent("rig", "numerical", {}, None)
    other = engine.dispatch.register_agent("rig-2", "numerical", {}, None)
    key = new_claim_key()
    first = engine.dispatch.claim(agent, None, key)
    assert first is not None
    second = engine.dispatch.claim(agent, None, new_claim_key())
    theirs = engine.dispatch.claim(other, None, key)  # the same key from another agent
    assert second is not None and theirs is not None
    assert len({first["test_id"], second["test_id"], theirs["test_id"]}) == 3
    # once its test is completed, the key holds nothing: a repeat claims the next test
    assert _upload(engine, make_channels, first, agent, None)["duplicate"] is False
    later = engine.dispatch.claim(agent, None, key)
    assert later is not None and later["test_id"] not in (first["test_id"], second["test_id"])
    # a lease that ran out and was re-claimed by another agent is not handed back either
    with engine.db.begin() as conn:
        conn.execute(
            update(RthsTest)
            .where(RthsTest.id == later["test_id"])
            .values(status=queue.QUEUED, agent_id=None)
        )
    taken = engine.dispatch.claim(other, None, None)
    assert taken is not None and taken["test_id"] == later["test_id"]
    repeat = engine.dispatch.claim(agent, None, key)
    assert repeat is None or repeat["test_id"] != later["test_id"]


def test_a_duplicate_upload_with_its_key_answers_the_job_the_first_claimed(
    engine: Services, make_channels: Any
) -> None:
    agent = engine.dispatch.register_agent("rig", "numerical", {}, None)
    job = engine.dispatch.claim(agent)
    assert job is not None
    key = new_claim_key()
    out = _upload(engine, make_channels, job, agent, key)
    nxt = out["next"]
    assert out["duplicate"] is False and nxt is not None
    again = _upload(engine, make_channels, job, agent, key)  # the first answer was lost
    assert again["duplicate"] is True and again["next"] is not None
    assert again["next"]["test_id"] == nxt["test_id"]
    assert again["next"]["lease_token"] == nxt["lease_token"]
    # without the key a duplicate hands out nothing, as before
    assert _upload(engine, make_channels, job, agent, None)["next"] is None
    assert [t for t, _, _ in _held(engine)] == [nxt["test_id"]]


def test_the_key_is_validated_and_repeats_over_http(
    settings: Settings, tokens: dict[str, str]
) -> None:
    headers = {"Authorization": f"Bearer {tokens['agent']}"}
    with TestClient(create_app(settings)) as client:
        client.post(
            "/api/studies",
            json=small_pso_spec("claim keys", 5, 3, 3),
            headers={"Authorization": f"Bearer {tokens['operator']}"},
        )
        body = {"name": "rig", "rig_kind": "numerical"}
        agent = client.post("/api/agents/register", json=body, headers=headers).json()["agent_id"]
        url = f"/api/agents/{agent}/claim"
        for bad in ("short", "x" * 65, "has spaces in it!!", "ünïcödé-ünïcödé-ü"):
            answer = client.post(url, params={"claim_key": bad}, headers=headers)
            assert answer.status_code == 422, bad
            assert answer.json()["detail"][0]["loc"] == ["query", "claim_key"]
        key = new_claim_key()
        first = client.post(url, params={"claim_key": key}, headers=headers)
        again = client.post(url, params={"claim_key": key}, headers=headers)
        assert first.status_code == again.status_code == 200
        assert again.json()["test_id"] == first.json()["test_id"]
        assert again.json()["lease_token"] == first.json()["lease_token"]
        tests = client.get(
            f"/api/studies/{first.json()['study_id']}/tests",
            headers={"Authorization": f"Bearer {tokens['viewer']}"},
        ).json()
        assert sum(t["status"] == "claimed" for t in tests) == 1
        assert json.loads(json.dumps(again.json()))["attempt"] == 1


def test_a_refused_upload_with_a_key_claims_nothing(engine: Services, make_channels: Any) -> None:
    """A truncated or garbage (NaN) upload that asks for its next job with a key is refused
    before any claim: no job is handed out, the test is not scored, and the key holds nothing.
    (Badly tracked RTHS uploads meet the same verdict first: tests/integration/test_validity_api.)"""
    agent = engine.dispatch.register_agent("rig", "numerical", {}, None)
    job = engine.dispatch.claim(agent)
    assert job is not None
    key = new_claim_key()
    good = make_channels(job).to_npz_bytes()
    truncated = good[: len(good) // 2]
    meta = {
        "lease_token": job["lease_token"],
        "status": "completed",
        "channels_sha256": hashlib.sha256(truncated).hexdigest(),
    }
    with pytest.raises(errors.BadResult):
        engine.intake.upload(job["test_id"], meta, truncated, None, agent, key)
    good_ch = make_channels(job)
    bad = Channels(dt=good_ch.dt)
    for name in good_ch.names():
        values = np.array(good_ch.data[name], dtype=np.float64)
        if name == "acc_floor1":
            values[len(values) // 2] = np.nan  # garbage: a non-finite sample
        bad.add(name, values, good_ch.units.get(name, ""))
    blob = bad.to_npz_bytes()
    meta["channels_sha256"] = hashlib.sha256(blob).hexdigest()
    with pytest.raises(errors.InvalidTest):
        engine.intake.upload(job["test_id"], meta, blob, None, agent, key)
    assert [t for t, _, _ in _held(engine)] == []  # re-queued, nothing new claimed for it
    with engine.db.read_session() as session:
        assert session.get(RthsTest, job["test_id"]).status == queue.QUEUED  # type: ignore[union-attr]
    again = engine.dispatch.claim(agent, None, key)  # the key made no claim: a fresh one
    assert again is not None and again["attempt"] == 1 + (again["test_id"] == job["test_id"])
