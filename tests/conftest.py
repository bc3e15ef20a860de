"""Shared fixtures: free loopback ports, a unique rig, emulator subprocesses, zenoh test sessions; and
the helpers of the tests over real processes: a Watcher of the controller's publications, RPC calls,
the worst tracking error of a cycle summary (tools.cycle_figures), garbage RPC payloads; the
listening sockets of processes. And the hang guard: a test blocked past its timeout ends the run."""
from __future__ import annotations

import faulthandler
import os
import random
import sys
import threading
import time
import uuid
from pathlib import Path

import msgpack
import pytest

from ffva_service import wire
from ffva_service.tools.cycle_figures import worst
from ffva_service.tools.processes import ChildProcess, Supervisor, ffva_command, free_port, free_port_base, project_env
from ffva_service.tools.up import listening_sockets, process_tree

REPO_ROOT = Path(__file__).resolve().parents[1]

# A hang the per-test timeout cannot break ends the run rather than the CI's time: pytest-timeout's alarm
# is handled by the main thread between bytecodes, so a native call that blocks there (a zenoh wait) never
# lets it through. faulthandler's own thread does: HANG_GRACE_S after a test's timeout it writes every
# thread's stack to stderr and exits 1. (pytest's own faulthandler_timeout is one value for every test;
# this guard follows each test's timeout, so a short test that hangs ends the run minutes sooner.)
HANG_GRACE_S = 120.0
_hang_report_fd = pytest.StashKey[int]()


def pytest_configure(config):
    config.stash[_hang_report_fd] = os.dup(sys.stderr.fileno())  # the run's stderr, not a test's captured one


def pytest_unconfigure(config):
    os.close(config.stash[_hang_report_fd])


def timeout_s_of(item) -> float:
    """The pytest-timeout limit of a test, as pytest-timeout takes it: its closest timeout mark, else the
    command line's --timeout, else the ini's."""
    marker = item.get_closest_marker("timeout")
    if marker is not None:
        return float(marker.kwargs.get("timeout", marker.args[0] if marker.args else 0.0))
    option = item.config.getoption("timeout", None)
    if option is not None:
        return float(option)
    return float(item.config.getini("timeout") or 0.0)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    timeout_s = timeout_s_of(item)
    if timeout_s <= 0:  # no timeout, no guard
        return (yield)
    faulthandler.dump_traceback_later(timeout_s + HANG_GRACE_S, exit=True, file=item.config.stash[_hang_report_fd])
    try:
        return (yield)
    finally:
        faulthandler.cancel_dump_traceback_later()


@pytest.fixture
def port_base() -> int:
    """A base port with base, base+1 and base+2 free on 127.0.0.1."""
    return free_port_base()


@pytest.fixture
def api_port(port_base) -> int:
    """A free TCP port on 127.0.0.1 for an HTTP server, none of port_base..port_base+2."""
    for _ in range(100):
        port = free_port()
        if not port_base <= port <= port_base + 2:
            return port
    pytest.fail("no free port on 127.0.0.1")


@pytest.fixture
def rig() -> str:
    return "t" + uuid.uuid4().hex[:12]


@pytest.fixture
def keys(rig) -> wire.Keys:
    return wire.Keys(rig)


@pytest.fixture
def start_ffva(port_base, rig, tmp_path):
    """start_ffva(command, *options) -> ChildProcess (a Popen) of `python -m ffva_service.tools.cli
    <command>` on this test's rig and ports. stdout/stderr go to files: proc.output() -> (stdout,
    stderr) so far. Every process is stopped at teardown (SIGTERM, then SIGKILL after 10 s)."""
    children = Supervisor(log_dir=tmp_path, cwd=REPO_ROOT)

    def start(command: str, *options: str) -> ChildProcess:  # the environment as it is now (tests set variables)
        return children.start(ffva_command(command, "--rig", rig, "--zenoh-port-base", str(port_base), *options,
                                           env=project_env()))

    yield start
    children.stop_all()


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


# ---------------------------------------------------------------------------------------- helpers
class Watcher:
    """The controller's publications (and optionally the plant samples) as a test session sees them."""

    def __init__(self, session, keys: wire.Keys):
        self.session, self.keys = session, keys
        self.cond = threading.Condition()
        self.summaries: list[dict] = []
        self.statuses: list[tuple[float, dict]] = []
        self.traces: list[dict] = []
        self.samples = []
        session.declare_subscriber(keys.controller_summary, self._on(self.summaries, wire.decode_controller_message))
        session.declare_subscriber(keys.controller_status, self._on(self.statuses, lambda p: (
            time.monotonic(), wire.decode_controller_message(p))))
        session.declare_subscriber(keys.controller_trace_root + "/*", self._on(self.traces, wire.decode_trace))

    def _on(self, into: list, decode):
        def callback(zsample):
            item = decode(zsample.payload.to_bytes())
            with self.cond:
                into.append(item)
                self.cond.notify_all()
        return callback

    def watch_samples(self) -> None:
        self.session.declare_subscriber(self.keys.sample, self._on(self.samples, wire.decode_sample))

    def wait_for(self, predicate, timeout_s: float, what: str):
        with self.cond:
            value = self.cond.wait_for(lambda: predicate(self), timeout=timeout_s)
        assert value, f"timed out after {timeout_s} s waiting for {what}"
        return value

    def linked(self, timeout_s: float = 60.0) -> dict:
        """The first status: the controller is up and its publications reach this session (start the
        emulator after this, or the first summaries may go out before the session has linked up)."""
        return self.wait_for(lambda w: w.statuses and w.statuses[0][1], timeout_s, "the controller's first status")

    def summaries_after(self, cycle: int) -> list[dict]:
        with self.cond:
            return [s for s in self.summaries if s["cycle"] > cycle]

    def last_cycle(self) -> int:
        with self.cond:
            return self.summaries[-1]["cycle"] if self.summaries else 0


