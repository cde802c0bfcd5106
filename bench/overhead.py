"""Orchestration overhead per test (claim → upload → objective → tell), next to Optuna's ask/tell.

Run `python -m bench.overhead [--quick] [--backends sqlite,postgresql] [--server-workers 1,2]` from
the repository root.
Per backend, one real server process (`python -m rtho.cli serve`, RTHO_RATE_LIMIT_PER_MIN=0);
per agent count N (1 and 8) a fresh two-story numerical PSO study with a wide swarm (100
particles × 1 record, `stall_iterations` 0, far more tests than a run can do) that N agent
clients (a warmed pool of processes, one agent token each, the typed `rtho_client.RthoClient`)
drive for `--seconds` (10; quick 5) the way `rig_agent` does: upload a small precomputed result
(a distinct 0.5-s, 6-channel NPZ per test, built outside the timed calls) that also claims the
next test (`claim_next`, one round trip), and claim on its own only when that answer held no
job; every claim carries a fresh claim key, as the agent's do (`claim_key`: the server looks
for the claim that key made before it claims; `--no-claim-key` leaves it out, to measure what it
costs); `--no-piggyback` claims and uploads separately (two round trips per test). So the server
does all its real work (lease, checksum, blob store, metrics from the channels, scoring and
`tell` at the end of each generation) but no simulation runs. The study is stopped before the
next run. Per test: its claim round trip (0 when the job came with the previous upload) plus its
upload round trip (median and p95, ms); per call, the plain claims and the uploads (each
including the next claim when piggybacked); throughput: tests done / wall time from the start
to the last accepted upload (generation barriers included: while a generation's last results
are awaited, the agents poll every 5 ms).

Optuna, in the same run: `study.ask()` → `suggest_float` → `study.tell()` on its RDB storage
(SQLite file; PostgreSQL schema `optuna_bench` of the database `rtho_bench`), RandomSampler so
that storage round trips, not the sampler's model, are measured, with 1 and 8 worker processes.
Writes `bench/results/overhead.json`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import (
    PG_BENCH_DB,
    Row,
    ServerProcess,
    cpu_delta,
    cpu_seconds,
    create_tokens,
    fsync_latency_ms,
    percentile,
    postgres_bench_url,
    postgres_cpu_seconds,
    prepare_backend,
    report,
)

TARGET_MEDIAN_MS_1 = 5.0  # the brief: < 5 ms median per test with one agent
TARGET_TPS_8_PG = 300.0  # the brief: ≥ 300 tests/s with 8 agents on PostgreSQL
SWARM = 100
RATE_HZ = 1024
N_SAMPLES = 512  # 0.5 s of channels: small, so only orchestration is measured


def small_channels(i: int) -> bytes:
    """A distinct small channels file (NPZ) per index; its peaks vary with i. It holds what
    the server's verdict asks of a numerical case-1 test under `short_record()`."""
    from rtho.channels import Channels

    t = np.arange(N_SAMPLES) / RATE_HZ
    amp = 1.0 + (i % 997) / 997.0
    ch = Channels(dt=1.0 / RATE_HZ)
    ch.add("t", t, "s")
    ch.add("ground_acc", np.sin(2 * np.pi * 2.0 * t), "m/s²")
    for k, dof in enumerate(("base", "floor1", "floor2")):
        ch.add(f"acc_{dof}", amp * (1 + k) * np.sin(2 * np.pi * 1.5 * t), "m/s²")
    ch.add("disp_base", 0.001 * amp * np.sin(2 * np.pi * 1.5 * t), "m")
    ch.add("disp_floor1", 0.0012 * amp * np.sin(2 * np.pi * 1.5 * t), "m")
    ch.add("disp_floor2", 0.0013 * amp * np.sin(2 * np.pi * 1.5 * t), "m")
    return ch.to_npz_bytes()


def short_record() -> tuple[str, bytes]:
    """A 0.5-s two-column record at the loop rate (N_SAMPLES samples), so that the small
    channels are a complete test of it (the server judges every upload against its record)."""
    t = np.arange(N_SAMPLES) / RATE_HZ
    acc = 0.5 * np.sin(2 * np.pi * 2.0 * t)
    return "bench-0.5s.csv", "\n".join(
        f"{a:.12f},{b:.6f}" for a, b in zip(t, acc, strict=True)
    ).encode()


