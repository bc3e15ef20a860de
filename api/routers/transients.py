"""POST / GET /transients, DELETE /transients/{id}: lift, duration, phase and mode transients (RPC transient,
list_transients, cancel_transient)."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from api.deps import WRITE, WRITE_JSON, ControllerDep
from api.routers._responses import READ, errors
from api.schemas import TransientIn, TransientOut, TransientsOut

router = APIRouter(tags=["transients"])


@router.post("/transients", response_model=TransientOut, status_code=201, dependencies=WRITE_JSON,
             responses=errors(400, 401, 409, 413, 415, 422, 502, 503,
                              e409="conflict: a valve of it has a transient pending or running, or a change of its"
                                   " own scheduled inside the transient's cycles"),
             summary="Request a transient", operation_id="post_transient")
async def post_transient(body: TransientIn, controller: ControllerDep) -> dict:
    """A step (ramp_cycles 0) or a ramp over ramp_cycles cycles. A valve with a transient pending
    refuses another (409). Answers the transient with the cycle(s) it takes effect."""
    return await controller.request_transient(**body.to_wire())


@router.get("/transients", response_model=TransientsOut, responses=READ, summary="Pending and past transients",
            operation_id="list_transients")
async def list_transients(controller: ControllerDep) -> dict:
    return await controller.list_transients()


@router.delete("/transients/{transient_id}", response_model=TransientOut, dependencies=WRITE,
               responses=errors(401, 404, 409, 422, 502, 503, e404="not_found: no transient with that id",
                                e409="conflict: it has started, is over, or was cancelled"),
               summary="Cancel a pending transient", operation_id="cancel_transient")
async def cancel_transient(transient_id: Annotated[int, Path(ge=1, le=2**31 - 1)], controller: ControllerDep) -> dict:
    """Take back a transient that has not started: its valves keep the events they had before it (in later
    scheduled steps too, where those only carried it forward). One that has started, is over or was
    cancelled is a conflict (409); an unknown id is 404. Answers the transient, now `cancelled`."""
    return await controller.cancel_transient(transient_id)
