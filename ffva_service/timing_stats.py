"""The spread of a run of timings (tick latencies, step times, round trips): median, 99th percentile,
max and count, the one shape every status and benchmark reports them in."""
from __future__ import annotations

import numpy as np


def timing_stats(values, *, empty: float | None = 0.0, digits: int | None = None) -> dict:
    """{median, p99, max, n} of values; for none, `empty` in each figure and n = 0. digits rounds the
    figures (None: as computed)."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {"median": empty, "p99": empty, "max": empty, "n": 0}
    median, p99 = np.percentile(a, [50.0, 99.0])
    figures = (float(median), float(p99), float(a.max()))
    if digits is not None:
        figures = tuple(round(x, digits) for x in figures)
    return {"median": figures[0], "p99": figures[1], "max": figures[2], "n": int(a.size)}
