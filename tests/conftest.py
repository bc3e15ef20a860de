"""Shared fixtures: free loopback ports, a unique rig, emulator subprocesses, zenoh test sessions."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from ffva_service import wire

REPO_ROOT = Path(__file__).resolve().parents[1]


def _port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture
def port_base() -> int:
    """A base port with base, base+1 and base+2 free on 127.0.0.1 (found by binding port 0)."""
    for _ in range(100):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            base = s.getsockname()[1]
        if base + 2 <= 65535 and all(_port_is_free(base + i) for i in range(3)):
            return base
    pytest.fail("no three consecutive free ports on 127.0.0.1")


@pytest.fixture
def rig() -> str:
    return "t" + uuid.uuid4().hex[:12]


@pytest.fixture
def keys(rig) -> wire.Keys:
    return wire.Keys(rig)


@pytest.fixture
def start_ffva(port_base, rig, tmp_path):
    """start_ffva(command, *options) -> Popen of `python -m ffva_service.cli <command>` on this test's
    rig and ports. stdout/stderr go to files: proc.output() -> (stdout, stderr) so far. Every process
    is stopped at teardown (SIGTERM, then SIGKILL after 10 s)."""
    procs: list[subprocess.Popen] = []

    def start(command: str, *options: str) -> subprocess.Popen:
        n = len(procs)
        out_path, err_path = tmp_path / f"{command}{n}.out", tmp_path / f"{command}{n}.err"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
        cmd = [sys.executable, "-m", "ffva_service.cli", command, "--rig", rig,
               "--zenoh-port-base", str(port_base), *options]
        with open(out_path, "w") as out, open(err_path, "w") as err:
            proc = subprocess.Popen(cmd, cwd=REPO_ROOT, env=env, stdout=out, stderr=err)
        proc.output = lambda: (out_path.read_text(), err_path.read_text())
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def start_emulator(start_ffva):
    """start_emulator(*options) -> Popen of `ffva emulator` on this test's rig and ports."""
    return lambda *options: start_ffva("emulator", *options)


@pytest.fixture
def start_controller(start_ffva):
    """start_controller(data_dir, *options) -> Popen of `ffva controller` on this test's rig and ports."""
    return lambda data_dir, *options: start_ffva("controller", "--data-dir", str(data_dir), *options)


@pytest.fixture
def open_session(port_base):
    """open_session(role) -> a zenoh session on this test's ports, closed at teardown."""
    sessions = []

    def open_(role: str):
        session = wire.open_session(wire.zenoh_config(role, port_base=port_base))
        sessions.append(session)
        return session

    yield open_
    for session in sessions:
        session.close()


@pytest.fixture(scope="session")
def rig_params():
    """The built-in emulated rig: four actuators with the default seeded build tolerances."""
    from plant_emulator.params import PlantParams

    return PlantParams.built()


@pytest.fixture(scope="session")
def rig_models(rig_params):
    """The design models of rig_params, the ones the controller runs on by default."""
    from plant_emulator.linear_model import design_models

    return design_models(rig_params)
