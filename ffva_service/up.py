"""`ffva up`: the whole loopback stack as child processes - emulator, controller, API.

It checks the ports first, starts the children, waits until each is ready (the emulator's and the
controller's status on zenoh, the API answering HTTP), prints where everything is, and then
supervises: Ctrl-C or SIGTERM stops all children cleanly; a child that dies stops the others and
makes `ffva up` exit 1 with the child's name and exit status. `--plant external` leaves the emulator
out, so the controller serves a real rig's I/O bridge on the same keys.
"""
from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field

from ffva_service import wire

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0


class UpError(RuntimeError):
    """The stack could not start (a port is taken, a child died or never became ready)."""


@dataclass
class Child:
    name: str
    argv: list[str]
    env: dict = field(default_factory=dict)
    proc: subprocess.Popen | None = None

    def start(self, quiet: bool) -> None:
        env = {**os.environ, **self.env}
        out = subprocess.DEVNULL if quiet else None
        # Each child in its own process group: Ctrl-C on the terminal reaches us, and we stop them in order.
        self.proc = subprocess.Popen(self.argv, env=env, stdout=out, stderr=None, start_new_session=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=STOP_TIMEOUT_S)
        return self.proc.returncode


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def check_ports(ports: dict[str, int], host: str = "127.0.0.1") -> None:
    taken = [f"{what} port {port}" for what, port in ports.items() if not port_free(port, host)]
    if taken:
        raise UpError(f"already in use on {host}: {', '.join(taken)} (another stack running? choose other ports "
                      "with --api-port / --zenoh-port-base)")


def _http_ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1.0) as r:
            return r.status == 200
    except OSError:
        return False


def _wait(what: str, ready, children: list[Child], timeout_s: float = READY_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in children:
            if c.proc is not None and not c.alive():
                raise UpError(f"{c.name} exited with status {c.proc.returncode} while starting")
        if ready():
            return
        time.sleep(0.1)
    raise UpError(f"{what} not ready after {timeout_s:g} s")


def build_children(args, token: str) -> list[Child]:
    py = [sys.executable, "-m", "ffva_service.cli"]
    zen = ["--rig", args.rig, "--zenoh-port-base", str(args.zenoh_port_base)]
    if args.zenoh_config:
        zen += ["--zenoh-config", args.zenoh_config]
    children = []
    if args.plant == "emulator":
        argv = py + ["emulator", "--mode", args.mode, "--rpm", str(args.rpm), "--quiet"] + zen
        if args.seed is not None:
            argv += ["--seed", str(args.seed)]
        children.append(Child("emulator", argv))
    argv = py + ["controller", "--data-dir", args.data_dir or os.path.join("data", args.rig), "--quiet"] + zen
    if args.strategy:
        argv += ["--strategy", args.strategy]
    children.append(Child("controller", argv))
    children.append(Child("api", py + ["api", "--host", "127.0.0.1", "--port", str(args.api_port), "--quiet"] + zen,
                          env={"FFVA_API_TOKEN": token}))
    return children


def run(args, say=print) -> int:
    """Start, wait for readiness, supervise. Returns the exit status. say(text, file=...) prints."""
    keys = wire.Keys(args.rig)
    ports = {"API": args.api_port}
    if not args.zenoh_config:
        ports.update({"zenoh controller": args.zenoh_port_base + 1, "zenoh api": args.zenoh_port_base + 2})
        if args.plant == "emulator":
            ports["zenoh emulator"] = args.zenoh_port_base
    check_ports(ports)
    token = os.environ.get("FFVA_API_TOKEN") or secrets.token_urlsafe(24)
    children = build_children(args, token)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    status_seen: set[str] = set()
    try:
        conf = wire.zenoh_config("tool", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        with wire.open_session(conf) as session:
            watchers = [session.declare_subscriber(keys.plant_status, lambda s: status_seen.add("emulator")),
                        session.declare_subscriber(keys.controller_status, lambda s: status_seen.add("controller"))]
            for c in children:
                say(f"starting {c.name}: {' '.join(c.argv[1:])}")
                c.start(args.quiet)
            if args.plant == "emulator":
                _wait("emulator", lambda: "emulator" in status_seen, children)
                say("emulator ready")
            _wait("controller", lambda: "controller" in status_seen, children)
            say("controller ready")
            base = f"http://127.0.0.1:{args.api_port}"
            _wait("api", lambda: _http_ready(base + "/api/v1/presets"), children)
            say("api ready")
            say("")
            say(f"REST API   {base}/api/v1   (docs: {base}/docs)")
            say(f"dashboard  {base}/")
            say(f"API token  {token if not os.environ.get('FFVA_API_TOKEN') else '(from FFVA_API_TOKEN)'}")
            say(f"zenoh      samples {keys.sample}, commands {keys.command}, cycle summaries {keys.controller_summary},")
            say(f"           traces {keys.controller_trace_root}/<valve>, status {keys.controller_status}, "
                f"{keys.plant_status}")
            say(f"plant      {'emulator, ' + args.mode if args.plant == 'emulator' else 'external (a rig I/O bridge on the same keys)'}")
            say("Ctrl-C stops everything.")
            while not stop.is_set():
                for c in children:
                    if not c.alive():
                        raise UpError(f"{c.name} exited with status {c.proc.returncode}")
                stop.wait(0.2)
            for w in watchers:
                w.undeclare()
        return 0
    except UpError as exc:
        say(f"ffva up: {exc}", file=sys.stderr)
        return 1
    finally:
        for c in reversed(children):  # the API first, the plant last: its watchdog seats the valves
            code = c.stop()
            if code is not None:
                say(f"stopped {c.name} ({code})")
        for s, h in previous.items():
            signal.signal(s, h)
