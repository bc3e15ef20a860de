"""GET /presets, /presets/{name}: the built-in strategies (local; no controller needed)."""
from __future__ import annotations

from fastapi import APIRouter

from api.errors import ApiError
from api.schemas import ErrorResponse, PresetOut
from ffva_service.strategy import PRESETS

router = APIRouter(tags=["presets"])


@router.get("/presets", response_model=list[PresetOut], summary="The preset strategies")
async def list_presets() -> list[dict]:
    return [{"name": name, "strategy": s.to_dict()} for name, s in PRESETS.items()]


@router.get("/presets/{name}", response_model=PresetOut, responses={404: {"model": ErrorResponse}},
            summary="One preset strategy")
async def get_preset(name: str) -> dict:
    if name not in PRESETS:
        raise ApiError("not_found", f"unknown preset {name!r}; presets are {', '.join(PRESETS)}")
    return {"name": name, "strategy": PRESETS[name].to_dict()}
