"""Access-log redaction: no secret that came in a URL reaches a log line.

The API never reads a token from a URL (the dashboard signs in with a cookie), but a client may
still put one there; uvicorn's access log writes the whole path with its query string, so any
`token`, `ticket`, `lease_token` or `access_token` query value is replaced by `***`.
"""

from __future__ import annotations

import logging
import re

_SECRET = re.compile(r"([?&;](?:token|ticket|lease_token|access_token)=)[^&;#\s\"]*", re.I)
ACCESS_LOGGER = "uvicorn.access"


def redact(text: str) -> str:
    """`text` with the values of secret-bearing query parameters replaced by `***`."""
    return _SECRET.sub(r"\1***", text)


class RedactSecrets(logging.Filter):
    """Redacts secret query values in a record's message and arguments."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
        return True


def install() -> None:
    """Add the filter to uvicorn's access logger (once per process)."""
    logger = logging.getLogger(ACCESS_LOGGER)
    if not any(isinstance(f, RedactSecrets) for f in logger.filters):
        logger.addFilter(RedactSecrets())
