"""create_app(settings): the FastAPI application.

Routers per resource under /api/v1 (api.routers), shared state through dependencies (api.deps),
errors mapped to HTTP in one place (api.errors.install), OpenAPI at /openapi.json with Swagger UI at
/docs (api.routers.docs: served from the API itself, no ReDoc).

The lifespan opens the zenoh session (wire.zenoh_config("api", ...)), subscribes to the controller's
cycle summaries (api.summaries.SummaryHub: the last N kept, fanned out to SSE listeners), hands the
session to the trace hub (api.traces.TraceHub: subscribes to the per-tick traces while GET /traces is
read), makes the controller-RPC and plant-control clients and the recorder (api.recordings.RecordingHub:
recordings into the data directory's recordings/), and closes all of it on shutdown.

The dashboard (api.routers.dashboard) is the page at / with its static files under /dashboard/.
"""
from __future__ import annotations

import asyncio
import inspect
import logging
from contextlib import asynccontextmanager

from fastapi import APIRouter, FastAPI
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api import auth, deps, errors
from api.client import ControllerClient, PlantClient
from api.deps import HubDep, SettingsDep
from api.recordings import RecordingHub
from api.routers import ALL, dashboard, docs
from api.schemas import HealthOut
from api.settings import Settings
from api.summaries import SummaryHub
from api.traces import TraceHub
from ffva_service import wire

API_PREFIX = "/api/v1"
log = logging.getLogger("api")


class BodyLimit:
    """Refuse request bodies over max_bytes (413, the one error shape) before the app reads any: by
    Content-Length, or for a chunked body (no Content-Length) by reading it here, up to the limit, and
    handing it on whole only if it stays within it."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        chunked = False
        for name, value in scope.get("headers", ()):
            if name == b"content-length" and (not value.isdigit() or int(value) > self.max_bytes):
                await self._refuse(scope, send)
                return
            chunked = chunked or name == b"transfer-encoding"
        if not chunked:
            await self.app(scope, receive, send)
            return
        parts, seen = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            parts.append(message.get("body", b""))
            seen += len(parts[-1])
            if seen > self.max_bytes:
                await self._refuse(scope, send)
                return
            if not message.get("more_body", False):
                break
        body = [{"type": "http.request", "body": b"".join(parts), "more_body": False}]

        async def replay() -> Message:
            return body.pop() if body else await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, send: Send) -> None:
        response = errors.error_response(
            errors.ApiError("payload_too_large", f"request body over {self.max_bytes} bytes"))
        await response(scope, None, send)  # a JSONResponse does not read receive


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings: Settings = app.state.settings
    hub: SummaryHub = app.state.hub
    traces: TraceHub = app.state.traces
    keys = settings.keys
    try:
        conf = wire.zenoh_config("api", port_base=settings.zenoh_port_base, config_file=settings.zenoh_config)
        session = await asyncio.to_thread(wire.open_session, conf)
    except (ValueError, RuntimeError) as exc:
        app.state.startup_error = str(exc)
        raise
    hub.bind(asyncio.get_running_loop())
    subscriber = session.declare_subscriber(keys.controller_summary, hub.on_sample)
    traces.bind(session, keys)
    tidy = asyncio.create_task(traces.tidy())
    controller = ControllerClient(session, keys, timeout_s=settings.rpc_timeout_s, workers=settings.rpc_workers)
    plant = PlantClient(session, keys, timeout_s=settings.rpc_timeout_s, workers=max(1, settings.rpc_workers // 2))
    app.state.controller, app.state.plant = controller, plant
    recordings = RecordingHub(settings.recordings_dir, quota_bytes=settings.recordings_quota_bytes)
    recordings.bind(session, keys, controller)
    app.state.recordings = recordings
    tidy_recordings = asyncio.create_task(recordings.tidy())
    log.info("api: rig %s, zenoh listen %s", settings.rig, ", ".join(wire.config_endpoints(conf, "listen")) or "-")
    try:
        yield
    finally:
        hub.close()
        tidy.cancel()
        tidy_recordings.cancel()
        app.state.recordings = None
        await recordings.close()
        app.state.controller = app.state.plant = None
        controller.close()
        plant.close()
        try:
            await traces.unsubscribe()
            subscriber.undeclare()
        finally:
            await asyncio.to_thread(session.close)


def _health_router() -> APIRouter:
    router = APIRouter(tags=["health"])

    @router.get("/health", response_model=HealthOut, summary="The API is up (no controller call)",
                operation_id="get_health")
    async def health(settings: SettingsDep, hub: HubDep) -> dict:
        return {"status": "ok", "rig": settings.rig, "summaries_received": hub.received,
                "sse_listeners": hub.listeners}

    return router


def create_app(settings: Settings) -> FastAPI:
    options = {}
    if "telemetry" in inspect.signature(FastAPI).parameters:  # never export requests (headers, bodies)
        options["telemetry"] = {"tracing": False, "metrics": False, "logs": False}
    app = FastAPI(
        title="FFVA controller API",
        version="1",
        summary="Valve strategies, transients and cycle telemetry of an FFVA (camless) engine test cell.",
        description="Reads are open; writes (PUT, PATCH, POST) need `Authorization: Bearer <token>`. "
                    "Every error is `{\"error\": {\"code\", \"message\", \"violations\"}}`.",
        lifespan=lifespan,
        docs_url=None,  # api.routers.docs serves /docs itself, from the API (FastAPI's loads from a CDN)
        redoc_url=None,
        **options,
    )
    app.state.settings = settings
    app.state.hub = SummaryHub(size=settings.history_size, queue_size=settings.sse_queue_size,
                               max_listeners=settings.max_sse_listeners)
    app.state.traces = TraceHub(size=settings.trace_cycles, idle_s=settings.trace_idle_s,
                                first_wait_s=settings.trace_first_wait_s)
    app.state.controller = app.state.plant = app.state.recordings = None
    app.state.startup_error = None
    errors.install(app, auth.write_denial, deps.body_denial)
    for router in (*ALL, _health_router()):
        app.include_router(router, prefix=API_PREFIX)
    app.include_router(dashboard.router)
    app.mount(dashboard.STATIC_PATH, dashboard.static_files(), name="dashboard")
    app.include_router(docs.router)
    app.mount(docs.ASSETS_PATH, docs.assets(), name="docs-assets")
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    app.openapi = lambda: _openapi(app)
    return app


def _openapi(app: FastAPI) -> dict:
    """FastAPI's document, once, with any validation error it declares by itself (a route that does not
    declare 422) in the one error shape the API answers, and FastAPI's own error schemas left out."""
    if app.openapi_schema is None:
        doc = FastAPI.openapi(app)
        error_ref = {"$ref": "#/components/schemas/ErrorResponse"}
        for operations in doc.get("paths", {}).values():
            for operation in operations.values():
                for response in operation.get("responses", {}).values():
                    for media in response.get("content", {}).values():
                        if media.get("schema") == {"$ref": "#/components/schemas/HTTPValidationError"}:
                            media["schema"] = dict(error_ref)
        schemas = doc.get("components", {}).get("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        app.openapi_schema = doc
    return app.openapi_schema
