"""Fixtures for the dashboard browser tests: a real `rtho serve` process on SQLite, a simulated
numerical rig agent, API tokens made with `rtho token create`, and headless Debian Chromium
driven by Playwright (no Playwright browser download: `executable_path=/usr/bin/chromium`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
SERVER_START_TIMEOUT_S = 60.0


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _rtho(*args: str) -> list[str]:
    return [sys.executable, "-m", "rtho.cli", *args]


def _parse_token(output: str) -> str:
    """The token printed by `rtho token create` (JSON with "token", or the last word printed)."""
    text = output.strip()
    with contextlib.suppress(ValueError):
        data = json.loads(text)
        if isinstance(data, dict) and data.get("token"):
            return str(data["token"])
    for line in reversed(text.splitlines()):
        if line.strip():
            return line.split()[-1].strip()
    raise AssertionError(f"`rtho token create` printed no token: {output!r}")


class Stack:
    """A running server (and its environment) that tests can talk to."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.db_url = f"sqlite:///{root / 'rtho.db'}"
        self.env = {
            **os.environ,
            "RTHO_DATA_DIR": str(root / "data"),
            "RTHO_DATABASE_URL": self.db_url,
            "RTHO_RATE_LIMIT_PER_MIN": "0",  # the dashboard test makes many requests (ours)
            "RTHO_RECOVER_SECONDS": "1",
        }
        self.env.pop("RTHO_TOKEN", None)
        self.procs: list[tuple[subprocess.Popen[bytes], Any]] = []

    def run(self, *args: str) -> str:
        done = subprocess.run(
            _rtho(*args), env=self.env, capture_output=True, text=True, timeout=120, check=False
        )
        assert done.returncode == 0, f"rtho {' '.join(args)} failed: {done.stdout}{done.stderr}"
        return done.stdout

    def token(self, role: str, name: str) -> str:
        return _parse_token(
            self.run(
                "token", "create", "--role", role, "--name", name, "--database-url", self.db_url
            )
        )

    def spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = (self.root / f"{name}.log").open("wb")
        proc = subprocess.Popen(_rtho(*args), env=self.env, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append((proc, log))
        return proc

    def log(self, name: str) -> str:
        path = self.root / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def api(self, token: str) -> httpx.Client:
        return httpx.Client(
            base_url=self.url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )

    def close(self) -> None:
        """Stop the processes and keep their logs next to the screenshots."""
        for proc, log in reversed(self.procs):
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
            log.close()
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        for name in ("server", "agent"):
            (ARTIFACTS / f"{name}.log").write_text(self.log(name))


@pytest.fixture(scope="session")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """`rtho serve` on a fresh SQLite database plus one numerical rig agent."""
    for module in ("server.cli", "server.app", "rig_agent.cli"):
        try:
            __import__(module)
        except ImportError as exc:
            pytest.skip(f"{module} is not importable yet ({exc}); the browser tests need it")
    root = tmp_path_factory.mktemp("rtho-browser")
    (root / "data").mkdir()
    s = Stack(root)
    try:
        s.run("db", "upgrade", "--database-url", s.db_url, "--data-dir", str(root / "data"))
        s.spawn(
            "server",
            "serve",
            "--port",
            str(s.port),
            "--database-url",
            s.db_url,
            "--data-dir",
            str(root / "data"),
        )
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while True:
            proc = s.procs[0][0]
            assert proc.poll() is None, f"server exited early:\n{s.log('server')}"
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{s.url}/api/health", timeout=2).status_code == 200:
                    break
            assert time.monotonic() < deadline, f"server did not start:\n{s.log('server')}"
            time.sleep(0.3)
        s.admin_token = s.token("admin", "browser-admin")
        s.viewer_token = s.token("viewer", "browser-viewer")
        agent_token = s.token("agent", "browser-rig")
        s.spawn(
            "agent",
            "agent",
            "--server",
            s.url,
            "--token",
            agent_token,
            "--rig",
            "numerical",
            "--name",
            "browser-rig",
            "--data-dir",
            str(root / "agent"),
        )
        yield s
    finally:
        s.close()


@pytest.fixture(scope="session")
def browser() -> Iterator[Any]:
    """Headless Debian Chromium (skips when /usr/bin/chromium is absent)."""
    if not CHROMIUM.exists():
        pytest.skip("/usr/bin/chromium is absent: apt-get install chromium to run browser tests")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


class Console:
    """Console errors and page errors seen by one page."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def check(self, allow: tuple[str, ...] = ()) -> None:
        bad = [e for e in self.errors if not any(a in e for a in allow)]
        assert not bad, f"browser console errors: {bad}"


def _new_page(browser: Any, width: int, height: int) -> tuple[Any, Any, Console]:
    context = browser.new_context(
        viewport={"width": width, "height": height}, accept_downloads=True
    )
    page = context.new_page()
    console = Console()
    page.on("console", lambda m: console.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda exc: console.errors.append(f"pageerror: {exc}"))
    page.set_default_timeout(20_000)
    return context, page, console


@pytest.fixture
def page(browser: Any) -> Iterator[tuple[Any, Console]]:
    """A 1280×800 page and its console record."""
    context, pg, console = _new_page(browser, 1280, 800)
    yield pg, console
    context.close()


@pytest.fixture
def narrow_page(browser: Any) -> Iterator[tuple[Any, Console]]:
    """A phone-sized (390×844) page and its console record."""
    context, pg, console = _new_page(browser, 390, 844)
    yield pg, console
    context.close()


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
