"""The controller's learned state.

DELETE /memories, /integrators and /learned, each for every valve or /{valve}: the controller forgets
that learned state at the next cycle boundary (RPC reset_learned) and learns it again from there: the
memories from the design model's warm start, the dwell integrators from zero. Answers the first cycle
without it. For a rig whose learning went wrong, or a memory carried over from another rig.

GET /memories[/{valve}] reads the learned corrections as memory.json holds them; PUT /memories takes
such a bank (another session's, another head's of this build) in place of the memories under the same
keys at the next cycle boundary (RPC export_memories, import_memories). The controller refuses what its
design models could not have learned, as it does with a stored memory.json at start, and its learning
guard rolls an imported memory that does worse than the valve's best back to that best."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import WRITE, WRITE_JSON, ControllerDep
from api.errors import ApiError
from api.routers._responses import WRITE_BODY, errors
from api.schemas import LearnedResetOut, MemoryBankIn, MemoryBankOut, MemoryImportOut, ValveName

router = APIRouter(tags=["learned state"])

_KINDS = {"memories": ["memories"], "integrators": ["integrators"], "learned": ["memories", "integrators"]}
TOO_LARGE = "payload_too_large: the memory bank does not fit one controller reply: ask per valve"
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

    @router.delete(f"/{resource}", response_model=LearnedResetOut, dependencies=WRITE,
                   responses=errors(400, 401, 502, 503),
                   summary=f"Forget {_WHAT[resource]} of every valve", operation_id=f"reset_{resource}",
                   description=description)
    async def reset_all(controller: ControllerDep) -> dict:
        return await _reset(controller, kinds, None)

    @router.delete(f"/{resource}/{{valve}}", response_model=LearnedResetOut, dependencies=WRITE,
                   responses=errors(400, 401, 422, 502, 503), summary=f"Forget {_WHAT[resource]} of one valve",
                   operation_id=f"reset_{resource}_of_valve", description=description)
    async def reset_valve(valve: ValveName, controller: ControllerDep) -> dict:
        return await _reset(controller, kinds, [valve])


for _resource in _KINDS:
    _routes(_resource)


@router.get("/memories", response_model=MemoryBankOut, responses=errors(413, 502, 503, e413=TOO_LARGE),
            summary="The learned corrections of every valve", operation_id="get_memories",
            description="The memory bank as the data dir's memory.json holds it (PUT /memories takes it back)."
                        " 413 when it does not fit one controller reply: ask per valve.")
async def get_memories(controller: ControllerDep) -> dict:
    return await _export(controller, None)


@router.get("/memories/{valve}", response_model=MemoryBankOut, responses=errors(413, 422, 502, 503, e413=TOO_LARGE),
            summary="The learned corrections of one valve", operation_id="get_memories_of_valve",
            description="As GET /memories, the memories of one valve only.")
async def get_memories_of_valve(valve: ValveName, controller: ControllerDep) -> dict:
    return await _export(controller, [valve])


async def _export(controller, valves: list[str] | None) -> dict:
    result = await controller.export_memories(valves)
    bank = result.get("memories")
    if type(result.get("cycle")) is not int or not isinstance(bank, dict) or not isinstance(bank.get("memories"), dict):
        raise ApiError("bad_gateway", "the controller's export_memories reply has no memory bank or cycle")
    return {**bank, "cycle": result["cycle"]}


@router.put("/memories", response_model=MemoryImportOut, dependencies=WRITE_JSON,
            responses=WRITE_BODY,
            summary="Import learned corrections", operation_id="import_memories",
            description="Takes the memories given (a bank as GET /memories or memory.json holds it) in place of"
                        " those held under the same keys, at the next cycle boundary, and answers the first"
                        " cycle that plays them. 422 invalid, and nothing changes, for a memory whose length fits"
                        " no segment of its key or one the design models in force could not have learned"
                        " (it would be set aside at start too). The segments playing across the boundary are"
                        " not learned from. The learning guard stays: an imported memory that does much worse"
                        " than the best its valve played is rolled back to that best.")
async def import_memories(body: MemoryBankIn, controller: ControllerDep) -> dict:
    result = await controller.import_memories(body.model_dump(by_alias=True))
    if type(result.get("cycle")) is not int or not isinstance(result.get("memories"), list):
        raise ApiError("bad_gateway", "the controller's import_memories reply has no cycle or keys")
    return result
