"""Server settings read from the environment (RTHO_* variables), with lab-friendly defaults.

| variable                  | default                        | meaning                              |
|---------------------------|--------------------------------|--------------------------------------|
| RTHO_DATA_DIR             | ./rtho-data                    | blobs and the default SQLite file    |
| RTHO_DATABASE_URL         | sqlite:///<data_dir>/rtho.db   | SQLAlchemy URL (SQLite or PostgreSQL)|
| RTHO_HOST / RTHO_PORT     | 127.0.0.1 / 8000               | where `rtho serve` listens           |
| RTHO_LEASE_SECONDS        | 30                             | test lease; agents heartbeat inside  |
| RTHO_MAX_ATTEMPTS         | 3                              | lease expiries before a test fails   |
| RTHO_MAX_UPLOAD_BYTES     | 67108864 (64 MiB)              | request body limit (413 above)       |
| RTHO_RATE_LIMIT_PER_MIN   | 600                            | requests per token per minute (429)  |
| RTHO_CORS_ORIGINS         | empty = CORS closed            | comma-separated allowed origins      |
| RTHO_FRONTEND_DIR         | <repo>/frontend                | static dashboard directory           |
| RTHO_RECOVER_SECONDS      | 5                              | period of the lease-recovery task    |
| RTHO_AUTH_CACHE_SECONDS   | 5                              | a verified token is trusted this long|
|                           |                                | (revocation reaches other processes) |
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import BaseModel, Field


def _default_frontend() -> Path:
    return Path(__file__).resolve().parent.parent / "frontend"


class Settings(BaseModel):
    """Everything the server needs; build with `Settings.from_env()` or directly in tests."""

    data_dir: Path = Path("./rtho-data")
    database_url: str | None = None
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    lease_seconds: float = Field(default=30.0, gt=0)
    max_attempts: int = Field(default=3, ge=1)
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    rate_limit_per_min: int = Field(default=600, ge=0)  # 0 disables the limit
    cors_origins: list[str] = Field(default_factory=list)
    frontend_dir: Path = Field(default_factory=_default_frontend)
    recover_seconds: float = Field(default=5.0, gt=0)
    sse_heartbeat_seconds: float = Field(default=10.0, gt=0)
    sse_poll_seconds: float = Field(default=1.0, gt=0)
    # how long a verified token is trusted without asking the database again (0: every
    # request); a revocation reaches other server processes within this time
    auth_cache_seconds: float = Field(default=5.0, ge=0)

    @property
    def url(self) -> str:
        """The database URL, defaulting to a SQLite file inside the data directory."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'rtho.db').resolve()}"

    @classmethod
    def from_env(cls, **overrides: object) -> Settings:
        """Settings from RTHO_* environment variables; keyword overrides win (None is ignored)."""
        env = os.environ
        values: dict[str, object] = {}
        mapping = {
            "data_dir": "RTHO_DATA_DIR",
            "database_url": "RTHO_DATABASE_URL",
            "host": "RTHO_HOST",
            "port": "RTHO_PORT",
            "lease_seconds": "RTHO_LEASE_SECONDS",
            "max_attempts": "RTHO_MAX_ATTEMPTS",
            "max_upload_bytes": "RTHO_MAX_UPLOAD_BYTES",
            "rate_limit_per_min": "RTHO_RATE_LIMIT_PER_MIN",
            "frontend_dir": "RTHO_FRONTEND_DIR",
            "recover_seconds": "RTHO_RECOVER_SECONDS",
            "auth_cache_seconds": "RTHO_AUTH_CACHE_SECONDS",
        }
        for field, var in mapping.items():
            if env.get(var):
                values[field] = env[var]
        origins = env.get("RTHO_CORS_ORIGINS", "")
        values["cors_origins"] = [o.strip() for o in origins.split(",") if o.strip()]
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls.model_validate(values)
