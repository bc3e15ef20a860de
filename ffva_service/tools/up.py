"""`ffva up`: the whole loopback stack as child processes - emulator, controller, API.

It checks the ports first, starts the children, waits until each is ready (the emulator's and the
controller's status on zenoh, the API answering HTTP), prints where everything is, and then
supervises: Ctrl-C or SIGTERM stops all children cleanly; a child that dies stops the others and
makes `ffva up` exit 1 with the child's name and exit status. `--plant external` leaves the emulator
out, so the controller serves a real rig's I/O bridge on the same keys. A port in use (a listener
on it; the connections of a stack just stopped, in TIME_WAIT, do not count) is refused with one line
naming the port and, when /proc tells, the process holding it.

Each child runs in its own session (start_new_session): Ctrl-C on the terminal goes to `ffva up`
alone, which stops the children in order, the API first and the plant last (its watchdog seats the
valves). Being in another session, a child no longer hears the terminal, so were `ffva up` killed
(SIGKILL, or killed while it stops them) nothing would stop it: an orphan holding the zenoh ports.
Hence each child is started through `python -m ffva_service.tools.up --child-of <pid> <argv>`, which on
Linux asks the kernel to kill it when its parent dies (prctl(PR_SET_PDEATHSIG)), checks that its
parent is still the `ffva up` that launched it (had that died before the prctl, the signal would
never come: it then exits at once) and execs argv: the setting survives exec, so the child keeps its
pid and its plain command line (`python -m ffva_service.tools.cli emulator ...`). This rather than a
thread in each child watching its parent: the kernel acts at once on any death, even SIGKILL,
without polling in processes that tick at 10 kHz and without touching their code. The parent the
kernel watches is the thread that started the child, so children are started from the main thread
(run() must run there anyway, for its signal handlers).

The signal is SIGKILL, not the SIGTERM of a clean stop: a clean stop took 0.1-3.7 s on a loaded
machine, where the children of a dead `ffva up` must be gone within a second, and the kernel sends
the signal again each time a thread of the dying `ffva up` exits (with SIGTERM, before the
children's handlers took only the first signal, that deadlocked 3 runs in about 45). A child killed like this
loses what a clean stop adds: the controller's memories and integrators since its last periodic
save (it restarts learned, as after a kill -9), the emulator's seating of the valves. All three were
gone, and their ports free, 0.02-0.16 s after a SIGKILL of `ffva up`. Off Linux there is no
prctl: there a killed `ffva up` leaves its children running.
"""
from __future__ import annotations

import ctypes
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass

from ffva_service.tools.processes import Command, Supervisor, ffva_command, port_free

READY_TIMEOUT_S = 60.0
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class UpError(RuntimeError):
    """The stack could not start (a port is taken, a child died or never became ready)."""


def refusal(host: str, taken: list[tuple[str, int, list[str]]]) -> str:
    """The one-line refusal for the taken ports: (what, port, the processes known to hold it)."""
    parts = [f"{what} port {port}" + (f" (held by {', '.join(owners)})" if owners else "") for what, port, owners in taken]
    return (f"already in use on {host}: {', '.join(parts)} (another stack running? choose other ports with "
            "--api-port / --zenoh-port-base)")


def check_ports(ports: dict[str, int], host: str = "127.0.0.1") -> None:
    taken = [(what, port, [describe_process(pid) for pid in port_holders(port)])
             for what, port in ports.items() if not port_free(port, host)]
    if taken:
        raise UpError(refusal(host, taken))


def _http_ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1.0) as r:
            return r.status == 200
    except OSError:
        return False


