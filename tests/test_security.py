"""Security (issue 7), against real processes on 127.0.0.1:

- the running stack (`ffva up` and its three children) listens on 127.0.0.1 only, on the expected ports;
- a configured API token never shows up in the stack's output, on zenoh, in the data directory, in a
  command line or in an HTTP answer, while writes with it and with wrong tokens go through the API;
- the zenoh deployment examples under deploy/zenoh/ parse as shipped, and their access control lets only
  the controller put on the command key: once with the emulator example's rules and user/password
  subjects (zenoh's usrpwd authentication), and once with the three example files themselves (mutual TLS,
  certificate common names), certificates made with the README's openssl recipe, running the whole stack.
"""
from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from ffva_service import wire

REPO_ROOT = Path(__file__).resolve().parents[1]
DEPLOY = REPO_ROOT / "deploy" / "zenoh"
DEPLOY_FILES = ("api.json5", "controller.json5", "emulator.json5")
DEPLOY_RIG = "rig0"  # the rig of the examples' key expressions

pytestmark = pytest.mark.timeout(120)


# ---------------------------------------------------------------------------------------- the stack
@dataclasses.dataclass
class Stack:
    proc: subprocess.Popen
    api: str  # http://127.0.0.1:PORT/api/v1
    api_port: int
    token: str
    out: Path
    err: Path
    data: Path
    pids: list[int]  # `ffva up` and its children, once ready

    def output(self) -> tuple[str, str]:
        return self.out.read_text(), self.err.read_text()

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM to `ffva up` (it stops its children); SIGKILL to all of them if that hangs."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                for pid in self.pids:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                self.proc.wait(timeout=10)
        return self.proc.returncode


@pytest.fixture
def stack(port_base, rig, tmp_path, api_port, process_tree):
    """`ffva up` with a distinctive random FFVA_API_TOKEN, its stdout and stderr in files; ready when it
    says so. Stopped at teardown."""
    token = "sekrit-" + secrets.token_urlsafe(24)
    out, err, data = tmp_path / "up.out", tmp_path / "up.err", tmp_path / "data"
    env = {**os.environ, "FFVA_API_TOKEN": token}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)
    with open(out, "w") as out_file, open(err, "w") as err_file:
        proc = subprocess.Popen([sys.executable, "-m", "ffva_service.tools.cli", "up", "--rig", rig, "--zenoh-port-base",
                                 str(port_base), "--api-port", str(api_port), "--data-dir", str(data), "--seed", "1"],
                                cwd=REPO_ROOT, env=env, stdout=out_file, stderr=err_file, start_new_session=True)
    s = Stack(proc, f"http://127.0.0.1:{api_port}/api/v1", api_port, token, out, err, data, [])
    try:
        deadline = time.monotonic() + 150
        while "Ctrl-C stops everything." not in out.read_text():
            assert proc.poll() is None and time.monotonic() < deadline, "ffva up not ready:\n%s\n%s" % s.output()
            time.sleep(0.1)
        s.pids = process_tree(proc.pid)
        yield s
    finally:
        s.pids = s.pids or process_tree(proc.pid)
        s.stop()


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def role_of(pid: int) -> str:
    """'up', 'emulator', 'controller' or 'api' from the command line of a stack process."""
    words = cmdline(pid).split()
    return next(w for w in words[words.index("ffva_service.tools.cli") + 1:] if not w.startswith("-"))


def test_the_socket_reader_tells_addresses_apart(listening_sockets):
    """The /proc reader behind the loopback checks: byte order, IPv6, UDP, listening versus connected."""
    opened = []
    try:
        for family, kind, address in ((socket.AF_INET, socket.SOCK_STREAM, "127.0.0.2"),
                                      (socket.AF_INET6, socket.SOCK_STREAM, "::1"),
                                      (socket.AF_INET, socket.SOCK_DGRAM, "127.0.0.3")):
            try:
                s = socket.socket(family, kind)
                s.bind((address, 0))
            except OSError:  # no IPv6 here
                continue
            if kind == socket.SOCK_STREAM:
                s.listen(1)
            opened.append(s)
        client = socket.create_connection(opened[0].getsockname()[:2])  # a connected socket is not listening
        opened.append(client)
        got = {(x.protocol, x.address, x.port) for x in listening_sockets([os.getpid()])}
        for s in opened[:-1]:
            protocol = ("tcp" if s.type == socket.SOCK_STREAM else "udp") + ("6" if s.family == socket.AF_INET6 else "")
            assert (protocol, *s.getsockname()[:2]) in got, (s, got)
        assert client.getsockname()[1] not in {p for _, _, p in got}
    finally:
        for s in opened:
            s.close()


