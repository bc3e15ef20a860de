"""Domain errors and their one mapping to HTTP.

Every error the API returns has the same JSON shape (schemas.ErrorResponse):

    {"error": {"code": "...", "message": "...", "violations": [...]}}

code is one of CODE_STATUS; violations are the controller's feasibility violations ({valve, event,
limit, message, value, bound, ...}) for "invalid", or one {field, message} per failed check for a
request the API itself refuses ("validation"). install(app, write_denial) registers the handlers:
ApiError (raised by routers, the RPC client, auth), FastAPI's RequestValidationError (malformed JSON
is 400, the rest 422; a write that write_denial refuses, auth's check, is 401 first, and one whose body is
not JSON, body_denial's check, 415 next; a field's location is its path in the request, never a pydantic
union tag),
ResponseValidationError (a controller reply that does not fit the response model: 502), Starlette's
HTTPException (unknown paths, wrong methods) and anything unexpected (500, no details leaked). This
module imports nothing of the API's own: auth builds on it, not the other way round.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError, ResponseValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("api")

# code -> HTTP status; the controller RPC's codes (wire.RPC_ERROR_CODES) keep their meaning.
CODE_STATUS = {
    "bad_request": 400,  # malformed request (bad JSON, a request the controller cannot parse)
    "unauthorized": 401,  # missing or wrong bearer token on a write
    "not_found": 404,
    "method_not_allowed": 405,
    "conflict": 409,  # e.g. a transient on a valve that has one pending
    "payload_too_large": 413,
    "unsupported_media_type": 415,  # a body that is not application/json
    "validation": 422,  # the request's shape or types (checked by the API)
    "invalid": 422,  # feasibility: a strategy the rig cannot run (checked by the controller)
    "internal": 500,
    "bad_gateway": 502,  # the controller or emulator answered something that breaks the wire contract
    "unavailable": 503,  # no controller / emulator reply in time
}
_STATUS_CODE = {400: "bad_request", 401: "unauthorized", 403: "unauthorized", 404: "not_found",
                405: "method_not_allowed", 409: "conflict", 413: "payload_too_large", 415: "unsupported_media_type",
                422: "validation",
                503: "unavailable"}


class ApiError(Exception):
    """An error with a code from CODE_STATUS, a message for people and optional violations."""

    def __init__(self, code: str, message: str, violations: Sequence[dict] = (), *,
                 headers: dict[str, str] | None = None) -> None:
        if code not in CODE_STATUS:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.violations = [dict(v) for v in violations]
        self.headers = headers

    @property
    def status_code(self) -> int:
        return CODE_STATUS[self.code]


def unauthorized(message: str) -> ApiError:
    return ApiError("unauthorized", message, headers={"WWW-Authenticate": "Bearer"})


def error_body(code: str, message: str, violations: Sequence[dict] = ()) -> dict:
    return {"error": {"code": code, "message": message, "violations": list(violations)}}


def error_response(error: ApiError) -> JSONResponse:
    return JSONResponse(error_body(error.code, error.message, error.violations), status_code=error.status_code,
                        headers=error.headers)


# ---------------------------------------------------------------------------------------- pydantic errors
# The tags of the two kinds a `strategy` field takes (api.schemas.StrategySpec: the input's type picks
# one); pydantic puts the tag in an error's location, the request has no such field: it is left out.
STRATEGY_TAGS = ("preset-name", "strategy-object")


def _field(loc: Sequence) -> str:
    """("body", "strategy", "valves", "intake_front", 0, "lift_mm") -> "strategy.valves.intake_front.0.lift_mm";
    ("body", "strategy", "strategy-object", "valves") -> "strategy.valves"."""
    parts = [str(p) for p in loc]
    if len(parts) > 1 and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    parts = [p for i, p in enumerate(parts) if not (p in STRATEGY_TAGS and i > 0 and parts[i - 1] == "strategy")]
    return ".".join(parts) or "body"


def _shown(value) -> str | None:
    """A short rendering of a scalar input, for the message; None for containers and missing values."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:g}" if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    return None


