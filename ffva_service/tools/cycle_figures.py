"""A cycle's figures read across the valves: the controller's cycle summary and `ffva simulate`'s
cycle row both hold them as {"valves": {valve: {figure: value or None, "valid": bool}}}.

A valve that did not track in a cycle (a seating fault, or an event it did not start) has "valid"
false and every figure None: its error is not known, and it is never taken as 0.0 mm. A cycle with
such a valve has no worst figure (None) and is in no bound.
"""
from __future__ import annotations

from collections.abc import Iterable


def invalid_valves(row: dict, valves: Iterable[str] | None = None) -> list[str]:
    """The valves of a cycle (all, or those named) whose figures are not valid (rows without "valid"
    are taken as valid)."""
    per_valve = row["valves"]
    return [v for v in (per_valve if valves is None else valves) if per_valve[v].get("valid", True) is False]


def worst(row: dict, field: str = "max_abs_error_mm", valves: Iterable[str] | None = None) -> float | None:
    """The largest |field| over the valves of a cycle (all, or those named), valves valid but without
    a value of that figure (None: a closing angle of a valve without events) left out. None when one of
    the valves is not valid (the worst is then unknown, not the valid ones' figure) or none has a value."""
    per_valve = row["valves"]
    names = list(per_valve if valves is None else valves)
    if invalid_valves(row, names):
        return None
    values = [abs(per_valve[v][field]) for v in names if per_valve[v][field] is not None]
    return max(values) if values else None


def within(row: dict, limit: float, field: str = "max_abs_error_mm", valves: Iterable[str] | None = None) -> bool:
    """Whether a cycle is in the bound |field| <= limit: every valve named valid and within it (a
    figure no valve has is nothing to hold)."""
    if invalid_valves(row, valves):
        return False
    value = worst(row, field, valves)
    return value is None or value <= limit