def _wait(what: str, ready, children: Supervisor, timeout_s: float = READY_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in children.children:
            if not c.alive():
                raise UpError(f"{c.name} exited with status {c.returncode} while starting")
        if ready():
            return
        time.sleep(0.1)
    raise UpError(f"{what} not ready after {timeout_s:g} s")


BUILTIN_SOURCE = "linearisation"  # the source of the emulator's own models (plant_emulator.linear_model)


def rig_models(args) -> tuple[str, bool]:
    """For --plant external: what the controller's data dir holds as design models, in one phrase, and
    whether they are the emulator's (or none yet, so that the emulator's would be written)."""
    from ffva_service.data_dir import DataDir, load_model
    from ffva_service.rig import VALVE_NAMES

    files = DataDir.of(args.data_dir, args.rig)
    sources = {}
    for valve in VALVE_NAMES:
        path = files.models_dir / f"{valve}.json"
        try:
            sources[valve] = load_model(path).source if path.exists() else None
        except (ValueError, OSError) as exc:
            sources[valve] = f"unreadable ({exc})"
    builtin = all(s is None or s == BUILTIN_SOURCE for s in sources.values())
    if all(s is None for s in sources.values()):
        return f"none in {files.models_dir}: the emulator's would be written", True
    named = sorted({"the emulator's" if s in (None, BUILTIN_SOURCE) else s for s in sources.values()})
    return f"{files.models_dir}: {'; '.join(named)}", builtin


# --twin in lockstep: a change's offer that falls due before the twin's runs are in (a change scheduled
# a few cycles ahead, at 0.3 s a lockstep cycle, against about 5 s for the runs) waits for them up to
# LOCKSTEP_TWIN_WAIT_MS, and the emulator waits for the controller longer than that: a hung controller
# is taken as gone after LOCKSTEP_TWIN_TIMEOUT_MS instead of 1 s (one whose liveliness token drops,
# at once as ever)
LOCKSTEP_TWIN_WAIT_MS = 20_000.0
LOCKSTEP_TWIN_TIMEOUT_MS = 30_000.0


def twin_waits(args) -> bool:
    """Whether the stack's controller waits for the twin's runs (--twin with the emulator in lockstep)."""
    return getattr(args, "twin", False) and args.plant == "emulator" and args.mode == "lockstep"


def build_children(args, token: str, *, learning: bool = True) -> list[Command]:
    """The stack's commands in starting order: the plant first, the API last."""
    zen = ["--rig", args.rig, "--zenoh-port-base", str(args.zenoh_port_base)]
    if args.zenoh_config:
        zen += ["--zenoh-config", args.zenoh_config]
    children = []
    if args.plant == "emulator":
        options = ["--mode", args.mode, "--rpm", str(args.rpm), "--quiet"] + zen
        if args.seed is not None:
            options += ["--seed", str(args.seed)]
        if twin_waits(args):  # the plant waits for the controller while a due offer waits for the twin
            options += ["--controller-timeout-ms", f"{LOCKSTEP_TWIN_TIMEOUT_MS:g}"]
        children.append(ffva_command("emulator", *options))
    options = (["--data-dir", args.data_dir] if args.data_dir else []) + ["--quiet"] + zen  # else its default, data/<rig>
    if args.strategy:
        options += ["--strategy", args.strategy]
    if not learning:
        options += ["--no-learning"]
    if getattr(args, "twin", False):
        options += ["--twin"] + (["--twin-wait-ms", f"{LOCKSTEP_TWIN_WAIT_MS:g}"] if twin_waits(args) else [])
    children.append(ffva_command("controller", *options))
    children.append(ffva_command("api", "--host", "127.0.0.1", "--port", str(args.api_port), "--quiet", *zen,
                                 *(["--data-dir", args.data_dir] if args.data_dir else []),  # recordings: <it>/recordings
                                 env={"FFVA_API_TOKEN": token}))
    return children


SHARES_PERIOD_S = 10.0  # realtime: how often the plant's horizon shares are printed


def run(args, say=print) -> int:
    """Start, wait for readiness, supervise. Returns the exit status. say(text, file=...) prints."""
    from ffva_service import wire  # here, not at the top: a child's launcher (this module) needs no zenoh

    if getattr(args, "twin", False) and args.plant != "emulator":
        say("ffva up: --twin is for the built-in emulator (the twin is its build); a real rig's twin is not"
            " built in", file=sys.stderr)
        return 2
    keys = wire.Keys(args.rig)
    ports = {"API": args.api_port}
    if not args.zenoh_config:
        ports.update({"zenoh controller": args.zenoh_port_base + 1, "zenoh api": args.zenoh_port_base + 2})
        if args.plant == "emulator":
            ports["zenoh emulator"] = args.zenoh_port_base
    try:
        check_ports(ports)
    except UpError as exc:
        say(f"ffva up: {exc}", file=sys.stderr)
        return 1
    token = os.environ.get("FFVA_API_TOKEN") or secrets.token_urlsafe(24)
    models_line, learning = None, True
    if args.plant == "external":
        # A rig is not the emulator: its models come from `ffva identify` on it. With the emulator's
        # the controller does not learn unless told so (its model check would also find the mismatch).
        what, builtin = rig_models(args)
        learning = not builtin or args.learn_with_emulator_models
        models_line = (f"models     {what}" + ("" if not builtin else
                       "; learning " + ("ON (--learn-with-emulator-models)" if learning else "OFF") +
                       f": run `ffva identify --rig {args.rig}"
                       + (f" --data-dir {args.data_dir}" if args.data_dir else "") + "` on this rig first"))
    commands = build_children(args, token, learning=learning)
    children = Supervisor()
    stop: list[int] = []  # the signals received: appending takes no lock, so a second Ctrl-C cannot deadlock
    previous = {s: signal.signal(s, lambda signum, _: stop.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    status_seen: set[str] = set()
    plant_status: list[bytes] = []  # the latest plant status (realtime: its horizon shares are shown)

    def on_plant_status(sample) -> None:
        status_seen.add("emulator")
        plant_status[:] = [sample.payload.to_bytes()]

    try:
        conf = wire.zenoh_config("tool", port_base=args.zenoh_port_base, config_file=args.zenoh_config)
        try:
            session = wire.open_session(conf)
        except RuntimeError as exc:  # its message names the endpoint
            raise UpError(str(exc)) from None
        with session:
            watchers = [session.declare_subscriber(keys.plant_status, on_plant_status),
                        session.declare_subscriber(keys.controller_status, lambda s: status_seen.add("controller"))]
            # each in a session of its own, through `python -m ffva_service.tools.up --child-of <our pid>`
            # (see the module docstring)
            launcher = [sys.executable, "-m", "ffva_service.tools.up", "--child-of", str(os.getpid())]
            for c in commands:
                say(f"starting {c.name}: {' '.join(c.argv[1:])}")
                children.start(c, launcher=launcher, stdout=subprocess.DEVNULL if args.quiet else None,
                               start_new_session=True)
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
            if models_line:
                say(models_line)
            say("Ctrl-C stops everything.")
            next_shares = time.monotonic() + SHARES_PERIOD_S
            while not stop:
                for c in children.children:
                    if not c.alive():
                        raise UpError(f"{c.name} exited with status {c.returncode}")
                if args.plant == "emulator" and args.mode == "realtime" and time.monotonic() >= next_shares:
                    next_shares += SHARES_PERIOD_S
                    try:
                        if plant_status:
                            say(horizon_shares(wire.decode_plant_status(plant_status[0])))
                    except wire.WireError:
                        pass
                time.sleep(0.2)
            for w in watchers:
                w.undeclare()
        return 0
    except UpError as exc:
        say(f"ffva up: {exc}", file=sys.stderr)
        return 1
    finally:
        # the API first, the plant last: its watchdog seats the valves
        for c, code in children.stop_all(last_first=True):
            say(f"stopped {c.name} ({code})")
        for s, h in previous.items():
            signal.signal(s, h)


def horizon_shares(status: dict) -> str:
    """One line of a real-time plant's status: how its ticks got their commands so far."""
    h = status["command_horizon"]
    total = max(1, h["on_time"] + h["from_horizon"] + h["uncovered"])
    return (f"plant      {status['ticks']} ticks at {status['tick_rate_hz']:.0f} Hz: commands on time"
            f" {100 * h['on_time'] / total:.1f} %, from the horizon {100 * h['from_horizon'] / total:.1f} % (age p99"
            f" {h['age_ticks']['p99']} ticks), uncovered {100 * h['uncovered'] / total:.3f} %;"
            f" watchdog trips {status['watchdog_trips']}")


# ------------------------------------------------------------------ a child: dies with its parent
def die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent dies (Linux), and exit now if the parent is
    not `parent` any more (it died before the prctl took effect)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            raise SystemExit(f"ffva up: prctl(PR_SET_PDEATHSIG): {os.strerror(ctypes.get_errno())}")
    if os.getppid() != parent:
        raise SystemExit(f"ffva up (pid {parent}) is gone; not starting")


def child_main(argv: list[str]) -> int:
    """`python -m ffva_service.tools.up --child-of PID PROGRAM [ARG...]`: exec PROGRAM, which the kernel
    kills when process PID, its parent, dies."""
    if len(argv) < 3 or argv[0] != "--child-of" or not argv[1].isdigit():
        raise SystemExit("usage: python -m ffva_service.tools.up --child-of PID PROGRAM [ARG...] (ffva up runs this)")
    die_with_parent(int(argv[1]))
    try:
        os.execv(argv[2], argv[2:])
    except OSError as exc:
        raise SystemExit(f"ffva up: cannot run {argv[2]}: {exc.strerror}") from None


# ------------------------------------------------------------------ /proc: sockets and processes (Linux)
# Best effort: a process of another user, or no /proc, gives nothing. The tests use these too.
@dataclass(frozen=True)
class ListeningSocket:
    pid: int
    protocol: str  # "tcp", "tcp6" (state LISTEN), "udp", "udp6" (bound, no peer)
    address: str  # as inet_ntop prints it: "127.0.0.1", "0.0.0.0", "::", "::ffff:127.0.0.1", ...
    port: int


_TCP_LISTEN, _TCP_CLOSE = "0A", "07"  # /proc/net/tcp states: listening; bound, neither listening nor connected


def socket_inodes(pid: int) -> set[int]:
    """The inodes of the sockets process pid has open (/proc/<pid>/fd)."""
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:  # gone, or not ours
        return inodes
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[len("socket:["):-1]))
    return inodes


def _proc_net_address(hex_address: str) -> str:
    """/proc/net/tcp{,6} prints addresses as 32-bit words in host (little-endian) order."""
    raw = bytes.fromhex(hex_address)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))


