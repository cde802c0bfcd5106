"""Input checks at the edge, the same on every backend: NUL characters and non-finite numbers.

PostgreSQL refuses a NUL in a text column and NaN / Infinity in a JSON column, where SQLite
stores both, so a request that carries one would be a 500 on one backend and silently stored on
the other. Every request is checked here before a route runs: the path and query parameters
and, for JSON bodies, every string, key and number (Python's json module reads `NaN`,
`Infinity` and `1e999` as floats). A hit is a 422 whose `loc` names the field (e.g.
`["body","capabilities","gain"]`). Routes that parse JSON out of a multipart form
(`meta` of a result upload) call `check_json` on it themselves.
"""

from __future__ import annotations

import json
import math
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError

Loc = tuple[str | int, ...]

#: the longest file name a record upload may carry (POSIX NAME_MAX on Linux)
MAX_FILENAME = 255


def _error(loc: Loc, msg: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": list(loc), "msg": msg}])


def find_bad_value(value: Any, loc: Loc) -> tuple[Loc, str] | None:
    """The first NUL-bearing string (or key) or non-finite float in `value`, with its loc."""
    if isinstance(value, str):
        return (loc, "must not contain a NUL character") if "\x00" in value else None
    if isinstance(value, float):
        return None if math.isfinite(value) else (loc, "must be a finite number")
    if isinstance(value, dict):
        for key, item in value.items():
            if "\x00" in str(key):
                return (loc, "keys must not contain a NUL character")
            found = find_bad_value(item, (*loc, str(key)))
            if found:
                return found
    if isinstance(value, list):
        for index, item in enumerate(value):
            found = find_bad_value(item, (*loc, index))
            if found:
                return found
    return None


def check_json(value: Any, loc: Loc) -> None:
    """Raise a 422 naming the field if `value` holds a NUL or a non-finite number."""
    found = find_bad_value(value, loc)
    if found:
        raise _error(*found)


def check_filename(filename: str | None, loc: Loc) -> str:
    """An uploaded file's own name (no directory part), or a 422 naming the field."""
    name = (filename or "").replace("\\", "/").rsplit("/", 1)[-1]
    if not name or "\x00" in name or name in (".", ".."):
        raise _error(loc, f"file name {filename!r} is not a plain file name")
    if len(name) > MAX_FILENAME:
        raise _error(loc, f"file name is {len(name)} characters long, at most {MAX_FILENAME}")
    return name


async def edge_checks(request: Request) -> None:
    """App-wide dependency: NUL in path or query parameters, NUL / NaN / inf in JSON bodies."""
    for name, value in request.path_params.items():
        if "\x00" in str(value):
            raise _error(("path", name), "must not contain a NUL character")
    for name, value in request.query_params.multi_items():
        if "\x00" in name or "\x00" in value:
            raise _error(("query", name), "must not contain a NUL character")
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind == "application/json" or (kind.startswith("application/") and kind.endswith("+json")):
        raw = await request.body()  # already read and cached by FastAPI for the route's body
        try:
            data = json.loads(raw) if raw else None
        except ValueError:
            return  # FastAPI answers malformed JSON itself (422 json_invalid)
        check_json(data, ("body",))