@pytest.mark.timeout(180)  # warm: ~20 s; a first run compiles the numba kernels
def test_the_running_stack_listens_on_loopback_only(stack, port_base, listening_sockets):
    """Every listening socket of `ffva up` and its children is on 127.0.0.1: zenoh on port_base (emulator),
    +1 (controller), +2 (api), HTTP on the API port, `ffva up`'s own zenoh session on an ephemeral port."""
    assert len(stack.pids) == 4, [cmdline(p) for p in stack.pids]
    roles = {role_of(pid): pid for pid in stack.pids}
    assert set(roles) == {"up", "emulator", "controller", "api"}, roles
    sockets = listening_sockets(stack.pids)
    assert sockets and {s.address for s in sockets} == {"127.0.0.1"}, sockets  # none on 0.0.0.0, ::, ...
    assert {s.protocol for s in sockets} == {"tcp"}, sockets  # no UDP (multicast scouting is off), no tcp6
    ports = {role: {s.port for s in sockets if s.pid == pid} for role, pid in roles.items()}
    assert ports["emulator"] == {port_base}, ports
    assert ports["controller"] == {port_base + 1}, ports
    assert ports["api"] == {port_base + 2, stack.api_port}, ports
    assert len(ports["up"]) == 1 and not ports["up"] & {port_base, port_base + 1, port_base + 2}, ports


