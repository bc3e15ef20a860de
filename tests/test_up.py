"""`ffva up` as a process: it starts again at once after a stop (the sockets of the last run in
TIME_WAIT do not count as a busy port), refuses a port really in use with one line naming the port
and the process holding it, and leaves no child behind when it is killed. Real processes and
sockets, 127.0.0.1 only."""
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from ffva_service.tools import processes, up

pytestmark = pytest.mark.timeout(400)

READY_LINE = "Ctrl-C stops everything."
READY_TIMEOUT_S = 150.0  # three children importing numpy, zenoh, uvicorn on a loaded 2-core machine
TIME_WAIT = "06"
ORPHAN_BOUND_S = 3.0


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
        assert not processes.port_free(port)
        with socket.create_connection(("127.0.0.1", port), timeout=5) as client:
            conn, _ = server.accept()
            conn.close()  # the server side closes first: its end goes to TIME_WAIT
            client.recv(1)
    assert port in time_wait_ports()
    with socket.socket() as plain, pytest.raises(OSError):
        plain.bind(("127.0.0.1", port))
    assert processes.port_free(port)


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



def test_a_burst_of_ctrl_c_stops_up_cleanly(start_ffva, api_port, tmp_path):
    """Twenty SIGINTs half a millisecond apart (an impatient Ctrl-C): `ffva up` stops every child and
    exits 0. (A handler calling Event.set() hung on a signal arriving inside it: 1 run in 4.)"""
    proc = start_ffva("up", "--api-port", str(api_port), "--data-dir", str(tmp_path / "data"), "--seed", "1")
    wait_ready(proc)
    for _ in range(20):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.0005)
    assert proc.wait(timeout=60) == 0, proc.output()
    out = proc.output()[0]
    assert all(f"stopped {name} (0)" in out for name in ("api", "controller", "emulator")), out


@pytest.mark.parametrize("command", ["emulator", "controller"])
def test_a_burst_of_ctrl_c_stops_a_service_cleanly(start_ffva, tmp_path, command):
    """The same burst on `ffva emulator` and `ffva controller`: each stops as on one Ctrl-C (exit 0, its
    final summary printed), never hung in its handler."""
    options = ("--data-dir", str(tmp_path / "data")) if command == "controller" else ("--mode", "lockstep")
    proc = start_ffva(command, *options)
    deadline = time.monotonic() + 60
    while "summary" not in proc.output()[0] and "keys:" not in proc.output()[0] and time.monotonic() < deadline:
        time.sleep(0.1)  # up and printing (its handlers are in place once its banner is out)
    time.sleep(1.0)
    for _ in range(20):
        proc.send_signal(signal.SIGINT)
        time.sleep(0.0005)
    assert proc.wait(timeout=30) == 0, proc.output()
    assert "summary: " in proc.output()[0], proc.output()


def living(pids) -> list[int]:
    """Those of pids with a thread still running. A zombie has stopped (it holds no socket, it only
    waits to be reaped), but a killed process's leader turns zombie before its other threads have
    gone, with the process's files still open: every thread counts."""
    left = []
    for pid in pids:
        try:
            tasks = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for task in tasks:
            try:
                with open(f"/proc/{pid}/task/{task}/stat") as f:
                    state = f.read().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state not in ("Z", "X"):
                left.append(pid)
                break
    return left


def commands(pids) -> list[str]:
    """The ffva command (emulator, controller, api) of each of pids running `python -m ffva_service.tools.cli ...`."""
    found = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().decode().split("\0")
        except OSError:
            continue
        if "ffva_service.tools.cli" in argv[:-1]:
            found.append(argv[argv.index("ffva_service.tools.cli") + 1])
    return found


def listening_on(ports) -> list[int]:
    return sorted({port for table in ("net/tcp", "net/tcp6") for _, port, _, state, _ in up.proc_net_sockets(table)
                   if state == "0A" and port in ports})


