"""Shared state, handed to the routers as dependencies (the objects live on app.state, made by the lifespan)."""
from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from api.auth import require_token
from api.client import ControllerClient, PlantClient
from api.errors import ApiError
from api.recordings import RecordingHub
from api.settings import Settings
from api.summaries import SummaryHub
from api.traces import TraceHub


BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})  # the writes that take a body (DELETE takes none)


def _media_type(request: Request) -> str | None:
    value = request.headers.get("content-type")
    return None if value is None else value.split(";", 1)[0].strip().lower()


def _has_body(request: Request) -> bool:
    length = request.headers.get("content-length")
    return "transfer-encoding" in request.headers or (length is not None and length.strip() not in ("", "0"))


def _is_json(media_type: str | None) -> bool:
    return media_type == "application/json" or (media_type or "").endswith("+json")


def require_json(request: Request) -> None:
    """A write's body must be JSON: another Content-Type (text/plain, a form), or none, is 415 naming it."""
    media_type = _media_type(request)
    if not _is_json(media_type):
        raise _unsupported(media_type)


def json_if_any(request: Request) -> None:
    """An optional body (POST /models/reload): none at all is fine; one that is not JSON is 415."""
    if (denied := body_denial(request)) is not None:
        raise denied


def body_denial(request: Request) -> ApiError | None:
    """For the validation handler (FastAPI reads a body before the dependencies run, and parses one sent
    without a Content-Type as JSON): the 415 for a write whose body is not declared JSON, else None."""
    if request.method not in BODY_METHODS or not _has_body(request):
        return None
    media_type = _media_type(request)
    return _unsupported(media_type) if not _is_json(media_type) else None


def _unsupported(media_type: str | None) -> ApiError:
    what = f"Content-Type {media_type[:60]!r}" if media_type else "no Content-Type"
    return ApiError("unsupported_media_type", f"request body with {what}: send application/json")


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


def get_recordings(request: Request) -> RecordingHub:
    return _started(request, "recordings")


SettingsDep = Annotated[Settings, Depends(get_settings)]
ControllerDep = Annotated[ControllerClient, Depends(get_controller)]
PlantDep = Annotated[PlantClient, Depends(get_plant)]
HubDep = Annotated[SummaryHub, Depends(get_hub)]
TracesDep = Annotated[TraceHub, Depends(get_traces)]
RecordingsDep = Annotated[RecordingHub, Depends(get_recordings)]
WRITE = [Depends(require_token)]  # route dependencies of every write
WRITE_JSON = [Depends(require_token), Depends(require_json)]  # a write with a JSON body: authorised first
WRITE_JSON_OPTIONAL = [Depends(require_token), Depends(json_if_any)]  # a write whose JSON body may be left out