def rpc(session, keys: wire.Keys, payload: bytes, timeout_s: float = 10.0) -> dict:
    replies = list(session.get(keys.controller_rpc, payload=payload, timeout=timeout_s))
    assert len(replies) == 1, replies
    assert replies[0].ok is not None, replies[0].err
    return wire.decode_rpc_reply(replies[0].ok.payload.to_bytes())


def call(session, keys, op: str, **args) -> dict:
    return rpc(session, keys, wire.encode_rpc_request(op, **args))


def assert_running(*procs) -> None:
    for proc in procs:
        if proc.poll() is not None:
            out, err = proc.output()
            raise AssertionError(f"exited with {proc.returncode}\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}")


def worst_mm(summary: dict, valves=None, digits: int = 4) -> float | None:
    """A cycle's worst |error| rounded for a message, None when a valve did not track (not valid)."""
    error = worst(summary, valves=valves)
    return None if error is None else round(error, digits)


def below(summary: dict, bound_mm: float) -> bool:
    """Every valve of a cycle tracked (its figures valid) with its max |error| under bound_mm."""
    error = worst(summary)
    return error is not None and error < bound_mm


def learned(watcher: Watcher, after_cycle: int, bound_mm: float, timeout_s: float, what: str) -> dict:
    return watcher.wait_for(lambda w: next((s for s in w.summaries if s["cycle"] > after_cycle and below(s, bound_mm)),
                                           None), timeout_s, what)


def rpc_fuzz_payloads(rng: random.Random, n: int) -> list[bytes]:
    """Garbage of every kind: none of it is a valid request."""
    def junk(depth=0):
        kind = rng.randrange(7 if depth < 3 else 5)
        return [lambda: rng.randint(-2**40, 2**40), lambda: rng.random() * 1e6, lambda: rng.choice([None, True, False]),
                lambda: "".join(rng.choice("abz_01 ") for _ in range(rng.randrange(12))),
                lambda: rng.randbytes(rng.randrange(8)),
                lambda: [junk(depth + 1) for _ in range(rng.randrange(4))],
                lambda: {f"k{rng.randrange(5)}": junk(depth + 1) for _ in range(rng.randrange(4))}][kind]()

    out = []
    for i in range(n):
        case = i % 6
        if case == 0:
            out.append(rng.randbytes(rng.randrange(64)))
        elif case == 1:
            out.append(msgpack.packb(junk(), use_bin_type=True))
        elif case == 2:  # a known op with a field no op takes
            out.append(msgpack.packb({"v": 1, "op": rng.choice(wire.CONTROLLER_OPS), f"bogus{rng.randrange(9)}": junk()},
                                     use_bin_type=True))
        elif case == 3:  # wrong version or unknown op
            out.append(msgpack.packb({"v": rng.choice([0, 2, "1", None]), "op": "get_state"}, use_bin_type=True)
                       if rng.random() < 0.5 else msgpack.packb({"v": 1, "op": junk()}, use_bin_type=True))
        elif case == 4:  # right op, wrong types
            op = rng.choice(["set_strategy", "transient", "history"])
            args = {"set_strategy": {"strategy": rng.choice([7, [], {"valves": junk()}, "no-such-preset"])},
                    "transient": {"kind": rng.choice(["lift", "phase", "mode", 3]), "valves": junk(), "value": "x"},
                    "history": {"last": rng.choice([0, -3, "10", 1.5, None, []])}}[op]
            out.append(msgpack.packb({"v": 1, "op": op, **args}, use_bin_type=True))
        else:  # a valid request cut short
            whole = wire.encode_rpc_request("transient", kind="lift", valves=["exhaust_front", "exhaust_rear"], value=3.0,
                                            ramp_cycles=0)
            out.append(whole[:rng.randrange(1, len(whole))])
    return out


# ---------------------------------------------------------------------------------------- sockets
# The /proc readers are the product's: ffva up names the holder of a busy port with them.
@pytest.fixture(name="listening_sockets")
def listening_sockets_fixture():
    """listening_sockets(pids) -> [ListeningSocket(pid, protocol, address, port)]: what those processes listen on."""
    if not os.path.exists("/proc/self/net/tcp"):
        pytest.skip("needs Linux /proc")
    return listening_sockets


@pytest.fixture(name="process_tree")
def process_tree_fixture():
    """process_tree(pid) -> [pid, and the pids of all its living descendants]."""
    return process_tree