@pytest.mark.parametrize("death", ["SIGKILL", "SIGTERM, then SIGKILL while it stops the children"])
def test_no_child_outlives_a_killed_up(start_ffva, port_base, api_port, tmp_path, process_tree, death):
    """`ffva up` killed (at once, or while it is stopping its children): every process it started is
    gone within 3 s (the kernel kills them on the parent's death; measured 0.02-0.16 s) and the
    stack's ports are free."""
    proc = start_ffva("up", "--api-port", str(api_port), "--data-dir", str(tmp_path / "data"), "--seed", "1")
    wait_ready(proc)
    ports = stack_ports(port_base, api_port)
    descendants = process_tree(proc.pid)[1:]
    try:
        assert sorted(commands(descendants)) == ["api", "controller", "emulator"], descendants
        assert listening_on(ports) == sorted(ports)
        if death != "SIGKILL":
            proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + 60
            while "stopped api" not in proc.output()[0]:  # the API is stopped; the controller and the plant not yet
                assert time.monotonic() < deadline and proc.poll() is None, proc.output()
                time.sleep(0.01)
        proc.kill()
        killed = time.monotonic()
        proc.wait(timeout=10)
        while (living(descendants) or listening_on(ports)) and time.monotonic() - killed < ORPHAN_BOUND_S:
            time.sleep(0.01)
        took = time.monotonic() - killed
        left = living(descendants)
        assert not left, f"still running {took:.2f} s after ffva up was killed: {left}"
        assert listening_on(ports) == [], f"{took:.2f} s after ffva up was killed"
        assert all(processes.port_free(port) for port in ports)
        print(f"{death}: every child gone and the ports free {took:.2f} s after the kill")
    finally:
        for pid in living(descendants):
            os.kill(pid, signal.SIGKILL)


def test_a_child_whose_launcher_is_gone_does_not_start(port_base):
    """`--child-of PID` where PID is not the parent (the launcher died before the child could ask for
    its death signal): one line, exit 1, nothing started."""
    proc = subprocess.run([sys.executable, "-m", "ffva_service.tools.up", "--child-of", str(os.getpid() + 1_000_000),
                           sys.executable, "-m", "ffva_service.tools.cli", "emulator", "--zenoh-port-base", str(port_base),
                           "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr == f"ffva up (pid {os.getpid() + 1_000_000}) is gone; not starting\n"


def _rig_line_and_learning(proc, api_port: int) -> tuple[str, bool]:
    from api.rest_client import RigClient

    wait_ready(proc)
    line = next(ln for ln in proc.output()[0].splitlines() if ln.startswith("models "))
    with RigClient(f"http://127.0.0.1:{api_port}") as client:
        learning_frozen = client.rig().learning_frozen
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0, proc.output()
    return line, learning_frozen


def test_up_with_an_external_plant_names_its_models_and_learns_only_with_the_rigs_own(
        start_ffva, api_port, tmp_path):
    """--plant external on a data dir with no models (the emulator's would be written) or the emulator's:
    the banner says so and to run `ffva identify`, and the controller runs without learning; with models
    from elsewhere (identify's) it learns."""
    import json

    data = tmp_path / "data"
    options = ("up", "--plant", "external", "--api-port", str(api_port), "--data-dir", str(data))
    line, frozen = _rig_line_and_learning(start_ffva(*options), api_port)
    print(f"\n{line}")
    assert "the emulator's would be written" in line and "learning OFF" in line and "ffva identify" in line, line
    assert frozen is True
    for path in (data / "models").glob("*.json"):  # as `ffva identify` on the rig would have written them
        model = json.loads(path.read_text())
        model["source"] = "ffva identify: multisine 20-800 Hz about 5 mm"
        path.write_text(json.dumps(model))
    line, frozen = _rig_line_and_learning(start_ffva(*options), api_port)
    print(line)
    assert "ffva identify: multisine 20-800 Hz" in line and "learning OFF" not in line, line
    assert frozen is False
