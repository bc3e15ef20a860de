"""Serving the app: the listening socket and the uvicorn server `ffva api` runs it on."""
from __future__ import annotations

import contextlib
import signal
import socket

import uvicorn
from fastapi import FastAPI


def listen_socket(host: str, port: int) -> socket.socket:
    """The bound, listening HTTP socket (bound before anything starts, so a busy port is one clear error)."""
    host = "127.0.0.1" if host == "localhost" else host
    # proto IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY on accepted connections only when the proto
    # says TCP, and without it every keep-alive request after the first waited ~40 ms (Nagle against
    # the client's delayed ACK)
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT only; a live listener still conflicts
        sock.bind((host, port))
        sock.listen(128)
        sock.set_inheritable(True)
    except OSError:
        sock.close()
        raise
    return sock


class ApiServer(uvicorn.Server):
    """uvicorn's server for the app: SIGINT/SIGTERM stop it cleanly (exit 0, as the other commands do),
    and a stop first ends the open event streams, so that shutdown does not wait on them."""

    def __init__(self, app: FastAPI, *, quiet: bool = False) -> None:
        super().__init__(uvicorn.Config(app, lifespan="on", log_level="warning" if quiet else "info",
                                        access_log=not quiet, server_header=False, proxy_headers=False,
                                        timeout_graceful_shutdown=3))
        self.hub = app.state.hub

    def handle_exit(self, sig, frame) -> None:
        self.hub.close_threadsafe()
        super().handle_exit(sig, frame)

    @contextlib.contextmanager
    def capture_signals(self):  # no re-raise of the signal after the stop, unlike uvicorn's own
        previous = {signum: signal.signal(signum, self.handle_exit) for signum in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