def study_spec(n_tests: int, record_id: str = "LA02-standin") -> dict[str, Any]:
    """A numerical two-story PSO study of about n_tests tests (100 per generation)."""
    return {
        "name": f"bench overhead {n_tests}",
        "case": "two-story",
        "mode": "numerical",
        "records": [{"id": record_id, "scale": 0.1}],
        "optimizer": {
            "name": "pso",
            "seed": 0,
            "settings": {
                "swarm_size": SWARM,
                "max_iterations": max(1, n_tests // SWARM),
                "stall_iterations": 0,
            },
        },
    }


def _warm(what: str) -> int:
    """Pool warm-up: import what a worker needs before the clock starts."""
    if what == "optuna":
        import optuna  # noqa: F401
    else:
        import rtho_client.client  # noqa: F401
        from rtho.channels import Channels  # noqa: F401
    return os.getpid()


def _agent_worker(args: tuple[str, str, str, int, float, int, bool, bool]) -> dict[str, Any]:
    """One agent client: (claim) / upload until the study is over or the deadline passes."""
    import hashlib

    from rtho_client import ApiError, ClaimedTest, RthoClient, new_claim_key

    base_url, token, name, offset, deadline_s, stride, piggyback, keyed = args

    def key() -> str | None:
        return new_claim_key() if keyed else None

    blobs = [small_channels(offset + stride * j) for j in range(64)]
    shas = [hashlib.sha256(b).hexdigest() for b in blobs]
    claim_ms: list[float] = []  # plain claims that returned a job
    upload_ms: list[float] = []
    test_ms: list[float] = []  # per test: its plain claim (0 if piggybacked) + its upload
    polls = 0
    last_done = time.monotonic()
    deadline = time.monotonic() + deadline_s
    cpu0 = time.process_time()
    with RthoClient(base_url, token=token, timeout=30.0) as client:
        agent_id = client.register_agent(name, "numerical")
        empty_since: float | None = None
        n = 0
        job: ClaimedTest | None = None  # the job that came with the last upload
        while time.monotonic() < deadline:
            claimed_ms = 0.0
            if job is None:
                t0 = time.perf_counter()
                job = client.claim(agent_id, claim_key=key())
                t1 = time.perf_counter()
                if job is None:
                    polls += 1
                    if empty_since is None:
                        empty_since = time.monotonic()
                    elif time.monotonic() - empty_since > 3.0:  # study over (or stalled)
                        break
                    time.sleep(0.005)
                    continue
                claimed_ms = 1e3 * (t1 - t0)
                claim_ms.append(claimed_ms)
            empty_since = None
            k = n % len(blobs)
            # a distinct blob per test: vary it with the test id (cheap: rebuild on wrap)
            if n and k == 0:
                blobs = [small_channels(offset + stride * (n + j)) for j in range(64)]
                shas = [hashlib.sha256(b).hexdigest() for b in blobs]
            meta = {
                "lease_token": job.lease_token,
                "status": "completed",
                "reason": "completed",
                "metrics": {},
                "tracking": {},
                "timing": {},
                "safety_events": [],
                "channels_sha256": shas[k],
            }
            t2 = time.perf_counter()
            try:
                if piggyback:
                    _, nxt = client.upload_and_claim(job.test_id, meta, blobs[k], agent_id, key())
                else:
                    client.upload_result(job.test_id, meta, blobs[k])
                    nxt = None
            except ApiError as exc:
                return {"error": f"upload of test {job.test_id}: {exc}"}
            t3 = time.perf_counter()
            upload_ms.append(1e3 * (t3 - t2))
            test_ms.append(claimed_ms + upload_ms[-1])
            last_done = time.monotonic()
            n += 1
            job = nxt
    return {
        "claim_ms": claim_ms,
        "upload_ms": upload_ms,
        "test_ms": test_ms,
        "client_cpu_s": time.process_time() - cpu0,
        "empty_polls": polls,
        "last_done_monotonic": last_done,
    }


def _summarise(parts: list[dict[str, Any]], wall: float) -> dict[str, Any]:
    errors = [p["error"] for p in parts if "error" in p]
    claim = [x for p in parts for x in p.get("claim_ms", [])]
    upload = [x for p in parts for x in p.get("upload_ms", [])]
    total = [x for p in parts for x in p.get("test_ms", [])]
    return {
        "tests": len(total),
        "plain_claims": len(claim),  # the other tests' jobs came with the previous upload
        "wall_s": wall,
        "tests_per_s": len(total) / max(1e-9, wall),  # start to the last accepted upload
        "median_ms": statistics.median(total) if total else float("nan"),
        "p95_ms": percentile(total, 95),
        "claim_median_ms": statistics.median(claim) if claim else float("nan"),
        "claim_p95_ms": percentile(claim, 95),
        "upload_median_ms": statistics.median(upload) if upload else float("nan"),
        "upload_p95_ms": percentile(upload, 95),
        "upload_max_ms": max(upload) if upload else float("nan"),
        "claim_max_ms": max(claim) if claim else float("nan"),
        "empty_polls": sum(p.get("empty_polls", 0) for p in parts),
        "client_cpu_ms_per_test": 1e3
        * sum(p.get("client_cpu_s", 0.0) for p in parts)
        / max(1, len(total)),
        "errors": errors,
    }


def run_rtho(
    backend: str,
    agent_counts: Sequence[int],
    root: Path,
    seconds: float,
    pool: Any,
    server_workers: int = 1,
    piggyback: bool = True,
    keyed: bool = True,
) -> list[dict[str, Any]]:
    """One server (`server_workers` processes) per backend; per agent count a fresh study
    driven for `seconds`."""
    from rtho_client import RthoClient

    data_dir = root / backend
    url = prepare_backend(backend, data_dir)
    n_max = max(agent_counts)
    names = [("bench-operator", "operator")] + [(f"ovh-agent-{i}", "agent") for i in range(n_max)]
    op_token, *agent_tokens = create_tokens(url, names)
    server = ServerProcess(
        url, data_dir / "server", env={"RTHO_WORKERS": str(server_workers)}
    ).start()
    fsync_ms = fsync_latency_ms(data_dir / "server")  # each accepted blob waits for one
    out: list[dict[str, Any]] = []
    try:
        with RthoClient(server.base_url, token=op_token, timeout=30.0) as op:
            record_id = op.upload_record(short_record())["id"]
            for n in agent_counts:
                study = op.create_study(study_spec(20_000, record_id))
                sid = int(study["id"])
                t0 = time.monotonic()
                jobs = [
                    (
                        server.base_url,
                        tok,
                        f"ovh-{n}-{i}",
                        10_000 * i + 1_000_000 * n,
                        seconds,
                        1,
                        piggyback,
                        keyed,
                    )
                    for i, tok in enumerate(agent_tokens[:n])
                ]
                assert server.proc is not None
                cpu0 = (cpu_seconds([server.proc.pid]), postgres_cpu_seconds())
                parts = pool.map_async(_agent_worker, jobs, chunksize=1).get(timeout=seconds + 90.0)
                cpu1 = (cpu_seconds([server.proc.pid]), postgres_cpu_seconds())
                ends = [p["last_done_monotonic"] for p in parts if "last_done_monotonic" in p]
                wall = (max(ends) if ends else time.monotonic()) - t0
                summary = _summarise(parts, wall)
                done = max(1, summary["tests"])
                # CPU per test does not depend on what else the machine runs (wall time does)
                summary["server_cpu_ms_per_test"] = 1e3 * (cpu1[0] - cpu0[0]) / done
                if backend == "postgresql":
                    summary["postgres_cpu_ms_per_test"] = 1e3 * cpu_delta(cpu0[1], cpu1[1]) / done
                final = op.get_study(sid)
                if final["status"] in ("running", "pausing", "paused"):
                    op.stop(sid)  # the next run gets a queue of its own
                out.append(
                    {
                        "backend": backend,
                        "agents": n,
                        "server_workers": server_workers,
                        "piggyback": piggyback,
                        "claim_key": keyed,
                        "study_status": final["status"],
                        "generation": final.get("generation"),
                        "fsync_ms": fsync_ms,
                        **summary,
                    }
                )
    except Exception as exc:
        # keep the evidence: the server log holds the traceback of a 500
        log = server.tail(4000)
        raise RuntimeError(
            f"{type(exc).__name__}: {exc}\n--- server log (tail) ---\n{log}"
        ) from exc
    finally:
        server.stop()
    return out


# ----------------------------------------------------------------------------- Optuna
def _optuna_storage(backend: str, root: Path) -> tuple[str, dict[str, Any]]:
    if backend == "sqlite":
        return f"sqlite:///{(root / 'optuna.db').resolve()}", {}
    import psycopg
    from sqlalchemy.engine import make_url

    url = make_url(postgres_bench_url())  # also recreates rtho_bench's public schema
    with psycopg.connect(
        host=url.host, port=url.port or 5432, user=url.username, dbname=PG_BENCH_DB, autocommit=True
    ) as c:
        c.execute("DROP SCHEMA IF EXISTS optuna_bench CASCADE")
        c.execute("CREATE SCHEMA optuna_bench")
    return url.render_as_string(hide_password=False), {
        "connect_args": {"options": "-csearch_path=optuna_bench"}
    }


def _optuna_worker(args: tuple[str, dict[str, Any], str, int, float]) -> dict[str, Any]:
    import optuna

    url, engine_kwargs, name, n, deadline_s = args
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs)
    study = optuna.load_study(
        study_name=name, storage=storage, sampler=optuna.samplers.RandomSampler(seed=os.getpid())
    )
    out: list[float] = []
    deadline = time.monotonic() + deadline_s
    for _ in range(n):
        if time.monotonic() > deadline:
            break
        t0 = time.perf_counter()
        trial = study.ask()
        x = trial.suggest_float("cb", 4.55, 201.73)
        study.tell(trial, (x - 80.0) ** 2)
        out.append(1e3 * (time.perf_counter() - t0))
    return {"ms": out, "last_done_monotonic": time.monotonic()}


