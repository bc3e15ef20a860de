"""The error responses each route documents in OpenAPI, all in the one error shape (ErrorResponse), each
with what it means there. errors(...) picks them; READ, READ_PARAMS and WRITE_BODY are the usual sets."""
from api.schemas import ErrorResponse
from ffva_service import wire

MEANING = {
    400: "bad_request: a malformed JSON body, or a request the controller cannot take (a cycle that has started)",
    401: "unauthorized: no bearer token, or a wrong one",
    404: "not_found: nothing by that name or number",
    409: "conflict: the state forbids it now (a valve with a transient pending, a transient that has started)",
    413: f"payload_too_large: a body over {wire.MAX_PAYLOAD_BYTES} bytes (chunked or not)",
    415: "unsupported_media_type: a body that is not application/json (the message names the type sent)",
    422: "validation: the request's shape or types, one violation a field; or invalid: what the rig (or the"
         " emulator) cannot take, one violation a limit",
    502: "bad_gateway: the controller's or emulator's reply breaks the contract",
    503: "unavailable: no controller (or emulator) reply in time",
}


def errors(*statuses: int, **meaning: str) -> dict:
    """{status: {"model": ErrorResponse, "description"}} for the statuses given; meaning={"e409": text}
    says what a status means on this route instead of the general MEANING."""
    return {s: {"model": ErrorResponse, "description": meaning.get(f"e{s}", MEANING[s])} for s in statuses}


READ = errors(502, 503)  # a read of the controller or the emulator without parameters
READ_PARAMS = errors(422, 502, 503)  # with query or path parameters
WRITE_BODY = errors(400, 401, 413, 415, 422, 502, 503)  # a write with a JSON body
