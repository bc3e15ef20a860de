"""GET /presets, /presets/{name}: the built-in strategies (local; no controller needed)."""
from __future__ import annotations

from fastapi import APIRouter

from api.errors import ApiError
from api.routers._responses import errors
from api.schemas import PresetOut
from ffva_service.strategy import PRESETS

router = APIRouter(tags=["presets"])


@router.get("/presets", response_model=list[PresetOut], summary="The preset strategies", operation_id="list_presets")
async def list_presets() -> list[dict]:
    return [{"name": name, "strategy": s.to_dict()} for name, s in PRESETS.items()]


@router.get("/presets/{name}", response_model=PresetOut, responses=errors(404, 422), summary="One preset strategy",
            operation_id="get_preset")
async def get_preset(name: str) -> dict:
    if name not in PRESETS:
        raise ApiError("not_found", f"unknown preset {name!r}; presets are {', '.join(PRESETS)}")
    return {"name": name, "strategy": PRESETS[name].to_dict()}
