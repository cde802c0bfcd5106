"""Durable local outbox: finished results are on disk before they are uploaded.

A finished test's result (meta JSON with its lease token, and the channels NPZ) is written to
``<data dir>/outbox/`` *before* the first upload attempt and deleted only after the server
acknowledged it. The agent flushes the outbox before it claims new work, after a restart too, so
a result survives a server outage, a network cut and an agent crash after the test finished.
Re-delivery is safe: the server accepts one result per lease token and answers a repeated
identical upload with 200.

Layout of one entry (a directory; its name sorts by creation time)::

    outbox/<ns timestamp>-<test id>-<lease hash>/
        entry.json      {"kind": "result"|"interrupted", "test_id", "lease_token", "created_at",
                         "attempts", "last_error", "reason"}
        meta.json       the result meta (docs/ARCHITECTURE.md, "Result upload meta")
        channels.npz    the measured channels (Channels.to_npz_bytes)

Atomicity: an entry is assembled in ``outbox/.tmp-*`` (files fsynced), then renamed into place in
one ``os.replace``; a crash leaves either a complete entry or a temp directory that is swept on
start. An entry the server refuses for good (for example its lease was reassigned after the agent
was cut off for too long) is moved to ``outbox/rejected/`` for the lab to inspect, never deleted.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

EntryKind = Literal["result", "interrupted"]


@dataclass
class OutboxEntry:
    """One pending delivery."""

    path: Path
    kind: EntryKind
    test_id: int | str
    lease_token: str
    created_at: float
    attempts: int
    reason: str = ""
    last_error: str = ""

    def meta(self) -> dict[str, Any]:
        """The result meta (JSON) of a result entry."""
        return json.loads((self.path / "meta.json").read_text())

    def channels_bytes(self) -> bytes:
        """The channels NPZ of a result entry."""
        return (self.path / "channels.npz").read_bytes()


def _fsync_write(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class Outbox:
    """A directory of pending deliveries (see the module docstring for the layout)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.rejected_dir = self.root / "rejected"
        self._sweep_temp()

    def _sweep_temp(self) -> None:
        """Remove half-written entries left by a crash during `put`."""
        for tmp in self.root.glob(".tmp-*"):
            shutil.rmtree(tmp, ignore_errors=True)

    def _write(
        self,
        kind: EntryKind,
        test_id: int | str,
        lease_token: str,
        files: dict[str, bytes],
        reason: str = "",
    ) -> OutboxEntry:
        if not lease_token:
            raise ValueError("outbox: an entry needs the lease token it was run under")
        lease_hash = hashlib.sha256(lease_token.encode()).hexdigest()[:12]
        name = f"{time.time_ns():020d}-{test_id}-{lease_hash}-{kind}"
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=self.root))
        now = time.time()
        record = {
            "kind": kind,
            "test_id": test_id,
            "lease_token": lease_token,
            "created_at": now,
            "attempts": 0,
            "reason": reason,
            "last_error": "",
        }
        for fname, data in files.items():
            _fsync_write(tmp / fname, data)
        _fsync_write(tmp / "entry.json", json.dumps(record, indent=1).encode())
        final = self.root / name
        os.replace(tmp, final)
        _fsync_dir(self.root)
        return OutboxEntry(final, kind, test_id, lease_token, now, 0, reason)

    def put_result(
        self, test_id: int | str, lease_token: str, meta: dict[str, Any], channels_npz: bytes
    ) -> OutboxEntry:
        """Store a finished test's result atomically; the meta must carry the lease token."""
        if meta.get("lease_token") not in (None, lease_token):
            raise ValueError("outbox: meta.lease_token differs from the entry's lease token")
        meta = {**meta, "lease_token": lease_token}
        files = {"meta.json": json.dumps(meta).encode(), "channels.npz": bytes(channels_npz)}
        return self._write("result", test_id, lease_token, files)

    def put_interrupted(self, test_id: int | str, lease_token: str, reason: str) -> OutboxEntry:
        """Store an "interrupted" report for delivery (POST /interrupted)."""
        return self._write("interrupted", test_id, lease_token, {}, reason=reason)

    def pending(self) -> list[OutboxEntry]:
        """Entries waiting for delivery, oldest first."""
        out: list[OutboxEntry] = []
        for path in sorted(self.root.iterdir()):
            if not path.is_dir() or path.name.startswith(".") or path == self.rejected_dir:
                continue
            try:
                rec = json.loads((path / "entry.json").read_text())
            except (OSError, ValueError):
                continue  # not an entry we wrote; leave it alone
            out.append(
                OutboxEntry(
                    path,
                    rec["kind"],
                    rec["test_id"],
                    rec["lease_token"],
                    float(rec["created_at"]),
                    int(rec.get("attempts", 0)),
                    rec.get("reason", ""),
                    rec.get("last_error", ""),
                )
            )
        return out

    def __len__(self) -> int:
        return len(self.pending())

    def record_attempt(self, entry: OutboxEntry, error: str) -> None:
        """Count a failed delivery attempt (kept in entry.json, atomically replaced)."""
        entry.attempts += 1
        entry.last_error = error
        rec = json.loads((entry.path / "entry.json").read_text())
        rec["attempts"] = entry.attempts
        rec["last_error"] = error
        tmp = entry.path / "entry.json.tmp"
        _fsync_write(tmp, json.dumps(rec, indent=1).encode())
        os.replace(tmp, entry.path / "entry.json")

    def acknowledge(self, entry: OutboxEntry) -> None:
        """The server has it: delete the entry.

        Not fsynced: if a crash undoes the deletion, the entry is delivered again and the
        server answers it as a duplicate (same lease token and checksum), so nothing is counted
        twice and one disk flush per test is saved.
        """
        shutil.rmtree(entry.path, ignore_errors=True)

    def reject(self, entry: OutboxEntry, error: str) -> Path:
        """The server refused it for good: keep it under rejected/ with the reason."""
        self.rejected_dir.mkdir(exist_ok=True)
        self.record_attempt(entry, error)
        dest = self.rejected_dir / entry.path.name
        os.replace(entry.path, dest)
        _fsync_dir(self.root)
        entry.path = dest
        return dest

    def rejected(self) -> list[Path]:
        """Entries the server refused (for inspection)."""
        if not self.rejected_dir.exists():
            return []
        return sorted(p for p in self.rejected_dir.iterdir() if p.is_dir())
