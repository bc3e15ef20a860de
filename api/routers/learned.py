"""DELETE /memories, /integrators and /learned, each for every valve or /{valve}: the controller forgets
that learned state at the next cycle boundary (RPC reset_learned) and learns it again from there: the
memories from the design model's warm start, the dwell integrators from zero. Answers the first cycle
without it. For a rig whose learning went wrong, or a memory carried over from another rig."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import WRITE, ControllerDep
from api.errors import ApiError
from api.routers._responses import WRITE as WRITE_ERRORS
from api.schemas import LearnedResetOut, ValveName

router = APIRouter(tags=["learned state"])

_KINDS = {"memories": ["memories"], "integrators": ["integrators"], "learned": ["memories", "integrators"]}
_WHAT = {"memories": "the learned corrections", "integrators": "the dwell regulators' integrators",
         "learned": "the learned corrections and the dwell integrators"}


async def _reset(controller, kinds: list[str], valves: list[str] | None) -> dict:
    result = await controller.reset_learned(kinds, valves)
    if type(result.get("cycle")) is not int:
        raise ApiError("bad_gateway", "the controller's reset_learned reply has no cycle")
    return result


def _routes(resource: str) -> None:
    kinds = _KINDS[resource]
    description = (f"Forgets {_WHAT[resource]} at the next cycle boundary and answers the first cycle without"
                   " them; the valves learn again from there (memories from the design model's warm start,"
                   " integrators from zero). A segment playing across the boundary finishes as it began and is"
                   " not learned from. The data dir's files follow at the next save.")

    @router.delete(f"/{resource}", response_model=LearnedResetOut, dependencies=WRITE, responses=WRITE_ERRORS,
                   summary=f"Forget {_WHAT[resource]} of every valve", operation_id=f"reset_{resource}",
                   description=description)
    async def reset_all(controller: ControllerDep) -> dict:
        return await _reset(controller, kinds, None)

    @router.delete(f"/{resource}/{{valve}}", response_model=LearnedResetOut, dependencies=WRITE,
                   responses=WRITE_ERRORS, summary=f"Forget {_WHAT[resource]} of one valve",
                   operation_id=f"reset_{resource}_of_valve", description=description)
    async def reset_valve(valve: ValveName, controller: ControllerDep) -> dict:
        return await _reset(controller, kinds, [valve])


for _resource in _KINDS:
    _routes(_resource)