def validation_violations(errors: Sequence[dict]) -> list[dict]:
    """Each pydantic error -> {"field", "message"}; the message starts with the field and names the
    offending input when it is a scalar ("strategy.valves.intake_front.0.lift_mm: Input should be greater
    than 0 (got -1)"). A bad mapping key (an unknown valve) is reported on the key itself."""
    out = []
    for e in errors:
        loc = tuple(e.get("loc", ()))
        is_key = bool(loc) and loc[-1] == "[key]"
        field = _field(loc[:-1] if is_key else loc)
        message = "Field required" if e.get("type") == "missing" else str(e.get("msg", "invalid"))
        if e.get("type") == "value_error" and message.startswith("Value error, "):
            message = message[len("Value error, "):]
        shown = _shown(e.get("input"))
        if is_key:
            message = f"unknown key {shown}: {message}" if shown else message
        elif shown is not None:
            message = f"{message} (got {shown})"
        out.append({"field": field, "message": f"{field}: {message}"})
    return out


def _validation_response(exc: RequestValidationError) -> JSONResponse:
    errors = list(exc.errors())
    bad_json = [e for e in errors if e.get("type") == "json_invalid"]
    if bad_json:
        e = bad_json[0]
        reason = (e.get("ctx") or {}).get("error", "not valid JSON")
        pos = e.get("loc", ("body", "?"))[-1]
        return JSONResponse(error_body("bad_request", f"malformed JSON body: {reason} at position {pos}",
                                       [{"field": "body", "message": f"{reason} at position {pos}"}]),
                            status_code=400)
    violations = validation_violations(errors)
    first = violations[0]["message"] if violations else "invalid request"
    more = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
    return JSONResponse(error_body("validation", f"invalid request: {first}{more}", violations), status_code=422)


# ---------------------------------------------------------------------------------------- handlers
def install(app: FastAPI, write_denial: Callable[[Request], "ApiError | None"],
            body_denial: Callable[[Request], "ApiError | None"] = lambda request: None) -> None:
    """Register the handlers: the one place where errors become HTTP responses. write_denial(request):
    the error to answer a write that is not authorised with, None for any other request; body_denial(request):
    the error to answer a body that is not JSON with (415), None for any other."""

    async def on_api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc)

    async def on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        # A write is authorised before anything about its body is said (FastAPI parses JSON first).
        if (denied := write_denial(request)) is not None or (denied := body_denial(request)) is not None:
            return error_response(denied)
        return _validation_response(exc)

    async def on_http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODE.get(exc.status_code, "bad_request" if exc.status_code < 500 else "internal")
        if exc.status_code == 404:
            message = f"no such resource: {request.url.path}"
        elif exc.status_code == 405:
            message = f"method {request.method} not allowed on {request.url.path}"
        else:
            message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        return JSONResponse(error_body(code, message), status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    async def on_bad_reply(request: Request, exc: ResponseValidationError) -> JSONResponse:
        # What the controller or emulator answered does not fit the API's response model.
        log.warning("%s %s: reply does not match the response model: %s", request.method, request.url.path,
                    "; ".join(f"{_field(e.get('loc', ()))}: {e.get('msg')}" for e in exc.errors()[:3]))
        return JSONResponse(error_body("bad_gateway", "the controller's or emulator's reply does not match the "
                                                      "API's response model"), status_code=502)

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("internal error on %s %s: %s", request.method, request.url.path, type(exc).__name__,
                  exc_info=exc)
        return JSONResponse(error_body("internal", "internal error"), status_code=500)

    app.add_exception_handler(ApiError, on_api_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
    app.add_exception_handler(ResponseValidationError, on_bad_reply)
    app.add_exception_handler(Exception, on_unexpected)
