"""The API's settings: where it listens, which rig it serves, how it reaches zenoh, its write token.

Built once at start (`ffva api` from its options and the environment) and handed to create_app; the
app shares them through a dependency (api.deps.get_settings). The token never appears in a repr.
"""
from __future__ import annotations

import dataclasses
import ipaddress
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from ffva_service import wire

TOKEN_ENV = "FFVA_API_TOKEN"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
MIN_TOKEN_CHARS = 16


@dataclass(frozen=True)
class Settings:
    host: str = DEFAULT_HOST  # loopback unless told otherwise
    port: int = DEFAULT_PORT
    rig: str = wire.DEFAULT_RIG
    zenoh_port_base: int = wire.DEFAULT_PORT_BASE
    zenoh_config: str | None = None  # a zenoh JSON5 file; replaces the loopback peer defaults
    token: str = field(default="", repr=False)  # bearer token for writes; never logged
    token_generated: bool = False  # True when no FFVA_API_TOKEN was set (the CLI prints it once)
    rpc_timeout_s: float = 2.5  # no reply within this -> "unavailable" (503); the controller's own limit is 2 s
    rpc_workers: int = 4  # threads blocking in zenoh queries (the event loop never does)
    history_size: int = 256  # cycle summaries kept for SSE replay (Last-Event-ID)
    sse_queue_size: int = 64  # per listener; a slow listener loses its oldest events, never blocks others
    max_sse_listeners: int = 16
    sse_keepalive_s: float = 15.0
    trace_cycles: int = 8  # whole cycles of per-tick traces kept for GET /traces
    trace_idle_s: float = 30.0  # the trace subscription ends this long after the last GET /traces
    trace_first_wait_s: float = 2.0  # a read this soon after subscribing waits for the first whole cycle
    max_body_bytes: int = wire.MAX_PAYLOAD_BYTES
    data_dir: str | None = None  # the rig's data directory (default data/<rig>); recordings go to <it>/recordings
    recordings_quota_bytes: int = 20_000_000_000  # the .mf4 files the recordings directory may hold

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            if self.host != "localhost":
                raise ValueError(f"host must be an IP address or localhost, got {self.host!r}") from None
        if type(self.port) is not int or not 0 <= self.port <= 65535:
            raise ValueError(f"port must be an integer in 0..65535, got {self.port!r}")
        wire.Keys(self.rig)  # raises ValueError on a bad rig name
        if type(self.zenoh_port_base) is not int or not 1 <= self.zenoh_port_base <= 65533:
            raise ValueError(f"zenoh port base must be an integer in 1..65533, got {self.zenoh_port_base!r}")
        if not isinstance(self.token, str) or len(self.token) < MIN_TOKEN_CHARS:
            raise ValueError(f"the API token must be at least {MIN_TOKEN_CHARS} characters")
        if not self.rpc_timeout_s > 0:
            raise ValueError(f"rpc_timeout_s must be positive, got {self.rpc_timeout_s!r}")
        if not self.trace_idle_s > 0:
            raise ValueError(f"trace_idle_s must be positive, got {self.trace_idle_s!r}")
        if not 0 <= self.trace_first_wait_s <= 30:
            raise ValueError(f"trace_first_wait_s must be in 0..30 s, got {self.trace_first_wait_s!r}")
        for name in ("rpc_workers", "history_size", "sse_queue_size", "max_sse_listeners", "max_body_bytes",
                     "trace_cycles", "recordings_quota_bytes"):
            value = getattr(self, name)
            if type(value) is not int or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")

    @property
    def recordings_dir(self) -> Path:
        return Path(self.data_dir if self.data_dir is not None else Path("data") / self.rig) / "recordings"

    @property
    def keys(self) -> wire.Keys:
        return wire.Keys(self.rig)

    @property
    def base_url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    def replace(self, **changes) -> "Settings":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_env(cls, environ=None, **values) -> "Settings":
        """Settings from keyword values; the token from FFVA_API_TOKEN, else a fresh random one."""
        environ = os.environ if environ is None else environ
        token = environ.get(TOKEN_ENV) or ""
        generated = not token
        if generated:
            token = secrets.token_urlsafe(32)
        elif len(token) < MIN_TOKEN_CHARS:
            raise ValueError(f"{TOKEN_ENV} must be at least {MIN_TOKEN_CHARS} characters")
        return cls(token=token, token_generated=generated, **values)
