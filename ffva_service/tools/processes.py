"""Child processes of the tools and the tests: `ffva up`'s stack, the bench's and the soak's processes,
the tests' `ffva` commands.

A Command says what to run; a Supervisor starts Commands, each as a ChildProcess (a Popen with the
command's name and, when the supervisor has a log directory, its stdout and stderr in files there),
and stops them all: SIGTERM, then SIGKILL for one still running STOP_TIMEOUT_S later.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

STOP_TIMEOUT_S = 10.0
REPO_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Command:
    name: str
    argv: list[str]
    env: dict = field(default_factory=dict)  # added to the supervisor's environment


def ffva_command(command: str, *options: str, name: str | None = None, env: dict | None = None) -> Command:
    """`python -m ffva_service.tools.cli <command> <options>` with this interpreter."""
    return Command(name or command, [sys.executable, "-m", "ffva_service.tools.cli", command, *options], env or {})


def project_env(base: dict | None = None) -> dict:
    """base (default: this process's environment) with the project importable (PYTHONPATH)."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


class ChildProcess(subprocess.Popen):
    """A started Command: a Popen with its name and its output files (None when not in files)."""

    def __init__(self, command: Command, argv: list[str], *, out_path: Path | None, err_path: Path | None, **popen) -> None:
        self.name = command.name
        self.command = command
        self.out_path, self.err_path = out_path, err_path
        if out_path is None:
            super().__init__(argv, **popen)
            return
        with open(out_path, "w") as out, open(err_path, "w") as err:
            super().__init__(argv, stdout=out, stderr=err, **popen)

    def alive(self) -> bool:
        return self.poll() is None

    def output(self) -> tuple[str, str]:
        """(stdout, stderr) written so far; for a child whose output is in files."""
        return self.out_path.read_text(), self.err_path.read_text()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGTERM, and SIGKILL if it is still running timeout_s later; its exit status."""
        if self.poll() is None:
            self.terminate()
            try:
                self.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
                self.wait(timeout=timeout_s)
        return self.returncode


class Supervisor:
    """The children started so far, in order. log_dir: each child's stdout and stderr in files
    <log_dir>/<name><n>.out and .err (n: how many were started before it), else inherited; env: the
    environment the commands' own env is added to (default: this process's); cwd: where they run."""

    def __init__(self, *, log_dir: Path | None = None, env: dict | None = None, cwd: Path | None = None) -> None:
        self.log_dir, self.env, self.cwd = log_dir, env, cwd
        self.children: list[ChildProcess] = []

    def start(self, command: Command, *, launcher: list[str] = (), **popen) -> ChildProcess:
        """Start command (behind launcher, a program that runs the argv it is given); popen: more of
        Popen's options (stdin, stdout when not in files, start_new_session, ...)."""
        n = len(self.children)
        out_path = err_path = None
        if self.log_dir is not None:
            out_path, err_path = (Path(self.log_dir) / f"{command.name}{n}.{ext}" for ext in ("out", "err"))
        env = {**(os.environ if self.env is None else self.env), **command.env}
        child = ChildProcess(command, [*launcher, *command.argv], out_path=out_path, err_path=err_path, env=env,
                             cwd=self.cwd, **popen)
        self.children.append(child)
        return child

    def stop_all(self, *, last_first: bool = False) -> list[tuple[ChildProcess, int]]:
        """Stop every child, in the order started (or the last started first); (child, exit status) each."""
        order = reversed(self.children) if last_first else self.children
        return [(child, child.stop()) for child in order]


# ------------------------------------------------------------------------------------ ports
def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a listener could bind host:port now. With SO_REUSEADDR, as the children's listeners
    (uvicorn's, zenoh's) set it: the connections of a stack just stopped, left in TIME_WAIT for a
    minute, do not count (Linux skips a TIME_WAIT socket when both set it); a socket listening on the
    port, or bound to it without SO_REUSEADDR, does."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A port free on 127.0.0.1 now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_base() -> int:
    """A base port with base, base+1 and base+2 free on 127.0.0.1 (the three zenoh ports of a stack)."""
    for _ in range(100):
        base = free_port()
        if base + 2 <= 65535 and all(port_free(base + i) for i in (1, 2)):
            return base
    raise RuntimeError("no three consecutive free ports on 127.0.0.1")
