"""GET /rig: the controller's state (RPC get_state)."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import ControllerDep, SettingsDep
from api.routers._responses import READ
from api.schemas import RigOut
from ffva_service.rig import VALVE_NAMES

router = APIRouter(tags=["rig"])


@router.get("/rig", response_model=RigOut, responses=READ, summary="The rig as the controller runs it",
            operation_id="get_rig")
async def get_rig(controller: ControllerDep, settings: SettingsDep) -> dict:
    """Valves (in the order every per-valve list uses), current cycle and speed (rpm, the controller's
    estimate), strategy, pending schedule, control mode per valve, faults, loop timing and counters."""
    state = await controller.get_state()
    return {**state, "rig": settings.rig, "valves": list(VALVE_NAMES)}
