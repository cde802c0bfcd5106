"""Hostile channel files for the upload tests and the zip-bomb benchmark.

`zip_bomb` writes one entry of zeros that deflates about 1000:1, streamed into the archive, so
building even a gigabyte bomb costs the test or benchmark process no more than a few MiB.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

CHUNK = 1 << 20


def zip_bomb(inflated_bytes: int) -> bytes:
    """An NPZ-shaped zip whose `ch_0.npy` inflates to `inflated_bytes` (a float64 .npy)."""
    n = inflated_bytes // 8
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (n,)}
    )
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
        meta = io.BytesIO()
        text = b'{"dt": 0.01, "units": {"a": "m"}, "order": ["a"]}'
        np.lib.format.write_array(meta, np.frombuffer(text, np.uint8))
        zf.writestr("__meta__.npy", meta.getvalue())
        info = zipfile.ZipInfo("ch_0.npy")
        info.compress_type = zipfile.ZIP_DEFLATED
        with zf.open(info, "w", force_zip64=True) as entry:
            entry.write(header.getvalue())
            zeros = bytes(CHUNK)
            left = n * 8
            while left > 0:
                entry.write(zeros[: min(CHUNK, left)])
                left -= CHUNK
    return out.getvalue()


def many_entries(count: int) -> bytes:
    """A zip of `count` empty entries (a central directory bomb)."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for i in range(count):
            zf.writestr(f"e{i}.npy", b"")
    return out.getvalue()
