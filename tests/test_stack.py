"""The whole stack as `ffva up` starts it: real processes, real zenoh, a real uvicorn server, all on
127.0.0.1. REST sets strategies and transients; a zenoh subscriber watches the cycle summaries."""
import os
import queue
import signal
import socket
import subprocess
import sys
import time

import pytest

from api.rest_client import RigClient
from ffva_service import wire
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.processes import free_port

TOKEN = "stack-test-token"
pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def stack(port_base, rig, tmp_path):
    """Start `ffva up` and wait for its readiness line; stop it with SIGTERM at teardown."""
    api_port = free_port()
    env = {**os.environ, "FFVA_API_TOKEN": TOKEN}
    out = open(tmp_path / "up.out", "w")
    proc = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "up", "--rig", rig, "--zenoh-port-base",
                             str(port_base), "--api-port", str(api_port), "--data-dir", str(tmp_path / "data"),
                             "--seed", "1"], stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    deadline = time.monotonic() + 120
    text = ""
    while time.monotonic() < deadline:
        text = (tmp_path / "up.out").read_text()
        if "Ctrl-C stops everything." in text or proc.poll() is not None:
            break
        time.sleep(0.2)
    assert "Ctrl-C stops everything." in text, text
    yield {"proc": proc, "api": f"http://127.0.0.1:{api_port}/api/v1", "keys": wire.Keys(rig), "log": tmp_path / "up.out",
           "api_port": api_port}
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    out.close()


def summaries(session, keys) -> "queue.Queue[dict]":
    q: queue.Queue = queue.Queue()
    session.declare_subscriber(keys.controller_summary,
                               lambda s: q.put(wire.decode_controller_message(s.payload.to_bytes())))
    return q


def wait_for_cycle(q, cycle: int, timeout_s: float = 60.0) -> dict[int, dict]:
    """Collect summaries until `cycle` has been seen; returns them by cycle."""
    seen = {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            s = q.get(timeout=1.0)
        except queue.Empty:
            continue
        seen[s["cycle"]] = s
        if s["cycle"] >= cycle:
            return seen
    raise AssertionError(f"cycle {cycle} not reached; last {max(seen) if seen else None}")


def test_strategy_lift_step_and_mode_switch_over_rest(stack, open_session):
    keys = stack["keys"]
    q = summaries(open_session("tool"), keys)
    with RigClient(stack["api"].removesuffix("/api/v1"), token=TOKEN) as rig:
        start = rig.set_strategy("hcci-recompression").cycle
        seen = wait_for_cycle(q, start + 6)
        for c in range(start + 5, start + 7):  # converged: the steady bound
            assert worst(seen[c]) <= 0.05, (c, seen[c])
            assert seen[c]["strategy"] == "hcci-recompression"

        exhaust = ["exhaust_front", "exhaust_rear"]
        step = rig.request_transient("lift", valves=exhaust, value=3.0, ramp_cycles=0).cycles[0]
        seen = wait_for_cycle(q, step + 3)
        assert worst(seen[step - 1], "peak_lift_mm", exhaust) > 3.8  # 4 mm before the step
        assert worst(seen[step], "peak_lift_mm", exhaust) < 3.2  # 3 mm from the stated cycle on
        assert worst(seen[step]) <= 0.6 and worst(seen[step + 2]) <= 0.05

        switch = rig.request_transient("mode", valves=exhaust + ["intake_front", "intake_rear"], strategy="si-eivc",
                                       ramp_cycles=0).cycles[0]
        seen = wait_for_cycle(q, switch + 3)
        assert seen[switch]["strategy"] == "si-eivc" and seen[switch - 1]["strategy"] != "si-eivc"
        assert worst(seen[switch], "peak_lift_mm", exhaust) > 7.5  # the eivc exhaust is 8 mm
        assert worst(seen[switch + 3]) <= 0.3

        assert rig.rig().strategy.name == "si-eivc"


def test_sigterm_stops_every_child(stack):
    proc = stack["proc"]
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    assert len(children) == 3
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    for pid in children:
        assert not os.path.exists(f"/proc/{pid}") or "zombie" in open(f"/proc/{pid}/status").read().lower()
    text = stack["log"].read_text()
    assert all(f"stopped {name}" in text for name in ("api", "controller", "emulator"))


def test_a_dying_child_stops_the_stack(stack):
    proc = stack["proc"]
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    api_child = [pid for pid in children if " api " in open(f"/proc/{pid}/cmdline").read().replace("\0", " ")]
    os.kill(int(api_child[0]), signal.SIGKILL)
    assert proc.wait(timeout=60) == 1
    assert "api exited with status -9" in stack["log"].read_text()


def test_a_taken_port_is_refused_clearly(port_base, rig, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        taken = s.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.cli", "up", "--rig", rig, "--zenoh-port-base",
                               str(port_base), "--api-port", str(taken), "--data-dir", str(tmp_path)],
                              capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert f"already in use on 127.0.0.1: API port {taken}" in proc.stderr


def test_external_plant_leaves_the_emulator_out(port_base, rig, tmp_path, start_emulator, open_session):
    """--plant external: no emulator child; a plant started on its own (here the emulator standing in
    for a rig's I/O bridge) on the same keys is served."""
    api_port = free_port()
    log = tmp_path / "up.out"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "up", "--plant", "external", "--rig", rig,
                                 "--zenoh-port-base", str(port_base), "--api-port", str(api_port), "--data-dir",
                                 str(tmp_path / "data")], stdout=out, stderr=subprocess.STDOUT,
                                env={**os.environ, "FFVA_API_TOKEN": TOKEN}, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while "Ctrl-C stops everything." not in log.read_text() and time.monotonic() < deadline:
            assert proc.poll() is None, log.read_text()
            time.sleep(0.2)
        text = log.read_text()
        assert "starting emulator" not in text and "external" in text
        children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
        assert len(children) == 2
        q = summaries(open_session("tool"), wire.Keys(rig))
        start_emulator("--mode", "lockstep", "--quiet")
        seen = wait_for_cycle(q, 3)
        assert worst(seen[max(seen)]) < 0.5
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