@pytest.mark.timeout(180)
def test_a_configured_token_is_never_logged_published_or_stored(stack, open_session, rig):
    """Writes with the token and with wrong ones while a tool session records everything under
    ffva/<rig>/**; then, stack stopped: the token is in none of its output, zenoh payloads, data files."""
    token, secret = stack.token, stack.token.encode()
    keys = wire.Keys(rig)
    received: list[tuple[str, bytes]] = []
    cond = threading.Condition()

    def record(sample):
        with cond:
            received.append((str(sample.key_expr), sample.payload.to_bytes()))
            cond.notify_all()

    session = open_session("tool")
    subscribers = [session.declare_subscriber(f"ffva/{rig}/**", record)]  # referenced to the end

    def summaries() -> list[dict]:
        return [wire.decode_controller_message(p) for k, p in received if k == keys.controller_summary]

    def wait_for_cycle(cycle: int, timeout_s: float = 30.0) -> list[dict]:
        with cond:
            assert cond.wait_for(lambda: any(s["cycle"] >= cycle for s in summaries()), timeout=timeout_s), \
                f"cycle {cycle} not seen on zenoh"
            return summaries()

    answers: list[httpx.Response] = []
    good = {"Authorization": f"Bearer {token}"}
    wrong = [{"Authorization": f"Bearer {token}x"}, {"Authorization": f"Bearer {token[:-1]}"},
             {"Authorization": f"Bearer {token.upper()}"}, {"Authorization": f"Basic {token}"},
             {"Authorization": token}, {"X-Api-Token": token}]
    exhaust = ["exhaust_front", "exhaust_rear"]
    with httpx.Client(timeout=10.0) as http:
        first = wait_for_cycle(1)[0]["cycle"]
        for headers in wrong:  # refused, and the refusal does not echo what was sent
            for method, path, body in (("PUT", "/strategy", {"preset": "si-eivc"}),
                                       ("POST", "/transients", {"kind": "lift", "valves": exhaust, "value": 2.0}),
                                       ("PUT", "/emulator/faults", {"drop_command_frac": 0.5})):
                r = http.request(method, stack.api + path, json=body, headers=headers)
                assert r.status_code == 401, (headers, r.text)
                answers.append(r)
        r = http.put(f"{stack.api}/strategy", json={"preset": "hcci-recompression"}, headers=good)
        assert r.status_code == 200, r.text
        answers.append(r)
        strategy_cycle = r.json()["cycle"]
        r = http.post(f"{stack.api}/transients", json={"kind": "lift", "valves": exhaust, "value": 3.0,
                                                        "ramp_cycles": 0, "at_cycle": strategy_cycle + 2}, headers=good)
        assert r.status_code == 201, r.text
        answers.append(r)
        step_cycle = r.json()["cycles"][0]
        r = http.put(f"{stack.api}/emulator/faults", json={"drop_command_frac": 0.0}, headers=good)
        assert r.status_code == 200, r.text
        answers.append(r)
        seen = {s["cycle"]: s for s in wait_for_cycle(step_cycle + 1)}
        assert seen[strategy_cycle]["strategy"] == "hcci-recompression" and first < strategy_cycle
        assert max(seen[step_cycle]["valves"][v]["peak_lift_mm"] for v in exhaust) < 3.2  # the transient ran
        for path in ("/rig", "/strategy", "/transients", "/cycles?last=5", "/emulator", "/presets"):
            answers.append(http.get(stack.api + path))
            assert answers[-1].status_code == 200, answers[-1].text
        answers.append(http.get(stack.api.rsplit("/api/v1", 1)[0] + "/openapi.json"))

    cmdlines = [cmdline(pid) for pid in stack.pids]  # argv is readable by every user on the host
    assert stack.stop() == 0
    subscribers.clear()
    with cond:
        payloads = list(received)
    out, err = stack.output()
    data_files = [p for p in stack.data.rglob("*") if p.is_file()]

    assert "API token  (from FFVA_API_TOKEN)" in out
    assert all(f"stopped {name}" in out for name in ("api", "controller", "emulator")), out
    assert token not in out and token not in err
    assert not [c for c in cmdlines if token in c]
    seen_keys = {k for k, _ in payloads}
    assert {keys.controller_summary, keys.controller_status, keys.plant_status,
            keys.controller_trace("exhaust_front")} <= seen_keys, seen_keys
    assert len(payloads) > 100 and sum(len(p) for _, p in payloads) > 100_000, len(payloads)
    assert not [k for k, p in payloads if secret in p or token in k]
    assert len(data_files) >= 5, data_files  # models/<valve>.json, memory, strategy
    assert not [p for p in data_files if secret in p.read_bytes()]
    assert len(answers) == 18 + 3 + 7
    assert not [r.request.url for r in answers if secret in r.content or token in str(r.headers)]


# ---------------------------------------------------------------------------------------- deploy examples
@pytest.mark.parametrize("name", DEPLOY_FILES)
def test_deploy_example_parses_as_shipped(name):
    """zenoh itself parses each example (unknown fields and message names are errors in zenoh's parser);
    every link is mutual TLS, listening on no wildcard address; the access control denies by default."""
    assert sorted(p.name for p in DEPLOY.glob("*.json5")) == list(DEPLOY_FILES)
    conf = zenoh.Config.from_file(str(DEPLOY / name))
    endpoints = wire.config_endpoints(conf, "listen") + wire.config_endpoints(conf, "connect")
    assert endpoints and all(e.startswith("tls/") and ".cell.example:744" in e for e in endpoints), endpoints
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"] == "/etc/ffva/tls/ca.pem"
    role = name.split(".")[0]
    assert tls["connect_certificate"] == f"/etc/ffva/tls/{role}.pem"
    assert tls["connect_private_key"] == f"/etc/ffva/tls/{role}.key"
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    key_exprs = [k for rule in acl["rules"] for k in rule["key_exprs"]]
    assert key_exprs and all(k.startswith(f"ffva/{DEPLOY_RIG}/") for k in key_exprs), key_exprs


