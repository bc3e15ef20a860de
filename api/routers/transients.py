"""POST / GET /transients, DELETE /transients/{id}: lift, duration, phase and mode transients (RPC transient,
list_transients, cancel_transient)."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from api.deps import WRITE, ControllerDep
from api.routers._responses import READ
from api.routers._responses import WRITE as WRITE_ERRORS
from api.schemas import TransientIn, TransientOut, TransientsOut

router = APIRouter(tags=["transients"])


@router.post("/transients", response_model=TransientOut, status_code=201, dependencies=WRITE,
             responses=WRITE_ERRORS, summary="Request a transient")
async def post_transient(body: TransientIn, controller: ControllerDep) -> dict:
    """A step (ramp_cycles 0) or a ramp over ramp_cycles cycles. A valve with a transient pending
    refuses another (409). Answers the transient with the cycle(s) it takes effect."""
    return await controller.request_transient(**body.to_wire())


@router.get("/transients", response_model=TransientsOut, responses=READ, summary="Pending and past transients")
async def list_transients(controller: ControllerDep) -> dict:
    return await controller.list_transients()


@router.delete("/transients/{transient_id}", response_model=TransientOut, dependencies=WRITE,
               responses={**WRITE_ERRORS, 404: WRITE_ERRORS[409]}, summary="Cancel a pending transient")
async def cancel_transient(transient_id: Annotated[int, Path(ge=1, le=2**31 - 1)], controller: ControllerDep) -> dict:
    """Take back a transient that has not started: its valves keep the events they had before it (in later
    scheduled steps too, where those only carried it forward). One that has started, is over or was
    cancelled is a conflict (409); an unknown id is 404. Answers the transient, now `cancelled`."""
    return await controller.cancel_transient(transient_id)
