"""GET /traces: the latest cycles' per-tick traces (desired and measured lift, command, control mode), as
the controller publishes them on zenoh (api.traces.TraceHub), thinned to at most `points` ticks a cycle.

The answer is built and encoded in a worker thread (its CPU work grows with the ticks given; the event
loop goes on answering everything else meanwhile), at most api.traces.ENCODERS at once, and a read is bounded
to MAX_READ_TICKS ticks (cycles x points): more is refused (422) before any work, not cut."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from api.deps import TracesDep
from api.errors import ApiError
from api.routers._responses import errors
from api.schemas import TracesOut
from api.traces import MAX_READ_TICKS, encode, read_size_error

router = APIRouter(tags=["traces"])
MAX_POINTS = 10_000
DESCRIPTION = (
    "Per cycle: the crank angle and time of each tick given, and per valve desired and measured lift (mm), servo "
    "command (V) and control mode (0 seat, 1 opening, 2 lift, 3 closing). At most "
    f"{MAX_READ_TICKS} ticks a read: min(last, kept) x points over that is refused (422, the message says the "
    "bound). The API listens to the traces only while they are read (until 30 s after the last read): a first "
    "read waits (up to 2 s) for the first whole cycle to come in.")


@router.get("/traces", response_model=TracesOut, summary="Per-tick traces of the latest cycles",
            description=DESCRIPTION, operation_id="get_traces",
            responses=errors(422, e422=f"validation: a bad parameter, or more than {MAX_READ_TICKS} ticks asked"
                                       " (the cycles given x points)"))
async def get_traces(traces: TracesDep,
                     last: Annotated[int, Query(ge=1, le=64, description="how many whole cycles, newest last (at "
                                                                          "most the `kept` ones)")] = 2,
                     points: Annotated[int, Query(ge=2, le=MAX_POINTS,
                                                  description="at most this many ticks per cycle (every "
                                                              "stride-th tick)")] = 500) -> Response:
    refused = read_size_error(last, points, traces.size)
    if refused is not None:
        raise ApiError("validation", refused, [{"field": "points", "message": f"points: {refused}"}])
    kept = await traces.read(min(last, traces.size))
    async with traces.encoders:
        body = await run_in_threadpool(encode, kept, points, traces.size)
    return Response(body, media_type="application/json")
