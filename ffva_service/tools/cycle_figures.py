"""A cycle's figures read across the valves: the controller's cycle summary and `ffva simulate`'s
cycle row both hold them as {"valves": {valve: {figure: value or None}}}."""
from __future__ import annotations

from collections.abc import Iterable


def worst(row: dict, field: str = "max_abs_error_mm", valves: Iterable[str] | None = None) -> float:
    """The largest |field| over the valves of a cycle (all, or those named), valves without a value
    (None) left out; 0 when none has one."""
    per_valve = row["valves"]
    values = [abs(per_valve[v][field]) for v in (per_valve if valves is None else valves) if per_valve[v][field] is not None]
    return max(values) if values else 0.0
