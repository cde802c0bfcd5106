"""Measured time histories of one test, with their units, and their file formats (NPZ, CSV).

Every test, numerical, simulated RTHS or hardware, produces a `Channels`: equally spaced samples
at `dt` seconds, one array per named channel (see docs/ARCHITECTURE.md for the names). The NPZ
form is lossless and compressed; the CSV form has a header naming each channel with its unit.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field

import numpy as np

META_KEY = "__meta__"


class ChannelsFormatError(ValueError):
    """A channels file that cannot be read: truncated, corrupted or inconsistent."""


@dataclass
class Channels:
    """Equally spaced channels sampled every `dt` seconds."""

    dt: float
    data: dict[str, np.ndarray] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)

    def add(self, name: str, values: np.ndarray, unit: str) -> None:
        """Add one channel; all channels must have the same length."""
        values = np.asarray(values)
        if values.ndim != 1:
            raise ValueError(f"channel {name!r} must be one-dimensional")
        if self.data and len(values) != self.n_samples:
            raise ValueError(
                f"channel {name!r} has {len(values)} samples, others have {self.n_samples}"
            )
        self.data[name] = values
        self.units[name] = unit

    @property
    def n_samples(self) -> int:
        """Number of samples per channel."""
        return len(next(iter(self.data.values()))) if self.data else 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def names(self) -> list[str]:
        """Channel names in insertion order."""
        return list(self.data)

    def to_npz_bytes(self) -> bytes:
        """Lossless, compressed NPZ with a JSON metadata entry (dt, units, order)."""
        meta = {"dt": self.dt, "units": self.units, "order": self.names()}
        buf = io.BytesIO()
        arrays = {f"ch_{i}": v for i, v in enumerate(self.data.values())}
        np.savez_compressed(
            buf, **{META_KEY: np.frombuffer(json.dumps(meta).encode(), np.uint8)}, **arrays
        )
        return buf.getvalue()

    @classmethod
    def from_npz_bytes(cls, blob: bytes) -> Channels:
        """Read `to_npz_bytes` output; raise ChannelsFormatError on anything malformed."""
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
                meta = json.loads(bytes(npz[META_KEY]).decode())
                dt = float(meta["dt"])
                order = list(meta["order"])
                out = cls(dt=dt)
                for i, name in enumerate(order):
                    out.add(name, np.array(npz[f"ch_{i}"]), str(meta["units"][name]))
        except ChannelsFormatError:
            raise
        except Exception as exc:  # zip, json, key and shape errors all mean a bad file
            raise ChannelsFormatError(f"not a valid channels file: {exc}") from exc
        if not (dt > 0.0 and np.isfinite(dt)):
            raise ChannelsFormatError(f"invalid sample time dt={dt}")
        return out

    def to_csv(self) -> str:
        """CSV text: a header `name [unit]` per column, then one row per sample."""
        header = ",".join(f"{n} [{self.units.get(n, '')}]" for n in self.names())
        buf = io.StringIO()
        buf.write(header + "\n")
        if self.data:
            table = np.column_stack([np.asarray(v, dtype=np.float64) for v in self.data.values()])
            np.savetxt(buf, table, delimiter=",", fmt="%.9g")
        return buf.getvalue()

    def to_json_dict(self, max_points: int | None = None) -> dict:
        """Plain dict for JSON (optionally decimated to at most `max_points` samples)."""
        step = 1
        if max_points and self.n_samples > max_points:
            step = int(np.ceil(self.n_samples / max_points))
        return {
            "dt": self.dt * step,
            "units": self.units,
            "data": {
                n: np.asarray(v[::step], dtype=np.float64).tolist() for n, v in self.data.items()
            },
        }