def shipped_access_control(name: str, rig: str) -> dict:
    """The access_control section of a deploy example as zenoh reads it, for `rig` (nulls left out)."""
    acl = json.loads(zenoh.Config.from_file(str(DEPLOY / name)).get_json("access_control"))
    text = json.dumps(acl).replace(f'"ffva/{DEPLOY_RIG}/', f'"ffva/{rig}/')
    strip = lambda v: ({k: strip(x) for k, x in v.items() if x is not None} if isinstance(v, dict)  # noqa: E731
                       else [strip(x) for x in v] if isinstance(v, list) else v)
    return strip(json.loads(text))


def command_put_subjects(acl: dict) -> set[str]:
    """The ids of the subjects a policy lets put on a command key."""
    rules = {r["id"] for r in acl["rules"] if "put" in r["messages"] and r["permission"] == "allow"
             and any(k.endswith("/plant/command") for k in r["key_exprs"])}
    return {s for p in acl["policies"] if rules & set(p["rules"]) for s in p["subjects"]}


# ---------------------------------------------------------------------------------------- loopback configs
TRANSPORT = {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}  # as wire.zenoh_config


def peer_config(*, listen=(), connect=(), transport=None, **sections) -> zenoh.Config:
    document = {"mode": "peer", "listen": {"endpoints": list(listen)}, "connect": {"endpoints": list(connect)},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": transport or TRANSPORT, **sections}
    return zenoh.Config.from_json5(json.dumps(document))


def user_session(port: int, user: str | None, password: str | None) -> zenoh.Session:
    """A peer that only connects (listens on nothing), logging in as user (None: no credentials)."""
    transport = dict(TRANSPORT)
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    return zenoh.open(peer_config(connect=[f"tcp/127.0.0.1:{port}"], transport=transport))


class Answerer:
    """Answers each plant sample with a command of its seq while `answering`; counts what it saw and sent."""

    def __init__(self, session, keys: wire.Keys, servo_v):
        self.servo_v = servo_v
        self.answering = True
        self.lock = threading.Lock()
        self.samples = self.sent = 0
        self.pub = session.declare_publisher(keys.command, express=True,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.sub = session.declare_subscriber(keys.sample, self._on_sample)

    def _on_sample(self, zsample) -> None:
        seq = wire.decode_sample(zsample.payload.to_bytes()).seq
        answering = self.answering
        if answering:
            self.pub.put(wire.encode_command(seq, self.servo_v))
        with self.lock:
            self.samples += 1
            self.sent += answering

    def counts(self) -> tuple[int, int]:
        with self.lock:
            return self.samples, self.sent


def wait_until(predicate, timeout_s: float, what: str, procs=()):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for proc in procs:
            if proc.poll() is not None:
                pytest.fail(f"exited with {proc.returncode} while waiting for {what}:\n%s\n%s" % proc.output())
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def plant_state(session, keys: wire.Keys, op: str = "get", **args) -> list[dict]:
    """The plant-control replies to one request (an empty list: refused or unanswered in 2 s)."""
    replies = session.get(keys.plant_control, payload=wire.encode_control_request(op, **args), timeout=2.0)
    return [wire.decode_control_reply(r.ok.payload.to_bytes())["result"] for r in replies if r.ok is not None]


STALE_SEQ = 10**9  # the seq of no published sample: counted as received and stale when it gets in


def test_only_the_controller_user_may_command_the_emulator(tmp_path, port_base, rig, start_emulator):
    """The emulator example's access control with its certificate subjects turned into usernames
    (zenoh user/password authentication, checkable on loopback): an authenticated intruder that sees the
    samples and the emulator's command subscription hijacks every sample, bursts stale and malformed
    commands and asks for faults: the emulator's counters show none of it, and count exactly what the
    controller sent, its 5 malformed and 3 stale commands included. Peers without valid credentials
    get no link at all."""
    keys = wire.Keys(rig)
    acl = shipped_access_control("emulator.json5", rig)
    assert command_put_subjects(acl) == {"controller"}
    for subject in acl["subjects"]:
        if "cert_common_names" in subject:  # controller.cell.example -> user "controller"
            subject["usernames"] = [cn.split(".")[0] for cn in subject.pop("cert_common_names")]
    assert {u for s in acl["subjects"] for u in s.get("usernames", ())} == {"controller", "api"}
    passwords = {user: secrets.token_hex(8) for user in ("controller", "api", "intruder")}
    dictionary = tmp_path / "zenoh-users.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    config = tmp_path / "emulator.json5"
    config.write_text(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port_base}"]}, "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {**TRANSPORT, "auth": {"usrpwd": {"dictionary_file": str(dictionary)}}},
        "access_control": acl}, indent=1))
    emulator = start_emulator("--mode", "lockstep", "--zenoh-config", str(config))

    sessions = []
    try:
        controller_session = user_session(port_base, "controller", passwords["controller"])
        sessions.append(controller_session)
        controller = Answerer(controller_session, keys, (0.5, 0.5, 0.5, 0.5))
        wait_until(lambda: controller.counts()[1] >= 2000, 60, "the lockstep run with the controller", [emulator])

        intruder_session = user_session(port_base, "intruder", passwords["intruder"])
        strangers = [user_session(port_base, None, None), user_session(port_base, "controller", "not-the-password")]
        sessions += [intruder_session, *strangers]
        intruder = Answerer(intruder_session, keys, (10.0, -10.0, 10.0, -10.0))  # hijacks every sample it sees
        intruder_pub = intruder_session.declare_publisher(keys.command,
                                                          congestion_control=zenoh.CongestionControl.BLOCK)
        stranger_samples = [0, 0]
        subscribers = [s.declare_subscriber(keys.sample, lambda _s, i=i: stranger_samples.__setitem__(
            i, stranger_samples[i] + 1)) for i, s in enumerate(strangers)]
        wait_until(lambda: intruder_pub.matching_status.matching and intruder.counts()[1] >= 1000, 20,
                   "the intruder to see the emulator's command subscription and hijack 1000 samples", [emulator])
        for i in range(200):
            intruder_pub.put(wire.encode_command(STALE_SEQ + i, (10.0, 10.0, 10.0, 10.0)))
            intruder_pub.put(b"\x00not a command" + bytes([i]))
        refused = plant_state(intruder_session, keys, "set_faults", faults={"drop_command_frac": 1.0})
        for i in range(5):
            controller.pub.put(b"\x00malformed from the controller" + bytes([i]))
        for i in range(3):
            controller.pub.put(wire.encode_command(STALE_SEQ + i, (0.0, 0.0, 0.0, 0.0)))
        wait_until(lambda: intruder.counts()[1] >= 3000, 20, "3000 hijack attempts", [emulator])

        controller.answering = intruder.answering = False
        time.sleep(0.5)  # the last commands in
        state = plant_state(controller_session, keys)
        samples, sent = controller.counts()
        intruder_samples, hijacks = intruder.counts()
        subscribers.clear()
    finally:
        for s in sessions:
            s.close()

    assert refused == []  # the intruder's control query never reached the queryable
    assert len(state) == 1, state  # the controller's did
    state = state[0]
    assert state["fault_settings"]["drop_command_frac"] == 0.0
    assert hijacks >= 3000 and intruder_samples >= hijacks
    assert stranger_samples == [0, 0]  # no credentials, a wrong password: no link
    assert state["commands_received"] == sent + 3, (state, sent)
    assert state["commands_applied"] + state["commands_late"] == sent, (state, sent)
    assert state["commands_stale"] == 3 and state["commands_malformed"] == 5, state
    assert sent >= 5000 and samples >= sent
    assert emulator.poll() is None


