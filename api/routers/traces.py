"""GET /traces: the latest cycles' per-tick traces (desired and measured lift, command, control mode), as
the controller publishes them on zenoh (api.traces.TraceHub), thinned to at most `points` ticks a cycle."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from api.deps import TracesDep
from api.schemas import TracesOut
from api.traces import MODE_NAMES

router = APIRouter(tags=["traces"])
MAX_POINTS = 10_000


@router.get("/traces", response_model=TracesOut, summary="Per-tick traces of the latest cycles")
async def get_traces(traces: TracesDep,
                     last: Annotated[int, Query(ge=1, le=64, description="how many whole cycles, newest last (at "
                                                                          "most the `kept` ones)")] = 2,
                     points: Annotated[int, Query(ge=2, le=MAX_POINTS,
                                                  description="at most this many ticks per cycle (every "
                                                              "stride-th tick)")] = 500) -> dict:
    """Per cycle: the crank angle and time of each tick given, and per valve desired and measured lift
    (mm), servo command (V) and control mode (0 seat, 1 opening, 2 lift, 3 closing). The API listens to
    the traces only while they are read (until 30 s after the last read): a first read answers no cycles yet."""
    kept = await traces.read(min(last, traces.size))
    return {"cycles": [c.thinned(points) for c in kept], "modes": list(MODE_NAMES), "kept": traces.size}
