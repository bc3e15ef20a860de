"""The error responses each kind of route documents in OpenAPI (all in the one error shape)."""
from api.schemas import ErrorResponse

_E = {"model": ErrorResponse}
READ = {502: _E, 503: _E}
WRITE = {400: _E, 401: _E, 409: _E, 422: _E, 502: _E, 503: _E}
