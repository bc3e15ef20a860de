"""GET /emulator, PUT /emulator/speed, PUT /emulator/faults: the plant emulator's control queryable.

Only with the emulator as the plant (a real rig has no such control). Each write is one request; the
emulator refuses a bad value with its reason (422) and changes nothing."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import WRITE_JSON, PlantDep
from api.routers._responses import READ, WRITE_BODY
from api.schemas import EmulatorOut, FaultsPut, SpeedPut

router = APIRouter(prefix="/emulator", tags=["emulator"])


@router.get("", response_model=EmulatorOut, responses=READ, summary="The emulator's state", operation_id="get_emulator")
async def get_emulator(plant: PlantDep) -> dict:
    """Mode, ticks, tick rate, deadline misses, command counters, watchdog, faults (active and injected),
    speed schedule, true piston positions."""
    return await plant.get()


@router.put("/speed", response_model=EmulatorOut, dependencies=WRITE_JSON, responses=WRITE_BODY,
            summary="Set the engine speed", operation_id="put_emulator_speed")
async def put_speed(body: SpeedPut, plant: PlantDep) -> dict:
    """{"rpm": x} for a constant speed, or {"breakpoints": [[cycle, rpm], ...]}, within the rig's 600..3000 rpm
    (else 422 invalid, naming the range). Answers the state after it."""
    return await plant.set_speed(body.to_wire())


@router.put("/faults", response_model=EmulatorOut, dependencies=WRITE_JSON, responses=WRITE_BODY,
            summary="Inject plant faults", operation_id="put_emulator_faults")
async def put_faults(body: FaultsPut, plant: PlantDep) -> dict:
    """Any of drop_sample_frac, drop_command_frac, lvdt_stuck [4], lvdt_offset_mm [4], supply_sag_bar; the
    others keep their setting. Answers the state after it."""
    return await plant.set_faults(body.to_wire())
