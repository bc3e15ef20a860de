"""Learned repetitive corrections, kept per ramp shape (docs/control-method.md, memory across transients).

A memory is the correction of one ramp segment normalised per mm of ramp amplitude, keyed by valve,
event index, direction, ramp length in ticks and lift (to 0.1 mm). Phase, duration and speed changes
keep the key, so the memory applies as is. A lift change finds no exact key and starts from the
nearest lift of the same shape, scaled by the new amplitude; going back to a lift already run finds
its own memory, learned.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

MEMORY_SCHEMA = "ffva.memory_bank/1"
DIRECTIONS = ("open", "close")


@dataclass(frozen=True, order=True)
class MemoryKey:
    valve: str
    event_index: int
    direction: str
    ramp_ticks: int
    lift_decimm: int  # lift in units of 0.1 mm

    @classmethod
    def of(cls, valve: str, event_index: int, direction: str, ramp_ticks: int, lift_mm: float) -> "MemoryKey":
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        return cls(valve, int(event_index), direction, int(ramp_ticks), int(round(lift_mm * 10)))

    def text(self) -> str:
        return f"{self.valve}/{self.event_index}/{self.direction}/{self.ramp_ticks}/{self.lift_decimm}"

    @classmethod
    def parse(cls, text: str) -> "MemoryKey":
        parts = text.split("/")
        if len(parts) != 5 or parts[2] not in DIRECTIONS:
            raise ValueError(f"memory key {text!r} must read valve/event/direction/ramp_ticks/lift_decimm")
        try:
            return cls(parts[0], int(parts[1]), parts[2], int(parts[3]), int(parts[4]))
        except ValueError:
            raise ValueError(f"memory key {text!r}: event, ramp_ticks and lift must be integers") from None


class MemoryBank:
    """The learned corrections of one controller, with atomic persistence."""

    def __init__(self) -> None:
        self._memories: dict[MemoryKey, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._memories)

    def keys(self) -> list[MemoryKey]:
        return sorted(self._memories)

    def items(self) -> list[tuple[MemoryKey, np.ndarray]]:
        """(key, memory) of every memory, sorted by key: from a copy of the map taken at once (another
        thread may put meanwhile), the arrays copied."""
        return [(k, m.copy()) for k, m in sorted(self._memories.copy().items())]

    def get(self, key: MemoryKey) -> np.ndarray | None:
        m = self._memories.get(key)
        return None if m is None else m.copy()

    def nearest(self, key: MemoryKey) -> tuple[MemoryKey, np.ndarray] | None:
        """The memory of the same valve, event, direction and ramp with the nearest lift."""
        same_shape = [k for k in self._memories if (k.valve, k.event_index, k.direction, k.ramp_ticks)
                      == (key.valve, key.event_index, key.direction, key.ramp_ticks)]
        if not same_shape:
            return None
        best = min(same_shape, key=lambda k: (abs(k.lift_decimm - key.lift_decimm), k.lift_decimm))
        return best, self._memories[best].copy()

    def put(self, key: MemoryKey, correction_per_mm: np.ndarray) -> None:
        arr = np.asarray(correction_per_mm, dtype=float)
        if arr.ndim != 1 or arr.size == 0:
            raise ValueError(f"memory {key.text()}: must be one value per segment tick")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"memory {key.text()}: refusing non-finite values")
        self._memories[key] = arr.copy()

    def drop(self, key: MemoryKey) -> None:
        """Forget one memory (none held: nothing happens)."""
        self._memories.pop(key, None)

    def drop_valves(self, valves) -> int:
        """Forget every memory of the valves named; returns how many went."""
        gone = [k for k in self._memories if k.valve in set(valves)]
        for k in gone:
            del self._memories[k]
        return len(gone)

    def digest(self) -> str:
        """A short fingerprint of every key and value (sha256, 16 hex digits): equal iff nothing changed."""
        h = hashlib.sha256()
        for key, values in sorted(self._memories.items()):
            h.update(key.text().encode())
            h.update(np.ascontiguousarray(values, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def to_dict(self) -> dict:
        return {"schema": MEMORY_SCHEMA,
                "memories": {k.text(): [float(x) for x in v] for k, v in sorted(self._memories.items())}}

    @classmethod
    def from_dict(cls, data: dict) -> "MemoryBank":
        if not isinstance(data, dict) or data.get("schema") != MEMORY_SCHEMA:
            raise ValueError(f"memory file: schema must be {MEMORY_SCHEMA!r}")
        memories = data.get("memories")
        if not isinstance(memories, dict):
            raise ValueError("memory file: 'memories' must be a map")
        bank = cls()
        for text, values in memories.items():
            key = MemoryKey.parse(text)
            if not isinstance(values, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                       and math.isfinite(x) for x in values):
                raise ValueError(f"memory {text}: values must be finite numbers")
            bank._memories[key] = np.array(values, dtype=float)
        return bank
