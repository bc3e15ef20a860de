"""Shared state, handed to the routers as dependencies (the objects live on app.state, made by the lifespan)."""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from api.auth import require_token
from api.client import ControllerClient, PlantClient
from api.errors import ApiError
from api.settings import Settings
from api.summaries import SummaryHub
from api.traces import TraceHub


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def _started(request: Request, name: str):
    value = getattr(request.app.state, name, None)
    if value is None:  # only between create_app and the lifespan's start, or after its end
        raise ApiError("unavailable", "the API is not connected to zenoh")
    return value


def get_controller(request: Request) -> ControllerClient:
    return _started(request, "controller")


def get_plant(request: Request) -> PlantClient:
    return _started(request, "plant")


def get_hub(request: Request) -> SummaryHub:
    return request.app.state.hub


def get_traces(request: Request) -> TraceHub:
    return request.app.state.traces


SettingsDep = Annotated[Settings, Depends(get_settings)]
ControllerDep = Annotated[ControllerClient, Depends(get_controller)]
PlantDep = Annotated[PlantClient, Depends(get_plant)]
HubDep = Annotated[SummaryHub, Depends(get_hub)]
TracesDep = Annotated[TraceHub, Depends(get_traces)]
WRITE = [Depends(require_token)]  # route dependencies of every write
