"""Channels files: plain and byte-shuffled (compact) NPZ are both lossless and both readable."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from rtho.channels import META_KEY, Channels, ChannelsFormatError


def _channels() -> Channels:
    rng = np.random.default_rng(3)
    n = 4096
    ch = Channels(dt=1.0 / 1024)
    ch.add("t", np.arange(n) / 1024, "s")
    ch.add("acc_base", np.cumsum(rng.normal(size=n)).astype(np.float32), "m/s^2")
    ch.add("disp_base", np.sin(np.arange(n) / 50.0), "m")
    ch.add("counts", rng.integers(-(2**17), 2**17, size=n).astype(np.int32), "1")
    ch.add("flag", (np.arange(n) % 7 == 0).astype(np.uint8), "1")
    return ch


@pytest.mark.parametrize("compact", [False, True])
def test_round_trip_is_bit_exact_with_dtypes(compact: bool) -> None:
    ch = _channels()
    back = Channels.from_npz_bytes(ch.to_npz_bytes(compact=compact))
    assert back.names() == ch.names() and back.units == ch.units and back.dt == ch.dt
    for name in ch.names():
        assert back[name].dtype == ch[name].dtype
        assert np.array_equal(back[name], ch[name])


def test_compact_is_smaller_and_downloads_become_plain_numpy() -> None:
    ch = _channels()
    smooth = Channels(dt=1.0 / 1024)  # a measured-like response: smooth, with sensor noise
    t = np.arange(40 * 1024) / 1024
    noise = np.random.default_rng(5).normal(scale=1e-3, size=t.size)
    smooth.add("acc_base", (np.sin(2 * np.pi * 1.3 * t) + noise).astype(np.float32), "m/s^2")
    assert len(smooth.to_npz_bytes(compact=True)) < 0.8 * len(smooth.to_npz_bytes())
    plain, compact = ch.to_npz_bytes(), ch.to_npz_bytes(compact=True)
    assert compact == ch.to_npz_bytes(compact=True)  # deterministic bytes (same checksum)
    assert Channels.plain_npz(plain) is plain  # already plain: served as stored
    served = Channels.plain_npz(compact)
    with np.load(io.BytesIO(served), allow_pickle=False) as npz:  # numpy alone reads it
        meta = json.loads(bytes(npz[META_KEY]).decode())
        assert "encoding" not in meta
        for i, name in enumerate(meta["order"]):
            assert np.array_equal(npz[f"ch_{i}"], ch[name])


def test_a_truncated_shuffled_channel_is_a_format_error() -> None:
    ch = Channels(dt=0.01)
    ch.add("acc_base", np.linspace(0.0, 1.0, 100), "m/s^2")
    blob = ch.to_npz_bytes(compact=True)
    with np.load(io.BytesIO(blob)) as npz:
        parts = {k: np.array(npz[k]) for k in npz.files}
    parts["ch_0_low"] = parts["ch_0_low"][:-3]  # three bytes of the low planes lost
    buf = io.BytesIO()
    np.savez_compressed(buf, **parts)
    with pytest.raises(ChannelsFormatError, match="whole number"):
        Channels.from_npz_bytes(buf.getvalue())
    del parts["ch_0_low"]  # a missing entry
    buf = io.BytesIO()
    np.savez_compressed(buf, **parts)
    with pytest.raises(ChannelsFormatError):
        Channels.from_npz_bytes(buf.getvalue())
    with pytest.raises(ChannelsFormatError):
        Channels.plain_npz(b"not a zip file")
