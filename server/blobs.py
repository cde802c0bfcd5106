"""Content-addressed blob store for measured channels (NPZ bytes, stored as received).

A blob lives at `<root>/ab/cdef...` where `abcdef...` is its sha256. Writes go to a temporary
file in the same directory, are fsynced and renamed into place (atomic on POSIX), so a crash
never leaves a half-written blob under a valid name. Reads verify the checksum again.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from pathlib import Path

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


class BlobError(ValueError):
    """A checksum mismatch or a malformed / missing blob."""


class BlobStore:
    """sha256-addressed files under a root directory."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        """Where the blob with this checksum lives."""
        if not _SHA256.match(sha256):
            raise BlobError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256[2:]

    def put(
        self, data: bytes, expected_sha256: str | None = None, *, verified: bool = False
    ) -> str:
        """Store `data` and return its sha256; refuse if it differs from `expected_sha256`.

        `verified=True` says the caller has just computed `expected_sha256` from these very
        bytes (the upload path), so it is not hashed a second time.
        """
        if verified and expected_sha256 is not None:
            digest = expected_sha256.lower()
        else:
            digest = hashlib.sha256(data).hexdigest()
            if expected_sha256 is not None and expected_sha256.lower() != digest:
                raise BlobError(
                    f"checksum mismatch: got sha256 {digest}, expected {expected_sha256}"
                )
        target = self.path(digest)
        if target.exists():
            return digest
        try:
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        except FileNotFoundError:  # first blob of this fan-out directory
            target.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as handle:
                handle.write(data)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return digest

    def get(self, sha256: str) -> bytes:
        """Read a blob and verify its checksum."""
        target = self.path(sha256)
        try:
            data = target.read_bytes()
        except FileNotFoundError as exc:
            raise BlobError(f"blob {sha256} is missing from {self.root}") from exc
        if hashlib.sha256(data).hexdigest() != sha256:
            raise BlobError(f"blob {sha256} is corrupted (checksum mismatch)")
        return data

    def exists(self, sha256: str) -> bool:
        """Whether the blob is stored."""
        return self.path(sha256).exists()
