"""GET / PUT / PATCH /strategy: the valve strategy the controller runs (RPC get_strategy, set_strategy);
GET /strategy/schedule and DELETE /strategy/schedule/{cycle}: the strategy changes scheduled for later
cycles (RPC get_schedule, unschedule_strategy).

Each write is one set_strategy call: the controller checks feasibility and applies all of it from one
cycle or nothing (422 "invalid" with the violations). A write replaces the schedule from its cycle on: the
changes scheduled from there are superseded, and its answer lists them (`superseded`)."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from api.deps import WRITE, WRITE_JSON, ControllerDep
from api.errors import ApiError
from api.routers._responses import READ, WRITE_BODY, errors
from api.schemas import (ScheduleCancelOut, StrategyChange, StrategyPatch, StrategyPut, StrategyScheduleOut,
                         StrategyState)

router = APIRouter(tags=["strategy"])


@router.get("/strategy", response_model=StrategyState, responses=READ, summary="The strategy running now",
            operation_id="get_strategy")
async def get_strategy(controller: ControllerDep) -> dict:
    return await controller.get_strategy()


def _change(result: dict, dry_run: bool) -> dict:
    if type(result.get("cycle")) is not int or not isinstance(result.get("strategy"), dict):
        raise ApiError("bad_gateway", "the controller's set_strategy reply has no cycle or strategy")
    if result.get("dry_run", False) is not dry_run:
        raise ApiError("bad_gateway", f"the controller's set_strategy reply does not say dry_run {str(dry_run).lower()}"
                                      " as asked")
    return {"cycle": result["cycle"], "strategy": result["strategy"],
            "cancelled_transients": result.get("cancelled_transients") or [],
            "superseded": result.get("superseded") or [], "superseded_more": result.get("superseded_more", 0),
            "dry_run": dry_run}


@router.put("/strategy", response_model=StrategyChange, dependencies=WRITE_JSON, responses=WRITE_BODY,
            summary="Replace the whole strategy", operation_id="put_strategy")
async def put_strategy(body: StrategyPut, controller: ControllerDep) -> dict:
    """A preset ({"preset": name}) or a full strategy ({"strategy": {...}}) from at_cycle (default: the
    next cycle). Answers the cycle it takes effect and the strategy; the strategy changes that were
    scheduled from that cycle on are replaced by it and listed in `superseded` (the transients with steps
    there in `cancelled_transients`)."""
    answer = await controller.set_strategy(strategy=body.to_wire(), at_cycle=body.at_cycle, dry_run=body.dry_run)
    return _change(answer, body.dry_run)


@router.patch("/strategy", response_model=StrategyChange, dependencies=WRITE_JSON, responses=WRITE_BODY,
              summary="Replace the events of some valves", operation_id="patch_strategy")
async def patch_strategy(body: StrategyPatch, controller: ControllerDep) -> dict:
    """{"valves": {valve: [events]}}: those valves get the events given, the others keep those of the
    cycle before at_cycle. As PUT, it replaces the schedule from that cycle on (`superseded`)."""
    answer = await controller.set_strategy(valves=body.to_wire(), at_cycle=body.at_cycle, dry_run=body.dry_run)
    return _change(answer, body.dry_run)


@router.get("/strategy/schedule", response_model=StrategyScheduleOut, responses=READ,
            summary="The strategy changes scheduled for later cycles", operation_id="get_strategy_schedule")
async def get_strategy_schedule(controller: ControllerDep) -> dict:
    """Each change: its cycle, the whole strategy from that cycle on, what scheduled it (put, patch, or a
    transient's step) and the transients with a step at that cycle. Earliest first."""
    result = await controller.get_schedule()
    if type(result.get("cycle")) is not int or not isinstance(result.get("changes"), list):
        raise ApiError("bad_gateway", "the controller's get_schedule reply has no cycle or changes")
    return result


@router.delete("/strategy/schedule/{cycle}", response_model=ScheduleCancelOut, dependencies=WRITE,
               responses=errors(401, 404, 409, 422, 502, 503, e404="not_found: no strategy change scheduled for that cycle",
                                e409="conflict: that cycle has started, or a transient has a step there (cancel"
                                     " the transient: DELETE /transients/{id})"),
               summary="Take back a scheduled strategy change", operation_id="cancel_scheduled_strategy")
async def cancel_scheduled_strategy(cycle: Annotated[int, Path(ge=1, le=2**31 - 1, description="the cycle of the change")],
                                    controller: ControllerDep) -> dict:
    """The change scheduled for that cycle, and that one only, is taken back: from that cycle to the next
    scheduled change the strategy in force before it plays on (each scheduled change is a whole strategy:
    the later ones stay as they are). A change made by a transient's step is the transient's to cancel."""
    result = await controller.unschedule_strategy(cycle)
    if type(result.get("cycle")) is not int or not isinstance(result.get("strategy"), dict):
        raise ApiError("bad_gateway", "the controller's unschedule_strategy reply has no cycle or strategy")
    return result
