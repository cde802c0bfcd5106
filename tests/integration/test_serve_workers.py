"""`rtho serve --workers N`: several server processes on one port and one database."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from support.live import free_port, role_tokens

from server.config import Settings


@pytest.mark.slow
def test_two_worker_processes_serve_one_database(settings: Settings, tmp_path: Path) -> None:
    tokens = role_tokens(settings, "workers")
    port = free_port()
    log = (tmp_path / "serve.log").open("wb")
    cmd = [sys.executable, "-m", "rtho.cli", "serve", "--workers", "2", "--port", str(port)]
    cmd += ["--database-url", settings.url, "--data-dir", str(settings.data_dir)]
    env = {**os.environ, "RTHO_RATE_LIMIT_PER_MIN": "0"}
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        url = f"http://127.0.0.1:{port}"
        # two spawned workers import everything anew: over a minute on two loaded cores
        deadline = time.monotonic() + 240
        while True:
            try:
                if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, (
                tmp_path / "serve.log"
            ).read_text()
            time.sleep(0.2)
        headers = {"Authorization": f"Bearer {tokens['viewer']}"}
        with httpx.Client(base_url=url, headers=headers) as client:
            answers = [client.get("/api/me") for _ in range(20)]
        assert all(a.status_code == 200 and a.json()["role"] == "viewer" for a in answers)
        text = (tmp_path / "serve.log").read_text()
        assert "2 worker processes" in text
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
    bad = subprocess.run(
        [sys.executable, "-m", "rtho.cli", "serve", "--workers", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "--workers" in bad.stderr
