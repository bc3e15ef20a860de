"""POST / GET /transients: lift, duration, phase and mode transients (RPC transient, list_transients)."""
from __future__ import annotations

from fastapi import APIRouter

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
    return await controller.call("transient", **body.to_wire())


@router.get("/transients", response_model=TransientsOut, responses=READ, summary="Pending and past transients")
async def list_transients(controller: ControllerDep) -> dict:
    return await controller.call("list_transients")
