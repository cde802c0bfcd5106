"""Whole campaigns under injected faults: real `rtho serve` and `rtho agent` processes, loopback.

Every test ends with every test of every generation counted exactly once (one accepted result per
test, n_told == candidates, one `test.completed` per test, one `generation.completed` per generation)
and with the same optimum and history as the uninterrupted in-process run with the same seed
(`harness.reference_run`, the agents' own evaluate):

- several kill -9 of agents at random moments (the first one surely mid-test), each killed agent
  restarted with its outbox (SQLite and PostgreSQL);
- kill -9 of the server twice mid-campaign, restarted on the same database (SQLite and
  PostgreSQL), while the agents keep running and retrying;
- PostgreSQL restarted twice mid-campaign: the server process survives (pre-ping, fresh
  connections) and the agents retry;
- the agent–server link cut (connections reset, new ones refused) and then hung (bytes held)
  by a TCP proxy between the agents and the server: results wait in the outbox and are delivered
  after, nothing lost and nothing doubled (SQLite: the fault is in the network, not the DB);
- all at once on PostgreSQL: 10 kill -9s of agents, 2 of the server, the second followed by a
  30-s outage, with no result refused (so none re-run because of the server).

Leases: 3 s when agents are killed (a killed agent's test comes back quickly); 20 s / 60 s when
the server or the link is down, so that a lease outlives the outage; 12 s in the PostgreSQL
campaign, shorter than its 30-s outage, where the server's start-up grace (one lease period
for every live lease) is what keeps the holders' results.

Studies are numerical (case two-story, PSO swarm 3, 4 iterations, one 2-s record at 512 Hz).
Agents run paced (a test lasts the record's 2 s of wall clock) so that faults land mid-test; the
random moments come from a seeded RNG, so a failure can be replayed.
"""

from __future__ import annotations

import random
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from harness import (
    PG_URL,
    AgentProc,
    Lab,
    TcpProxy,
    assert_counted_once,
    close_lab,
    make_lab,
    reference_run,
    study_spec,
)
from sqlalchemy import create_engine, text
from support.live import wait_for

from rtho_client import RthoClient

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

CAMPAIGN_TIMEOUT_S = 150.0


def _done(op: RthoClient, study_id: int) -> bool:
    return op.get_study(study_id)["status"] in ("completed", "stopped", "failed")


def _n_done(op: RthoClient, study_id: int) -> int:
    return int(op.get_study(study_id)["progress"]["done"])


def _claimed_by(op: RthoClient, study_id: int, agent_name: str) -> dict[str, Any] | None:
    ids = {a["id"] for a in op.list_agents() if a["name"] == agent_name}
    for t in op.tests(study_id):
        if t["status"] == "claimed" and t["agent_id"] in ids:
            return t
    return None


def _running(op: RthoClient, study_id: int, agent: AgentProc) -> bool:
    """Whether `agent` holds a claimed test of the study and has said it runs it."""
    test = _claimed_by(op, study_id, agent.name)
    return test is not None and f"claimed test {test['id']} of study" in agent.text()


def _finish(lab: Lab, study_id: int) -> None:
    try:
        wait_for(lambda: _done(lab.op, study_id), CAMPAIGN_TIMEOUT_S, "the study to complete")
    except AssertionError as exc:
        logs = "\n".join(f"== {a.name}\n{a.text()[-1500:]}" for a in lab.agents[-3:])
        raise AssertionError(f"{exc}\n== server\n{lab.server.text()[-3000:]}\n{logs}") from exc


def _pending(agent: AgentProc) -> list[Path]:
    """Results / reports still waiting in the agent's outbox (not the rejected ones)."""
    outbox = agent.data_dir / "outbox"
    if not outbox.exists():
        return []
    return [
        p
        for p in outbox.iterdir()
        if p.is_dir() and not p.name.startswith(".") and p.name != "rejected"
    ]


def _rejected(agent: AgentProc) -> list[Path]:
    return list((agent.data_dir / "outbox" / "rejected").glob("*"))


