"""GET /cycles (RPC history) and GET /cycles/stream (server-sent events, one per cycle summary)."""
from __future__ import annotations

import asyncio
import json
import math
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from api.deps import ControllerDep, HubDep, SettingsDep
from api.routers._responses import READ_PARAMS, errors
from api.schemas import CyclesOut
from api.summaries import CLOSED

router = APIRouter(tags=["cycles"])
MAX_LAST = 64  # the controller answers at most this many (ffva_service.controller_rpc.HISTORY_MAX): more is refused, not cut


@router.get("/cycles", response_model=CyclesOut, responses=READ_PARAMS, summary="Recent cycle summaries",
            operation_id="get_cycles")
async def get_cycles(controller: ControllerDep,
                     last: Annotated[int, Query(ge=1, le=MAX_LAST, description="how many, newest last")] = 10) -> dict:
    """Per cycle: rpm_mean, strategy, faults and per valve the tracking figures of `ffva simulate --json`."""
    return await controller.history(last)


def _finite(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def _event(summary: dict) -> str:
    data = json.dumps(_finite(summary), separators=(",", ":"), default=str)
    return f"id: {summary['cycle']}\nevent: summary\ndata: {data}\n\n"


EVENT_STREAM = {
    "description": "Server-sent events: first `retry: 2000`, then one `summary` event per engine cycle: `id: <cycle>`,"
                   " `event: summary`, `data: <the cycle's summary as one line of JSON>` (a CycleSummaryOut, as"
                   " an item of GET /cycles), and `: keepalive` comments while no cycle ends.",
    "content": {"text/event-stream": {
        "schema": {"type": "string", "description": "a stream of text/event-stream events; each event's data is"
                                                    " a CycleSummaryOut as JSON"},
        "x-event-data": {"$ref": "#/components/schemas/CycleSummaryOut"},
        "example": 'retry: 2000\n\nid: 412\nevent: summary\ndata: {"cycle":412,"ticks":1000,"rpm_mean":1200.0,'
                   '"strategy":"si-eivc","faults":[],"valves":{...}}\n\n',
    }},
}


@router.get("/cycles/stream", response_class=StreamingResponse, summary="Cycle summaries as server-sent events",
            operation_id="stream_cycles",
            responses={200: EVENT_STREAM, **errors(422, 503, e503="unavailable: too many streams open, or the API stopping")})
async def stream_cycles(request: Request, hub: HubDep, settings: SettingsDep,
                        last_event_id: Annotated[str | None, Header()] = None) -> StreamingResponse:
    """Each event: `id: <cycle>`, `event: summary`, `data: <the summary as JSON>`. A reconnecting client
    sending Last-Event-ID first gets the kept summaries after that cycle. Comments keep idle streams alive."""
    after = int(last_event_id) if last_event_id is not None and last_event_id.strip().isdigit() else None
    queue = hub.subscribe(after)
    keepalive_s = settings.sse_keepalive_s

    async def events():
        try:
            yield "retry: 2000\n\n"
            while True:
                try:
                    item = await asyncio.wait_for(queue.get(), timeout=keepalive_s)
                except asyncio.TimeoutError:
                    if await request.is_disconnected():
                        return
                    yield ": keepalive\n\n"
                    continue
                if item is CLOSED:
                    return
                yield _event(item)
        finally:
            hub.unsubscribe(queue)

    return StreamingResponse(events(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
