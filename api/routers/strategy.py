"""GET / PUT / PATCH /strategy: the valve strategy the controller runs (RPC get_strategy, set_strategy).

Each write is one set_strategy call: the controller checks feasibility and applies all of it from one
cycle or nothing (422 "invalid" with the violations)."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import WRITE, ControllerDep
from api.errors import ApiError
from api.routers._responses import READ
from api.routers._responses import WRITE as WRITE_ERRORS
from api.schemas import StrategyChange, StrategyPatch, StrategyPut, StrategyState
from ffva_service.strategy import PRESETS

router = APIRouter(tags=["strategy"])


@router.get("/strategy", response_model=StrategyState, responses=READ, summary="The strategy running now")
async def get_strategy(controller: ControllerDep) -> dict:
    return await controller.get_strategy()


async def _strategy_from(controller, cycle: int) -> dict:
    """The strategy scheduled for `cycle` (after a write whose reply did not carry it): a read only."""
    state = await controller.get_state()
    for entry in state.get("pending") or []:
        if entry.get("cycle") == cycle:
            return entry["strategy"]
    return state["strategy"]  # already in effect


def _cycle_of(result: dict) -> int:
    cycle = result.get("cycle")
    if type(cycle) is not int:
        raise ApiError("bad_gateway", "the controller's set_strategy reply has no cycle")
    return cycle


@router.put("/strategy", response_model=StrategyChange, dependencies=WRITE, responses=WRITE_ERRORS,
            summary="Replace the whole strategy")
async def put_strategy(body: StrategyPut, controller: ControllerDep) -> dict:
    """A preset ({"preset": name}) or a full strategy ({"strategy": {...}}) from at_cycle (default: the
    next cycle). Answers the cycle it takes effect and the strategy."""
    strategy = body.to_wire()
    result = await controller.set_strategy(strategy=strategy, at_cycle=body.at_cycle)
    cycle = _cycle_of(result)
    cancelled = result.get("cancelled_transients") or []
    if isinstance(result.get("strategy"), dict):
        return {"cycle": cycle, "strategy": result["strategy"], "cancelled_transients": cancelled}
    return {"cycle": cycle, "strategy": PRESETS[strategy].to_dict() if isinstance(strategy, str) else strategy,
            "cancelled_transients": cancelled}


@router.patch("/strategy", response_model=StrategyChange, dependencies=WRITE, responses=WRITE_ERRORS,
              summary="Replace the events of some valves")
async def patch_strategy(body: StrategyPatch, controller: ControllerDep) -> dict:
    """{"valves": {valve: [events]}}: those valves get the events given, the others keep theirs."""
    result = await controller.set_strategy(valves=body.to_wire(), at_cycle=body.at_cycle)
    cycle = _cycle_of(result)
    strategy = result.get("strategy")
    if not isinstance(strategy, dict):
        strategy = await _strategy_from(controller, cycle)
    return {"cycle": cycle, "strategy": strategy, "cancelled_transients": result.get("cancelled_transients") or []}
