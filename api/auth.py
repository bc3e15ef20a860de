"""Bearer-token authorisation of writes.

Reads are open; every PUT / PATCH / POST needs `Authorization: Bearer <token>` with the token from
FFVA_API_TOKEN (or the one generated at start). The comparison is constant-time (hmac.compare_digest);
the token is never logged, echoed in an error, or put in a query string.
"""
from __future__ import annotations

import hmac

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.errors import ApiError, unauthorized

WRITE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})

# auto_error=False: a missing header is ours to answer (401 in the stable error shape, not FastAPI's 403).
bearer_scheme = HTTPBearer(auto_error=False, description="The API token (FFVA_API_TOKEN) for writes.")


def _token_ok(presented: str, expected: str) -> bool:
    return hmac.compare_digest(presented.encode("utf-8", "surrogatepass"), expected.encode("utf-8"))


def authorization_error(request: Request) -> ApiError | None:
    """None when the request carries the right bearer token, else the 401 to answer."""
    header = request.headers.get("authorization")
    if not header:
        return unauthorized("this request needs an Authorization: Bearer <token> header")
    scheme, _, credentials = header.partition(" ")
    if scheme.lower() != "bearer" or not credentials.strip():
        return unauthorized("the Authorization header must be: Bearer <token>")
    if not _token_ok(credentials.strip(), request.app.state.settings.token):
        return unauthorized("invalid token")
    return None


def write_denial(request: Request) -> ApiError | None:
    """The 401 to answer a write without the right bearer token with; None for reads and authorised writes."""
    return authorization_error(request) if request.method in WRITE_METHODS else None


async def require_token(request: Request,
                        _credentials: HTTPAuthorizationCredentials | None = Depends(bearer_scheme)) -> None:
    """Router dependency for writes (the bearer_scheme parameter puts the scheme in the OpenAPI document)."""
    error = authorization_error(request)
    if error is not None:
        raise error
