"""The durable outbox: atomic entries that survive a restart and go only once acknowledged."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from rig_agent.outbox import Outbox
from rtho.channels import Channels


def _npz() -> bytes:
    ch = Channels(dt=1 / 1024)
    ch.add("t", np.arange(8) / 1024, "s")
    ch.add("acc_base", np.linspace(-1.0, 1.0, 8), "m/s²")
    return ch.to_npz_bytes()


def test_result_round_trip_and_acknowledge(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "outbox")
    npz = _npz()
    entry = box.put_result(7, "lease-abc", {"status": "completed", "metrics": {"x": 1.5}}, npz)
    [pending] = box.pending()
    assert pending.path == entry.path
    assert (pending.kind, pending.test_id, pending.lease_token) == ("result", 7, "lease-abc")
    assert pending.meta() == {
        "status": "completed",
        "metrics": {"x": 1.5},
        "lease_token": "lease-abc",
    }
    assert pending.channels_bytes() == npz
    ch = Channels.from_npz_bytes(pending.channels_bytes())
    assert ch["acc_base"][-1] == pytest.approx(1.0)
    box.acknowledge(pending)
    assert box.pending() == [] and not entry.path.exists()


def test_survives_restart_in_order(tmp_path: Path) -> None:
    root = tmp_path / "outbox"
    box = Outbox(root)
    box.put_result(1, "l1", {"status": "completed"}, _npz())
    box.put_interrupted(2, "l2", "stopped by the server")
    box.put_result(3, "l3", {"status": "aborted"}, _npz())
    del box
    again = Outbox(root)  # a new agent process
    pending = again.pending()
    assert [(e.test_id, e.kind) for e in pending] == [
        (1, "result"),
        (2, "interrupted"),
        (3, "result"),
    ]
    assert pending[1].reason == "stopped by the server"
    assert len(again) == 3


def test_half_written_entry_is_swept_and_never_delivered(tmp_path: Path) -> None:
    root = tmp_path / "outbox"
    box = Outbox(root)
    box.put_result(1, "l1", {"status": "completed"}, _npz())
    # a crash in the middle of put(): only the temp directory exists
    tmp = root / ".tmp-crash"
    tmp.mkdir()
    (tmp / "meta.json").write_text('{"status": "comp')
    assert [e.test_id for e in box.pending()] == [1]
    Outbox(root)  # start-up sweeps it
    assert not tmp.exists()
    assert [e.test_id for e in Outbox(root).pending()] == [1]


def test_attempts_are_counted_durably(tmp_path: Path) -> None:
    root = tmp_path / "outbox"
    box = Outbox(root)
    entry = box.put_result(5, "l5", {"status": "completed"}, _npz())
    box.record_attempt(entry, "ConnectError: refused")
    box.record_attempt(entry, "ConnectError: refused again")
    [again] = Outbox(root).pending()
    assert again.attempts == 2 and again.last_error == "ConnectError: refused again"
    rec = json.loads((entry.path / "entry.json").read_text())
    assert rec["attempts"] == 2


def test_rejected_entries_are_kept_not_deleted(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "outbox")
    npz = _npz()
    entry = box.put_result(9, "stale", {"status": "completed"}, npz)
    dest = box.reject(entry, "HTTP 409: stale lease token")
    assert box.pending() == []
    assert box.rejected() == [dest]
    assert (dest / "channels.npz").read_bytes() == npz
    assert json.loads((dest / "entry.json").read_text())["last_error"].startswith("HTTP 409")


def test_entry_files_are_complete_on_disk(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "outbox")
    entry = box.put_result(4, "lease", {"status": "completed"}, _npz())
    names = sorted(os.listdir(entry.path))
    assert names == ["channels.npz", "entry.json", "meta.json"]
    assert not list((tmp_path / "outbox").glob(".tmp-*"))


def test_bad_input_is_refused(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "outbox")
    with pytest.raises(ValueError, match="lease token"):
        box.put_result(1, "", {"status": "completed"}, b"")
    with pytest.raises(ValueError, match="differs"):
        box.put_result(1, "a", {"lease_token": "b"}, b"")
    assert box.pending() == []


def test_foreign_directories_are_ignored(tmp_path: Path) -> None:
    root = tmp_path / "outbox"
    box = Outbox(root)
    (root / "notes").mkdir()
    (root / "README.txt").write_text("lab notes")
    assert box.pending() == []