def _pg_started_at() -> str:
    assert PG_URL is not None
    engine = create_engine(PG_URL)
    try:
        with engine.connect() as conn:
            return str(conn.execute(text("SELECT pg_postmaster_start_time()")).scalar_one())
    finally:
        engine.dispose()


def _pg_restart() -> None:
    versions = sorted(p.name for p in Path("/etc/postgresql").iterdir())
    subprocess.run(
        ["pg_ctlcluster", "--skip-systemctl-redirect", versions[-1], "main", "restart"],
        check=True,
        timeout=60,
        capture_output=True,
    )


# -- 1. agents killed with SIGKILL ------------------------------------------------------------


def _kill_agents_at_random(
    lab: Lab,
    study_id: int,
    running: dict[str, AgentProc],
    rng: random.Random,
    n: int,
    min_gap_s: float,
) -> int:
    """kill -9 up to `n` agents picked by `rng` at random moments (stopping once the study is
    done), each restarted at once with the same name, token and outbox; returns the kills."""
    kills = 0
    while kills < n and not _done(lab.op, study_id):
        time.sleep(rng.uniform(min_gap_s, 2.5))
        name = rng.choice(list(running))
        running[name].kill9()
        kills += 1
        time.sleep(rng.uniform(0.0, 0.5))
        running[name] = lab.agent(name, "--paced")
    return kills


def test_agents_killed_9_at_random_moments(lab: Lab) -> None:
    spec = study_spec(lab.record_id, seed=11)
    expected = reference_run(spec, lab.csv_path)
    study_id = int(lab.op.create_study(spec)["id"])
    rng = random.Random(20261213)
    names = ["rig-a", "rig-b"]
    running = {name: lab.agent(name, "--paced") for name in names}
    # first kill: surely in the middle of a test
    victim = wait_for(
        lambda: _claimed_by(lab.op, study_id, "rig-a"), 60, "rig-a to claim a test", every=0.05
    )
    time.sleep(0.5)
    running["rig-a"].kill9()
    running["rig-a"] = lab.agent("rig-a", "--paced")
    # then at random moments, whatever the agent is doing (claiming, running, uploading)
    kills = 1 + _kill_agents_at_random(lab, study_id, running, rng, 3, 0.3)
    _finish(lab, study_id)
    tests = assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
    killed = next(t for t in tests if t["id"] == victim["id"])
    assert killed["attempts"] >= 2  # its lease expired and it was run again
    assert kills == 4


# -- 2. the server killed with SIGKILL ---------------------------------------------------------


@pytest.mark.parametrize("lab", [20.0], indirect=True)  # a lease that outlives a restart
def test_server_killed_9_mid_campaign_and_restarted(lab: Lab) -> None:
    spec = study_spec(lab.record_id, seed=5)
    expected = reference_run(spec, lab.csv_path)
    study_id = int(lab.op.create_study(spec)["id"])
    rng = random.Random(7)
    agents = [lab.agent("paced", "--paced"), lab.agent("fast", "--unpaced")]
    for threshold in (2, 7):
        wait_for(lambda t=threshold: _n_done(lab.op, study_id) >= t, 90, f"{threshold} tests done")
        time.sleep(rng.uniform(0.0, 1.5))
        lab.server.kill9()
        time.sleep(rng.uniform(0.5, 1.5))
        lab.server.start()  # same port, same database, same blobs
    _finish(lab, study_id)
    assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
    assert lab.server.starts == 3
    assert all(a.alive() for a in agents)  # they rode out both outages
    for agent in agents:  # everything they measured was delivered
        wait_for(lambda a=agent: not _pending(a), 20, f"{agent.name}'s outbox to empty")


# -- 3. PostgreSQL restarted -------------------------------------------------------------------


