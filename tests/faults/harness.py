"""Helpers of the fault-injection suite: server / agent processes, a TCP proxy, the reference run.

- `ServerProc`: a `rtho serve` process on a given database URL, restartable on the same port and
  data (SIGTERM or kill -9);
- `AgentProc`: a `rtho agent --rig numerical` process (kill -9 / wait);
- `TcpProxy`: a loopback TCP proxy between agents and the server that can hold traffic (`pause`,
  a hung link) or drop every connection and refuse new ones (`cut`), then `restore`;
- `reference_run`: the uninterrupted in-process study (`rtho.campaign.run_campaign`) with the same
  evaluate as the agents (`rtho.rths.loop.run_test`, mode "numerical"), and
  `assert_counted_once`, the end-of-campaign bookkeeping check shared by every fault test.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import subprocess
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import func, select
from support.live import free_port, rtho_cmd, terminate, wait_for
from support.specs import small_pso_spec

from rtho.campaign import CampaignResult, PlannedTest, run_campaign
from rtho.ground_motions import GroundMotion, read_record
from rtho.objectives import channel_metrics
from rtho.rths.loop import RthsTestSpec, run_test
from rtho.spec import StudySpec
from rtho_client import RthoClient

REPO = Path(__file__).resolve().parents[2]  # subprocesses run from the repo root
RATE_HZ = 512  # our choice: a low loop rate keeps each numerical test short
RECORD_S = 2.0  # duration of the uploaded test record, s (a paced test lasts this long)
SCALE = 0.5
PG_URL = os.environ.get("RTHO_TEST_DATABASE_URL")


def record_csv(duration_s: float = RECORD_S) -> bytes:
    """A 2-Hz sine burst with a Hann envelope, two-column CSV in m/s² (dt 0.01 s)."""
    dt = 0.01
    t = np.arange(0.0, duration_s, dt)
    acc = 2.0 * np.sin(2 * np.pi * 2.0 * t) * np.sin(np.pi * t / duration_s) ** 2
    buf = io.StringIO()
    buf.write("time_s,acc_m_s2\n")
    np.savetxt(buf, np.column_stack([t, acc]), delimiter=",", fmt="%.6f")
    return buf.getvalue().encode()


def study_spec(
    record_id: str, swarm: int = 3, iterations: int = 4, seed: int = 11, name: str = "faults"
) -> dict[str, Any]:
    """A small numerical two-story PSO study on one record (no stall stop)."""
    return small_pso_spec(
        name, seed, swarm, iterations, (record_id, SCALE), RATE_HZ, {"stall_iterations": 0}
    )


_REFERENCES: dict[tuple[str, bytes], CampaignResult] = {}


def reference_run(spec_data: dict[str, Any], csv_path: Path) -> CampaignResult:
    """`_reference_run`, computed once per spec and record in a session."""
    key = (json.dumps(spec_data, sort_keys=True), csv_path.read_bytes())
    if key not in _REFERENCES:
        _REFERENCES[key] = _reference_run(spec_data, csv_path)
    return _REFERENCES[key]


def _reference_run(spec_data: dict[str, Any], csv_path: Path) -> CampaignResult:
    """The uninterrupted in-process study, evaluating every test like a numerical agent does.

    The uploaded record id is not a catalog id, so the spec is validated with a catalog id in
    its place; per-test seeds depend only on the study seed and the test's indices, and the
    evaluate reads the very CSV the server parsed.
    """
    gm: GroundMotion = read_record(csv_path)
    data = {**spec_data, "records": [{**r, "id": "LA02-standin"} for r in spec_data["records"]]}
    spec = StudySpec.model_validate(data, context={"allow_files": False})

    def evaluate(task: PlannedTest) -> dict[str, Any]:
        request = RthsTestSpec(
            case=spec.case,
            mode="numerical",
            params=dict(task.params),
            record=gm,
            scale=task.scale,
            rate_hz=spec.rate_hz,
            seed=task.seed,
        )
        result = run_test(request)
        assert result.status == "completed", result.reason
        return channel_metrics(result.channels)  # what the server recomputes from the channels

    return run_campaign(spec, evaluate)


class ServerProc:
    """A `rtho serve` process on `database_url` (restartable on the same port and data)."""

    def __init__(
        self, root: Path, database_url: str, lease_s: float = 3.0, port: int | None = None
    ) -> None:
        self.root = root
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.database_url = database_url
        (root / "server").mkdir(parents=True, exist_ok=True)
        self.env = {
            **os.environ,
            "RTHO_DATA_DIR": str(root / "server"),
            "RTHO_DATABASE_URL": database_url,
            "RTHO_PORT": str(self.port),
            "RTHO_HOST": "127.0.0.1",
            "RTHO_LEASE_SECONDS": str(lease_s),
            "RTHO_RECOVER_SECONDS": "0.5",
            "RTHO_MAX_ATTEMPTS": "10",
            "RTHO_RATE_LIMIT_PER_MIN": "0",
        }
        self.env.pop("RTHO_TOKEN", None)
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = root / "server.log"
        self.starts = 0
        from server.db import upgrade  # in-process: the same as `rtho db upgrade`

        upgrade(database_url)

    def token(self, role: str, name: str) -> str:
        """A new token (the server's Python API, as `rtho token create` does)."""
        from server.auth import create_token
        from server.db import Database

        database = Database(self.database_url)
        try:
            with database.session() as session:
                return create_token(session, name, role)
        finally:
            database.dispose()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> None:
        """Start and wait until /api/health answers."""
        with open(self.log, "ab") as fh:
            fh.write(f"\n--- start {self.starts} ---\n".encode())
            fh.flush()
            self.proc = subprocess.Popen(
                rtho_cmd("serve"), env=self.env, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO
            )
        self.starts += 1
        wait_for(
            lambda: httpx.get(f"{self.url}/api/health", timeout=1).status_code == 200,
            60,
            f"the server to answer /api/health (log {self.log})",
            every=0.1,
        )

    def kill9(self) -> None:
        """kill -9: no shutdown, no lifespan exit, open transactions lost."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None

    def stop(self) -> None:
        """SIGTERM (kill after 15 s)."""
        terminate(self.proc)
        self.proc = None

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


class AgentProc:
    """A `rtho agent --rig numerical` process; its log goes to a file (appended on restart)."""

    def __init__(self, root: Path, server_url: str, name: str, token: str, *args: str) -> None:
        self.name = name
        self.log = root / f"agent-{name}.log"
        self.data_dir = root / f"agent-{name}"
        cmd = rtho_cmd(
            "agent",
            "--server",
            server_url,
            "--rig",
            "numerical",
            "--name",
            name,
            "--data-dir",
            str(self.data_dir),
            *args,
        )
        env = {**os.environ, "RTHO_TOKEN": token}
        with open(self.log, "ab") as fh:
            self.proc = subprocess.Popen(
                cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO
            )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill9(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"agent {self.name} did not exit:\n{self.text()[-3000:]}") from exc


class TcpProxy:
    """A loopback TCP proxy to `upstream_port`, with `pause` (hold bytes), `cut` and `restore`.

    - paused: connections stay open and new ones are accepted, but no byte is forwarded in
      either direction until `restore` (a hung link; requests time out or complete late);
    - cut: every open connection is closed (the peer sees a reset / EOF) and new connections are
      closed as soon as they are accepted (the link is down);
    - `lose_answer(marker)`: the next request whose bytes contain `marker` reaches the server,
      but its connection is closed when the answer comes back (the answer is lost on the wire
      after the server acted on the request); `answers_lost` counts them.
    """

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self._listener = socket.create_server(("127.0.0.1", 0))
        self._listener.settimeout(0.2)
        self.port = int(self._listener.getsockname()[1])
        self.url = f"http://127.0.0.1:{self.port}"
        self._flowing = threading.Event()
        self._flowing.set()
        self._cut = False
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._conns: list[socket.socket] = []
        self.accepted = 0
        self.refused = 0
        self._lose: bytes | None = None
        self.answers_lost = 0
        self._thread = threading.Thread(target=self._accept_loop, name="proxy", daemon=True)
        self._thread.start()

    def pause(self) -> None:
        self._flowing.clear()

    def lose_answer(self, marker: bytes) -> None:
        with self._lock:
            self._lose = marker

    def cut(self) -> None:
        with self._lock:
            self._cut = True
            conns, self._conns = self._conns, []
        for conn in conns:
            self._close(conn)

    def restore(self) -> None:
        with self._lock:
            self._cut = False
        self._flowing.set()

    def close(self) -> None:
        self._closed.set()
        self._flowing.set()
        self.cut()
        self._thread.join(timeout=5)
        self._listener.close()

    @staticmethod
    def _close(conn: socket.socket) -> None:
        with contextlib.suppress(OSError):
            conn.shutdown(socket.SHUT_RDWR)
        conn.close()

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                cut = self._cut
            if cut:
                self.refused += 1
                self._close(client)
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port), timeout=5)
            except OSError:
                self._close(client)  # the server is down: the agent sees the link drop
                continue
            self.accepted += 1
            with self._lock:
                self._conns += [client, upstream]
            doomed = threading.Event()  # this connection's next answer is to be lost
            for src, dst, up in ((client, upstream, True), (upstream, client, False)):
                args = (src, dst, doomed, up)
                threading.Thread(target=self._pump, args=args, daemon=True).start()

    def _pump(
        self, src: socket.socket, dst: socket.socket, doomed: threading.Event, up: bool
    ) -> None:
        try:
            while True:
                data = src.recv(65536)
                if not data:
                    break
                self._flowing.wait()  # held while paused
                if up:
                    with self._lock:
                        if self._lose is not None and self._lose in data:
                            self._lose = None
                            doomed.set()
                elif doomed.is_set():
                    self.answers_lost += 1
                    break  # the server answered; the client never sees it
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for conn in (src, dst):
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)


def result_counts(database_url: str, study_id: int) -> dict[int, int]:
    """Accepted result rows per test id of a study, straight from the database."""
    from server.db import Database
    from server.models import Result, RthsTest

    db = Database(database_url)
    try:
        with db.read_session() as session:
            rows = session.execute(
                select(RthsTest.id, func.count(Result.id))
                .outerjoin(Result, Result.test_id == RthsTest.id)
                .where(RthsTest.study_id == study_id)
                .group_by(RthsTest.id)
            ).all()
        return {int(test_id): int(n) for test_id, n in rows}
    finally:
        db.dispose()


def events_of(op: RthoClient, study_id: int) -> list[dict[str, Any]]:
    """The whole audit log of a study (paged)."""
    out: list[dict[str, Any]] = []
    after = 0
    while True:
        page = op._json(  # the client has no audit-log method
            "GET",
            "/api/events/log",
            params={"study_id": study_id, "after_id": after, "limit": 1000},
        )
        if not page:
            return out
        out += page
        after = int(page[-1]["id"])


def assert_counted_once(
    op: RthoClient, study_id: int, expected: CampaignResult, database_url: str
) -> list[dict[str, Any]]:
    """Every test of every generation has exactly one accepted result; same optimum as `expected`.

    Returns the study's tests (for further checks by the caller).
    """
    study = op.get_study(study_id)
    assert study["status"] == "completed", study
    tests = op.tests(study_id)
    n = expected.n_tests
    assert len(tests) == n, (len(tests), n)
    keys = {(t["generation"], t["candidate_index"], t["record_index"]) for t in tests}
    assert len(keys) == n, "a test was inserted twice"
    assert all(t["status"] == t["result_status"] == "completed" for t in tests), tests
    assert study["progress"] == {"done": n, "total": n}
    counts = result_counts(database_url, study_id)
    assert sorted(counts) == sorted(t["id"] for t in tests)
    assert set(counts.values()) == {1}, counts  # number of results == number of tests
    cands = op.candidates(study_id)
    assert len(cands) == n  # one record: one test per candidate
    assert len({(c["generation"], c["index"]) for c in cands}) == n
    assert all(c["status"] == "completed" for c in cands), cands
    assert study["optimizer"]["n_told"] == len(cands)  # each candidate told exactly once
    events = events_of(op, study_id)
    done = [e["payload"]["test_id"] for e in events if e["kind"] == "test.completed"]
    assert sorted(done) == sorted(t["id"] for t in tests), "a test was scored twice or never"
    gens = [e["payload"].get("generation") for e in events if e["kind"] == "generation.completed"]
    assert len(gens) == len(set(gens)) == expected.n_generations, gens
    history = op.history(study_id)
    assert len(history) == expected.n_generations
    got = [o for h in history for o in h["objectives"]]
    want = [c["objective"] for gen in expected.history for c in gen]
    assert np.allclose(got, want, rtol=1e-9, atol=0.0), (got, want)
    assert expected.best is not None
    best = study["best"]
    for name, value in expected.best.params.items():
        assert abs(best["params"][name] - value) <= 1e-12 * max(1.0, abs(value)), (best, expected)
    assert abs(best["objective"] - expected.best.objective) <= 1e-9 * abs(expected.best.objective)
    return tests


@dataclass
class Lab:
    """A running server, an admin client, the uploaded record and the agents started so far."""

    root: Path
    server: ServerProc
    op: RthoClient
    record_id: str
    admin_token: str
    csv_path: Path
    agents: list[AgentProc] = field(default_factory=list)
    tokens: dict[str, str] = field(default_factory=dict)

    def agent(self, name: str, *args: str, url: str | None = None) -> AgentProc:
        """Start (or restart, same name, token and outbox) a numerical agent process."""
        if name not in self.tokens:
            self.tokens[name] = self.server.token("agent", name)
        proc = AgentProc(self.root, url or self.server.url, name, self.tokens[name], *args)
        self.agents.append(proc)
        return proc


def make_lab(root: Path, database_url: str, lease_s: float) -> Lab:
    """Start the server on `database_url` and upload the test record."""
    server = ServerProc(root, database_url, lease_s=lease_s)
    admin = server.token("admin", "admin")
    server.start()
    op = RthoClient(server.url, token=admin, timeout=30)
    csv_path = root / "burst.csv"
    csv_path.write_bytes(record_csv())
    record = op.upload_record(("burst.csv", csv_path.read_bytes()), name="burst")
    return Lab(
        root=root,
        server=server,
        op=op,
        record_id=record["id"],
        admin_token=admin,
        csv_path=csv_path,
    )


def close_lab(lab: Lab) -> None:
    """Kill every agent and the server; close the client."""
    for proc in lab.agents:
        proc.kill9()
    lab.op.close()
    lab.server.stop()