def proc_net_sockets(table: str) -> list[tuple[str, int, str, str, int]]:
    """The sockets of /proc/<table> ("net/tcp", "<pid>/net/udp6", ...) as (local address, local port,
    remote address:port in hex, state in hex, inode); [] if it cannot be read."""
    try:
        with open(f"/proc/{table}") as f:
            lines = f.read().splitlines()[1:]
    except OSError:
        return []
    found = []
    for line in lines:
        fields = line.split()
        address, port = fields[1].rsplit(":", 1)
        found.append((_proc_net_address(address), int(port, 16), fields[2], fields[3], int(fields[9])))
    return found


def process_tree(pid: int) -> list[int]:
    """pid and all its living descendants (from the ppid field of every /proc/<n>/stat)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # the command name may hold spaces and parentheses
        children.setdefault(ppid, []).append(int(entry))
    tree, todo = [], [pid]
    while todo:
        p = todo.pop()
        tree.append(p)
        todo.extend(children.get(p, ()))
    return tree


def listening_sockets(pids) -> list[ListeningSocket]:
    """Every TCP socket in LISTEN and every UDP socket bound without a peer that one of these processes
    holds, read from /proc/<pid>/fd (socket inodes) and /proc/<pid>/net/{tcp,tcp6,udp,udp6}."""
    found = []
    for pid in pids:
        inodes = socket_inodes(pid)
        if not inodes:
            continue
        for protocol in ("tcp", "tcp6", "udp", "udp6"):
            for address, port, remote, state, inode in proc_net_sockets(f"{pid}/net/{protocol}"):
                listening = state == _TCP_LISTEN if protocol.startswith("tcp") else remote.endswith(":0000")
                if inode in inodes and listening:
                    found.append(ListeningSocket(pid, protocol, address, port))
    return found


def port_holders(port: int) -> list[int]:
    """The pids holding a TCP socket on local port `port` in this network namespace: listening ones
    first, then ones bound without listening, then connections (TIME_WAIT belongs to no process)."""
    rank = {}
    for protocol in ("tcp", "tcp6"):
        for _, local_port, _, state, inode in proc_net_sockets(f"net/{protocol}"):
            if local_port == port and inode:
                rank[inode] = min(rank.get(inode, 2), {_TCP_LISTEN: 0, _TCP_CLOSE: 1}.get(state, 2))
    if not rank:
        return []
    holders = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            held = [rank[i] for i in socket_inodes(int(entry)) if i in rank]
            if held:
                holders[int(entry)] = min(held)
    return sorted(holders, key=lambda pid: (holders[pid], pid))


def describe_process(pid: int, width: int = 60) -> str:
    """'pid 123: python -m ffva_service.tools.cli api --host 127.0.0.1 --p...': its command line, shortened."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = f.read().rstrip(b"\0").decode(errors="replace").split("\0")
        command = " ".join(" ".join([os.path.basename(argv[0]), *argv[1:]]).split())  # one line, whatever the argv
    except (OSError, IndexError):
        command = ""
    if not command:
        try:
            with open(f"/proc/{pid}/comm") as f:
                command = f.read().strip()
        except OSError:
            return f"pid {pid}"
    return f"pid {pid}: {command if len(command) <= width else command[:width - 3] + '...'}"


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