# ---------------------------------------------------------------------------------------- mutual TLS
def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def make_ca(directory: Path, name: str) -> None:
    """The README's recipe: a CA key and self-signed certificate."""
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "30",
            "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-keyout", "ca.key", "-out", "ca.pem", cwd=directory)


def make_host(directory: Path, role: str, host: str) -> None:
    """The README's recipe for one host: key, request, certificate signed by the CA (CN = host name);
    the test adds IP:127.0.0.1 to the names so that verify_name_on_connect holds on loopback."""
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", f"/CN={host}",
            "-keyout", f"{role}.key", "-out", f"{role}.csr", cwd=directory)
    (directory / f"{role}.ext").write_text(f"subjectAltName=DNS:{host},IP:127.0.0.1\n"
                                           "extendedKeyUsage=serverAuth,clientAuth\n")
    openssl("x509", "-req", "-in", f"{role}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "30",
            "-extfile", f"{role}.ext", "-out", f"{role}.pem", cwd=directory)


def shipped_on_loopback(name: str, tmp_path: Path, port_base: int, rig: str, tls_dir: Path) -> Path:
    """A deploy example with only its placeholders replaced: hosts by 127.0.0.1 and this test's ports,
    /etc/ffva/tls/ by tls_dir, rig0 by rig."""
    text = (DEPLOY / name).read_text()
    for old, new in ((f"emulator.cell.example:{wire.DEFAULT_PORT_BASE}", f"127.0.0.1:{port_base}"),
                     (f"controller.cell.example:{wire.DEFAULT_PORT_BASE + 1}", f"127.0.0.1:{port_base + 1}"),
                     ("/etc/ffva/tls/", f"{tls_dir}/"), (f"ffva/{DEPLOY_RIG}/", f"ffva/{rig}/")):
        if old.startswith("controller") and name == "emulator.json5":
            continue
        assert old in text, (name, old)
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def tls_peer(tls_dir: Path, role: str, *connect: str, root_ca: Path) -> zenoh.Session:
    """A peer with the certificate `role` of tls_dir, trusting root_ca (no listener, no access control)."""
    tls = {"root_ca_certificate": str(root_ca), "connect_certificate": str(tls_dir / f"{role}.pem"),
           "connect_private_key": str(tls_dir / f"{role}.key"), "enable_mtls": True, "verify_name_on_connect": True}
    return zenoh.open(peer_config(connect=connect, transport={**TRANSPORT, "link": {"protocols": ["tls"], "tls": tls}}))


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
@pytest.mark.timeout(180)
def test_the_deploy_examples_run_the_stack_over_mutual_tls(tmp_path, port_base, rig, api_port, start_ffva,
                                                          monkeypatch):
    """emulator, controller and API on the three example files as shipped (placeholders replaced) with
    certificates of the README's recipe: the API works through them; a peer with a certificate of the
    same CA but another name sees the telemetry, yet its hijacked commands, fake samples, strategy RPC
    and fault query change nothing and are counted nowhere; a peer of another CA gets no link."""
    keys = wire.Keys(rig)
    tls_dir, other_ca = tmp_path / "tls", tmp_path / "other-ca"
    tls_dir.mkdir(), other_ca.mkdir()
    make_ca(tls_dir, "ffva cell CA")
    for role in ("emulator", "controller", "api", "intruder"):
        make_host(tls_dir, role, f"{role}.cell.example")
    make_ca(other_ca, "someone else's CA")
    make_host(other_ca, "stranger", "controller.cell.example")  # the right name, the wrong CA

    files = {n.split(".")[0]: shipped_on_loopback(n, tmp_path, port_base, rig, tls_dir) for n in DEPLOY_FILES}
    token = "tls-test-" + secrets.token_hex(12)
    monkeypatch.setenv("FFVA_API_TOKEN", token)
    emulator = start_ffva("emulator", "--mode", "lockstep", "--seed", "1", "--zenoh-config", str(files["emulator"]))
    controller = start_ffva("controller", "--data-dir", str(tmp_path / "data"), "--quiet",
                            "--zenoh-config", str(files["controller"]))
    api = start_ffva("api", "--port", str(api_port), "--quiet", "--zenoh-config", str(files["api"]))
    procs = [emulator, controller, api]
    base = f"http://127.0.0.1:{api_port}/api/v1"
    auth = {"Authorization": f"Bearer {token}"}
    emulator_at, controller_at = f"tls/127.0.0.1:{port_base}", f"tls/127.0.0.1:{port_base + 1}"

    def get(http, path):
        try:
            r = http.get(base + path)
        except httpx.HTTPError:
            return None
        return r if r.status_code == 200 else None

    def last_cycle(http) -> int:
        r = get(http, "/cycles?last=1")
        return r.json()["cycles"][-1]["cycle"] if r is not None and r.json()["cycles"] else -1

    sessions = []
    try:
        with httpx.Client(timeout=10.0) as http:
            wait_until(lambda: get(http, "/rig"), 120, "the controller through the API over TLS", procs)
            # the API's plant-control query is allowed (its TLS link to the emulator may come up after the controller's)
            wait_until(lambda: get(http, "/emulator"), 30, "the emulator through the API over TLS", procs)
            r = http.put(base + "/strategy", json={"preset": "hcci-recompression"}, headers=auth)
            assert r.status_code == 200, r.text
            wait_until(lambda: last_cycle(http) >= r.json()["cycle"], 30, "the strategy's first cycle in the API",
                       procs)
            # the per-tick traces (the dashboard's) too: the first read subscribes
            wait_until(lambda: (t := get(http, "/traces")) is not None and t.json()["cycles"], 30,
                       "a whole cycle of traces through the API", procs)

            cell_ca = tls_dir / "ca.pem"
            intruder = tls_peer(tls_dir, "intruder", emulator_at, controller_at, root_ca=cell_ca)
            # trusts the cell's CA, but shows a certificate of another CA (with the controller's name)
            stranger = tls_peer(other_ca, "stranger", emulator_at, controller_at, root_ca=cell_ca)
            sessions += [intruder, stranger]
            seen = {"intruder": 0, "stranger": 0}
            lock = threading.Lock()

            def count(who):
                def callback(_sample):
                    with lock:
                        seen[who] += 1
                return callback

            statuses: list[tuple[float, dict]] = []  # the controller's, as the intruder gets them
            subscribers = [intruder.declare_subscriber(keys.controller_summary, count("intruder")),
                           intruder.declare_subscriber(keys.controller_status, lambda z: statuses.append(
                               (time.monotonic(), wire.decode_controller_message(z.payload.to_bytes())))),
                           stranger.declare_subscriber(keys.sample, count("stranger")),
                           stranger.declare_subscriber(keys.controller_summary, count("stranger"))]
            hijacker = Answerer(intruder, keys, (10.0, -10.0, 10.0, -10.0))
            fake_samples = intruder.declare_publisher(keys.sample, congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: hijacker.counts()[1] >= 1000 and seen["intruder"] >= 2, 30,
                       "the intruder to get samples and summaries", procs)
            assert hijacker.pub.matching_status.matching and fake_samples.matching_status.matching
            for i in range(200):
                hijacker.pub.put(wire.encode_command(STALE_SEQ + i, (10.0, 10.0, 10.0, 10.0)))
                hijacker.pub.put(b"\x00not a command" + bytes([i]))
                fake_samples.put(b"\x00not a sample" + bytes([i]))
            faked_at = time.monotonic()
            rpc = list(intruder.get(keys.controller_rpc, timeout=2.0,
                                    payload=wire.encode_rpc_request("set_strategy", strategy="si-eivc")))
            faults = plant_state(intruder, keys, "set_faults", faults={"drop_command_frac": 1.0})
            wait_until(lambda: hijacker.counts()[1] >= 3000, 30, "3000 hijack attempts", procs)
            hijacker.answering = False

            strategy = http.get(base + "/strategy").json()
            emulator_state = http.get(base + "/emulator").json()
            status = wait_until(lambda: [st for t, st in list(statuses) if t > faked_at + 1.2], 10,
                                "a controller status well after the fake samples", procs)[-1]
            subscribers.clear()
    finally:
        for s in sessions:
            s.close()

    assert rpc == [] and faults == []  # neither query reached its queryable
    assert strategy["strategy"]["name"] == "hcci-recompression", strategy
    assert emulator_state["fault_settings"]["drop_command_frac"] == 0.0
    assert seen["stranger"] == 0  # another CA: no link to either process
    assert status["counters"]["malformed"] == 0, status["counters"]  # no fake sample reached the controller
    emulator.send_signal(signal.SIGTERM)
    assert emulator.wait(timeout=30) == 0
    summary = json.loads([line for line in emulator.output()[0].splitlines() if line.startswith("summary: ")][-1][9:])
    assert summary["commands_stale"] == 0 and summary["commands_malformed"] == 0, summary
    assert summary["commands_applied"] >= 3000, summary
    assert controller.poll() is None and api.poll() is None
