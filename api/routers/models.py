"""POST /models/reload: the controller reloads its design models from its data dir (RPC reload_models).

The controller reads and checks the four model files and builds their learning laws off its tick, then
swaps them in at a cycle boundary; the learned memories stay. A file that does not load or a model the
running loop cannot take (another rate or inner-loop gain, unstable) is 422 "invalid" and changes nothing."""
from __future__ import annotations

from fastapi import APIRouter

from api.deps import WRITE_JSON_OPTIONAL, ControllerDep
from api.errors import ApiError
from api.routers._responses import errors
from api.schemas import ModelsReloadIn, ModelsReloadOut

router = APIRouter(prefix="/models", tags=["models"])


@router.post("/reload", response_model=ModelsReloadOut, dependencies=WRITE_JSON_OPTIONAL,
             responses=errors(400, 401, 413, 415, 422, 502, 503,
                              e422="validation: a bad at_cycle; invalid: a model file that does not load, or a model"
                                   " the running loop cannot take (nothing changes)"),
             summary="Reload the design models from the controller's data dir", operation_id="reload_models")
async def reload_models(controller: ControllerDep, body: ModelsReloadIn | None = None) -> dict:
    """Reads models/<valve>.json (written by `ffva identify`, or by hand) and swaps them in from at_cycle
    (default: the next cycle). Answers that cycle and what each model is."""
    result = await controller.reload_models(None if body is None else body.at_cycle)
    if type(result.get("cycle")) is not int:
        raise ApiError("bad_gateway", "the controller's reload_models reply has no cycle")
    return result