def run_optuna(
    backend: str, n_workers: int, root: Path, seconds: float, pool: Any
) -> dict[str, Any]:
    """Optuna ask/tell per trial (ms) and trials/s on its RDB storage, for `seconds`."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    where = root / f"optuna-{backend}-{n_workers}"
    where.mkdir(parents=True, exist_ok=True)
    url, kw = _optuna_storage(backend, where)
    name = f"bench-{backend}-{n_workers}"
    storage = optuna.storages.RDBStorage(url, engine_kwargs=kw)
    optuna.create_study(study_name=name, storage=storage, direction="minimize")
    storage.engine.dispose()
    t0 = time.monotonic()
    jobs = [(url, kw, name, 1_000_000, seconds)] * n_workers
    parts = pool.map_async(_optuna_worker, jobs, chunksize=1).get(timeout=seconds + 90.0)
    wall = max(p["last_done_monotonic"] for p in parts) - t0
    times = [x for p in parts for x in p["ms"]]
    return {
        "backend": backend,
        "workers": n_workers,
        "trials": len(times),
        "wall_s": wall,
        "trials_per_s": len(times) / wall if wall > 0 else float("nan"),
        "median_ms": statistics.median(times) if times else float("nan"),
        "p95_ms": percentile(times, 95),
        "sampler": "RandomSampler",
        "optuna_version": optuna.__version__,
    }


def _rtho_rows(r: dict[str, Any]) -> list[Row]:
    n = r["agents"]
    workers = int(r.get("server_workers", 1))
    backend = r["backend"] + (f" ({workers} server processes)" if workers > 1 else "")
    note = f"{r['tests']} tests"
    if r.get("piggyback", True):
        note += f" ({r['tests'] - r.get('plain_claims', 0)} claimed with the previous upload)"
    if r["errors"]:
        note += f"; errors: {r['errors'][0][:120]}"
    is_target = n == 8 and r["backend"] == "postgresql"
    return [
        Row(
            f"RTHO {backend}, {n} agent(s): median ms/test (claim + upload)",
            r["median_ms"],
            "ms",
            TARGET_MEDIAN_MS_1 if n == 1 and workers == 1 else None,
            "lower" if n == 1 and workers == 1 else "",
            "{:.2f}",
            note
            + f"; plain claim {r['claim_median_ms']:.1f} / upload"
            + (" + next claim" if r.get("piggyback", True) else "")
            + f" {r['upload_median_ms']:.1f} ms",
        ),
        Row(
            f"RTHO {backend}, {n} agent(s): p95 ms/test",
            r["p95_ms"],
            "ms",
            fmt="{:.2f}",
            note=f"slowest single upload {r['upload_max_ms']:.0f} ms",
        ),
        Row(
            f"RTHO {backend}, {n} agent(s): tests/s",
            r["tests_per_s"],
            "1/s",
            TARGET_TPS_8_PG if is_target else None,
            "higher" if is_target else "",
            "{:.1f}",
        ),
        Row(
            f"RTHO {backend}, {n} agent(s): CPU ms/test server / agent client"
            + (" / PostgreSQL" if "postgres_cpu_ms_per_test" in r else ""),
            r.get("server_cpu_ms_per_test"),
            "ms",
            fmt="{:.2f}",
            note=f"client {r.get('client_cpu_ms_per_test', float('nan')):.2f} ms"
            + (
                f", PostgreSQL {r['postgres_cpu_ms_per_test']:.2f} ms"
                if "postgres_cpu_ms_per_test" in r
                else ""
            )
            + f"; fsync of a 30-kB file {r.get('fsync_ms', float('nan')):.1f} ms",
        ),
    ]


def _optuna_rows(o: dict[str, Any]) -> list[Row]:
    backend, n = o["backend"], o["workers"]
    return [
        Row(
            f"Optuna {backend}, {n} worker(s): median ms/trial (ask + tell)",
            o["median_ms"],
            "ms",
            fmt="{:.2f}",
            note=f"{o['trials']} trials, p95 {o['p95_ms']:.1f} ms",
        ),
        Row(f"Optuna {backend}, {n} worker(s): trials/s", o["trials_per_s"], "1/s", fmt="{:.1f}"),
    ]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="shorter runs (5 s each)")
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--agents", default="1,8")
    parser.add_argument("--no-optuna", action="store_true")
    parser.add_argument(
        "--server-workers",
        default="1",
        help="comma-separated server process counts to run (`rtho serve --workers`), e.g. 1,2",
    )
    parser.add_argument(
        "--seconds", type=float, default=None, help="length of each run, s (default 10, quick 5)"
    )
    parser.add_argument(
        "--no-piggyback",
        action="store_true",
        help="claim and upload in separate round trips (no claim_next on the upload)",
    )
    parser.add_argument(
        "--no-claim-key",
        action="store_true",
        help="claims without a claim key (the agent always sends one)",
    )
    args = parser.parse_args(argv)
    seconds = args.seconds or (5.0 if args.quick else 10.0)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    agent_counts = [int(a) for a in args.agents.split(",") if a.strip()]
    worker_counts = [int(w) for w in args.server_workers.split(",") if w.strip()]
    results: list[dict[str, Any]] = []
    optuna_results: list[dict[str, Any]] = []
    rows: list[Row] = []
    try:
        import optuna  # noqa: F401

        have_optuna = not args.no_optuna
    except ImportError:
        have_optuna = False
        rows.append(Row("Optuna", None, note="optuna not installed (pip install optuna)"))
    ctx = mp.get_context("spawn")
    n_pool = max(agent_counts)
    with (
        tempfile.TemporaryDirectory(prefix="rtho-bench-overhead-") as tmp,
        ctx.Pool(n_pool) as pool,
    ):
        root = Path(tmp)
        # warm the workers (imports) before any clock starts
        pool.map(_warm, ["rtho"] * n_pool, chunksize=1)
        if have_optuna:
            pool.map(_warm, ["optuna"] * n_pool, chunksize=1)
        for backend in backends:
            for workers in worker_counts:
                # more than one server process only pays with several agents
                counts = [n for n in agent_counts if workers == 1 or n > 1]
                if not counts:
                    continue
                try:
                    runs = run_rtho(
                        backend,
                        counts,
                        root,
                        seconds,
                        pool,
                        workers,
                        not args.no_piggyback,
                        not args.no_claim_key,
                    )
                except Exception as exc:
                    results.append(
                        {"backend": backend, "server_workers": workers, "error": str(exc)}
                    )
                    first = str(exc).splitlines()[0] if str(exc) else repr(exc)
                    rows.append(Row(f"RTHO {backend} ×{workers}", None, note=first[:200]))
                    print(f"RTHO {backend} failed:\n{str(exc)[-3000:]}", flush=True)
                    continue
                for r in runs:
                    results.append(r)
                    rows.extend(_rtho_rows(r))
        if have_optuna:
            for backend in backends:
                for n in agent_counts:
                    try:
                        o = run_optuna(backend, n, root, seconds, pool)
                    except Exception as exc:
                        optuna_results.append(
                            {"backend": backend, "workers": n, "error": repr(exc)}
                        )
                        rows.append(Row(f"Optuna {backend}, {n}", None, note=repr(exc)[:200]))
                        continue
                    optuna_results.append(o)
                    rows.extend(_optuna_rows(o))
    report(
        "overhead",
        "Orchestration overhead per test (claim → upload → objective → tell)",
        rows,
        {
            "seconds_per_run": seconds,
            "swarm": SWARM,
            "n_samples": N_SAMPLES,
            "piggyback": not args.no_piggyback,
            "claim_key": not args.no_claim_key,
            "rtho": results,
            "optuna": optuna_results,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
