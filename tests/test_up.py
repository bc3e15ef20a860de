"""`ffva up` as a process: it starts again at once after a stop (the sockets of the last run in
TIME_WAIT do not count as a busy port), refuses a port really in use with one line naming the port
and the process holding it. Real processes and sockets, 127.0.0.1 only."""
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from ffva_service import up

pytestmark = pytest.mark.timeout(400)

READY_LINE = "Ctrl-C stops everything."
READY_TIMEOUT_S = 150.0  # three children importing numpy, zenoh, uvicorn on a loaded 2-core machine
TIME_WAIT = "06"


def wait_ready(proc, timeout_s: float = READY_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        out, err = proc.output()
        if READY_LINE in out:
            return
        assert proc.poll() is None, f"ffva up exited with {proc.returncode}\nstdout:\n{out}\nstderr:\n{err}"
        time.sleep(0.2)
    out, err = proc.output()
    raise AssertionError(f"ffva up not ready after {timeout_s:g} s\nstdout:\n{out}\nstderr:\n{err}")


def time_wait_ports() -> set[int]:
    return {port for table in ("net/tcp", "net/tcp6") for _, port, _, state, _ in up.proc_net_sockets(table)
            if state == TIME_WAIT}


def stack_ports(port_base: int, api_port: int) -> set[int]:
    return {port_base, port_base + 1, port_base + 2, api_port}


def test_the_port_check_ignores_time_wait_but_not_a_listener():
    """A connection the server closed first leaves its port in TIME_WAIT: a plain bind fails there,
    the check (SO_REUSEADDR) finds the port free; while something listens it is not. The server sets
    SO_REUSEADDR, as the children's listeners (uvicorn's, zenoh's) do: Linux ignores a TIME_WAIT
    socket in a bind only if both sockets set it."""
    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        assert not up.port_free(port)
        with socket.create_connection(("127.0.0.1", port), timeout=5) as client:
            conn, _ = server.accept()
            conn.close()  # the server side closes first: its end goes to TIME_WAIT
            client.recv(1)
    assert port in time_wait_ports()
    with socket.socket() as plain, pytest.raises(OSError):
        plain.bind(("127.0.0.1", port))
    assert up.port_free(port)


def test_up_starts_again_at_once_after_a_stop(start_ffva, port_base, api_port, tmp_path):
    options = ("up", "--api-port", str(api_port), "--data-dir", str(tmp_path / "data"), "--seed", "1")
    first = start_ffva(*options)
    wait_ready(first)
    first.send_signal(signal.SIGINT)
    assert first.wait(timeout=60) == 0, first.output()
    stopped = time.monotonic()
    lingering = time_wait_ports() & stack_ports(port_base, api_port)
    second = start_ffva(*options)
    assert time.monotonic() - stopped < 1.0
    assert lingering, "no socket of the first run in TIME_WAIT: this test would not test the restart"
    wait_ready(second)
    second.send_signal(signal.SIGTERM)
    assert second.wait(timeout=60) == 0, second.output()
    assert "Traceback" not in second.output()[1]


def test_a_port_in_use_is_one_line_naming_its_holder(start_ffva, port_base, api_port, tmp_path):
    """The zenoh controller port held by a listener in another process: one line on stderr with the
    port, the holder's pid and command; exit 1; nothing started."""
    holder = subprocess.Popen([sys.executable, "-c", "import socket, sys, time\n"
                               "s = socket.socket(); s.bind(('127.0.0.1', int(sys.argv[1]))); s.listen()\n"
                               "print('listening', flush=True); time.sleep(120)", str(port_base + 1)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "listening\n"
        proc = start_ffva("up", "--api-port", str(api_port), "--data-dir", str(tmp_path / "data"))
        assert proc.wait(timeout=60) == 1
        out, err = proc.output()
    finally:
        holder.kill()
        holder.wait()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("ffva up: already in use on 127.0.0.1: ")
    name = os.path.basename(sys.executable)
    assert f"zenoh controller port {port_base + 1} (held by pid {holder.pid}: {name} -c import socket" in err, err
    assert "API port" not in err and "starting" not in out