@pytest.mark.postgres
def test_postgresql_restart_mid_campaign(pg_lab: Lab) -> None:
    lab = pg_lab
    spec = study_spec(lab.record_id, seed=3)
    expected = reference_run(spec, lab.csv_path)
    study_id = int(lab.op.create_study(spec)["id"])
    agents = [lab.agent("pg-a", "--paced"), lab.agent("pg-b", "--paced")]
    server_pid = lab.server.proc.pid if lab.server.proc else None
    for threshold in (2, 7):
        wait_for(lambda t=threshold: _n_done(lab.op, study_id) >= t, 90, f"{threshold} tests done")
        before = _pg_started_at()
        _pg_restart()
        assert _pg_started_at() != before  # PostgreSQL really went down and came back
        assert lab.server.alive(), lab.server.text()[-3000:]
        wait_for(
            lambda: (
                httpx.get(f"{lab.server.url}/api/studies/{study_id}", headers=_auth(lab))
                .raise_for_status()
                .json()
            ),
            30,
            "the server to read the database again",
        )
    _finish(lab, study_id)
    assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
    assert lab.server.alive() and lab.server.proc is not None
    assert lab.server.proc.pid == server_pid  # the same process served the whole campaign
    assert lab.server.starts == 1
    assert all(a.alive() for a in agents)


def _auth(lab: Lab) -> dict[str, str]:
    return {"Authorization": f"Bearer {lab.admin_token}"}


# -- 4. the agent-server link dropped ----------------------------------------------------------


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the link, not the DB
# The lease must outlive the cut, which lasts until far-a's paced test has ended and its result
# sits in the outbox, plus the retries after it: on a loaded machine that took more than 15 s,
# the lease ran out and far-b claimed the test first. 60 s outlives it with room to spare.
@pytest.mark.parametrize("lab", [60.0], indirect=True)
def test_link_cut_and_hung_results_delivered_after(lab: Lab) -> None:
    spec = study_spec(lab.record_id, seed=19)
    expected = reference_run(spec, lab.csv_path)
    study_id = int(lab.op.create_study(spec)["id"])
    proxy = TcpProxy(lab.server.port)
    try:
        agents = [lab.agent(n, "--paced", url=proxy.url) for n in ("far-a", "far-b")]
        # far-a mid-test: the server lists the claim and far-a has the job (a cut while the
        # claim's answer is on the wire would leave far-a with nothing to keep in its outbox)
        wait_for(lambda: _running(lab.op, study_id, agents[0]), 60, "far-a to run a test")
        # the link goes down while far-a is mid-test: its result must wait in the outbox
        proxy.cut()
        wait_for(  # the rest of far-a's paced test, then its failed upload: within the lease
            lambda: "kept in the outbox" in agents[0].text(),
            30,
            "far-a to keep its result in the outbox",
        )
        time.sleep(2.0)
        assert proxy.refused > 0  # the agents kept trying while the link was down
        proxy.restore()
        wait_for(lambda: "delivered" in agents[0].text(), 30, "the outbox to be delivered")
        # later the link hangs (bytes held both ways) for a few seconds mid-campaign
        wait_for(lambda: _n_done(lab.op, study_id) >= 6, 90, "6 tests done")
        wait_for(lambda: _claimed_by(lab.op, study_id, "far-b"), 60, "far-b to claim a test")
        proxy.pause()
        time.sleep(4.0)
        proxy.restore()
        _finish(lab, study_id)
        assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
        for agent in agents:
            assert agent.alive()
            wait_for(lambda a=agent: not _pending(a), 20, f"{agent.name}'s outbox to empty")
            assert _rejected(agent) == []  # nothing refused: every result counted
        assert "refused the result" not in agents[0].text() + agents[1].text()
    finally:
        proxy.close()


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the link, not the DB
@pytest.mark.parametrize("lab", [60.0], indirect=True)
def test_a_claim_whose_answer_is_lost_is_repeated_not_left_to_its_lease(lab: Lab) -> None:
    """The server commits a claim and its answer is lost on the wire: the agent repeats the
    claim with its key and runs that same test at once, on its first attempt, long before the
    60-s lease would have re-queued it; the study completes, every test counted once."""
    spec = study_spec(lab.record_id, seed=23, iterations=2)
    expected = reference_run(spec, lab.csv_path)
    study_id = int(lab.op.create_study(spec)["id"])
    proxy = TcpProxy(lab.server.port)
    try:
        proxy.lose_answer(b"/claim")
        started = time.monotonic()
        agent = lab.agent("lossy", url=proxy.url)
        wait_for(lambda: proxy.answers_lost == 1, 60, "a claim's answer to be lost")
        lost = _claimed_by(lab.op, study_id, "lossy")
        assert lost is not None  # the server did claim it for the agent
        wait_for(
            lambda: f"claimed test {lost['id']} of study" in agent.text(),
            20,
            "the agent to get that test on its retry",
        )
        _finish(lab, study_id)
        assert time.monotonic() - started < 60.0  # never waited for the lease to run out
        assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
        test = next(t for t in lab.op.tests(study_id) if t["id"] == lost["id"])
        assert test["attempts"] == 1, test  # the repeat was the same claim, not another
        assert agent.text().count(f"claimed test {lost['id']} of study") == 1
    finally:
        proxy.close()


