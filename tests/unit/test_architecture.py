"""The science package imports no web, database or HTTP library (the seam the README promises)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import rtho

FORBIDDEN = ("fastapi", "starlette", "sqlalchemy", "alembic", "httpx", "uvicorn", "psycopg")
# the console script reaches the other packages lazily, only when their command runs
ALLOWED_ENTRY_POINTS = {"rtho.cli"}


def test_science_core_imports_no_web_or_db_library() -> None:
    modules = [
        m.name
        for m in pkgutil.walk_packages(rtho.__path__, prefix="rtho.")
        if m.name not in ALLOWED_ENTRY_POINTS
    ]
    assert "rtho.spec" in modules
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"bad = sorted(n for n in sys.modules if n.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"rtho imports {out.stdout.strip()}"