# -- 5. everything at once on PostgreSQL ----------------------------------------------------------

OUTAGE_S = 30.0  # issue 17: the server down for 30 s


@pytest.mark.postgres
@pytest.mark.timeout(900)
def test_postgresql_campaign_with_agent_and_server_kills_and_an_outage(
    tmp_path: Path, pg_url: str
) -> None:
    """10 kill -9s of agents, 2 of the server (the second followed by a 30-s outage) in one
    campaign: every result that reached an outbox is accepted (none refused, so none re-run
    because of the server), nothing is lost or counted twice, and the optimum is the
    uninterrupted run's.

    The 12-s lease is shorter than the outage: the start-up grace (one lease period for every
    live lease) is what lets the holders deliver from their outboxes (their retry backoff is at
    most 10 s) before anyone else may claim those tests.
    """
    lab = make_lab(tmp_path, pg_url, 12.0)
    try:
        spec = study_spec(lab.record_id, iterations=12, seed=23)
        expected = reference_run(spec, lab.csv_path)
        study_id = int(lab.op.create_study(spec)["id"])
        names = ["pg-a", "pg-b", "pg-c"]
        running = {name: lab.agent(name, "--paced") for name in names}
        rng = random.Random(20261218)
        kills = _kill_agents_at_random(lab, study_id, running, rng, 5, 0.5)
        lab.server.kill9()
        time.sleep(rng.uniform(0.5, 1.5))
        lab.server.start()
        kills += _kill_agents_at_random(lab, study_id, running, rng, 5, 0.5)
        wait_for(lambda: _claimed_by(lab.op, study_id, "pg-a"), 60, "pg-a to claim a test")
        time.sleep(0.5)  # mid-test: its result will wait in the outbox through the outage
        assert not _done(lab.op, study_id)  # the outage lands mid-campaign
        lab.server.kill9()
        time.sleep(OUTAGE_S)
        lab.server.start()
        _finish(lab, study_id)
        assert kills == 10 and lab.server.starts == 3
        tests = assert_counted_once(lab.op, study_id, expected, lab.server.database_url)
        for name in names:
            agent = running[name]
            wait_for(lambda a=agent: not _pending(a), 30, f"{name}'s outbox to empty")
            assert _rejected(agent) == [], f"{name}: a result was refused"
        logs = "".join(a.text() for a in lab.agents)
        assert "refused the result" not in logs
        assert "kept in the outbox" in logs  # the outage really held results back
        reruns = sum(t["attempts"] - 1 for t in tests)
        print(
            f"\nPostgreSQL campaign: {len(tests)} tests, {kills} agent kills, 2 server kills, "
            f"a {OUTAGE_S:.0f}-s outage; {reruns} re-claims (tests of killed agents), 0 results "
            "refused"
        )
    finally:
        close_lab(lab)
